//! A stable-Rust mutation fuzzer over every parser of the event side: `.npy` (headers and data,
//! as event columns, disparity stacks and voxel sequences), `.npz` (zip of `.npy`), voxel
//! `.safetensors`, AEDAT4 (container, IOHeader flatbuffer, XML description, packets), Prophesee
//! RAW (EVT 2.0 / 3.0 headers and words of every type) and DSEC
//! sequence folders (HDF5 datasets of random shapes, types, storage and values, plus byte-level
//! mutations of a valid `events.h5`). Every reader must return `Ok` or a typed error: a panic,
//! an abort or a hang fails the test.
//!
//! Runs for `TES_FUZZ_SECS` seconds (default 3; CI keeps the default). `TES_FUZZ_SEED` picks the
//! seed (default fixed, so a failure reproduces); `TES_FUZZ_TARGETS` (e.g. `npy,aedat4`) limits
//! the targets. Each target reports its case count on stderr.

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use tes_events::npy::npy_bytes;
use tes_events::{Schedule, SensorSize, WindowSource};
use tes_fuzzkit::{mutate, Rng, INTERESTING};

fn f32_bytes(v: impl Iterator<Item = f32>) -> Vec<u8> {
    v.flat_map(|x| x.to_le_bytes()).collect()
}

/// Event columns x, y, t, p of `n` events in a 16 x 12 sensor, 1 ms apart.
fn columns(n: usize, seed: u64) -> [Vec<f64>; 4] {
    let mut r = Rng(seed | 1);
    let x = (0..n).map(|_| r.below(16) as f64).collect();
    let y = (0..n).map(|_| r.below(12) as f64).collect();
    let t = (0..n).map(|i| (i * 1000) as f64).collect();
    let p = (0..n).map(|_| r.below(2) as f64).collect();
    [x, y, t, p]
}

fn npz_bytes(members: &[(&str, Vec<u8>)], deflate: bool) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let method = if deflate { zip::CompressionMethod::Deflated } else { zip::CompressionMethod::Stored };
    let opts = zip::write::FileOptions::default().compression_method(method);
    for (name, bytes) in members {
        w.start_file(format!("{name}.npy"), opts).unwrap();
        w.write_all(bytes).unwrap();
    }
    w.finish().unwrap().into_inner()
}

fn pair_npz(seed: u64) -> Vec<u8> {
    let mut members = Vec::new();
    for (side, s) in [("left", seed), ("right", seed + 1)] {
        let c = columns(200, s);
        for (k, col) in ["x", "y", "t", "p"].iter().zip(&c) {
            let data: Vec<u8> = col.iter().flat_map(|v| v.to_le_bytes()).collect();
            members.push((format!("{side}_{k}"), npy_bytes("<f8", false, &[col.len()], &data)));
        }
    }
    members.push(("height".into(), npy_bytes("<i8", false, &[], &12i64.to_le_bytes())));
    members.push(("width".into(), npy_bytes("<i8", false, &[], &16i64.to_le_bytes())));
    let refs: Vec<(&str, Vec<u8>)> = members.iter().map(|(n, b)| (n.as_str(), b.clone())).collect();
    npz_bytes(&refs, seed.is_multiple_of(2))
}

const DV_XML: &str = r#"<?xml version="1.0"?><dv version="2.0"><node name="outInfo" path="/x/"><node name="0" path="/x/0/"><attr key="compression" type="string">NONE</attr><attr key="typeIdentifier" type="string">EVTS</attr><node name="info" path="/x/0/info/"><attr key="sizeX" type="int">16</attr><attr key="sizeY" type="int">12</attr><attr key="source" type="string">a &amp; b</attr></node></node></node></dv>"#;

