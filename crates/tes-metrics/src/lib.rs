//! Disparity metrics of docs/spec.md section 7.
//!
//! - DSEC: 1PE, 2PE (% of pixels with |err| > 1, > 2 px), MAE, RMSE.
//! - MVSEC: mean and median depth error (cm), mean disparity error (px), 1PA (% with
//!   |err| <= 1 px); depth = 19.941772 / (disparity + 1e-7) for prediction and ground truth.
//!
//! Both over the pixels with ground truth: finite and > 0 (DSEC PNG 0 and MVSEC NaN depth are
//! invalid). Each frame is scored alone ([`DsecFrame`], [`MvsecFrame`]); a sequence summary
//! gives the mean over frames (frames without valid pixels are skipped and counted) and, for
//! every metric but the median, the figure pooled over all valid pixels of all frames.

use serde::Serialize;

/// Focal length x baseline of MVSEC indoor_flying (px * m).
pub const MVSEC_FOCAL_BASELINE: f64 = 19.941772;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MetricsError {
    #[error("prediction has {pred} pixels, ground truth {gt}")]
    SizeMismatch { pred: usize, gt: usize },
    #[error("prediction is not finite at pixel {index} where ground truth is valid")]
    NonFinitePrediction { index: usize },
}

pub type Result<T> = std::result::Result<T, MetricsError>;

fn valid(g: f32) -> bool {
    g.is_finite() && g > 0.0
}

/// Absolute disparity errors at the valid pixels.
fn abs_errors(pred: &[f32], gt: &[f32]) -> Result<Vec<(f64, f64, f64)>> {
    if pred.len() != gt.len() {
        return Err(MetricsError::SizeMismatch { pred: pred.len(), gt: gt.len() });
    }
    let mut out = Vec::new();
    for (i, (&p, &g)) in pred.iter().zip(gt).enumerate() {
        if !valid(g) {
            continue;
        }
        if !p.is_finite() {
            return Err(MetricsError::NonFinitePrediction { index: i });
        }
        out.push(((p as f64 - g as f64).abs(), p as f64, g as f64));
    }
    Ok(out)
}

/// Sums over one frame's valid pixels (pooled across frames by adding).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct DsecCounts {
    pub valid: u64,
    pub over_1px: u64,
    pub over_2px: u64,
    pub sum_abs: f64,
    pub sum_sq: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DsecMetrics {
    #[serde(rename = "1PE")]
    pub one_pe: f64,
    #[serde(rename = "2PE")]
    pub two_pe: f64,
    #[serde(rename = "MAE")]
    pub mae: f64,
    #[serde(rename = "RMSE")]
    pub rmse: f64,
}

impl DsecCounts {
    /// `None` without valid pixels.
    pub fn metrics(&self) -> Option<DsecMetrics> {
        if self.valid == 0 {
            return None;
        }
        let n = self.valid as f64;
        Some(DsecMetrics {
            one_pe: 100.0 * self.over_1px as f64 / n,
            two_pe: 100.0 * self.over_2px as f64 / n,
            mae: self.sum_abs / n,
            rmse: (self.sum_sq / n).sqrt(),
        })
    }
}

/// Score one DSEC frame.
pub fn dsec_frame(pred: &[f32], gt: &[f32]) -> Result<DsecCounts> {
    let mut c = DsecCounts::default();
    for (e, _, _) in abs_errors(pred, gt)? {
        c.valid += 1;
        c.over_1px += (e > 1.0) as u64;
        c.over_2px += (e > 2.0) as u64;
        c.sum_abs += e;
        c.sum_sq += e * e;
    }
    Ok(c)
}

/// One MVSEC frame's figures and sums.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct MvsecFrame {
    pub valid: u64,
    pub within_1px: u64,
    pub sum_disp_err: f64,
    pub sum_depth_err_cm: f64,
    pub median_depth_err_cm: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MvsecMetrics {
    pub mean_depth_error_cm: f64,
    /// `None` in pooled summaries (a median does not pool by adding).
    pub median_depth_error_cm: Option<f64>,
    pub mean_disparity_error_px: f64,
    #[serde(rename = "1PA")]
    pub one_pa: f64,
}

fn depth_m(disp: f64) -> f64 {
    MVSEC_FOCAL_BASELINE / (disp + 1e-7)
}

