//! Prophesee RAW (EVT 2.0 / 3.0) on files written here word by word from the public format
//! description (docs/events.md): every word type, time-high wraps, vectorised EVT 3.0 words,
//! truncated files, and bad input (counted skips or errors, never a panic).

use std::path::{Path, PathBuf};

use tes_events::prophesee::{read_header, RawDecoder, RawFormat, RawPair};
use tes_events::{EventChunks, EventsError, SensorSize, WindowSource};

type Ev = (i32, i32, i64, i8);

fn write(dir: &Path, name: &str, header: &str, body: &[u8]) -> PathBuf {
    let p = dir.join(name);
    let mut bytes = header.as_bytes().to_vec();
    bytes.extend_from_slice(body);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn words32(w: &[u32]) -> Vec<u8> {
    w.iter().flat_map(|w| w.to_le_bytes()).collect()
}

fn words16(w: &[u16]) -> Vec<u8> {
    w.iter().flat_map(|w| w.to_le_bytes()).collect()
}

/// Every event of `path` and the decoder's skip count.
fn decode(path: &Path) -> Result<(Vec<Ev>, u64), EventsError> {
    let (mut d, _) = RawDecoder::open(path)?;
    let mut out = Vec::new();
    while d.next_chunk(&mut out)? {}
    Ok((out, d.skipped()))
}

// EVT 2.0 words: type in bits 31..28.
fn cd2(on: bool, t_low: u32, x: u32, y: u32) -> u32 {
    (on as u32) << 28 | (t_low & 0x3f) << 22 | x << 11 | y
}
fn th2(high: u32) -> u32 {
    0x8 << 28 | (high & 0x0fff_ffff)
}

const EVT2: &str = "% format EVT2;height=480;width=640\n% end\n";
const EVT3: &str = "% evt 3.0\n% geometry 640x480\n% end\n";

#[test]
fn headers_of_both_styles() {
    let dir = tempfile::tempdir().unwrap();
    let a = read_header(&write(dir.path(), "a.raw", EVT2, &[])).unwrap();
    assert_eq!((a.format, a.size), (RawFormat::Evt2, SensorSize { height: 480, width: 640 }));
    assert_eq!(a.data_offset as usize, EVT2.len());
    let b = read_header(&write(dir.path(), "b.raw", "% camera_integrator_name Prophesee\n% format EVT3;height=720;width=1280\n", &[0x08, 0x80])).unwrap();
    assert_eq!((b.format, b.size), (RawFormat::Evt3, SensorSize { height: 720, width: 1280 }));
    let c = read_header(&write(dir.path(), "c.raw", EVT3, &[])).unwrap();
    assert_eq!((c.format, c.size), (RawFormat::Evt3, SensorSize { height: 480, width: 640 }));
    for (name, header, want) in [
        ("d.raw", "% geometry 640x480\n", "names no event format"),
        ("e.raw", "% format EVT21;height=480;width=640\n", "EVT21 is not supported"),
        ("f.raw", "% format EVT3\n", "gives no sensor size"),
        ("g.raw", "% format EVT3;height=0;width=640\n", "outside 1..2048"),
    ] {
        let e = read_header(&write(dir.path(), name, header, &[])).unwrap_err().to_string();
        assert!(e.contains(want), "{name}: {e}");
    }
}

#[test]
fn evt2_every_word_type() {
    let dir = tempfile::tempdir().unwrap();
    let w = [
        cd2(true, 5, 1, 1),         // before any time high: no time base, skipped
        th2(10),                    // t = 640 + low
        cd2(true, 3, 100, 200),     // ON
        cd2(false, 63, 639, 479),   // OFF, last pixel
        0xA << 28 | 0x1234,         // EXT_TRIGGER: no CD event
        0xE << 28 | 0x1,            // OTHERS
        0xF << 28 | 0x2,            // CONTINUED
        0x3 << 28 | 0x55,           // reserved type: skipped
        th2(11),
        cd2(true, 0, 7, 8),
    ];
    let (ev, skipped) = decode(&write(dir.path(), "a.raw", EVT2, &words32(&w))).unwrap();
    assert_eq!(ev, vec![(100, 200, 643, 1), (639, 479, 703, -1), (7, 8, 704, 1)]);
    assert_eq!(skipped, 2);
}

#[test]
fn evt2_time_high_wraps_forward() {
    let dir = tempfile::tempdir().unwrap();
    let top = 0x0fff_ffff;
    let w = [th2(top), cd2(true, 63, 1, 1), th2(0), cd2(false, 1, 2, 2), th2(1), cd2(true, 0, 3, 3)];
    let (ev, _) = decode(&write(dir.path(), "a.raw", EVT2, &words32(&w))).unwrap();
    let period = 1i64 << 34;
    assert_eq!(ev, vec![(1, 1, period - 1, 1), (2, 2, period + 1, -1), (3, 3, period + 64, 1)]);
}

#[test]
fn evt2_time_going_backwards_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let w = [th2(1000), cd2(true, 0, 1, 1), th2(990), cd2(true, 0, 1, 1)];
    let e = decode(&write(dir.path(), "a.raw", EVT2, &words32(&w))).unwrap_err().to_string();
    assert!(e.contains("time high goes backwards at word 2") && e.contains("1000 then 990"), "{e}");
}

