//! The event voxel grid E_t (Zhu et al. 2019, as the paper uses it; DESIGN.md "Voxel grid").
//!
//! Each event `(x, y, t, p)` of the window `[t0, t1)` adds `p` with trilinear weights over
//! (bin, y, x) at `t* = (B-1)(t - t0)/(t1 - t0)`; neighbours outside the grid receive nothing.
//! Then the non-zero cells are normalised, `(v - mean) / std`, with the unbiased std (n - 1,
//! torch's `Tensor.std`, as the DSEC reference code uses); with one non-zero cell or std 0 only
//! the mean is subtracted. `export/tes_export/data/voxel.py` computes the same grid.

use crate::error::{EventsError, Result};
use crate::events::Events;

/// A normalised voxel grid, row-major `[bins, height, width]`.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelGrid {
    pub bins: usize,
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
}

impl VoxelGrid {
    /// Copy into `out` of shape `[bins, padded_height, padded_width]`, zeros at the bottom and
    /// right (the network's padding, DESIGN.md "Shapes").
    pub fn write_padded(&self, out: &mut [f32], padded_height: usize, padded_width: usize) -> Result<()> {
        if padded_height < self.height || padded_width < self.width {
            return Err(EventsError::InvalidArgument(format!(
                "padded size {padded_height}x{padded_width} is smaller than {}x{}",
                self.height, self.width
            )));
        }
        if out.len() != self.bins * padded_height * padded_width {
            return Err(EventsError::InvalidArgument(format!(
                "output buffer holds {} values, expected {}",
                out.len(),
                self.bins * padded_height * padded_width
            )));
        }
        out.fill(0.0);
        for b in 0..self.bins {
            for y in 0..self.height {
                let src = &self.data[(b * self.height + y) * self.width..][..self.width];
                out[(b * padded_height + y) * padded_width..][..self.width].copy_from_slice(src);
            }
        }
        Ok(())
    }
}

/// Builds voxel grids of one size, reusing its accumulation buffer between windows.
#[derive(Debug, Clone)]
pub struct VoxelGridder {
    bins: usize,
    height: usize,
    width: usize,
    /// Accumulator `[bins, height, width]`, f32: events are time-ordered, so only two planes
    /// (2.4 MB at DSEC size) are hot at a time. voxel.py adds the same f32 weights in the same
    /// event order into float32 (`np.add.at`) and gets the same bits.
    acc: Vec<f32>,
    /// Per chunk of `CHUNK` cells of `acc`: does it hold a non-zero cell (normalise_into).
    nonzero_chunks: Vec<bool>,
}

/// Cells per chunk in the normalisation's zero test.
const CHUNK: usize = 16;

/// What a voxel grid computation left out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VoxelDrops {
    /// Events with `t` outside `[t0, t1)`.
    pub outside_window: u64,
    /// Events with no neighbour cell inside the grid (or non-finite coordinates).
    pub outside_grid: u64,
}

impl VoxelGridder {
    pub fn new(bins: usize, height: usize, width: usize) -> Result<Self> {
        if bins < 2 || height == 0 || width == 0 {
            return Err(EventsError::InvalidArgument(format!(
                "voxel grid needs bins >= 2 and a non-empty frame, got {bins} x {height} x {width}"
            )));
        }
        let n = bins
            .checked_mul(height)
            .and_then(|v| v.checked_mul(width))
            .ok_or_else(|| EventsError::InvalidArgument("voxel grid too large".into()))?;
        Ok(VoxelGridder { bins, height, width, acc: vec![0.0; n], nonzero_chunks: Vec::with_capacity(n.div_ceil(CHUNK)) })
    }

    /// The normalised voxel grid of `events` in the window `[t0, t1)`.
    pub fn grid(&mut self, events: &Events, t0: i64, t1: i64) -> Result<(VoxelGrid, VoxelDrops)> {
        let mut out = VoxelGrid {
            bins: self.bins,
            height: self.height,
            width: self.width,
            data: vec![0.0; self.acc.len()],
        };
        let drops = self.grid_into(events, t0, t1, &mut out.data)?;
        Ok((out, drops))
    }