fn aedat4_bytes(n: usize, per_packet: usize, compression: i32, seed: u64) -> Vec<u8> {
    use aedat::base::ioheader_generated as ioh;
    use aedat::events_generated as evg;
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let desc = fbb.create_string(DV_XML);
    let h = ioh::Ioheader::create(
        &mut fbb,
        &ioh::IoheaderArgs { compression: ioh::Compression(compression), file_data_position: -1, description: Some(desc) },
    );
    fbb.finish_size_prefixed(h, None);
    let mut out = b"#!AER-DAT4.0\r\n".to_vec();
    out.extend_from_slice(fbb.finished_data());
    let mut r = Rng(seed | 1);
    let mut t = 0i64;
    for start in (0..n).step_by(per_packet.max(1)) {
        let events: Vec<evg::Event> = (start..(start + per_packet).min(n))
            .map(|_| {
                t += 500 + r.below(1000) as i64;
                evg::Event::new(t, r.below(16) as i16, r.below(12) as i16, r.chance(2))
            })
            .collect();
        let mut b = flatbuffers::FlatBufferBuilder::new();
        let v = b.create_vector(&events);
        let p = evg::EventPacket::create(&mut b, &evg::EventPacketArgs { elements: Some(v) });
        evg::finish_size_prefixed_event_packet_buffer(&mut b, p);
        let body = b.finished_data().to_vec();
        let body = match compression {
            1 | 2 => {
                let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
                e.write_all(&body).unwrap();
                e.finish().0
            }
            3 | 4 => zstd::stream::encode_all(&body[..], 1).unwrap(),
            _ => body,
        };
        out.extend_from_slice(&0u32.to_le_bytes());
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend_from_slice(&body);
    }
    out
}

fn voxel_npy(frames: usize, fortran: bool) -> Vec<u8> {
    let n = frames * 2 * 2 * 3 * 4;
    npy_bytes("<f4", fortran, &[frames, 2, 2, 3, 4], &f32_bytes((0..n).map(|i| i as f32 * 0.5)))
}

fn voxel_safetensors(frames: usize) -> Vec<u8> {
    let n = frames * 2 * 3 * 4 * 4;
    let header = format!(
        r#"{{"voxel_left":{{"dtype":"F32","shape":[{frames},2,3,4],"data_offsets":[0,{n}]}},"voxel_right":{{"dtype":"F32","shape":[{frames},2,3,4],"data_offsets":[{n},{}]}},"t_us":{{"dtype":"I64","shape":[{frames}],"data_offsets":[{},{}]}}}}"#,
        2 * n,
        2 * n,
        2 * n + 8 * frames
    );
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend(f32_bytes((0..2 * n / 4).map(|i| i as f32)));
    for i in 0..frames {
        b.extend_from_slice(&(i as i64 * 50_000).to_le_bytes());
    }
    b
}

/// Pulls at most `limit` windows from a source (a mutated file may plan many legitimately).
fn drain(src: &mut dyn WindowSource, limit: usize) {
    for _ in 0..limit {
        match src.next_window() {
            Ok(Some(w)) => {
                let s = src.sensor_size();
                if s.height * s.width <= 1 << 16 {
                    let mut g = tes_events::VoxelGridder::new(2, s.height, s.width).unwrap();
                    let _ = g.grid(&w.left, w.t_start_us, w.t_end_us);
                }
            }
            _ => return,
        }
    }
}

fn write(path: &Path, bytes: &[u8]) {
    std::fs::write(path, bytes).unwrap();
}

