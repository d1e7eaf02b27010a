//! The runtime against torch's golden clip, stream semantics (padding, reset, time gaps),
//! thread independence, and refused inputs. The package is the exporter's small MVSEC step
//! (see tests/common).

mod common;

use ndarray::{s, ArrayD, IxDyn};
use tes_runtime::golden::{compare, golden_frames, run_clip, GoldenClip, Tolerance};
use tes_runtime::{Backend, Mode, Model, RuntimeError, StreamOptions};

fn clip() -> GoldenClip {
    GoldenClip::of_package(common::package()).expect("golden clip")
}

fn model(backend: Backend, mode: Mode) -> Model {
    Model::load(common::package(), backend, &common::options(mode)).expect("load model")
}

fn max_abs(a: &ArrayD<f32>, b: &ArrayD<f32>) -> f32 {
    assert_eq!(a.shape(), b.shape());
    a.iter().zip(b.iter()).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Disparity of every golden frame within 1e-4 px of torch, every named tensor compared.
fn check_against_golden(backend: Backend, mode: Mode) {
    let opts = tes_runtime::ModelOptions { trace: true, ..common::options(mode) };
    let m = Model::load(common::package(), backend, &opts).unwrap();
    let c = clip();
    let pkg = tes_model::Package::load(common::package()).unwrap();
    let got = run_clip(&m, &c).unwrap();
    let cmp = compare(&golden_frames(&c, &pkg.manifest.states), &got, Tolerance::default());
    assert!(cmp.missing.is_empty(), "{backend:?} {mode:?}: golden tensors not produced: {:?}", cmp.missing);
    assert!(cmp.first_divergence.is_none(), "{backend:?} {mode:?}: {:?}\n{:#?}", cmp.first_divergence, cmp.tensors);
    let d = cmp.tensors.iter().find(|t| t.name == "disparity").unwrap();
    assert!(d.max_abs <= 1e-4 && d.frames == c.frames.len(), "{d:?}");
    // Every named intermediate of the contract was compared.
    for name in tes_runtime::NAMED_INTERMEDIATES {
        assert!(cmp.tensors.iter().any(|t| t.name == *name), "{name} not compared");
    }
}

#[test]
fn ort_split_matches_torch_golden() {
    check_against_golden(Backend::Ort, Mode::Split);
}

#[test]
fn ort_fused_matches_torch_golden() {
    check_against_golden(Backend::Ort, Mode::Fused);
}

#[test]
fn tract_split_matches_torch_golden() {
    check_against_golden(Backend::Tract, Mode::Split);
}

#[test]
fn tract_fused_matches_torch_golden() {
    check_against_golden(Backend::Tract, Mode::Fused);
}

/// Frames of a stream: the golden clip's grids, then the same grids mirrored, so streams of
/// different seeds see different inputs.
fn inputs(seed: usize, n: usize) -> Vec<(ArrayD<f32>, ArrayD<f32>)> {
    let c = clip();
    (0..n)
        .map(|i| {
            let f = &c.frames[(i + seed) % c.frames.len()];
            let (mut l, mut r) = (f["voxel_left"].clone(), f["voxel_right"].clone());
            if seed % 2 == 1 {
                l.invert_axis(ndarray::Axis(2));
                r.invert_axis(ndarray::Axis(2));
                l = l.as_standard_layout().to_owned();
                r = r.as_standard_layout().to_owned();
            }
            (l, r)
        })
        .collect()
}

fn run_stream(m: &Model, frames: &[(ArrayD<f32>, ArrayD<f32>)]) -> Vec<ndarray::Array2<f32>> {
    let mut s = m.stream();
    frames.iter().map(|(l, r)| s.step(l.view(), r.view()).unwrap()).collect()
}

fn threads_bit_identical(backend: Backend) {
    let m = model(backend, Mode::Split);
    let streams: Vec<Vec<(ArrayD<f32>, ArrayD<f32>)>> = (0..4).map(|k| inputs(k, 4)).collect();
    let sequential: Vec<_> = streams.iter().map(|f| run_stream(&m, f)).collect();
    // 4 streams on 2 threads, interleaved frame by frame within each thread.
    let parallel: Vec<Vec<ndarray::Array2<f32>>> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..2)
            .map(|t| {
                let m = m.clone();
                let mine: Vec<&Vec<(ArrayD<f32>, ArrayD<f32>)>> = streams.iter().skip(t).step_by(2).collect();
                sc.spawn(move || {
                    let mut ss: Vec<_> = mine.iter().map(|_| m.stream()).collect();
                    let mut out: Vec<Vec<_>> = mine.iter().map(|_| Vec::new()).collect();
                    for i in 0..4 {
                        for (k, f) in mine.iter().enumerate() {
                            out[k].push(ss[k].step(f[i].0.view(), f[i].1.view()).unwrap());
                        }
                    }
                    out
                })
            })
            .collect();
        let per_thread: Vec<Vec<Vec<_>>> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        let mut all = vec![Vec::new(); 4];
        for (t, outs) in per_thread.into_iter().enumerate() {
            for (k, o) in outs.into_iter().enumerate() {
                all[t + 2 * k] = o;
            }
        }
        all
    });
    for (k, (a, b)) in sequential.iter().zip(&parallel).enumerate() {
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(x.iter().zip(y.iter()).all(|(p, q)| p.to_bits() == q.to_bits()), "stream {k} frame {i} differs");
        }
    }
    // The streams really differ from each other (the test would be vacuous otherwise).
    assert!(max_abs(&sequential[0][3].clone().into_dyn(), &sequential[1][3].clone().into_dyn()) > 1e-3);
}