    /// As [`grid`](Self::grid), writing `[bins, height, width]` into `out`.
    pub fn grid_into(&mut self, events: &Events, t0: i64, t1: i64, out: &mut [f32]) -> Result<VoxelDrops> {
        if t1 <= t0 {
            return Err(EventsError::InvalidArgument(format!("empty window [{t0}, {t1})")));
        }
        if out.len() != self.acc.len() {
            return Err(EventsError::InvalidArgument(format!(
                "voxel output holds {} values, expected {}",
                out.len(),
                self.acc.len()
            )));
        }
        if events.x.len() != events.t.len() || events.y.len() != events.t.len() || events.p.len() != events.t.len() {
            return Err(EventsError::LengthMismatch {
                what: "events x, y, t, p".into(),
                lengths: format!("{}, {}, {}, {}", events.x.len(), events.y.len(), events.t.len(), events.p.len()),
            });
        }
        // `acc` is all zeros here: new() makes it so and normalise_into() clears what it reads.
        let drops = self.accumulate(events, t0, t1);
        self.normalise_into(out);
        Ok(drops)
    }

    fn accumulate(&mut self, ev: &Events, t0: i64, t1: i64) -> VoxelDrops {
        let (nb, h, w) = (self.bins, self.height, self.width);
        let hw = h * w;
        let scale = (nb - 1) as f64 / (t1 - t0) as f64;
        let (wf, hf) = (w as f32, h as f32);
        let acc = &mut self.acc[..];
        let mut drops = VoxelDrops::default();
        for (((&t, &x), &y), &p) in ev.t.iter().zip(&ev.x).zip(&ev.y).zip(&ev.p) {
            if t < t0 || t >= t1 {
                drops.outside_window += 1;
                continue;
            }
            // Also rejects NaN: no neighbour of the event would be inside the grid.
            if !(x > -1.0 && x < wf && y > -1.0 && y < hf) {
                drops.outside_grid += 1;
                continue;
            }
            let tn = ((t - t0) as f64 * scale) as f32;
            let p = p as f32;
            // tn is in [0, bins-1); min() guards f32 rounding up to bins-1 on very long windows.
            let b0 = (tn as usize).min(nb - 2);
            let ft = tn - b0 as f32;
            let (x0, y0) = (floor(x), floor(y));
            let fx = x - x0 as f32;
            let fy = y - y0 as f32;
            let wt = [p * (1.0 - ft), p * ft];
            let wy0 = 1.0 - fy;
            let wx0 = 1.0 - fx;
            if x0 >= 0 && y0 >= 0 && (x0 as usize) + 1 < w && (y0 as usize) + 1 < h {
                // Interior event: its 8 cells are 2x2 pixels in the planes b0 and b0 + 1.
                let a = wy0 * wx0;
                let b = wy0 * fx;
                let c = fy * wx0;
                let d = fy * fx;
                let base = b0 * hw + y0 as usize * w + x0 as usize;
                for (k, &wtk) in wt.iter().enumerate() {
                    let o = base + k * hw;
                    let r0 = &mut acc[o..o + 2];
                    r0[0] += a * wtk;
                    r0[1] += b * wtk;
                    let r1 = &mut acc[o + w..o + w + 2];
                    r1[0] += c * wtk;
                    r1[1] += d * wtk;
                }
            } else {
                for (yy, wy) in [(y0, wy0), (y0 + 1, fy)] {
                    if yy < 0 || yy as usize >= h {
                        continue;
                    }
                    for (xx, wx) in [(x0, wx0), (x0 + 1, fx)] {
                        if xx < 0 || xx as usize >= w {
                            continue;
                        }
                        let ww = wy * wx;
                        let o = b0 * hw + yy as usize * w + xx as usize;
                        acc[o] += ww * wt[0];
                        acc[o + hw] += ww * wt[1];
                    }
                }
            }
        }
        drops
    }