fn fuzz_npy(rng: &mut Rng, dir: &Path) {
    let seeds = [
        npy_bytes("<f8", false, &[6, 4], &(0..24).flat_map(|i| (i as f64).to_le_bytes()).collect::<Vec<_>>()),
        npy_bytes(">f4", true, &[3, 4], &(0..12).flat_map(|i| (i as f32).to_be_bytes()).collect::<Vec<_>>()),
        npy_bytes("<i2", false, &[2, 3, 2], &[1u8; 24]),
        npy_bytes("|u1", false, &[4, 4], &[7u8; 16]),
    ];
    let mut b = seeds[rng.below(seeds.len())].clone();
    mutate(rng, &mut b);
    let _ = tes_events::npy::decode(&b, Path::new("x.npy"), "x");
    let p = dir.join("ev.npy");
    write(&p, &b);
    let _ = tes_events::memory::read_camera_file(&p, "");
    if let Ok(f) = tes_events::npy::NpyFile::open(&p) {
        let n = f.header().len();
        let _ = f.read_f32(n / 2, n - n / 2);
    }
    // The same bytes as an eval stack or map.
    if let Ok(frames) = tes_events::frames::list_frames(&p) {
        let mut l = tes_events::frames::FrameLoader::default();
        for (_, f) in frames.iter().take(4) {
            let _ = l.load(f, rng.chance(2));
        }
    }
}

fn fuzz_npz(rng: &mut Rng, dir: &Path) {
    let mut b = pair_npz(rng.next());
    mutate(rng, &mut b);
    let p = dir.join("pair.npz");
    write(&p, &b);
    let size = if rng.chance(2) { Some(SensorSize { height: 12, width: 16 }) } else { None };
    if let Ok(mut src) = tes_events::memory::open_pair_npz(&p, size, [50_000, 1_000, 7_000][rng.below(3)]) {
        drain(&mut src, 32);
    }
}

fn fuzz_voxels(rng: &mut Rng, dir: &Path) {
    let (mut b, name) = match rng.below(3) {
        0 => (voxel_npy(3, false), "v.npy"),
        1 => (voxel_npy(3, true), "v.npy"),
        _ => (voxel_safetensors(3), "v.safetensors"),
    };
    mutate(rng, &mut b);
    let p = dir.join(name);
    write(&p, &b);
    if let Ok(mut s) = tes_events::sequence::VoxelSequence::open(&p) {
        for _ in 0..4 {
            if !matches!(s.next_frame(), Ok(Some(_))) {
                break;
            }
        }
    }
}

fn fuzz_aedat4(rng: &mut Rng, dir: &Path) {
    let compression = [0, 1, 3][rng.below(3)];
    let mut b = aedat4_bytes(300, 1 + rng.below(120), compression, rng.next());
    mutate(rng, &mut b);
    let (l, r) = (dir.join("l.aedat4"), dir.join("r.aedat4"));
    write(&l, &b);
    write(&r, &aedat4_bytes(300, 100, 0, 5));
    let (a, c) = if rng.chance(2) { (&l, &r) } else { (&r, &l) };
    if let Ok(mut src) = tes_events::aedat4::Aedat4Pair::open(a, c, 50_000) {
        drain(&mut src, 32);
    }
}

/// A Prophesee RAW file (EVT 2.0 or 3.0) of a 12 x 16 sensor: its header and a run of words of
/// every type (time high rising, so the decoder gets past its first error path).
fn raw_bytes(rng: &mut Rng, evt3: bool, words: usize) -> Vec<u8> {
    let mut b = if evt3 { "% evt 3.0\n% geometry 16x12\n% end\n" } else { "% format EVT2;height=12;width=16\n% end\n" }.as_bytes().to_vec();
    let mut high = 0u32;
    for _ in 0..words {
        if evt3 {
            let w: u16 = match rng.below(10) {
                0 => {
                    high += 1;
                    0x8 << 12 | (high as u16 & 0xfff) // TIME_HIGH
                }
                1 => 0x6 << 12 | rng.below(0x1000) as u16, // TIME_LOW
                2 | 3 => rng.below(14) as u16,           // ADDR_Y
                4 => 0x2 << 12 | (rng.below(2) as u16) << 11 | rng.below(18) as u16, // ADDR_X
                5 => 0x3 << 12 | (rng.below(2) as u16) << 11 | rng.below(18) as u16, // VECT_BASE_X
                6 => 0x4 << 12 | rng.below(0x1000) as u16, // VECT_12
                7 => 0x5 << 12 | rng.below(0x100) as u16,  // VECT_8
                _ => ([0xA, 0xE, 0xF, 0x1, 0x7][rng.below(5)] as u16) << 12 | rng.below(0x1000) as u16,
            };
            b.extend_from_slice(&w.to_le_bytes());
        } else {
            let w: u32 = match rng.below(6) {
                0 => {
                    high += 1;
                    0x8 << 28 | high // EVT_TIME_HIGH
                }
                1..=3 => (rng.below(2) as u32) << 28 | (rng.below(64) as u32) << 22 | (rng.below(18) as u32) << 11 | rng.below(14) as u32,
                _ => ([0xA, 0xE, 0xF, 0x3][rng.below(4)] as u32) << 28 | rng.below(1 << 20) as u32,
            };
            b.extend_from_slice(&w.to_le_bytes());
        }
    }
    b
}

