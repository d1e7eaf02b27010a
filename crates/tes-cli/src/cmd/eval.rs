//! `tes eval`: the metrics of docs/spec.md of predicted against ground-truth disparity, and the DSEC
//! benchmark-submission checker (docs/events.md).
//!
//! Two ways to pair frames: a `tes run` output folder against a dataset sequence (a DSEC folder
//! with `disparity/timestamps.txt`, an MVSEC `*_gt.hdf5`) pairs them by time, `frames.txt`'s
//! window ends against the ground truth's timestamps, exactly (both on the readers' microsecond
//! clock); two frame folders or stacks pair them by name.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use tes_events::frames::{list_frames, FrameLoader, FrameRef};
use tes_events::submission::{check_submission, read_test_set};
use tes_metrics::{DsecEvaluator, MvsecEvaluator, Summary};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Dataset {
    Dsec,
    Mvsec,
}

#[derive(Args, Debug)]
#[command(about = "Score predicted disparity against ground truth, or check a DSEC submission")]
pub struct EvalArgs {
    /// Predictions: a `tes run` output folder (paired with a sequence by time), or a folder of
    /// uint16 PNGs (disparity * 256) or .npy maps, or one .npy [N, H, W] (paired by name)
    #[arg(required_unless_present = "check_submission")]
    pub pred: Option<PathBuf>,
    /// Ground truth: a DSEC sequence folder (disparity/event + disparity/timestamps.txt) or an
    /// MVSEC *_gt.hdf5, paired by time; or frames of PRED's forms, paired by name. PNG 0, NaN
    /// and values <= 0 are "no ground truth"
    #[arg(required_unless_present = "check_submission")]
    pub gt: Option<PathBuf>,
    /// Which metrics: dsec (1PE, 2PE, MAE, RMSE) or mvsec (depth errors, disparity error, 1PA);
    /// default: the sequence's dataset (required when pairing by name)
    #[arg(long, value_enum)]
    pub dataset: Option<Dataset>,
    /// Print JSON instead of a table
    #[arg(long)]
    pub json: bool,
    /// Also list each frame's metrics
    #[arg(long)]
    pub per_frame: bool,
    /// Check a DSEC benchmark submission folder instead of scoring
    #[arg(long, value_name = "DIR", conflicts_with_all = ["pred", "gt", "dataset"], requires = "test_csv")]
    pub check_submission: Option<PathBuf>,
    /// The test timestamps: a folder of <sequence>.csv (DSEC's layout) or one <sequence>.csv
    #[arg(long, value_name = "PATH")]
    pub test_csv: Option<PathBuf>,
}

/// Table rows: (row name, [(column header, value)]).
type Rows = Vec<(&'static str, Vec<(&'static str, Option<f64>)>)>;

fn fmt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}"))
}

/// Ground truth that carries timestamps: what pairs with a `tes run` output by time.
enum Sequence {
    Dsec(Vec<(i64, PathBuf)>),
    Mvsec(tes_events::mvsec::MvsecGroundTruth),
}

/// `gt` as a dataset sequence, if it is one.
fn open_sequence(gt: &Path) -> anyhow::Result<Option<Sequence>> {
    if gt.is_dir() && gt.join("disparity").join("timestamps.txt").is_file() {
        return Ok(Some(Sequence::Dsec(tes_events::dsec::ground_truth_frames(gt)?)));
    }
    let ext = gt.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
    if gt.is_file() && matches!(ext.as_str(), "hdf5" | "h5") {
        // A `*_data.hdf5` given for its sequence: the `*_gt.hdf5` beside it.
        let depth = tes_events::open::mvsec_gt_path(gt);
        return Ok(Some(Sequence::Mvsec(tes_events::mvsec::MvsecGroundTruth::open(&depth)?)));
    }
    if gt.is_dir() && gt.join("events").is_dir() {
        bail!("{}: a DSEC sequence without ground truth (no disparity/timestamps.txt)", gt.display());
    }
    Ok(None)
}

/// A `tes run` output's frames by window end: `frames.txt` lines `index t_end_us [name]`, the
/// PNG `disparity/<name or %06d index>.png`.
fn run_output_frames(out: &Path) -> anyhow::Result<BTreeMap<i64, (String, PathBuf)>> {
    let list = out.join("frames.txt");
    let text = std::fs::read_to_string(&list).with_context(|| format!("reading {}", list.display()))?;
    let mut frames = BTreeMap::new();
    for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let f: Vec<&str> = line.split_whitespace().collect();
        let bad = || anyhow::anyhow!("{} line {}: expected `index t_end_us [name]`, got `{line}`", list.display(), n + 1);
        let index: usize = f[0].parse().map_err(|_| bad())?;
        let Some(t) = f.get(1) else {
            bail!(
                "{}: the frames have no times (a voxel-grid input without t_us): pair by name instead, \
                 `tes eval {}/disparity GT_FOLDER --dataset ...`",
                list.display(),
                out.display()
            );
        };
        let t: i64 = t.parse().map_err(|_| bad())?;
        let name = f.get(2).map_or_else(|| format!("{index:06}"), |s| s.to_string());
        let png = out.join("disparity").join(format!("{name}.png"));
        if frames.insert(t, (name, png)).is_some() {
            bail!("{}: two frames end at {t} us", list.display());
        }
    }
    Ok(frames)
}