#[test]
fn ort_streams_on_threads_bit_identical_to_sequential() {
    threads_bit_identical(Backend::Ort);
}

#[test]
fn tract_streams_on_threads_bit_identical_to_sequential() {
    threads_bit_identical(Backend::Tract);
}

#[test]
fn reset_and_time_gap_restart_the_state() {
    let m = model(Backend::Ort, Mode::Split);
    let f = inputs(0, 3);
    let fresh = |i: usize| m.stream().step(f[i].0.view(), f[i].1.view()).unwrap();
    let mut s = m.stream_with(StreamOptions { max_gap_us: Some(100_000) });
    let d0 = s.step_at(0, f[0].0.view(), f[0].1.view()).unwrap();
    assert_eq!(d0, fresh(0));
    // 50 ms later: state carried, so not the stateless result.
    let d1 = s.step_at(50_000, f[1].0.view(), f[1].1.view()).unwrap();
    assert!(max_abs(&d1.clone().into_dyn(), &fresh(1).into_dyn()) > 1e-4, "state had no effect");
    // 250 ms later: gap > 100 ms, automatic reset, so exactly the stateless result.
    let d2 = s.step_at(300_000, f[2].0.view(), f[2].1.view()).unwrap();
    assert_eq!(d2, fresh(2));
    assert_eq!(s.resets(), 1);
    // Time going backwards resets too; an explicit reset gives a first frame.
    let d = s.step_at(100_000, f[1].0.view(), f[1].1.view()).unwrap();
    assert_eq!(d, fresh(1));
    s.reset();
    assert_eq!(s.step(f[2].0.view(), f[2].1.view()).unwrap(), fresh(2));
}

#[test]
fn sensor_size_inputs_are_zero_padded_and_output_cropped() {
    // The same graph declared for a 66 x 90 sensor (padded 72 x 96).
    let dir = common::edited_package("sensor", |m| {
        m["input"]["height"] = 66.into();
        m["input"]["width"] = 90.into();
    });
    let small = Model::load(&dir, Backend::Ort, &common::options(Mode::Split)).unwrap();
    let full = model(Backend::Ort, Mode::Split);
    let f = inputs(0, 2);
    let (mut a, mut b) = (small.stream(), full.stream());
    for (l, r) in &f {
        let (ls, rs) = (l.slice(s![0, .., ..66, ..90]).to_owned().into_dyn(), r.slice(s![0, .., ..66, ..90]).to_owned().into_dyn());
        let mut lp = ArrayD::<f32>::zeros(IxDyn(&[1, 5, 72, 96]));
        lp.slice_mut(s![.., .., ..66, ..90]).assign(&l.slice(s![.., .., ..66, ..90]));
        let mut rp = ArrayD::<f32>::zeros(IxDyn(&[1, 5, 72, 96]));
        rp.slice_mut(s![.., .., ..66, ..90]).assign(&r.slice(s![.., .., ..66, ..90]));
        let got = a.step(ls.view(), rs.view()).unwrap();
        let want = b.step(lp.view(), rp.view()).unwrap();
        assert_eq!(got.dim(), (66, 90));
        assert_eq!(got, want.slice(s![..66, ..90]));
    }
    // Already padded inputs are accepted by the sensor-size model as well.
    let mut c = small.stream();
    let mut lp = ArrayD::<f32>::zeros(IxDyn(&[5, 72, 96]));
    lp.slice_mut(s![.., ..66, ..90]).assign(&f[0].0.slice(s![0, .., ..66, ..90]));
    let got = c.step(lp.view(), lp.view()).unwrap();
    let want = small.stream().step(lp.slice(s![.., ..66, ..90]).into_dyn(), lp.slice(s![.., ..66, ..90]).into_dyn()).unwrap();
    assert_eq!(got, want);
}

