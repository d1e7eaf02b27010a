//! A catalogue of bad inputs across the subcommands. Each case asserts exit status 1, a message
//! that names the problem, no panic text, and nothing left in the folder of `--out` (no
//! `.OUT.partial-PID`, no temporary file). Then the interrupt cases: SIGINT and SIGTERM remove
//! the staging folder and exit 130 / 143 with one line; a SIGKILLed run's staging folder is
//! removed by the next run beside it. And two layout cases that must read correctly, not
//! merely not fail: Fortran-order and big-endian `.npy` inputs give the C-order result.

use std::ffi::OsString;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

fn tes() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_tes"));
    c.env("RUST_BACKTRACE", "1");
    c
}

/// The shipped model converted once per test process.
fn package() -> &'static Path {
    static PKG: OnceLock<PathBuf> = OnceLock::new();
    PKG.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("catalogue-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let pkg = dir.join("pkg");
        let out = tes().arg("convert").arg(root().join("models/mvsec-synthetic/model.onnx")).arg("--out").arg(&pkg).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        pkg
    })
}

/// Sensor 72 x 96, 5 bins (models/mvsec-synthetic).
const B: usize = 5;
const H: usize = 72;
const W: usize = 96;

use tes_events::npy::{f32_le_bytes as f32_le, npy_bytes};

/// A sparse voxel texture for frame `t` (C order `[T, 2, B, H, W]` values).
fn voxel_value(t: usize, s: usize, b: usize, y: usize, x: usize) -> f32 {
    let k = (t * 7 + s * 3 + b * 5 + y * 11 + x * 13) % 17;
    if k < 3 { (k as f32 - 1.0) * 0.5 } else { 0.0 }
}

fn voxels_c(frames: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(frames * 2 * B * H * W);
    for t in 0..frames {
        for s in 0..2 {
            for b in 0..B {
                for y in 0..H {
                    for x in 0..W {
                        v.push(voxel_value(t, s, b, y, x));
                    }
                }
            }
        }
    }
    v
}

fn voxels_fortran(frames: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(frames * 2 * B * H * W);
    for x in 0..W {
        for y in 0..H {
            for b in 0..B {
                for s in 0..2 {
                    for t in 0..frames {
                        v.push(voxel_value(t, s, b, y, x));
                    }
                }
            }
        }
    }
    v
}

fn npz_bytes(members: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    for (name, bytes) in members {
        w.start_file(format!("{name}.npy"), zip::write::FileOptions::default()).unwrap();
        w.write_all(bytes).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// An event pair npz: `n` events per camera, `dt` us apart; `edit` changes the columns.
fn pair_npz(n: usize, dt: f64, edit: impl Fn(&str, &str, &mut Vec<f64>)) -> Vec<u8> {
    let mut members = Vec::new();
    for side in ["left", "right"] {
        for k in ["x", "y", "t", "p"] {
            let mut col: Vec<f64> = (0..n)
                .map(|i| match k {
                    "x" => (i * 7 % W) as f64,
                    "y" => (i * 5 % H) as f64,
                    "t" => i as f64 * dt,
                    _ => (i % 2) as f64,
                })
                .collect();
            edit(side, k, &mut col);
            let data: Vec<u8> = col.iter().flat_map(|v| v.to_le_bytes()).collect();
            members.push((format!("{side}_{k}"), npy_bytes("<f8", false, &[col.len()], &data)));
        }
    }
    let refs: Vec<(&str, Vec<u8>)> = members.iter().map(|(n, b)| (n.as_str(), b.clone())).collect();
    npz_bytes(&refs)
}

const DV_XML: &str = r#"<dv version="2.0"><node name="outInfo" path="/o/"><node name="0" path="/o/0/"><attr key="typeIdentifier" type="string">EVTS</attr><node name="info" path="/o/0/info/"><attr key="sizeX" type="int">WIDTH</attr><attr key="sizeY" type="int">HEIGHT</attr></node></node></node></dv>"#;

/// AEDAT4 bytes: a valid header with `xml`, then `packets` as (declared length, body).
fn aedat4(xml: &str, packets: &[(u32, Vec<u8>)]) -> Vec<u8> {
    use aedat::base::ioheader_generated as ioh;
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let desc = fbb.create_string(xml);
    let h = ioh::Ioheader::create(&mut fbb, &ioh::IoheaderArgs { compression: ioh::Compression::None, file_data_position: -1, description: Some(desc) });
    fbb.finish_size_prefixed(h, None);
    let mut out = b"#!AER-DAT4.0\r\n".to_vec();
    out.extend_from_slice(fbb.finished_data());
    for (n, body) in packets {
        out.extend_from_slice(&0u32.to_le_bytes());
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(body);
    }
    out
}

/// An AEDAT4 event packet (declared length, body) with events at `ts` (us).
fn event_packet(ts: &[i64]) -> (u32, Vec<u8>) {
    use aedat::events_generated as evg;
    let events: Vec<evg::Event> =
        ts.iter().enumerate().map(|(i, &t)| evg::Event::new(t, (i * 7 % W) as i16, (i * 5 % H) as i16, i % 2 == 0)).collect();
    let mut b = flatbuffers::FlatBufferBuilder::new();
    let v = b.create_vector(&events);
    let p = evg::EventPacket::create(&mut b, &evg::EventPacketArgs { elements: Some(v) });
    evg::finish_size_prefixed_event_packet_buffer(&mut b, p);
    let body = b.finished_data().to_vec();
    (body.len() as u32, body)
}

fn dv_xml(h: usize, w: usize) -> String {
    DV_XML.replace("WIDTH", &w.to_string()).replace("HEIGHT", &h.to_string())
}

fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: `c` is a valid NUL-terminated path for the call's duration.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0, "mkfifo {}", p.display());
}

/// A copy of the package with its manifest edited.
fn edited_package(work: &Path, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let dst = work.join("pkg");
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(package()).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    let mp = dst.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&mp).unwrap()).unwrap();
    edit(&mut m);
    std::fs::write(&mp, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    dst
}