fn fuzz_evt(rng: &mut Rng, dir: &Path) {
    let (evt3, words) = (rng.chance(2), 1 + rng.below(400));
    let mut b = raw_bytes(rng, evt3, words);
    mutate(rng, &mut b);
    let (l, r) = (dir.join("l.raw"), dir.join("r.raw"));
    write(&l, &b);
    let evt3 = rng.chance(2);
    let valid = raw_bytes(rng, evt3, 400);
    write(&r, &valid);
    let (a, c) = if rng.chance(2) { (&l, &r) } else { (&r, &l) };
    if let Ok(mut src) = tes_events::prophesee::RawPair::open(a, c, 1_000) {
        drain(&mut src, 32);
    }
}

/// A DSEC camera folder with datasets of random shapes, types, storage and values.
fn dsec_camera(rng: &mut Rng, d: &Path, h: usize, w: usize) {
    std::fs::create_dir_all(d).unwrap();
    let f = hdf5::File::create(d.join("events.h5")).unwrap();
    let g = f.create_group("events").unwrap();
    let n = [0usize, 1, 5, 200][rng.below(4)];
    let mut t: Vec<i64> = (0..n).map(|i| (i as i64) * [1, 997, 250_000][rng.below(3)]).collect();
    if rng.chance(4) && n > 1 {
        let k = rng.below(n);
        t[k] = [i64::MIN, i64::MAX, -5, 0][rng.below(4)];
    }
    let len = |rng: &mut Rng| if rng.chance(8) { n + 1 } else { n };
    let x: Vec<u16> = (0..len(rng)).map(|_| rng.below(w + 2) as u16).collect();
    let y: Vec<u16> = (0..len(rng)).map(|_| rng.below(h + 2) as u16).collect();
    let pmax = if rng.chance(8) { 3 } else { 2 };
    let p: Vec<u8> = (0..len(rng)).map(|_| rng.below(pmax) as u8).collect();
    let ds = |name: &str, rng: &mut Rng| -> bool {
        // Sometimes a dataset declaring far more than it stores.
        if rng.chance(10) {
            let _ = g.new_dataset::<u16>().chunk(1024).shape([1usize << 40]).create(name);
            return false;
        }
        true
    };
    if ds("x", rng) {
        g.new_dataset_builder().with_data(&x).create("x").unwrap();
    }
    if ds("y", rng) {
        g.new_dataset_builder().with_data(&y).create("y").unwrap();
    }
    if ds("t", rng) {
        if rng.chance(6) {
            g.new_dataset_builder().with_data(&ndarray::Array2::<i64>::zeros((t.len().max(1), 2))).create("t").unwrap();
        } else {
            g.new_dataset_builder().chunk(t.len().max(1)).blosc_zstd(3, true).with_data(&t).create("t").unwrap();
        }
    }
    if ds("p", rng) {
        g.new_dataset_builder().with_data(&p).create("p").unwrap();
    }
    let last_ms = t.iter().copied().filter(|v| *v >= 0).max().unwrap_or(0).min(10_000_000) / 1000 + 2;
    let mut ms: Vec<u64> = (0..=last_ms).map(|m| t.partition_point(|&v| v < m * 1000) as u64).collect();
    match rng.below(6) {
        0 => {
            let _ = f.new_dataset::<u64>().chunk(4096).shape([100_000_000_000usize]).create("ms_to_idx");
        }
        1 if !ms.is_empty() => {
            let k = rng.below(ms.len());
            ms[k] = INTERESTING[rng.below(INTERESTING.len())];
            f.new_dataset_builder().with_data(&ms[..]).create("ms_to_idx").unwrap();
        }
        _ => {
            f.new_dataset_builder().with_data(&ms[..]).create("ms_to_idx").unwrap();
        }
    }
    let off: i64 = [0, 1_000_000, i64::MAX, i64::MIN, -1][rng.below(5)];
    match rng.below(8) {
        0 => {
            f.new_dataset_builder().with_data(&[off, off]).create("t_offset").unwrap();
        }
        1 => {
            let _ = f.new_dataset::<i64>().shape([1usize << 40]).create("t_offset");
        }
        _ => {
            f.new_dataset::<i64>().create("t_offset").unwrap().write_scalar(&off).unwrap();
        }
    }
    drop(f);
    let m = hdf5::File::create(d.join("rectify_map.h5")).unwrap();
    match rng.below(6) {
        0 => {
            let _ = m.new_dataset::<f32>().chunk([64, 64, 2]).shape([200_000usize, 200_000, 2]).create("rectify_map");
        }
        1 => {
            m.new_dataset_builder().with_data(&ndarray::Array3::<f32>::zeros((h + 1, w, 2))).create("rectify_map").unwrap();
        }
        2 => {
            let a = ndarray::Array3::<f32>::from_elem((h, w, 2), [f32::NAN, f32::INFINITY, -1e30, 3.0][rng.below(4)]);
            m.new_dataset_builder().with_data(&a).create("rectify_map").unwrap();
        }
        _ => {
            let a = ndarray::Array3::<f32>::from_shape_fn((h, w, 2), |(y, x, c)| if c == 0 { x as f32 + 0.25 } else { y as f32 });
            m.new_dataset_builder().with_data(&a).create("rectify_map").unwrap();
        }
    }
}