#[test]
fn bad_voxel_grids_are_typed_errors_and_leave_the_state() {
    let m = model(Backend::Ort, Mode::Split);
    let f = inputs(0, 2);
    let mut s = m.stream();
    s.step(f[0].0.view(), f[0].1.view()).unwrap();
    let wrong_size = ArrayD::<f32>::zeros(IxDyn(&[1, 5, 70, 96]));
    assert!(matches!(s.step(wrong_size.view(), f[1].1.view()), Err(RuntimeError::InputShape { ref name, .. }) if name == "voxel_left"));
    let wrong_bins = ArrayD::<f32>::zeros(IxDyn(&[1, 15, 72, 96]));
    assert!(matches!(s.step(f[1].0.view(), wrong_bins.view()), Err(RuntimeError::Bins { expected: 5, got: 15, .. })));
    let wrong_rank = ArrayD::<f32>::zeros(IxDyn(&[72, 96]));
    assert!(matches!(s.step(wrong_rank.view(), f[1].1.view()), Err(RuntimeError::InputShape { .. })));
    let mut nan = f[1].0.clone();
    nan[[0, 2, 10, 20]] = f32::NAN;
    let e = s.step(nan.view(), f[1].1.view()).unwrap_err();
    assert!(matches!(e, RuntimeError::NonFinite { .. }), "{e}");
    assert!(e.to_string().contains("NaN"), "{e}");
    let mut inf = f[1].1.clone();
    inf[[0, 0, 0, 0]] = f32::INFINITY;
    assert!(matches!(s.step(f[1].0.view(), inf.view()), Err(RuntimeError::NonFinite { .. })));
    // The refused steps did not touch the state: frame 1 equals an undisturbed stream's.
    let got = s.step(f[1].0.view(), f[1].1.view()).unwrap();
    let mut t = m.stream();
    t.step(f[0].0.view(), f[0].1.view()).unwrap();
    assert_eq!(got, t.step(f[1].0.view(), f[1].1.view()).unwrap());
}

#[test]
fn other_format_version_is_refused() {
    let dir = common::edited_package("version", |m| m["format_version"] = 99.into());
    match Model::load(&dir, Backend::Tract, &common::options(Mode::Split)) {
        Err(RuntimeError::Package(tes_model::PackageError::FormatVersion { found: 99, .. })) => {}
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a version-99 package loaded"),
    }
}

#[test]
fn modified_subgraph_is_refused_by_checksum() {
    let dir = common::edited_package("checksum", |_| {});
    let pkg = tes_model::Package::load(&dir).unwrap();
    let file = pkg.manifest.plan.iter().find_map(|s| match s {
        tes_model::Step::Subgraph { file, .. } => Some(file.clone()),
        _ => None,
    });
    let p = dir.join(file.unwrap());
    let mut bytes = std::fs::read(&p).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 1;
    std::fs::write(&p, bytes).unwrap();
    let e = Model::load(&dir, Backend::Tract, &common::options(Mode::Split)).err().expect("refused");
    assert!(matches!(e, RuntimeError::Package(tes_model::PackageError::Checksum { .. })), "{e}");
}

/// `ModelOptions::ort_profile`: each ONNX Runtime session writes its per-node profile into the
/// directory when the model is dropped, one file per subgraph, with every run and its nodes.
#[test]
fn ort_profile_writes_each_sessions_runs() {
    let dir = std::env::temp_dir().join(format!("tes-ort-profile-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let opts = tes_runtime::ModelOptions { ort_profile: Some(dir.clone()), ..common::options(Mode::Split) };
    let m = Model::load(common::package(), Backend::Ort, &opts).unwrap();
    let f = inputs(3, 2);
    run_stream(&m, &f);
    drop(m);
    let pkg = tes_model::Package::load(common::package()).unwrap();
    let graphs: Vec<String> = pkg
        .manifest
        .plan
        .iter()
        .filter_map(|s| match s {
            tes_model::Step::Subgraph { file, .. } => Some(file.clone()),
            _ => None,
        })
        .collect();
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files.len(), graphs.len(), "{files:?}");
    for g in &graphs {
        let file = files.iter().find(|p| p.file_name().unwrap().to_string_lossy().starts_with(g.as_str())).expect(g);
        let events: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(file).unwrap()).unwrap();
        let runs = events.iter().filter(|e| e["name"] == "model_run").count();
        assert_eq!(runs, f.len(), "{g}: one profiled run per frame");
        assert!(events.iter().any(|e| e["cat"] == "Node"), "{g}: node events");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
