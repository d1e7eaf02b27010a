//! DSEC disparity benchmark submissions: one folder per test sequence, `%06d.png` by the test
//! csv's `file_index`, uint16 of `disparity * 256`, 480 x 640, one file per csv row.
//!
//! [`SubmissionWriter`] stages everything in a hidden sibling folder and renames it into place
//! only after [`check_submission`] passes on it, so a failed or interrupted run leaves nothing
//! half-written under the output path.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::dsec::{read_test_csv, TestRow, DSEC_SIZE};
use crate::error::{io_err, EventsError, Result};
use crate::png_io::{disparity_to_u16, read_u16_png, write_u16_png};

/// The test rows of every sequence, by sequence name.
pub type TestSet = BTreeMap<String, Vec<TestRow>>;

/// Read the official layout: a folder of `<sequence>.csv`, or a single csv (named by its stem).
pub fn read_test_set(path: &Path) -> Result<TestSet> {
    let mut set = TestSet::new();
    let files: Vec<PathBuf> = if path.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(io_err(path))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "csv"))
            .collect();
        v.sort();
        v
    } else {
        vec![path.to_path_buf()]
    };
    if files.is_empty() {
        return Err(EventsError::Missing { path: path.into(), what: "test csv files (<sequence>.csv)".into() });
    }
    for f in files {
        let name = f.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        set.insert(name, read_test_csv(&f)?);
    }
    Ok(set)
}

/// What a passing check saw.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SubmissionReport {
    pub sequences: usize,
    pub files: usize,
}

fn valid_sequence_name(name: &str) -> bool {
    !name.is_empty() && name != "." && name != ".." && !name.contains(['/', '\\'])
}

/// Check `dir` as the official checker does; every problem found is listed in the error.
pub fn check_submission(dir: &Path, tests: &TestSet) -> Result<SubmissionReport> {
    let mut problems = Vec::new();
    let mut files = 0;
    for (seq, rows) in tests {
        let sdir = dir.join(seq);
        if !sdir.is_dir() {
            problems.push(format!("missing sequence folder {seq}/"));
            continue;
        }
        let expected: BTreeSet<String> = rows.iter().map(|r| format!("{:06}.png", r.file_index)).collect();
        for name in &expected {
            let p = sdir.join(name);
            if !p.is_file() {
                problems.push(format!("{seq}/{name} missing"));
                continue;
            }
            match read_u16_png(&p) {
                Ok((h, w, _)) if (h, w) == (DSEC_SIZE.height, DSEC_SIZE.width) => files += 1,
                Ok((h, w, _)) => problems.push(format!("{seq}/{name} is {h}x{w}, expected 480x640")),
                Err(e) => problems.push(format!("{seq}/{name}: {e}")),
            }
        }
        let entries = std::fs::read_dir(&sdir).map_err(io_err(&sdir))?;
        for e in entries.filter_map(|e| e.ok()) {
            let name = e.file_name().to_string_lossy().into_owned();
            if !expected.contains(&name) {
                problems.push(format!("{seq}/{name} is not in the test csv"));
            }
        }
    }
    if problems.is_empty() {
        Ok(SubmissionReport { sequences: tests.len(), files })
    } else {
        let n = problems.len();
        problems.truncate(20);
        Err(EventsError::Submission(format!("{n} problem(s) in {}: {}", dir.display(), problems.join("; "))))
    }
}

/// Writes a DSEC submission atomically (see the module doc).
pub struct SubmissionWriter {
    staging: tes_staging::Staging,
    written: BTreeMap<String, BTreeSet<u32>>,
}

impl SubmissionWriter {
    /// Start a submission that will appear at `out`, which must not exist yet.
    pub fn create(out: &Path) -> Result<Self> {
        Ok(SubmissionWriter { staging: tes_staging::Staging::new(out)?, written: BTreeMap::new() })
    }

    /// Write the prediction for one test row. `disparity` is `[480, 640]` row-major, pixels.
    pub fn write(&mut self, sequence: &str, file_index: u32, disparity: &[f32], height: usize, width: usize) -> Result<()> {
        if !valid_sequence_name(sequence) {
            return Err(EventsError::InvalidArgument(format!("bad sequence name {sequence:?}")));
        }
        if (height, width) != (DSEC_SIZE.height, DSEC_SIZE.width) {
            return Err(EventsError::InvalidArgument(format!(
                "submission disparity must be 480x640, got {height}x{width}"
            )));
        }
        if !self.written.entry(sequence.into()).or_default().insert(file_index) {
            return Err(EventsError::InvalidArgument(format!("{sequence}/{file_index:06}.png written twice")));
        }
        let _hold = self.staging.hold();
        let dir = self.staging.dir().join(sequence);
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        write_u16_png(&dir.join(format!("{file_index:06}.png")), height, width, &disparity_to_u16(disparity))
    }

    /// Check the staged submission against `tests` and move it to its final path.
    pub fn finish(self, tests: &TestSet) -> Result<SubmissionReport> {
        let report = {
            let _hold = self.staging.hold();
            for seq in tests.keys() {
                let d = self.staging.dir().join(seq);
                std::fs::create_dir_all(&d).map_err(io_err(&d))?;
            }
            check_submission(self.staging.dir(), tests)?
        };
        self.staging.commit()?;
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tests_for(rows: &[(i64, u32)]) -> TestSet {
        let mut t = TestSet::new();
        t.insert(
            "zurich_city_00_a".into(),
            rows.iter().map(|&(timestamp_us, file_index)| TestRow { timestamp_us, file_index }).collect(),
        );
        t
    }

    #[test]
    fn writer_stages_checks_and_renames() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("sub");
        let tests = tests_for(&[(100, 0), (200, 7)]);
        let mut w = SubmissionWriter::create(&out).unwrap();
        let d = vec![1.5f32; 480 * 640];
        w.write("zurich_city_00_a", 0, &d, 480, 640).unwrap();
        assert!(!out.exists());
        w.write("zurich_city_00_a", 7, &d, 480, 640).unwrap();
        assert!(w.write("zurich_city_00_a", 7, &d, 480, 640).is_err());
        assert!(w.write("x", 1, &d[..10], 2, 5).is_err());
        let r = w.finish(&tests).unwrap();
        assert_eq!(r, SubmissionReport { sequences: 1, files: 2 });
        let (_, _, v) = read_u16_png(&out.join("zurich_city_00_a/000007.png")).unwrap();
        assert!(v.iter().all(|&x| x == 384));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn incomplete_submission_is_rejected_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("sub");
        let tests = tests_for(&[(100, 0), (200, 1)]);
        let mut w = SubmissionWriter::create(&out).unwrap();
        w.write("zurich_city_00_a", 0, &vec![0.0; 480 * 640], 480, 640).unwrap();
        let e = w.finish(&tests).unwrap_err().to_string();
        assert!(e.contains("000001.png missing"), "{e}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn checker_flags_wrong_size_and_extra_files() {
        let dir = tempfile::tempdir().unwrap();
        let seq = dir.path().join("zurich_city_00_a");
        std::fs::create_dir_all(&seq).unwrap();
        write_u16_png(&seq.join("000000.png"), 2, 2, &[1, 2, 3, 4]).unwrap();
        std::fs::write(seq.join("notes.txt"), "x").unwrap();
        let e = check_submission(dir.path(), &tests_for(&[(1, 0)])).unwrap_err().to_string();
        assert!(e.contains("is 2x2") && e.contains("notes.txt"), "{e}");
    }
}