/// The scores so far and how to print them.
struct Scores {
    dataset: Dataset,
    dsec: DsecEvaluator,
    mvsec: MvsecEvaluator,
    frames: Vec<serde_json::Value>,
}

impl Scores {
    fn new(dataset: Dataset) -> Self {
        Scores { dataset, dsec: DsecEvaluator::default(), mvsec: MvsecEvaluator::default(), frames: Vec::new() }
    }

    fn add(&mut self, key: &str, t_us: Option<i64>, p: &tes_events::Disparity, g: &tes_events::Disparity) -> anyhow::Result<()> {
        if (p.height, p.width) != (g.height, g.width) {
            bail!("frame {key}: prediction is {}x{}, ground truth {}x{}", p.height, p.width, g.height, g.width);
        }
        let m = match self.dataset {
            Dataset::Dsec => serde_json::to_value(self.dsec.add(&p.values, &g.values).with_context(|| format!("frame {key}"))?)?,
            Dataset::Mvsec => serde_json::to_value(self.mvsec.add(&p.values, &g.values).with_context(|| format!("frame {key}"))?)?,
        };
        let mut f = serde_json::json!({"frame": key, "metrics": m});
        if let Some(t) = t_us {
            f["t_us"] = t.into();
        }
        self.frames.push(f);
        Ok(())
    }
}

/// What the pairing left over.
struct Pairing {
    by: &'static str,
    unused_predictions: usize,
    ground_truth_without_prediction: usize,
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    if let Some(dir) = &args.check_submission {
        let csv = args.test_csv.as_ref().context("--check-submission needs --test-csv")?;
        let tests = read_test_set(csv)?;
        let report = check_submission(dir, &tests)?;
        if args.json {
            println!("{}", serde_json::json!({"ok": true, "sequences": report.sequences, "files": report.files}));
        } else {
            println!("submission OK: {} sequences, {} files", report.sequences, report.files);
        }
        return Ok(());
    }
    let (Some(pred), Some(gt)) = (&args.pred, &args.gt) else {
        bail!("PRED and GT are required");
    };
    if let Some(seq) = open_sequence(gt)? {
        return by_time(&args, pred, gt, seq);
    }
    let Some(dataset) = args.dataset else {
        bail!("--dataset (dsec or mvsec) is required when GT is not a DSEC sequence folder or an MVSEC .hdf5");
    };
    let preds = list_frames(pred)?;
    let gts = list_frames(gt)?;
    let pred_keys: BTreeMap<&str, usize> = preds.iter().enumerate().map(|(i, (k, _))| (k.as_str(), i)).collect();
    let missing: Vec<&str> = gts.iter().map(|(k, _)| k.as_str()).filter(|k| !pred_keys.contains_key(k)).collect();
    if !missing.is_empty() {
        bail!(
            "{} ground-truth frame(s) have no prediction in {} (first: {}); a `tes run` output folder pairs with a \
             DSEC sequence folder or an MVSEC _gt.hdf5 by time",
            missing.len(),
            pred.display(),
            missing[0]
        );
    }
    let unused = preds.len() - gts.len().min(preds.len());
    let (mut pl, mut gl) = (FrameLoader::default(), FrameLoader::default());
    let mut scores = Scores::new(dataset);
    for (key, gref) in &gts {
        let g = gl.load(gref, true)?;
        let p = pl.load(&preds[pred_keys[key.as_str()]].1, false)?;
        scores.add(key, None, &p, &g)?;
    }
    report(&args, scores, Pairing { by: "name", unused_predictions: unused, ground_truth_without_prediction: 0 })
}