fn set_input_shape(m: &mut serde_json::Value, name: &str, shape: serde_json::Value) {
    for t in m["inputs"].as_array_mut().unwrap() {
        if t["name"] == name {
            t["shape"] = shape.clone();
        }
    }
}

/// A DSEC sequence folder: `events.h5` for both cameras (`n` events) and `map` as the left
/// camera's rectify map (`None`: a proper one).
fn dsec_folder(root: &Path, map_shape: Option<[usize; 3]>, huge_ms_to_idx: bool) {
    for side in ["left", "right"] {
        let d = root.join("events").join(side);
        std::fs::create_dir_all(&d).unwrap();
        let f = hdf5::File::create(d.join("events.h5")).unwrap();
        let g = f.create_group("events").unwrap();
        let n = 100;
        let t: Vec<i64> = (0..n).map(|i| i * 1000).collect();
        g.new_dataset_builder().with_data(&(0..n).map(|i| (i % W as i64) as u16).collect::<Vec<_>>()).create("x").unwrap();
        g.new_dataset_builder().with_data(&(0..n).map(|i| (i % H as i64) as u16).collect::<Vec<_>>()).create("y").unwrap();
        g.new_dataset_builder().with_data(&t).create("t").unwrap();
        g.new_dataset_builder().with_data(&vec![1u8; n as usize]).create("p").unwrap();
        if huge_ms_to_idx {
            f.new_dataset::<u64>().chunk(4096).shape([100_000_000_000usize]).create("ms_to_idx").unwrap();
        } else {
            let ms: Vec<u64> = (0..=n as u64 + 1).map(|m| m.min(n as u64)).collect();
            f.new_dataset_builder().with_data(&ms).create("ms_to_idx").unwrap();
        }
        f.new_dataset::<i64>().create("t_offset").unwrap().write_scalar(&0i64).unwrap();
        let m = hdf5::File::create(d.join("rectify_map.h5")).unwrap();
        match map_shape {
            Some(s) if side == "left" => {
                let ds = m.new_dataset::<f32>().chunk([s[0].min(64), s[1].min(64), 2]).shape(s).create("rectify_map").unwrap();
                if s[0] * s[1] <= 1 << 20 {
                    // A small map is stored (the storage check passes); a huge one is declared only.
                    ds.write(&ndarray::Array3::<f32>::zeros((s[0], s[1], s[2]))).unwrap();
                }
            }
            _ => {
                let a = ndarray::Array3::<f32>::from_shape_fn((H, W, 2), |(y, x, c)| if c == 0 { x as f32 } else { y as f32 });
                m.new_dataset_builder().with_data(&a).create("rectify_map").unwrap();
            }
        }
    }
}

/// Builds a case's inputs in the work folder; returns its arguments.
type Setup = Box<dyn Fn(&Path) -> Vec<OsString>>;

struct Case {
    name: &'static str,
    /// Builds the inputs in the work folder; returns the arguments (`OUT` is replaced by the
    /// `--out` path inside the work folder).
    setup: Setup,
    expect: &'static [&'static str],
}

fn args(v: &[&dyn AsRef<std::ffi::OsStr>]) -> Vec<OsString> {
    v.iter().map(|a| a.as_ref().to_os_string()).collect()
}

fn run_voxels(p: &Path) -> Vec<OsString> {
    args(&[&"run", &package(), &"--events", &p, &"--out", &"OUT", &"--backend", &"tract"])
}

