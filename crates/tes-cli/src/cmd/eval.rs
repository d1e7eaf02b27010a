//! `tes eval`: the metrics of docs/spec.md of predicted against ground-truth disparity, and the DSEC
//! benchmark-submission checker (docs/events.md).

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use tes_events::frames::{list_frames, FrameLoader};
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
    /// Predictions: a folder of uint16 PNGs (disparity * 256) or .npy maps, or one .npy [N, H, W]
    #[arg(required_unless_present = "check_submission")]
    pub pred: Option<PathBuf>,
    /// Ground truth, same forms; PNG 0, NaN and values <= 0 are "no ground truth"
    #[arg(required_unless_present = "check_submission")]
    pub gt: Option<PathBuf>,
    /// Which metrics: dsec (1PE, 2PE, MAE, RMSE) or mvsec (depth errors, disparity error, 1PA)
    #[arg(long, value_enum, required_unless_present = "check_submission")]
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
    let (Some(pred), Some(gt), Some(dataset)) = (&args.pred, &args.gt, args.dataset) else {
        bail!("PRED, GT and --dataset are required");
    };
    let preds = list_frames(pred)?;
    let gts = list_frames(gt)?;
    let pred_keys: std::collections::BTreeMap<&str, usize> =
        preds.iter().enumerate().map(|(i, (k, _))| (k.as_str(), i)).collect();
    let missing: Vec<&str> = gts.iter().map(|(k, _)| k.as_str()).filter(|k| !pred_keys.contains_key(k)).collect();
    if !missing.is_empty() {
        bail!(
            "{} ground-truth frame(s) have no prediction in {} (first: {})",
            missing.len(),
            pred.display(),
            missing[0]
        );
    }
    let unused = preds.len() - gts.len().min(preds.len());
    let mut pl = FrameLoader::default();
    let mut gl = FrameLoader::default();
    let mut dsec = DsecEvaluator::default();
    let mut mvsec = MvsecEvaluator::default();
    let mut frames = Vec::new();
    for (key, gref) in &gts {
        let g = gl.load(gref, true)?;
        let p = pl.load(&preds[pred_keys[key.as_str()]].1, false)?;
        if (p.height, p.width) != (g.height, g.width) {
            bail!("frame {key}: prediction is {}x{}, ground truth {}x{}", p.height, p.width, g.height, g.width);
        }
        let m = match dataset {
            Dataset::Dsec => serde_json::to_value(dsec.add(&p.values, &g.values).with_context(|| format!("frame {key}"))?)?,
            Dataset::Mvsec => serde_json::to_value(mvsec.add(&p.values, &g.values).with_context(|| format!("frame {key}"))?)?,
        };
        frames.push(serde_json::json!({"frame": key, "metrics": m}));
    }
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
            "summary": summary,
            "unused_predictions": unused,
        });
        if args.per_frame {
            v["per_frame"] = serde_json::Value::Array(frames);
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "{}: {} frames scored, {} without ground truth, {} valid pixels{}",
        format!("{dataset:?}").to_lowercase(),
        summary["frames"],
        summary["frames_without_gt"],
        summary["valid_pixels"],
        if unused > 0 { format!(" ({unused} predictions without ground truth ignored)") } else { String::new() }
    );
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