/// Median of a non-empty slice (mean of the two middle values for even lengths).
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// Score one MVSEC frame.
pub fn mvsec_frame(pred: &[f32], gt: &[f32]) -> Result<MvsecFrame> {
    let errs = abs_errors(pred, gt)?;
    let mut f = MvsecFrame::default();
    let mut depth_err: Vec<f64> = Vec::with_capacity(errs.len());
    for (e, p, g) in errs {
        f.valid += 1;
        f.within_1px += (e <= 1.0) as u64;
        f.sum_disp_err += e;
        let de = (depth_m(p) - depth_m(g)).abs() * 100.0;
        f.sum_depth_err_cm += de;
        depth_err.push(de);
    }
    if !depth_err.is_empty() {
        f.median_depth_err_cm = median(&mut depth_err);
    }
    Ok(f)
}

impl MvsecFrame {
    pub fn metrics(&self) -> Option<MvsecMetrics> {
        if self.valid == 0 {
            return None;
        }
        let n = self.valid as f64;
        Some(MvsecMetrics {
            mean_depth_error_cm: self.sum_depth_err_cm / n,
            median_depth_error_cm: Some(self.median_depth_err_cm),
            mean_disparity_error_px: self.sum_disp_err / n,
            one_pa: 100.0 * self.within_1px as f64 / n,
        })
    }
}

/// A sequence's summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary<M> {
    /// Frames scored (with at least one valid pixel).
    pub frames: usize,
    /// Frames skipped for having no valid ground truth.
    pub frames_without_gt: usize,
    pub valid_pixels: u64,
    /// Mean over frames of each frame's metrics.
    pub mean_over_frames: Option<M>,
    /// Over all valid pixels of all frames at once.
    pub pooled: Option<M>,
}

/// Accumulates DSEC frames.
#[derive(Debug, Clone, Default)]
pub struct DsecEvaluator {
    total: DsecCounts,
    per_frame: Vec<DsecMetrics>,
    empty: usize,
}

impl DsecEvaluator {
    pub fn add(&mut self, pred: &[f32], gt: &[f32]) -> Result<Option<DsecMetrics>> {
        let c = dsec_frame(pred, gt)?;
        self.total.valid += c.valid;
        self.total.over_1px += c.over_1px;
        self.total.over_2px += c.over_2px;
        self.total.sum_abs += c.sum_abs;
        self.total.sum_sq += c.sum_sq;
        let m = c.metrics();
        match m {
            Some(m) => self.per_frame.push(m),
            None => self.empty += 1,
        }
        Ok(m)
    }

    pub fn summary(&self) -> Summary<DsecMetrics> {
        let n = self.per_frame.len();
        let mean = (n > 0).then(|| {
            let s = |f: fn(&DsecMetrics) -> f64| self.per_frame.iter().map(f).sum::<f64>() / n as f64;
            DsecMetrics { one_pe: s(|m| m.one_pe), two_pe: s(|m| m.two_pe), mae: s(|m| m.mae), rmse: s(|m| m.rmse) }
        });
        Summary {
            frames: n,
            frames_without_gt: self.empty,
            valid_pixels: self.total.valid,
            mean_over_frames: mean,
            pooled: self.total.metrics(),
        }
    }
}

/// Accumulates MVSEC frames.
#[derive(Debug, Clone, Default)]
pub struct MvsecEvaluator {
    per_frame: Vec<MvsecMetrics>,
    valid: u64,
    within_1px: u64,
    sum_disp_err: f64,
    sum_depth_err_cm: f64,
    empty: usize,
}

impl MvsecEvaluator {
    pub fn add(&mut self, pred: &[f32], gt: &[f32]) -> Result<Option<MvsecMetrics>> {
        let f = mvsec_frame(pred, gt)?;
        self.valid += f.valid;
        self.within_1px += f.within_1px;
        self.sum_disp_err += f.sum_disp_err;
        self.sum_depth_err_cm += f.sum_depth_err_cm;
        let m = f.metrics();
        match m {
            Some(m) => self.per_frame.push(m),
            None => self.empty += 1,
        }
        Ok(m)
    }