fn run_events(p: &Path, extra: &[&str]) -> Vec<OsString> {
    let mut a = args(&[&"run", &package(), &"--events", &p, &"--out", &"OUT", &"--backend", &"tract"]);
    a.extend(extra.iter().map(OsString::from));
    a
}

fn cases() -> Vec<Case> {
    let c = |name: &'static str, expect: &'static [&'static str], setup: Setup| Case { name, setup, expect };
    let voxel_file = |bytes: Vec<u8>| -> Setup {
        Box::new(move |w: &Path| {
            let p = w.join("v.npy");
            std::fs::write(&p, &bytes).unwrap();
            run_voxels(&p)
        })
    };
    let file = |name: &'static str, bytes: Vec<u8>, extra: &'static [&'static str]| -> Setup {
        Box::new(move |w: &Path| {
            let p = w.join(name);
            std::fs::write(&p, &bytes).unwrap();
            run_events(&p, extra)
        })
    };
    let one_frame = f32_le(&voxels_c(1));
    let st = |header: &str, data: usize| {
        let mut b = (header.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(header.as_bytes());
        b.extend(vec![0u8; data]);
        b
    };
    let grid = B * H * W * 4;
    let aedat_pair = |l: Vec<u8>, r: Vec<u8>| -> Setup {
        Box::new(move |w: &Path| {
            let (lp, rp) = (w.join("l.aedat4"), w.join("r.aedat4"));
            std::fs::write(&lp, &l).unwrap();
            std::fs::write(&rp, &r).unwrap();
            let mut a = run_events(&lp, &[]);
            a.extend(args(&[&"--events-right", &rp]));
            a
        })
    };
    let good_aedat = aedat4(&dv_xml(H, W), &[]);
    let manifest_case = |edit: fn(&mut serde_json::Value)| -> Setup {
        Box::new(move |w: &Path| {
            let pkg = edited_package(w, edit);
            let v = w.join("v.npy");
            std::fs::write(&v, npy_bytes("<f4", false, &[1, 2, B, H, W], &f32_le(&voxels_c(1)))).unwrap();
            args(&[&"run", &pkg, &"--events", &v, &"--out", &"OUT", &"--backend", &"tract"])
        })
    };
    let inspect_case = |edit: fn(&mut serde_json::Value)| -> Setup {
        Box::new(move |w: &Path| args(&[&"inspect", &edited_package(w, edit)]))
    };
    vec![
        // ---- tes run: voxel sequences
        c("npy declaring 1e9 frames in 128 bytes", &["bytes of data", "the file has"], voxel_file(npy_bytes("<f4", false, &[1_000_000_000, 2, B, H, W], &[0; 64]))),
        c("npy of rank 4", &["expected [T, 2, B, H, W]"], voxel_file(npy_bytes("<f4", false, &[1, B, H, W], &one_frame[..grid]))),
        c("npy with 3 bins for a 5-bin model", &["3 time bins", "the model takes 5"], voxel_file(npy_bytes("<f4", false, &[1, 2, 3, H, W], &vec![0; 2 * 3 * H * W * 4]))),
        c("npy of complex numbers", &["unsupported dtype `<c8`"], voxel_file(npy_bytes("<c8", false, &[1, 2, B, H, W], &vec![0; grid * 4]))),
        c("npy cut short", &["the file has"], voxel_file(npy_bytes("<f4", false, &[2, 2, B, H, W], &one_frame))),
        c("npy with a garbage header", &["malformed .npy header"], voxel_file(b"\x93NUMPY\x01\x00\x10\x00{'descr' '<f4'}\n".to_vec())),
        c("not an npy at all", &["not an .npy file"], voxel_file(b"hello world, not numpy".to_vec())),
        c("npy with no frames", &["no frames"], voxel_file(npy_bytes("<f4", false, &[0, 2, B, H, W], &[]))),
        c("npy with a NaN", &["must be finite"], voxel_file({
            let mut v = voxels_c(1);
            v[17] = f32::NAN;
            npy_bytes("<f4", false, &[1, 2, B, H, W], &f32_le(&v))
        })),
        c("safetensors with a garbage header", &["not a safetensors file"], file("v.safetensors", st("{not json", 0), &[])),
        c("safetensors offsets past the data", &["data_offsets", "needs"], file("v.safetensors", st(r#"{"voxel_left":{"dtype":"F32","shape":[100,5,72,96],"data_offsets":[0,16]},"voxel_right":{"dtype":"F32","shape":[100,5,72,96],"data_offsets":[0,16]}}"#, 16), &[])),
        c("safetensors without voxel_right", &["no tensor `voxel_right`"], file("v.safetensors", st(r#"{"voxel_left":{"dtype":"F32","shape":[1,1,1,1],"data_offsets":[0,4]}}"#, 4), &[])),
        c("a FIFO as the voxel file", &["not a regular file"], Box::new(|w: &Path| {
            let p = w.join("fifo.npy");
            mkfifo(&p);
            run_voxels(&p)
        })),
        c("an unknown input extension", &["expected a .npy / .safetensors voxel sequence"], file("v.txt", b"1 2 3".to_vec(), &[])),
        c("a missing input file", &["no-such.npy", "No such file"], Box::new(|w: &Path| run_voxels(&w.join("no-such.npy")))),
        // ---- tes run: event files
        c("two events 1e13 us apart", &["limit of 1000000"], file("ev.npz", pair_npz(50, 1000.0, |_, k, col| if k == "t" { col[49] = 1e13 }), &[])),
        c("--window-us 1", &["window length 1 us", "1000..=10000000"], file("ev.npz", pair_npz(50, 1000.0, |_, _, _| {}), &["--window-us", "1"])),
        c("--window-us -5", &["window length -5 us"], file("ev.npz", pair_npz(50, 1000.0, |_, _, _| {}), &["--window-us=-5"])),
        c("--protocol clip:300 (15 s read at once)", &["clip:300 reads 300 windows", "10000000 us"], file("ev.npz", pair_npz(50, 1000.0, |_, _, _| {}), &["--protocol", "clip:300"])),
        c("a truncated npz", &["ev.npz", "zip"], file("ev.npz", pair_npz(50, 1000.0, |_, _, _| {})[..200].to_vec(), &[])),
        c("an npz without right_p", &["missing array `right_p`"], file("ev.npz", {
            let full = pair_npz(5, 1000.0, |_, _, _| {});
            let _ = full;
            let mut members = Vec::new();
            for (side, k) in [("left", "x"), ("left", "y"), ("left", "t"), ("left", "p"), ("right", "x"), ("right", "y"), ("right", "t")] {
                members.push((format!("{side}_{k}"), npy_bytes("<f8", false, &[1], &0f64.to_le_bytes())));
            }
            let refs: Vec<(&str, Vec<u8>)> = members.iter().map(|(n, b)| (n.as_str(), b.clone())).collect();
            npz_bytes(&refs)
        }, &[])),
        c("npz columns of different lengths", &["arrays of different lengths"], file("ev.npz", pair_npz(50, 1000.0, |s, k, col| if s == "left" && k == "y" { col.pop(); }), &[])),
        c("npz timestamps going backwards", &["timestamps go backwards"], file("ev.npz", pair_npz(50, 1000.0, |s, k, col| if s == "right" && k == "t" { col.swap(10, 11) }), &[])),
        c("AEDAT4 of random bytes", &["wrong magic number"], aedat_pair((0..200u32).map(|i| (i * 37 % 251) as u8).collect(), good_aedat.clone())),
        c("AEDAT4 header declaring 4 GiB", &["the file header declares 4294967295 bytes"], aedat_pair({
            let mut b = b"#!AER-DAT4.0\r\n".to_vec();
            b.extend_from_slice(&u32::MAX.to_le_bytes());
            b.extend_from_slice(&[0; 64]);
            b
        }, good_aedat.clone())),
        c("AEDAT4 with a corrupt header flatbuffer", &["corrupt file header"], aedat_pair({
            let mut b = b"#!AER-DAT4.0\r\n".to_vec();
            b.extend_from_slice(&32u32.to_le_bytes());
            b.extend_from_slice(&[0xff; 32]);
            b
        }, good_aedat.clone())),
        c("AEDAT4 with a malformed XML description", &["stream description", "closed by"], aedat_pair(aedat4("<dv><node name=\"outInfo\"></dv>", &[]), good_aedat.clone())),
        c("AEDAT4 with a non-numeric sensor size", &["sizeX `wide` is not a size"], aedat_pair(aedat4(&DV_XML.replace("WIDTH", "wide").replace("HEIGHT", "72"), &[]), good_aedat.clone())),
        c("AEDAT4 packet declaring more than the file", &["declares 4000000000 bytes"], aedat_pair(aedat4(&dv_xml(H, W), &[(4_000_000_000, vec![1, 2, 3])]), good_aedat.clone())),
        c("AEDAT4 packet that is not an event packet", &["not an event packet"], aedat_pair(aedat4(&dv_xml(H, W), &[(16, vec![7; 16])]), good_aedat.clone())),
        c("AEDAT4 events 1e13 us apart", &["windows of 50000 us on the way", "limit of 1000000"], {
            let ts: Vec<i64> = (0..50).map(|i| i * 1000).chain([10_000_000_000_000]).collect();
            let f = aedat4(&dv_xml(H, W), &[event_packet(&ts[..50]), event_packet(&ts[50..])]);
            aedat_pair(f.clone(), f)
        }),
        c("AEDAT4 cameras of different sizes", &["left is 72x96, right is 10x96"], aedat_pair(good_aedat.clone(), aedat4(&dv_xml(10, W), &[]))),
        c("DSEC rectify map declaring 200000 x 200000", &["rectify_map", "each side must be 1..=16384"], Box::new(|w: &Path| {
            let d = w.join("seq");
            dsec_folder(&d, Some([200_000, 200_000, 2]), false);
            run_events(&d, &[])
        })),
        c("DSEC rectify map of another size", &["the events are 10x12, the model takes 72x96"], Box::new(|w: &Path| {
            let d = w.join("seq");
            dsec_folder(&d, Some([10, 12, 2]), false);
            run_events(&d, &[])
        })),
        c("DSEC ms_to_idx declaring 1e11 entries", &["ms_to_idx", "chunks, the file holds"], Box::new(|w: &Path| {
            let d = w.join("seq");
            dsec_folder(&d, None, true);
            run_events(&d, &[])
        })),
        c("DSEC folder without the right camera", &["missing events/right/events.h5"], Box::new(|w: &Path| {
            let d = w.join("seq");
            dsec_folder(&d, None, false);
            std::fs::remove_dir_all(d.join("events/right")).unwrap();
            std::fs::create_dir_all(d.join("events/right")).unwrap();
            run_events(&d, &[])
        })),
        c("MVSEC file that is not HDF5", &["HDF5"], file("x_data.hdf5", b"not hdf5".to_vec(), &[])),
        c("MVSEC depth timestamps declaring 1e11 entries", &["depth_image_rect_ts", "chunks, the file holds"], Box::new(|w: &Path| {
            let p = w.join("m_data.hdf5");
            let f = hdf5::File::create(&p).unwrap();
            f.new_dataset_builder().with_data(&ndarray::Array2::<f64>::zeros((4, 4))).create("davis/left/events").unwrap();
            f.new_dataset_builder().with_data(&ndarray::Array2::<f64>::zeros((4, 4))).create("davis/right/events").unwrap();
            f.new_dataset::<f64>().chunk([1, 260, 346]).shape([1usize, 260, 346]).create("davis/left/depth_image_rect").unwrap();
            f.new_dataset::<f64>().chunk(4096).shape([100_000_000_000usize]).create("davis/left/depth_image_rect_ts").unwrap();
            run_events(&p, &[])
        })),
        // ---- tes run: packages and options
        c("a folder that is not a package", &["manifest.json"], Box::new(|w: &Path| {
            let v = w.join("v.npy");
            std::fs::write(&v, npy_bytes("<f4", false, &[1, 2, B, H, W], &f32_le(&voxels_c(1)))).unwrap();
            args(&[&"run", &w, &"--events", &v, &"--out", &"OUT"])
        })),
        c("a state of 2^40 x 2^40 elements", &["a stream would allocate", "limit 8192 MiB"], manifest_case(|m| {
            let big = serde_json::json!([1099511627776i64, 1099511627776i64]);
            m["states"][0]["shape"] = big.clone();
            let name = m["states"][0]["input"].as_str().unwrap().to_string();
            set_input_shape(m, &name, big);
        })),
        c("a state of 2^20 x 2^20 elements (4 TiB, consistent)", &["MiB", "limit"], manifest_case(|m| {
            let big = serde_json::json!([1048576, 1048576]);
            m["states"][0]["shape"] = big.clone();
            let name = m["states"][0]["input"].as_str().unwrap().to_string();
            set_input_shape(m, &name, big);
        })),
        c("a sensor larger than the padded size", &["at most the padded size"], manifest_case(|m| m["input"]["height"] = serde_json::json!(100000))),
        c("-1 time bins", &["expected float32 [1, B,"], manifest_case(|m| {
            set_input_shape(m, "voxel_left", serde_json::json!([1, -1, 72, 96]));
            set_input_shape(m, "voxel_right", serde_json::json!([1, -1, 72, 96]));
        })),
        c("2^62 time bins", &["expected float32 [1, B,"], manifest_case(|m| {
            set_input_shape(m, "voxel_left", serde_json::json!([1, 4611686018427387904i64, 72, 96]));
            set_input_shape(m, "voxel_right", serde_json::json!([1, 4611686018427387904i64, 72, 96]));
        })),
        c("a manifest voxel shape the subgraph does not take", &["the manifest says", "subgraph_"], manifest_case(|m| {
            set_input_shape(m, "voxel_left", serde_json::json!([1, 5, 144, 96]));
            set_input_shape(m, "voxel_right", serde_json::json!([1, 5, 144, 96]));
            m["input"]["padded_height"] = serde_json::json!(144);
        })),
        c("a FIFO in place of a subgraph", &["subgraph_00.onnx", "not a regular file"], Box::new(|w: &Path| {
            let pkg = edited_package(w, |_| {});
            std::fs::remove_file(pkg.join("subgraph_00.onnx")).unwrap();
            mkfifo(&pkg.join("subgraph_00.onnx"));
            args(&[&"inspect", &pkg])
        })),
        c("a symlink leaving the package", &["outside the package"], Box::new(|w: &Path| {
            let pkg = edited_package(w, |_| {});
            let outside = w.join("elsewhere.onnx");
            std::fs::rename(pkg.join("subgraph_00.onnx"), &outside).unwrap();
            std::os::unix::fs::symlink(&outside, pkg.join("subgraph_00.onnx")).unwrap();
            args(&[&"inspect", &pkg])
        })),
        c("a garbage subgraph with a matching checksum", &["subgraph_00.onnx:", "decode"], Box::new(|w: &Path| {
            let pkg = edited_package(w, |_| {});
            let junk = b"\xff\xff\xff\xff garbage".to_vec();
            std::fs::write(pkg.join("subgraph_00.onnx"), &junk).unwrap();
            let mp = pkg.join("manifest.json");
            let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&mp).unwrap()).unwrap();
            m["files"]["subgraph_00.onnx"] = tes_model::package::sha256_hex(&junk).into();
            std::fs::write(&mp, serde_json::to_vec(&m).unwrap()).unwrap();
            args(&[&"inspect", &pkg])
        })),
        c("--threads 100000", &["100000 intra-op threads", "limit is 256"], Box::new(|w: &Path| {
            let v = w.join("v.npy");
            std::fs::write(&v, npy_bytes("<f4", false, &[1, 2, B, H, W], &f32_le(&voxels_c(1)))).unwrap();
            let mut a = run_voxels(&v);
            a.extend(args(&[&"--threads", &"100000"]));
            a
        })),
        c("--out below a regular file", &["is a file, not a folder"], Box::new(|w: &Path| {
            let v = w.join("v.npy");
            std::fs::write(&v, npy_bytes("<f4", false, &[1, 2, B, H, W], &f32_le(&voxels_c(1)))).unwrap();
            std::fs::write(w.join("afile"), b"").unwrap();
            args(&[&"run", &package(), &"--events", &v, &"--out", &w.join("afile/out"), &"--backend", &"tract"])
        })),
        c("--out that exists", &["already exists"], Box::new(|w: &Path| {
            let v = w.join("v.npy");
            std::fs::write(&v, npy_bytes("<f4", false, &[1, 2, B, H, W], &f32_le(&voxels_c(1)))).unwrap();
            std::fs::create_dir(w.join("taken")).unwrap();
            args(&[&"run", &package(), &"--events", &v, &"--out", &w.join("taken"), &"--backend", &"tract"])
        })),
        // ---- tes inspect
        c("inspect a package tes run would refuse", &["invalid manifest", "72x5000", "at most the padded size"], inspect_case(|m| m["input"]["width"] = serde_json::json!(5000))),
        c("inspect a FIFO", &["not a package folder or a regular file"], Box::new(|w: &Path| {
            let p = w.join("m.onnx");
            mkfifo(&p);
            args(&[&"inspect", &p])
        })),
        // ---- tes eval
        c("eval a stack declaring (1e9, 0, 0)", &["empty frames"], Box::new(|w: &Path| {
            let p = w.join("pred.npy");
            std::fs::write(&p, npy_bytes("<f4", false, &[1_000_000_000, 0, 0], &[])).unwrap();
            args(&[&"eval", &p, &p, &"--dataset", &"mvsec"])
        })),
        c("eval a stack cut short", &["the file has"], Box::new(|w: &Path| {
            let p = w.join("pred.npy");
            std::fs::write(&p, npy_bytes("<f4", false, &[10, 4, 4], &[0; 64])).unwrap();
            args(&[&"eval", &p, &p, &"--dataset", &"dsec"])
        })),
        c("eval a stack of strings", &["unsupported dtype `<U4`"], Box::new(|w: &Path| {
            let p = w.join("pred.npy");
            std::fs::write(&p, npy_bytes("<U4", false, &[1, 2, 2], &[0; 64])).unwrap();
            args(&[&"eval", &p, &p, &"--dataset", &"dsec"])
        })),
        // ---- tes bench, tes convert
        c("bench --frames 0", &["--frames 0"], Box::new(|_: &Path| args(&[&"bench", &package(), &"--frames", &"0", &"--no-python", &"--backend", &"tract"]))),
        c("convert a file that is not ONNX", &["cannot decode the ONNX protobuf"], Box::new(|w: &Path| {
            let p = w.join("m.onnx");
            std::fs::write(&p, b"\xff\xff\xff\xff not onnx").unwrap();
            args(&[&"convert", &p, &"--out", &"OUT"])
        })),
        c("convert with --out below a file", &["is a file, not a folder"], Box::new(|w: &Path| {
            std::fs::write(w.join("afile"), b"").unwrap();
            args(&[&"convert", &root().join("models/mvsec-synthetic/model.onnx"), &"--out", &w.join("afile/pkg")])
        })),
    ]
}

fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = walk(dir).iter().map(|p| p.strip_prefix(dir).unwrap().display().to_string()).collect();
    v.sort();
    v
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        out.push(p.clone());
        if e.file_type().unwrap().is_dir() {
            out.extend(walk(&p));
        }
    }
    out
}

fn check_failure(out: &Output, expect: &[&str]) -> Result<(), String> {
    let err = String::from_utf8_lossy(&out.stderr);
    let mut problems = Vec::new();
    if out.status.code() != Some(1) {
        problems.push(format!("exit status {:?}, expected 1", out.status.code()));
    }
    for e in expect {
        if !err.contains(e) {
            problems.push(format!("message lacks {e:?}"));
        }
    }
    for bad in ["panicked", "RUST_BACKTRACE", "stack backtrace", "memory allocation of"] {
        if err.contains(bad) {
            problems.push(format!("panic text {bad:?}"));
        }
    }
    // Where the ONNX Runtime library was found by searching (not ORT_DYLIB_PATH), a line says
    // where: information, not part of the error.
    let found_ort = |l: &str| l.starts_with("ONNX Runtime: ") && l.contains(" (from ");
    let lines = err.lines().filter(|l| !l.trim().is_empty() && !found_ort(l)).count();
    if lines != 1 {
        problems.push(format!("{lines} lines on stderr, expected one"));
    }
    if problems.is_empty() { Ok(()) } else { Err(format!("{}; stderr: {err}", problems.join(", "))) }
}

#[test]
fn bad_inputs_fail_cleanly() {
    let cases = cases();
    assert!(cases.len() >= 40, "{} cases", cases.len());
    let base = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for (i, case) in cases.iter().enumerate() {
        let work = base.path().join(format!("case{i:02}"));
        std::fs::create_dir(&work).unwrap();
        let out_path = work.join("out");
        let a: Vec<OsString> = (case.setup)(&work).into_iter().map(|a| if a == "OUT" { out_path.clone().into() } else { a }).collect();
        let before = listing(&work);
        let t0 = Instant::now();
        let out = tes().args(&a).output().unwrap();
        let mut r = check_failure(&out, case.expect);
        let after = listing(&work);
        if after != before {
            let new: Vec<&String> = after.iter().filter(|p| !before.contains(p)).collect();
            r = r.and(Err(format!("left behind: {new:?}")));
        }
        if let Err(e) = r {
            failures.push(format!("[{i}] {}: {e}", case.name));
        }
        eprintln!("[{i:02}] {:.2} s  {}", t0.elapsed().as_secs_f64(), case.name);
    }
    assert!(failures.is_empty(), "{} of {} cases failed:\n{}", failures.len(), cases.len(), failures.join("\n"));
}

/// `frames` of a voxel npy for a long run (about 30 ms a frame: longer than the signal takes).
/// Only the first frame is written; the rest is a hole the file system reads as zeros, so the
/// 800 MB input takes no disk (CI machines have little).
fn long_input(dir: &Path, frames: usize) -> PathBuf {
    let p = dir.join("long.npy");
    let one = f32_le(&voxels_c(1));
    let mut b = npy_bytes("<f4", false, &[frames, 2, B, H, W], &[]);
    let total = (b.len() + frames * one.len()) as u64;
    b.extend_from_slice(&one);
    let mut f = std::fs::File::create(&p).unwrap();
    f.write_all(&b).unwrap();
    f.set_len(total).unwrap();
    p
}

/// Starts `tes run` into `out` and waits until its staging folder holds a frame.
fn start_run(input: &Path, out: &Path) -> (std::process::Child, PathBuf) {
    let child = tes()
        .args(args(&[&"run", &package(), &"--events", &input, &"--out", &out, &"--backend", &"ort"]))
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let staging = out.parent().unwrap().join(format!(".{}.partial-{}", out.file_name().unwrap().to_string_lossy(), child.id()));
    let t0 = Instant::now();
    while !staging.join("disparity/000001.png").exists() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no frame written in 120 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    (child, staging)
}

#[test]
fn interrupts_leave_nothing() {
    if std::env::var_os("ORT_DYLIB_PATH").is_none() {
        eprintln!("SKIPPED interrupts_leave_nothing: ORT_DYLIB_PATH is not set (the run uses ONNX Runtime for speed)");
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let input = long_input(d.path(), 3000);
    let work = d.path().join("work");
    std::fs::create_dir(&work).unwrap();
    for (sig, code, name) in [(libc::SIGINT, 130, "SIGINT"), (libc::SIGTERM, 143, "SIGTERM")] {
        let out = work.join("out");
        let (child, staging) = start_run(&input, &out);
        // SAFETY: signalling a child process we started and have not reaped.
        assert_eq!(unsafe { libc::kill(child.id() as i32, sig) }, 0);
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{name}: {err}");
        assert!(err.contains(&format!("interrupted ({name}): removed the unfinished output")), "{name}: {err}");
        assert!(!staging.exists() && !out.exists(), "{name} left {:?}", listing(&work));
        assert!(listing(&work).is_empty(), "{name} left {:?}", listing(&work));
    }
    // SIGKILL leaves the staging folder; the next run beside it removes it.
    let out = work.join("out");
    let (mut child, staging) = start_run(&input, &out);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(staging.exists());
    let short = d.path().join("short.npy");
    std::fs::write(&short, npy_bytes("<f4", false, &[1, 2, B, H, W], &f32_le(&voxels_c(1)))).unwrap();
    let o = tes().args(args(&[&"run", &package(), &"--events", &short, &"--out", &work.join("other"), &"--backend", &"ort"])).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(listing(&work), vec!["other", "other/disparity", "other/disparity/000000.png", "other/frames.txt"]);
}

#[test]
fn convert_sweeps_stale_staging() {
    let d = tempfile::tempdir().unwrap();
    let mut child = Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let stale = d.path().join(format!(".pkg.partial-{dead}"));
    std::fs::create_dir(&stale).unwrap();
    std::fs::write(stale.join("subgraph_00.onnx"), b"half").unwrap();
    let o = tes().arg("convert").arg(root().join("models/mvsec-synthetic/model.onnx")).arg("--out").arg(d.path().join("pkg2")).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!stale.exists());
    assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
}

fn run_ok(input: &Path, out: &Path) {
    let o = tes()
        .args(args(&[&"run", &package(), &"--events", &input, &"--out", &out, &"--backend", &"tract", &"--npy"]))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn every_npy_layout_gives_the_c_order_result() {
    let d = tempfile::tempdir().unwrap();
    let frames = 2;
    let c = voxels_c(frames);
    let shape = [frames, 2, B, H, W];
    let inputs = [
        ("c.npy", npy_bytes("<f4", false, &shape, &f32_le(&c))),
        ("be.npy", npy_bytes(">f4", false, &shape, &c.iter().flat_map(|v| v.to_be_bytes()).collect::<Vec<_>>())),
        ("f.npy", npy_bytes("<f4", true, &shape, &f32_le(&voxels_fortran(frames)))),
    ];
    let mut outputs = Vec::new();
    for (name, bytes) in &inputs {
        let p = d.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        let out = d.path().join(format!("out-{name}"));
        run_ok(&p, &out);
        outputs.push((std::fs::read(out.join("npy/000000.npy")).unwrap(), std::fs::read(out.join("npy/000001.npy")).unwrap()));
    }
    assert!(outputs.iter().all(|o| o == &outputs[0]), "the three layouts gave different disparity");
    // tes eval: a Fortran-order stack against the C-order stack of the same array scores perfect.
    let n = 3;
    let a: Vec<f32> = (0..n * 4 * 6).map(|i| 1.0 + (i * 7 % 23) as f32).collect();
    let mut f = Vec::new();
    for x in 0..6 {
        for y in 0..4 {
            for k in 0..n {
                f.push(a[k * 24 + y * 6 + x]);
            }
        }
    }
    let (pc, pf) = (d.path().join("c_stack.npy"), d.path().join("f_stack.npy"));
    std::fs::write(&pc, npy_bytes("<f4", false, &[n, 4, 6], &f32_le(&a))).unwrap();
    std::fs::write(&pf, npy_bytes("<f4", true, &[n, 4, 6], &f32_le(&f))).unwrap();
    let o = tes().args(args(&[&"eval", &pf, &pc, &"--dataset", &"dsec", &"--json"])).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["summary"]["pooled"]["1PE"].as_f64(), Some(0.0), "{v}");
    assert_eq!(v["summary"]["pooled"]["MAE"].as_f64(), Some(0.0), "{v}");
}
