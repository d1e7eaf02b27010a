//! The voxel grid of the authors' released DSEC model (representation `dsec-official`,
//! docs/official-model.md "Input and protocol"), kept as their preprocessing computes it so
//! their checkpoint sees the input it was trained on.
//!
//! Per window (the events of `[t1 - 50 ms, t1)`, rectified to float coordinates):
//! - time is normalised by the window's *events*, not its bounds: with `t_first`, `t_last` the
//!   first and last event in the window, `t* = (B - 1) * f32(f32(t - t_first) / f32(t_last -
//!   t_first))`, all in f32 as their numpy / torch code does;
//! - corners are `trunc` of the coordinates (toward zero, their integer cast), not `floor`:
//!   for a coordinate in (-2, 0) the "lower" corner is 0 or -1 and a weight `1 - |corner - x|`
//!   can be negative. Kept: it is what their model saw;
//! - each of the 8 corners inside `[0, B) x [0, H) x [0, W)` adds
//!   `((p * (1 - |xc - x|)) * (1 - |yc - y|)) * (1 - |tc - t*|)` (f32, in that order);
//! - then the non-zero cells are normalised as the TES grid's ([`crate::voxel`]).
//!
//! Where their formula divides by zero (one event in the window, or all its events at one
//! timestamp: `t_last == t_first`) their code gives NaN times and drops every event; here every
//! event gets `t* = 0` (bin 0), so the window keeps its events. An empty window is all zeros.
//! `export/tes_export/data/official_voxel.py` computes the same grid, to the bit.

use crate::error::{EventsError, Result};
use crate::events::Events;
use crate::voxel::{check_grid_call, normalise_nonzero, VoxelDrops, VoxelGrid};

/// Builds `dsec-official` voxel grids of one size.
#[derive(Debug, Clone)]
pub struct OfficialGridder {
    bins: usize,
    height: usize,
    width: usize,
}

impl OfficialGridder {
    pub fn new(bins: usize, height: usize, width: usize) -> Result<Self> {
        if bins == 0 || height == 0 || width == 0 {
            return Err(EventsError::InvalidArgument(format!(
                "voxel grid needs bins >= 1 and a non-empty frame, got {bins} x {height} x {width}"
            )));
        }
        // Corner indices are computed in i64; the grid must be addressable.
        let fits = bins.checked_mul(height).and_then(|v| v.checked_mul(width)).is_some_and(|n| n <= i64::MAX as usize);
        if !fits || height > i32::MAX as usize || width > i32::MAX as usize {
            return Err(EventsError::InvalidArgument("voxel grid too large".into()));
        }
        Ok(OfficialGridder { bins, height, width })
    }

    fn len(&self) -> usize {
        self.bins * self.height * self.width
    }

    /// The normalised grid of the events of `[t0, t1)` (events outside are dropped and counted).
    pub fn grid(&mut self, events: &Events, t0: i64, t1: i64) -> Result<(VoxelGrid, VoxelDrops)> {
        let mut data = vec![0.0; self.len()];
        let drops = self.grid_into(events, t0, t1, &mut data)?;
        Ok((VoxelGrid { bins: self.bins, height: self.height, width: self.width, data }, drops))
    }

    /// As [`grid`](Self::grid), writing `[bins, height, width]` into `out` (every value of it).
    pub fn grid_into(&mut self, events: &Events, t0: i64, t1: i64, out: &mut [f32]) -> Result<VoxelDrops> {
        check_grid_call(events, t0, t1, out.len(), self.len())?;
        let n = events.t.len();
        out.fill(0.0);
        let mut drops = VoxelDrops::default();
        let in_window = |t: i64| t >= t0 && t < t1;
        drops.outside_window = events.t.iter().filter(|&&t| !in_window(t)).count() as u64;
        // Their normalisation uses the first and last event of the window (array order).
        let mut kept = events.t.iter().copied().filter(|&t| in_window(t));
        let Some(t_first) = kept.next() else {
            return Ok(drops);
        };
        let t_last = kept.next_back().unwrap_or(t_first);
        let span = (t_last - t_first) as f32;
        let (nb, h, w) = (self.bins as i64, self.height as i64, self.width as i64);
        let scale = (self.bins - 1) as f32;
        for i in 0..n {
            let (t, x, y) = (events.t[i], events.x[i], events.y[i]);
            if !in_window(t) {
                continue;
            }
            // A corner inside needs trunc(x) in [-1, W - 1], i.e. x in (-2, W) (NaN fails too).
            if !(x > -2.0 && x < w as f32 && y > -2.0 && y < h as f32) {
                drops.outside_grid += 1;
                continue;
            }
            // One event or one timestamp: 0 / 0 in their code; here bin 0 (module doc).
            let tn = if span > 0.0 { scale * ((t - t_first) as f32 / span) } else { 0.0 };
            let p = events.p[i] as f32;
            let (x0, y0, b0) = (x.trunc() as i64, y.trunc() as i64, tn.trunc() as i64);
            let mut inside = false;
            for xc in [x0, x0 + 1] {
                let wx = p * (1.0 - (xc as f32 - x).abs());
                for yc in [y0, y0 + 1] {
                    let wxy = wx * (1.0 - (yc as f32 - y).abs());
                    for bc in [b0, b0 + 1] {
                        if xc < 0 || xc >= w || yc < 0 || yc >= h || bc < 0 || bc >= nb {
                            continue;
                        }
                        inside = true;
                        out[((bc * h + yc) * w + xc) as usize] += wxy * (1.0 - (bc as f32 - tn).abs());
                    }
                }
            }
            drops.outside_grid += (!inside) as u64;
        }
        normalise_nonzero(out);
        Ok(drops)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_of(ev: &Events, t0: i64, t1: i64, b: usize, h: usize, w: usize) -> Vec<f32> {
        OfficialGridder::new(b, h, w).unwrap().grid(ev, t0, t1).unwrap().0.data
    }

    /// `(v - mean) / std` (unbiased) of hand-computed cell values.
    fn normalised(vals: &[f64]) -> Vec<f64> {
        let n = vals.len() as f64;
        let mean = vals.iter().sum::<f64>() / n;
        let std = (vals.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0)).sqrt();
        vals.iter().map(|v| (v - mean) / std).collect()
    }