/// A `tes run` output against a sequence's ground truth, frame by frame where the times meet;
/// ground truth without a prediction and predictions without ground truth are counted.
fn by_time(args: &EvalArgs, pred: &Path, gt: &Path, seq: Sequence) -> anyhow::Result<()> {
    if !pred.join("frames.txt").is_file() || !pred.join("disparity").is_dir() {
        bail!(
            "{} is a dataset sequence (ground truth by time): PRED must be a `tes run` output folder \
             (frames.txt and disparity/), and {} is not",
            gt.display(),
            pred.display()
        );
    }
    let dataset = args.dataset.unwrap_or(match seq {
        Sequence::Dsec(_) => Dataset::Dsec,
        Sequence::Mvsec(_) => Dataset::Mvsec,
    });
    let preds = run_output_frames(pred)?;
    let gt_times: Vec<i64> = match &seq {
        Sequence::Dsec(f) => f.iter().map(|(t, _)| *t).collect(),
        Sequence::Mvsec(m) => m.timestamps_us.clone(),
    };
    let (mut pl, mut gl) = (FrameLoader::default(), FrameLoader::default());
    let mut scores = Scores::new(dataset);
    let mut without = 0usize;
    for (i, &t) in gt_times.iter().enumerate() {
        let Some((name, png)) = preds.get(&t) else {
            without += 1;
            continue;
        };
        let g = match &seq {
            Sequence::Dsec(f) => gl.load(&FrameRef::Png(f[i].1.clone()), true)?,
            Sequence::Mvsec(m) => m.disparity(i)?,
        };
        let p = pl.load(&FrameRef::Png(png.clone()), false)?;
        scores.add(name, Some(t), &p, &g)?;
    }
    let scored = scores.frames.len();
    if scored == 0 {
        let span = |t: &mut dyn Iterator<Item = i64>| {
            let v: Vec<i64> = t.collect();
            match (v.iter().min(), v.iter().max()) {
                (Some(a), Some(b)) => format!("{a}..{b} us"),
                _ => "none".into(),
            }
        };
        bail!(
            "no prediction has the timestamp of a ground-truth frame (predictions {}, ground truth {}): \
             was {} run on {}?",
            span(&mut preds.keys().copied()),
            span(&mut gt_times.iter().copied()),
            pred.display(),
            gt.display()
        );
    }
    report(args, scores, Pairing { by: "time", unused_predictions: preds.len() - scored, ground_truth_without_prediction: without })
}

fn report(args: &EvalArgs, scores: Scores, pairing: Pairing) -> anyhow::Result<()> {
    let Scores { dataset, dsec, mvsec, frames } = scores;
    let (summary, rows): (serde_json::Value, Rows) = match dataset {
        Dataset::Dsec => {
            let s: Summary<_> = dsec.summary();
            let row = |m: Option<tes_metrics::DsecMetrics>| {
                vec![
                    ("1PE %", m.map(|m| m.one_pe)),
                    ("2PE %", m.map(|m| m.two_pe)),
                    ("MAE px", m.map(|m| m.mae)),
                    ("RMSE px", m.map(|m| m.rmse)),
                ]
            };
            let rows = vec![("mean over frames", row(s.mean_over_frames)), ("pooled pixels", row(s.pooled))];
            (serde_json::to_value(&s)?, rows)
        }
        Dataset::Mvsec => {
            let s = mvsec.summary();
            let row = |m: Option<tes_metrics::MvsecMetrics>| {
                vec![
                    ("mean depth cm", m.map(|m| m.mean_depth_error_cm)),
                    ("median depth cm", m.and_then(|m| m.median_depth_error_cm)),
                    ("mean disp px", m.map(|m| m.mean_disparity_error_px)),
                    ("1PA %", m.map(|m| m.one_pa)),
                ]
            };
            let rows = vec![("mean over frames", row(s.mean_over_frames)), ("pooled pixels", row(s.pooled))];
            (serde_json::to_value(&s)?, rows)
        }
    };
    if args.json {
        let mut v = serde_json::json!({
            "dataset": format!("{dataset:?}").to_lowercase(),
            "paired_by": pairing.by,
            "summary": summary,
            "unused_predictions": pairing.unused_predictions,
            "ground_truth_without_prediction": pairing.ground_truth_without_prediction,
        });
        if args.per_frame {
            v["per_frame"] = serde_json::Value::Array(frames);
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "{}: {} frames scored (paired by {}), {} without valid ground truth, {} valid pixels",
        format!("{dataset:?}").to_lowercase(),
        summary["frames"],
        pairing.by,
        summary["frames_without_gt"],
        summary["valid_pixels"],
    );
    if pairing.unused_predictions > 0 || pairing.ground_truth_without_prediction > 0 {
        println!(
            "skipped: {} prediction(s) without ground truth, {} ground-truth frame(s) without prediction",
            pairing.unused_predictions, pairing.ground_truth_without_prediction
        );
    }
    let header: Vec<&str> = rows[0].1.iter().map(|(h, _)| *h).collect();
    println!("{:<18}{}", "", header.iter().map(|h| format!("{h:>16}")).collect::<String>());
    for (name, vals) in &rows {
        println!("{name:<18}{}", vals.iter().map(|(_, v)| format!("{:>16}", fmt(*v))).collect::<String>());
    }
    if args.per_frame {
        for f in &frames {
            println!("{} {}", f["frame"].as_str().unwrap_or(""), f["metrics"]);
        }
    }
    Ok(())
}
