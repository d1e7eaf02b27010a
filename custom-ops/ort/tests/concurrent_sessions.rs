//! Sessions with the tes operators created at once in a fresh process all succeed.
//!
//! Its own test binary (one test), so that the `tes` domain is not yet in ONNX's process-wide
//! domain map when the threads start: the first registration is the racy one (see
//! `tes_ops_ort::commit_with_operators`: "Trying to add a domain to DomainToVersion map, but the
//! domain is already exist" when two sessions register it at once).

#[path = "../../testdata.rs"]
mod testdata;
mod common;

use std::sync::Barrier;

#[test]
fn sessions_created_at_once_in_a_fresh_process_all_succeed() {
    let threads = 8;
    let barrier = Barrier::new(threads);
    let dir = testdata::dir();
    let results: Vec<Result<(), String>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    barrier.wait();
                    common::session(&dir, "four_ops.onnx").map(drop).map_err(|e| e.to_string())
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("session thread panicked")).collect()
    });
    let failed: Vec<&String> = results.iter().filter_map(|r| r.as_ref().err()).collect();
    assert!(failed.is_empty(), "{} of {threads} sessions failed: {failed:?}", failed.len());
}
