use crate::parallel::for_each_task;
use crate::{DisjointOut, KernelError, check_len, element_count};

/// Entropy-based cost fusion (paper Sec. 3.3, "Weighted sum of C_t and C̃_t finalizes the cost
/// fusion"): `out(n,c,d,h,w) = w(n,0,h,w) * cost(n,c,d,h,w) + w(n,1,h,w) * warped_cost(n,c,d,h,w)`,
/// the pixel weights broadcast over channels and disparities.
///
/// * `cost` (`C_t`), `warped_cost` (`C̃_t`): `[N,C,D,H,W]` row-major, shape `cost_shape`;
/// * `w`: `[N,2,H,W]`, the reliability weights `w0, w1` from the entropy maps;
/// * `out`: `[N,C,D,H,W]`, overwritten.
///
/// Plain IEEE arithmetic: NaN or infinity in an input propagates to the affected outputs.
pub fn entropy_fusion(
    cost: &[f32],
    warped_cost: &[f32],
    cost_shape: [usize; 5],
    w: &[f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    let [n, c, d, h, wd] = cost_shape;
    let total = element_count(&cost_shape)?;
    check_len("EntropyFusion cost", total, cost.len())?;
    check_len("EntropyFusion warped_cost", total, warped_cost.len())?;
    check_len("EntropyFusion w", element_count(&[n, 2, h, wd])?, w.len())?;
    check_len("EntropyFusion output", total, out.len())?;
    if total == 0 {
        return Ok(());
    }
    let plane = h * wd;
    let per_sample = c * d;
    let out = DisjointOut::new(out);
    // One task per (channel, disparity) plane.
    for_each_task(n * per_sample, |i| {
        let ni = i / per_sample;
        let w0 = &w[2 * ni * plane..][..plane];
        let w1 = &w[(2 * ni + 1) * plane..][..plane];
        let (a, b) = (&cost[i * plane..][..plane], &warped_cost[i * plane..][..plane]);
        // SAFETY: plane `i` is this task's and no other's.
        let o = unsafe { out.slice(i * plane, plane) };
        for ((((o, &a), &b), &w0), &w1) in o.iter_mut().zip(a).zip(b).zip(w0).zip(w1) {
            *o = w0 * a + w1 * b;
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_sum_broadcasts_over_c_and_d() {
        // N=1, C=2, D=2, H=1, W=2; w0 = [1, 0.25], w1 = [0, 0.5].
        let cost: Vec<f32> = (0..8).map(|v| v as f32).collect();
        let warped = vec![10.0; 8];
        let w = [1.0, 0.25, 0.0, 0.5];
        let mut out = vec![0.0; 8];
        entropy_fusion(&cost, &warped, [1, 2, 2, 1, 2], &w, &mut out).unwrap();
        let want: Vec<f32> = (0..8).map(|i| if i % 2 == 0 { i as f32 } else { 0.25 * i as f32 + 5.0 }).collect();
        assert_eq!(out, want);
    }

    #[test]
    fn batch_uses_its_own_weights() {
        let cost = vec![1.0; 4];
        let warped = vec![2.0; 4];
        let w = [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]; // n=0: [1,0], n=1: [0,1]
        let mut out = vec![0.0; 4];
        entropy_fusion(&cost, &warped, [2, 1, 1, 1, 2], &w, &mut out).unwrap();
        assert_eq!(out, vec![1.0, 1.0, 2.0, 2.0]);
    }

    #[test]
    fn length_mismatches_are_errors() {
        let mut out = vec![0.0; 8];
        let e = entropy_fusion(&[0.0; 8], &[0.0; 7], [1, 2, 2, 1, 2], &[0.0; 4], &mut out);
        assert!(matches!(e, Err(KernelError::BufferLength { name: "EntropyFusion warped_cost", .. })));
        let e = entropy_fusion(&[0.0; 8], &[0.0; 8], [1, 2, 2, 1, 2], &[0.0; 2], &mut out);
        assert!(matches!(e, Err(KernelError::BufferLength { name: "EntropyFusion w", .. })));
    }
}