// EVT 3.0 words: type in bits 15..12.
fn y3(y: u16) -> u16 {
    y
}
fn x3(x: u16, on: bool) -> u16 {
    0x2 << 12 | (on as u16) << 11 | x
}
fn base3(x: u16, on: bool) -> u16 {
    0x3 << 12 | (on as u16) << 11 | x
}
fn tl3(t: u16) -> u16 {
    0x6 << 12 | (t & 0xfff)
}
fn th3(t: u16) -> u16 {
    0x8 << 12 | (t & 0xfff)
}

#[test]
fn evt3_every_word_type_and_vectors() {
    let dir = tempfile::tempdir().unwrap();
    let w = [
        x3(5, true),                  // no time or row yet: skipped
        th3(2),                       // t = 2 << 12 = 8192
        tl3(10),                      // t = 8202
        x3(6, true),                  // no EVT_ADDR_Y yet: skipped
        y3(33),
        x3(100, true),                // single ON event
        x3(101, false),               // single OFF event
        0x4 << 12 | 0b1000_0000_0101, // VECT_12 before VECT_BASE_X: skipped
        base3(200, false),
        0x4 << 12 | 0b1000_0000_0101, // VECT_12: 200, 202, 211 (OFF); base -> 212
        0x5 << 12 | 0b1000_0001,      // VECT_8: 212, 219; base -> 220
        0x7 << 12 | 0xf,              // CONTINUED_4
        0xA << 12 | 0x1,              // EXT_TRIGGER
        0xE << 12 | 0x1,              // OTHERS
        0xF << 12 | 0x1,              // CONTINUED_12
        0x1 << 12 | 0x1,              // reserved: skipped
        tl3(11),
        base3(639, true),
        0x5 << 12 | 0b1,              // one ON event at 639
        y3(479),
        x3(0, false),
    ];
    let (ev, skipped) = decode(&write(dir.path(), "a.raw", EVT3, &words16(&w))).unwrap();
    let t = 8202;
    assert_eq!(
        ev,
        vec![
            (100, 33, t, 1),
            (101, 33, t, -1),
            (200, 33, t, -1),
            (202, 33, t, -1),
            (211, 33, t, -1),
            (212, 33, t, -1),
            (219, 33, t, -1),
            (639, 33, t + 1, 1),
            (0, 479, t + 1, -1),
        ]
    );
    assert_eq!(skipped, 4);
}

#[test]
fn evt3_time_high_wraps_forward() {
    let dir = tempfile::tempdir().unwrap();
    let w = [
        th3(0xfff),
        tl3(0xfff),
        y3(1),
        x3(1, true),
        th3(0),
        tl3(2),
        x3(2, true),
        th3(1),
        x3(3, false),
        tl3(7),
        th3(1), // the same high part again: the low part stays
        x3(4, true),
    ];
    let (ev, _) = decode(&write(dir.path(), "a.raw", EVT3, &words16(&w))).unwrap();
    let period = 1i64 << 24;
    // A new time high starts its low bits from zero until the next EVT_TIME_LOW.
    assert_eq!(
        ev,
        vec![(1, 1, period - 1, 1), (2, 1, period + 2, 1), (3, 1, period + 4096, -1), (4, 1, period + 4096 + 7, 1)]
    );
}

