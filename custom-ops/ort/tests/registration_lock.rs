//! The adapter serialises the creation of sessions with the tes operators until the first has
//! succeeded (the cure of ONNX Runtime's registration race, `tes_ops_ort::commit_with_operators`),
//! checked directly: deterministic, where the race itself shows only with some timing.
//!
//! Its own test binary (one test): it must see the process's first registration.

#[path = "../../testdata.rs"]
mod testdata;
mod common;

use std::sync::Barrier;
use std::time::{Duration, Instant};

use ort::session::Session;

#[test]
fn creations_overlap_only_after_the_first_succeeded() {
    let threads = 4;
    let barrier = Barrier::new(threads);
    let dir = testdata::dir();
    // Each commit's [start, end): the adapter runs the commit closure under its lock until one
    // session exists, so the first commit to finish overlaps no other.
    let spans: Vec<(Instant, Instant)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let builder = Session::builder(common::env()).unwrap();
                    barrier.wait();
                    let mut span = None;
                    tes_ops_ort::commit_with_operators(builder, |b| {
                        let start = Instant::now();
                        // Long enough that commits running at once would overlap.
                        std::thread::sleep(Duration::from_millis(50));
                        let session = b.commit_from_file(dir.join("four_ops.onnx"));
                        span = Some((start, Instant::now()));
                        session
                    })
                    .expect("session");
                    span.expect("the commit ran")
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("session thread panicked")).collect()
    });
    let first = *spans.iter().min_by_key(|(_, end)| *end).unwrap();
    for &(start, end) in &spans {
        if (start, end) != first {
            assert!(start >= first.1, "a creation started while the first was still running");
        }
    }
}