    #[test]
    fn time_is_normalised_by_the_first_and_last_event() {
        // Two events at integer pixels, 1000 us apart inside a 50 ms window, B = 3: the first
        // goes to bin 0, the last to bin 2 (t* = 2 exactly), whatever the window's bounds.
        let ev = Events::from_arrays(vec![1.0, 2.0], vec![0.0, 1.0], vec![20_000, 21_000], vec![1, -1]).unwrap();
        let g = grid_of(&ev, 0, 50_000, 3, 2, 3);
        let at = |b: usize, y: usize, x: usize| g[(b * 2 + y) * 3 + x];
        let want = normalised(&[1.0, -1.0]); // cells (0,0,1) = +1, (2,1,2) = -1
        assert!((at(0, 0, 1) as f64 - want[0]).abs() < 1e-6);
        assert!((at(2, 1, 2) as f64 - want[1]).abs() < 1e-6);
        assert_eq!(g.iter().filter(|v| **v != 0.0).count(), 2);
    }

    #[test]
    fn corners_are_truncated_toward_zero_with_their_negative_weights() {
        // x = -0.5 truncates to 0: corners x = 0 (weight 1 - 0.5 = 0.5) and x = 1 (1 - 1.5 =
        // -0.5); y = 0.25: rows 0 (0.75) and 1 (0.25). One event: t* = 0, bin 0 only (bin 1
        // has weight 0). B = 2, 2 x 2 frame. A second event far in time makes two bins count.
        let ev = Events::from_arrays(vec![-0.5, 1.0], vec![0.25, 1.0], vec![0, 10], vec![1, 1]).unwrap();
        let g = grid_of(&ev, 0, 100, 2, 2, 2);
        // bin 0: event 0 only; bin 1: event 1 at (1, 1) weight 1, plus event 0's bin-1 weight 0.
        let cells = [0.5 * 0.75, -0.5 * 0.75, 0.5 * 0.25, -0.5 * 0.25, 1.0];
        let want = normalised(&cells);
        let got = [g[0], g[1], g[2], g[3], g[7]];
        for (a, b) in got.iter().zip(&want) {
            assert!((*a as f64 - b).abs() < 1e-6, "{got:?} vs {want:?}");
        }
        assert_eq!(&g[4..7], &[0.0, 0.0, 0.0]);
    }

    #[test]
    fn a_single_event_goes_to_bin_zero() {
        // Their formula divides 0 by 0 here; this grid puts the event in bin 0. Fractional
        // coordinates spread it over four cells, normalised to (v - mean) / std.
        let ev = Events::from_arrays(vec![1.5], vec![0.25], vec![30_000], vec![-1]).unwrap();
        let (g, drops) = OfficialGridder::new(15, 3, 4).unwrap().grid(&ev, 0, 50_000).unwrap();
        let g = g.data;
        assert_eq!(drops, VoxelDrops::default());
        let cells = [-0.5 * 0.75, -0.5 * 0.75, -0.5 * 0.25, -0.5 * 0.25]; // (y0,x1) (y0,x2) (y1,x1) (y1,x2)
        let want = normalised(&cells);
        let got = [g[1], g[2], g[5], g[6]];
        for (a, b) in got.iter().zip(&want) {
            assert!((*a as f64 - b).abs() < 1e-6, "{got:?} vs {want:?}");
        }
        assert_eq!(g.iter().filter(|v| **v != 0.0).count(), 4);
        // The same event at an integer pixel: one non-zero cell, minus its own mean = all zeros.
        let ev = Events::from_arrays(vec![1.0], vec![2.0], vec![30_000], vec![1]).unwrap();
        let (g, _) = OfficialGridder::new(15, 3, 4).unwrap().grid(&ev, 0, 50_000).unwrap();
        assert!(g.data.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn drops_and_empty_windows() {
        let ev = Events::from_arrays(
            vec![0.5, 1.0, -2.0, f32::NAN, 4.0, 1.0],
            vec![0.5, 1.0, 0.0, 0.0, 0.0, 1.0],
            vec![-1, 5, 6, 7, 8, 100],
            vec![1, 1, 1, 1, 1, 1],
        )
        .unwrap();
        let (_, drops) = OfficialGridder::new(3, 4, 4).unwrap().grid(&ev, 0, 100).unwrap();
        // t = -1 and t = 100 outside [0, 100); x = -2, NaN, 4 have no corner inside.
        assert_eq!(drops, VoxelDrops { outside_window: 2, outside_grid: 3 });
        let (g, _) = OfficialGridder::new(3, 4, 4).unwrap().grid(&Events::default(), 0, 100).unwrap();
        assert!(g.data.iter().all(|&v| v == 0.0));
        assert!(OfficialGridder::new(3, 4, 4).unwrap().grid(&ev, 5, 5).is_err());
        assert!(OfficialGridder::new(0, 4, 4).is_err());
        let mut out = vec![f32::NAN; 3 * 4 * 4];
        OfficialGridder::new(3, 4, 4).unwrap().grid_into(&ev, 0, 100, &mut out).unwrap();
        assert!(out.iter().all(|v| v.is_finite()));
    }
}