#[test]
fn truncated_files_keep_their_whole_words() {
    let dir = tempfile::tempdir().unwrap();
    let mut body = words16(&[th3(1), tl3(0), y3(4), x3(9, true)]);
    body.push(0x02); // half a word: the recording was cut
    let (ev, skipped) = decode(&write(dir.path(), "a.raw", EVT3, &body)).unwrap();
    assert_eq!((ev, skipped), (vec![(9, 4, 4096, 1)], 1));
    let mut body = words32(&[th2(1), cd2(true, 1, 2, 3)]);
    body.extend_from_slice(&[1, 2, 3]);
    let (ev, skipped) = decode(&write(dir.path(), "b.raw", EVT2, &body)).unwrap();
    assert_eq!((ev, skipped), (vec![(2, 3, 65, 1)], 1));
    // Header only: no events, no error.
    assert_eq!(decode(&write(dir.path(), "c.raw", EVT3, &[])).unwrap(), (vec![], 0));
}

#[test]
fn a_pair_gives_windows_with_outside_events_dropped_and_skips_counted() {
    let dir = tempfile::tempdir().unwrap();
    // Left EVT 2.0, right EVT 3.0, 64 x 48 sensors; events 1000..121000 us.
    let size = "height=48;width=64";
    let mut lw = Vec::new();
    let mut rw = vec![y3(0)];
    for k in 0..120u32 {
        let t = 1000 + k * 1000;
        lw.push(th2(t >> 6));
        lw.push(cd2(k % 2 == 0, t & 63, k % 64, k % 48));
        rw.push(th3((t >> 12) as u16));
        rw.push(tl3((t & 0xfff) as u16));
        rw.push(y3((k % 48) as u16));
        rw.push(x3((k % 64) as u16, true));
    }
    lw.push(cd2(true, 0, 64, 0)); // x outside the sensor: dropped
    lw.push(0x3 << 28); // reserved: skipped
    let l = write(dir.path(), "l.raw", &format!("% format EVT2;{size}\n"), &words32(&lw));
    let r = write(dir.path(), "r.raw", &format!("% format EVT3;{size}\n"), &words16(&rw));
    let mut pair = RawPair::open(&l, &r, 50_000).unwrap();
    assert_eq!(pair.sensor_size(), SensorSize { height: 48, width: 64 });
    let mut windows = Vec::new();
    while let Some(w) = pair.next_window().unwrap() {
        windows.push((w.t_start_us, w.t_end_us, w.left.len(), w.right.len()));
    }
    assert_eq!(windows, vec![(1000, 51000, 50, 50), (51000, 101000, 50, 50), (101000, 151000, 20, 20)]);
    let d = pair.drops();
    assert_eq!((d.outside_sensor, d.skipped_words), (1, 1));
    // Sensors of different sizes are refused.
    let other = write(dir.path(), "o.raw", "% format EVT3;height=48;width=65\n", &words16(&rw));
    assert!(RawPair::open(&l, &other, 50_000).is_err());
}

#[test]
fn events_going_backwards_across_words_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    // EVT 3.0 time low falling under the same time high: time goes backwards.
    let w = [th3(1), tl3(500), y3(1), x3(1, true), tl3(100), x3(2, true)];
    let l = write(dir.path(), "l.raw", EVT3, &words16(&w));
    let r = write(dir.path(), "r.raw", EVT3, &words16(&[th3(1), tl3(500), y3(1), x3(1, true)]));
    let e = RawPair::open(&l, &r, 50_000).and_then(|mut p| {
        while p.next_window()?.is_some() {}
        Ok(())
    });
    let msg = e.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(msg.contains("timestamps go backwards"), "{msg}");
}

#[test]
fn a_gap_of_more_windows_than_the_limit_is_refused_when_seen() {
    // Both cameras jump ~4.8 hours ahead (the last time high of EVT 2.0): 17 million windows of
    // 1 ms, more than tes_events::MAX_WINDOWS, are refused at once instead of planned.
    let dir = tempfile::tempdir().unwrap();
    let w = [th2(0), cd2(true, 1, 1, 1), th2(0x0fff_fff0), cd2(true, 2, 2, 2)];
    let l = write(dir.path(), "l.raw", EVT2, &words32(&w));
    let r = write(dir.path(), "r.raw", EVT2, &words32(&w));
    let mut pair = RawPair::open(&l, &r, 1_000).unwrap();
    let e = pair.next_window().unwrap_err().to_string();
    assert!(e.contains("windows of 1000 us on the way") && e.contains("limit of 1000000"), "{e}");
    let e = RawPair::open(&l, &r, 5).err().expect("a 5 us window is refused").to_string();
    assert!(e.contains("window length 5 us is outside"), "{e}");
}