    pub fn summary(&self) -> Summary<MvsecMetrics> {
        let n = self.per_frame.len();
        let mean = (n > 0).then(|| {
            let s = |f: fn(&MvsecMetrics) -> f64| self.per_frame.iter().map(f).sum::<f64>() / n as f64;
            MvsecMetrics {
                mean_depth_error_cm: s(|m| m.mean_depth_error_cm),
                median_depth_error_cm: Some(s(|m| m.median_depth_error_cm.unwrap_or(0.0))),
                mean_disparity_error_px: s(|m| m.mean_disparity_error_px),
                one_pa: s(|m| m.one_pa),
            }
        });
        let pooled = (self.valid > 0).then(|| {
            let v = self.valid as f64;
            MvsecMetrics {
                mean_depth_error_cm: self.sum_depth_err_cm / v,
                median_depth_error_cm: None,
                mean_disparity_error_px: self.sum_disp_err / v,
                one_pa: 100.0 * self.within_1px as f64 / v,
            }
        });
        Summary { frames: n, frames_without_gt: self.empty, valid_pixels: self.valid, mean_over_frames: mean, pooled }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAN: f32 = f32::NAN;

    #[test]
    fn dsec_hand_computed() {
        // valid gt at 4 pixels (0 and NaN are invalid); errors 0.5, 1.5, 3.0, 1.0
        let gt = [10.0, 20.0, 0.0, 5.0, NAN, 8.0];
        let pred = [10.5, 18.5, 99.0, 8.0, 3.0, 9.0];
        let m = dsec_frame(&pred, &gt).unwrap().metrics().unwrap();
        assert_eq!(m.one_pe, 50.0); // 1.5 and 3.0 (1.0 is not > 1)
        assert_eq!(m.two_pe, 25.0);
        assert!((m.mae - 6.0 / 4.0).abs() < 1e-12);
        assert!((m.rmse - ((0.25 + 2.25 + 9.0 + 1.0) / 4.0f64).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn mvsec_hand_computed() {
        // gt disparity 10 and 20 px; pred 11 and 20; depth = 19.941772 / d
        let gt = [10.0, 20.0, NAN];
        let pred = [11.0, 20.0, 5.0];
        let m = mvsec_frame(&pred, &gt).unwrap().metrics().unwrap();
        let de0 = (19.941772 / (11.0 + 1e-7) - 19.941772 / (10.0 + 1e-7)) * -100.0;
        assert!((m.mean_depth_error_cm - de0 / 2.0).abs() < 1e-9);
        assert!((m.median_depth_error_cm.unwrap() - de0 / 2.0).abs() < 1e-9);
        assert_eq!(m.mean_disparity_error_px, 0.5);
        assert_eq!(m.one_pa, 100.0);
    }

    #[test]
    fn summaries_mean_over_frames_vs_pooled() {
        let mut e = DsecEvaluator::default();
        e.add(&[1.0, 1.0], &[1.0, 4.0]).unwrap(); // errors 0, 3 -> 1PE 50
        e.add(&[2.0, 0.0], &[2.0, 0.0]).unwrap(); // one valid pixel, error 0 -> 1PE 0
        e.add(&[2.0], &[NAN]).unwrap(); // no gt
        let s = e.summary();
        assert_eq!((s.frames, s.frames_without_gt, s.valid_pixels), (2, 1, 3));
        assert_eq!(s.mean_over_frames.unwrap().one_pe, 25.0);
        assert!((s.pooled.unwrap().one_pe - 100.0 / 3.0).abs() < 1e-12);
        assert_eq!(s.mean_over_frames.unwrap().mae, 0.75);
        assert_eq!(s.pooled.unwrap().mae, 1.0);
    }

    #[test]
    fn bad_input_is_an_error() {
        assert_eq!(dsec_frame(&[1.0], &[1.0, 2.0]), Err(MetricsError::SizeMismatch { pred: 1, gt: 2 }));
        assert_eq!(mvsec_frame(&[NAN, NAN], &[NAN, 3.0]), Err(MetricsError::NonFinitePrediction { index: 1 }));
        let mut e = MvsecEvaluator::default();
        e.add(&[1.0], &[NAN]).unwrap();
        assert!(e.summary().mean_over_frames.is_none());
    }

    #[test]
    fn median_even_count() {
        let mut v = [3.0, 1.0, 4.0, 2.0];
        assert_eq!(median(&mut v), 2.5);
    }
}