fn fuzz_dsec(rng: &mut Rng, dir: &Path, valid_events: &[u8]) {
    let root = dir.join("dsec");
    let _ = std::fs::remove_dir_all(&root);
    let (h, w) = (6, 8);
    for side in ["left", "right"] {
        dsec_camera(rng, &root.join("events").join(side), h, w);
    }
    if rng.chance(3) {
        // Byte-level mutation of a valid events.h5 instead.
        let mut b = valid_events.to_vec();
        mutate(rng, &mut b);
        write(&root.join("events/left/events.h5"), &b);
    }
    if rng.chance(4) {
        let csv = ["# timestamp_us, file_index\n1000, 0\n900000, 1\n", "1, 2, 3\n", "9223372036854775807, 4\n", "-9223372036854775808, 1\n"];
        write(&root.join("test_timestamps.csv"), csv[rng.below(csv.len())].as_bytes());
    }
    let schedule = if rng.chance(3) { Schedule::Dense { period_us: 50_000, warmup: 2 } } else { Schedule::Targets };
    let opts = tes_events::dsec::DsecOptions {
        sensor: SensorSize { height: h, width: w },
        rectify: !rng.chance(4),
        schedule,
        window_us: [50_000, 1_000][rng.below(2)],
        ..Default::default()
    };
    let _ = tes_events::dsec::sequence_sensor_size(&root);
    if let Ok(mut seq) = tes_events::dsec::DsecSequence::open(&root, &opts) {
        drain(&mut seq, 16);
    }
}