    /// Normalise the non-zero cells. The sums run sequentially in `[bins, h, w]` order and the
    /// std is `sqrt((ss - s*mean)/(n-1))`: voxel.py computes exactly this (np.cumsum is
    /// sequential) to get the same bits.
    fn normalise_into(&mut self, out: &mut [f32]) {
        let (mut n, mut s, mut ss) = (0u64, 0f64, 0f64);
        // Most cells are zero, in runs: all-zero chunks are marked and skipped in both passes,
        // and the others' cells are added without a branch per cell. Adding a zero leaves a sum's
        // bits unchanged (a sum is never -0 here), so this is voxel.py's sequential sum.
        self.nonzero_chunks.clear();
        for chunk in self.acc.chunks(CHUNK) {
            let any = chunk.iter().fold(false, |any, &v| any | (v != 0.0));
            self.nonzero_chunks.push(any);
            if any {
                for &v in chunk {
                    n += (v != 0.0) as u64;
                    let v = v as f64;
                    s += v;
                    ss += v * v;
                }
            }
        }
        let (mean, inv_std) = if n == 0 {
            (0.0, 1.0)
        } else {
            let mean = s / n as f64;
            let var = if n > 1 { ((ss - s * mean) / (n - 1) as f64).max(0.0) } else { 0.0 };
            let std = var.sqrt();
            (mean, if std > 0.0 { 1.0 / std } else { 1.0 })
        };
        // Clearing the accumulator in the same pass saves a separate fill of the whole grid.
        let chunks = out.chunks_mut(CHUNK).zip(self.acc.chunks_mut(CHUNK)).zip(&self.nonzero_chunks);
        for ((o, a), &any) in chunks {
            if !any {
                o.fill(0.0);
                continue;
            }
            for (o, a) in o.iter_mut().zip(a.iter_mut()) {
                let v = std::mem::take(a);
                *o = if v != 0.0 { ((v as f64 - mean) * inv_std) as f32 } else { 0.0 };
            }
        }
    }
}

/// `floor` of a finite `v > -1`, inline: baseline x86-64 has no rounding instruction, and the
/// libm call cost a third of the time per event. Exact: `v` and its truncation are both exactly
/// representable, and the fraction `v - floor(v)` is computed as before.
#[inline(always)]
fn floor(v: f32) -> isize {
    let t = v as isize;
    if (t as f32) > v { t - 1 } else { t }
}