#[test]
fn fuzz_event_readers() {
    let secs: f64 = std::env::var("TES_FUZZ_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let seed: u64 = std::env::var("TES_FUZZ_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(0x00e7_e475);
    let only: Option<Vec<String>> = std::env::var("TES_FUZZ_TARGETS").ok().map(|s| s.split(',').map(String::from).collect());
    let targets = ["npy", "npz", "voxels", "aedat4", "evt", "dsec"];
    let active: Vec<usize> = (0..targets.len()).filter(|&i| only.as_ref().is_none_or(|o| o.iter().any(|t| t == targets[i]))).collect();
    assert!(!active.is_empty(), "TES_FUZZ_TARGETS names no target of {targets:?}");
    let dir = tempfile::tempdir().unwrap();
    // A valid events.h5 for byte-level mutation.
    let valid = {
        let d = dir.path().join("valid");
        let mut r = Rng(3);
        loop {
            dsec_camera(&mut r, &d, 6, 8);
            let p = d.join("events.h5");
            if tes_events::dsec::DsecCamera::open(tes_events::Camera::Left, &p, None, SensorSize { height: 6, width: 8 }).is_ok() {
                break std::fs::read(p).unwrap();
            }
        }
    };
    let mut rng = Rng(seed | 1);
    let mut cases = vec![0u64; targets.len()];
    let deadline = Instant::now() + Duration::from_secs_f64(secs);
    // DSEC cases write HDF5 files (slow): one in eight.
    while Instant::now() < deadline {
        let t = active[rng.below(active.len())];
        if targets[t] == "dsec" && active.len() > 1 && !rng.chance(8) {
            continue;
        }
        match targets[t] {
            "npy" => fuzz_npy(&mut rng, dir.path()),
            "npz" => fuzz_npz(&mut rng, dir.path()),
            "voxels" => fuzz_voxels(&mut rng, dir.path()),
            "aedat4" => fuzz_aedat4(&mut rng, dir.path()),
            "evt" => fuzz_evt(&mut rng, dir.path()),
            _ => fuzz_dsec(&mut rng, dir.path(), &valid),
        }
        cases[t] += 1;
    }
    let total: u64 = cases.iter().sum();
    let per: Vec<String> = active.iter().map(|&i| format!("{} {}", targets[i], cases[i])).collect();
    eprintln!("fuzz: {total} cases in {secs} s (seed {seed}): {}", per.join(", "));
    assert!(active.iter().all(|&i| cases[i] > 0));
}

#[test]
fn seeds_are_valid_inputs() {
    // The fuzzer's seeds must parse, or it only ever tests the first error path.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("pair.npz");
    write(&p, &pair_npz(2));
    let mut src = tes_events::memory::open_pair_npz(&p, None, 50_000).unwrap();
    assert!(src.next_window().unwrap().is_some());
    let p = dir.path().join("pair2.npz");
    write(&p, &pair_npz(3));
    assert_eq!(tes_events::memory::npz_sensor_size(&p).unwrap(), Some(SensorSize { height: 12, width: 16 }));
    for c in [0, 1, 3] {
        let (l, r) = (dir.path().join("l.aedat4"), dir.path().join("r.aedat4"));
        write(&l, &aedat4_bytes(300, 50, c, 1));
        write(&r, &aedat4_bytes(300, 100, 0, 2));
        let mut a = tes_events::aedat4::Aedat4Pair::open(&l, &r, 50_000).unwrap();
        assert_eq!(a.sensor_size(), SensorSize { height: 12, width: 16 });
        let w = a.next_window().unwrap().unwrap();
        assert!(!w.left.is_empty() && !w.right.is_empty(), "compression {c}");
    }
    for (name, b) in [("v.npy", voxel_npy(3, false)), ("f.npy", voxel_npy(3, true)), ("v.safetensors", voxel_safetensors(3))] {
        let p = dir.path().join(name);
        write(&p, &b);
        let mut s = tes_events::sequence::VoxelSequence::open(&p).unwrap();
        assert_eq!(s.grid_shape(), (2, 3, 4));
        assert!(s.next_frame().unwrap().is_some());
    }
}