/// One-shot convenience: the normalised voxel grid of `events` in `[t0, t1)`.
pub fn voxel_grid(events: &Events, t0: i64, t1: i64, bins: usize, height: usize, width: usize) -> Result<VoxelGrid> {
    Ok(VoxelGridder::new(bins, height, width)?.grid(events, t0, t1)?.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(events: &Events, t0: i64, t1: i64, b: usize, h: usize, w: usize) -> Vec<f32> {
        let mut g = VoxelGridder::new(b, h, w).unwrap();
        g.accumulate(events, t0, t1);
        g.acc.clone()
    }

    #[test]
    fn one_event_splits_trilinearly() {
        // B=3, window [0,100): t=25 -> t*=0.5; x=1.25, y=0.5
        let ev = Events::from_arrays(vec![1.25], vec![0.5], vec![25], vec![-1]).unwrap();
        let g = raw(&ev, 0, 100, 3, 2, 3);
        let at = |b: usize, y: usize, x: usize| g[(b * 2 + y) * 3 + x];
        // weights: bin 0.5/0.5, y 0.5/0.5, x 0.75 (x=1) / 0.25 (x=2)
        for b in 0..2 {
            for y in 0..2 {
                assert!((at(b, y, 1) + 0.5 * 0.5 * 0.75).abs() < 1e-7);
                assert!((at(b, y, 2) + 0.5 * 0.5 * 0.25).abs() < 1e-7);
                assert_eq!(at(b, y, 0), 0.0);
            }
        }
        assert!((0..6).all(|i| g[2 * 6 + i] == 0.0));
        let total: f32 = g.iter().sum();
        assert!((total + 1.0).abs() < 1e-6);
    }

    #[test]
    fn border_events_lose_outside_neighbours() {
        // x = -0.5: only column 0 gets weight 0.5; y = 1.5 at h=2: only row 1 gets 0.5.
        let ev = Events::from_arrays(vec![-0.5], vec![1.5], vec![0], vec![1]).unwrap();
        let g = raw(&ev, 0, 10, 2, 2, 2);
        assert!((g[2] - 0.25).abs() < 1e-7); // (bin 0, y 1, x 0) of a 2x2 frame
        assert!((g.iter().sum::<f32>() - 0.25).abs() < 1e-7);
    }

    #[test]
    fn normalisation_uses_unbiased_std_over_nonzero_cells() {
        // Integer coordinates, t at bin centres: cells get exactly 1, 1, 3 (one cell each).
        let ev = Events::from_arrays(
            vec![0., 1., 1., 1., 1.],
            vec![0., 0., 1., 1., 1.],
            vec![0, 0, 0, 0, 0],
            vec![1, 1, 1, 1, 1],
        )
        .unwrap();
        let (g, drops) = VoxelGridder::new(2, 2, 2).unwrap().grid(&ev, 0, 10).unwrap();
        assert_eq!(drops, VoxelDrops::default());
        let mean = 5.0 / 3.0;
        let std = (((1.0 - mean) * (1.0 - mean) * 2.0 + (3.0 - mean) * (3.0 - mean)) / 2.0f64).sqrt();
        assert!((g.data[0] as f64 - (1.0 - mean) / std).abs() < 1e-6);
        assert!((g.data[3] as f64 - (3.0 - mean) / std).abs() < 1e-6);
        assert_eq!(g.data[2], 0.0);
        assert!(g.data[4..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn empty_window_gives_zeros_and_drops_are_counted() {
        let ev = Events::from_arrays(vec![0.5, 100.0, f32::NAN], vec![0.5, 0.0, 0.0], vec![-5, 3, 4], vec![1, 1, 1]).unwrap();
        let (g, drops) = VoxelGridder::new(3, 4, 4).unwrap().grid(&ev, 0, 10).unwrap();
        assert!(g.data.iter().all(|&v| v == 0.0));
        assert_eq!(drops, VoxelDrops { outside_window: 1, outside_grid: 2 });
        assert!(VoxelGridder::new(3, 4, 4).unwrap().grid(&ev, 10, 10).is_err());
    }

    #[test]
    fn reused_gridder_matches_a_fresh_one() {
        let a = Events::from_arrays(vec![0.5, 2.25, 1.0], vec![0.5, 1.75, 0.0], vec![0, 30, 60], vec![1, -1, 1]).unwrap();
        let b = Events::from_arrays(vec![3.5, 0.0], vec![2.5, 1.0], vec![10, 90], vec![-1, -1]).unwrap();
        let mut g = VoxelGridder::new(3, 4, 5).unwrap();
        g.grid(&a, 0, 100).unwrap();
        let (second, _) = g.grid(&b, 0, 100).unwrap();
        let (fresh, _) = VoxelGridder::new(3, 4, 5).unwrap().grid(&b, 0, 100).unwrap();
        assert_eq!(second, fresh);
        assert!(second.data.iter().any(|&v| v != 0.0));
    }

    #[test]
    fn padding_puts_zeros_bottom_right() {
        let g = VoxelGrid { bins: 1, height: 1, width: 2, data: vec![1.0, 2.0] };
        let mut out = vec![9.0; 6];
        g.write_padded(&mut out, 2, 3).unwrap();
        assert_eq!(out, vec![1.0, 2.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(g.write_padded(&mut out, 1, 1).is_err());
    }
}
