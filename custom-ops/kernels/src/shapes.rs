//! Shape checks shared by every runtime adapter.
//!
//! Runtimes hand over shapes of any rank as `i64` (ONNX Runtime) or `usize` (tract, converted
//! by the caller); these functions check them against the operator contract of `docs/spec.md` and
//! return the concrete shape the kernel is called with. The output shape of each operator is the
//! shape of its first input, except [`entropy_output`] and [`disparity_regression_output`].
//! [`OPERATORS`] is the one list of the operators and their inputs.

use crate::KernelError;

/// A `tes` operator's signature: every operator has these inputs (float32, in this order), one
/// float32 output and no attributes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpSignature {
    /// The ONNX op type.
    pub name: &'static str,
    /// Input names (as in docs/contract.md and the errors) and ranks.
    pub inputs: &'static [(&'static str, usize)],
    /// Rank of the output.
    pub output_rank: usize,
}

impl OpSignature {
    pub fn arity(&self) -> usize {
        self.inputs.len()
    }
}

/// The operators of domain `tes`, version 1 (docs/contract.md "Custom nodes").
pub const OPERATORS: &[OpSignature] = &[
    OpSignature { name: "SpatialWarp", inputs: &[("x", 4), ("flow", 4)], output_rank: 4 },
    OpSignature { name: "CostVolumeWarp", inputs: &[("cost", 5), ("sf", 4)], output_rank: 5 },
    OpSignature { name: "Entropy", inputs: &[("logits", 5)], output_rank: 4 },
    OpSignature { name: "EntropyFusion", inputs: &[("cost", 5), ("warped_cost", 5), ("w", 4)], output_rank: 5 },
    OpSignature { name: "DisparityRegression", inputs: &[("logits", 5)], output_rank: 3 },
];

/// The signature of the operator `name`, if it is one of [`OPERATORS`].
pub fn operator(name: &str) -> Option<&'static OpSignature> {
    OPERATORS.iter().find(|op| op.name == name)
}

/// The operators' names, comma-separated (for error messages).
pub fn operator_names() -> String {
    OPERATORS.iter().map(|op| op.name).collect::<Vec<_>>().join(", ")
}

fn concrete<const R: usize>(
    op: &'static str,
    input: &'static str,
    shape: &[i64],
) -> Result<[usize; R], KernelError> {
    if shape.len() != R {
        return Err(KernelError::Rank { op, input, expected: R, got: shape.to_vec() });
    }
    let mut out = [0usize; R];
    for (o, &d) in out.iter_mut().zip(shape) {
        *o = usize::try_from(d)
            .map_err(|_| KernelError::UnknownDim { op, input, got: shape.to_vec() })?;
    }
    Ok(out)
}

fn expect(
    op: &'static str,
    input: &'static str,
    ok: bool,
    expected: impl FnOnce() -> String,
    got: &[i64],
) -> Result<(), KernelError> {
    if ok {
        Ok(())
    } else {
        Err(KernelError::Shape { op, input, expected: expected(), got: got.to_vec() })
    }
}

/// `SpatialWarp(x [N,C,H,W], flow [N,2,H,W])`: returns `[N,C,H,W]`.
pub fn spatial_warp(x: &[i64], flow: &[i64]) -> Result<[usize; 4], KernelError> {
    const OP: &str = "SpatialWarp";
    let xs = concrete::<4>(OP, "x", x)?;
    let fs = concrete::<4>(OP, "flow", flow)?;
    let [n, _, h, w] = xs;
    expect(OP, "flow", fs == [n, 2, h, w], || format!("[{n}, 2, {h}, {w}]"), flow)?;
    Ok(xs)
}

/// `CostVolumeWarp(cost [N,C,D,H,W], sf [N,4,H,W])`: returns `[N,C,D,H,W]`.
pub fn cost_volume_warp(cost: &[i64], sf: &[i64]) -> Result<[usize; 5], KernelError> {
    const OP: &str = "CostVolumeWarp";
    let cs = concrete::<5>(OP, "cost", cost)?;
    let ss = concrete::<4>(OP, "sf", sf)?;
    let [n, _, _, h, w] = cs;
    expect(OP, "sf", ss == [n, 4, h, w], || format!("[{n}, 4, {h}, {w}]"), sf)?;
    Ok(cs)
}

/// `Entropy(logits [N,1,D,H,W])`: returns the logits' shape; see [`entropy_output`].
pub fn entropy(logits: &[i64]) -> Result<[usize; 5], KernelError> {
    const OP: &str = "Entropy";
    let ls = concrete::<5>(OP, "logits", logits)?;
    let [n, _, d, h, w] = ls;
    expect(OP, "logits", ls[1] == 1, || format!("[{n}, 1, {d}, {h}, {w}]"), logits)?;
    Ok(ls)
}

/// Output shape of `Entropy`: `[N,1,H,W]` for logits `[N,1,D,H,W]`.
pub fn entropy_output(logits: [usize; 5]) -> [usize; 4] {
    [logits[0], 1, logits[3], logits[4]]
}

/// `EntropyFusion(cost [N,C,D,H,W], warped_cost [N,C,D,H,W], w [N,2,H,W])`: returns
/// `[N,C,D,H,W]`.
pub fn entropy_fusion(cost: &[i64], warped_cost: &[i64], w: &[i64]) -> Result<[usize; 5], KernelError> {
    const OP: &str = "EntropyFusion";
    let cs = concrete::<5>(OP, "cost", cost)?;
    let ws = concrete::<5>(OP, "warped_cost", warped_cost)?;
    let fs = concrete::<4>(OP, "w", w)?;
    expect(OP, "warped_cost", ws == cs, || format!("{cs:?}"), warped_cost)?;
    let [n, _, _, h, wd] = cs;
    expect(OP, "w", fs == [n, 2, h, wd], || format!("[{n}, 2, {h}, {wd}]"), w)?;
    Ok(cs)
}

/// `DisparityRegression(logits [N,1,d,h,w])`: returns the logits' shape; see
/// [`disparity_regression_output`].
pub fn disparity_regression(logits: &[i64]) -> Result<[usize; 5], KernelError> {
    const OP: &str = "DisparityRegression";
    let ls = concrete::<5>(OP, "logits", logits)?;
    let [n, _, d, h, w] = ls;
    expect(OP, "logits", ls[1] == 1, || format!("[{n}, 1, {d}, {h}, {w}]"), logits)?;
    Ok(ls)
}

/// Output shape of `DisparityRegression`: `[N,4h,4w]` for logits `[N,1,d,h,w]` (saturating: a
/// size that overflows is refused by the kernel's own checks).
pub fn disparity_regression_output(logits: [usize; 5]) -> [usize; 3] {
    [logits[0], logits[3].saturating_mul(4), logits[4].saturating_mul(4)]
}

/// Converts a `usize` shape (tract) to the `i64` form these checks take.
pub fn to_i64(shape: &[usize]) -> Vec<i64> {
    shape.iter().map(|&d| i64::try_from(d).unwrap_or(i64::MAX)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_contract_shapes() {
        assert_eq!(spatial_warp(&[1, 12, 66, 87], &[1, 2, 66, 87]).unwrap(), [1, 12, 66, 87]);
        assert_eq!(cost_volume_warp(&[1, 3, 4, 5, 6], &[1, 4, 5, 6]).unwrap(), [1, 3, 4, 5, 6]);
        assert_eq!(entropy_output(entropy(&[2, 1, 4, 5, 6]).unwrap()), [2, 1, 5, 6]);
        assert_eq!(disparity_regression_output(disparity_regression(&[2, 1, 12, 5, 6]).unwrap()), [2, 20, 24]);
        assert_eq!(
            entropy_fusion(&[1, 3, 4, 5, 6], &[1, 3, 4, 5, 6], &[1, 2, 5, 6]).unwrap(),
            [1, 3, 4, 5, 6]
        );
    }

    #[test]
    fn operator_table() {
        assert_eq!(operator("Entropy").unwrap().arity(), 1);
        assert_eq!(operator("EntropyFusion").unwrap().inputs[2], ("w", 4));
        assert!(operator("entropy").is_none());
        assert!(operator_names().ends_with("EntropyFusion, DisparityRegression"));
    }

    #[test]
    fn rejects_mismatches() {
        assert!(matches!(spatial_warp(&[1, 3, 4, 5], &[1, 2, 5, 4]), Err(KernelError::Shape { .. })));
        assert!(matches!(spatial_warp(&[1, 3, 4, 5], &[1, 3, 4, 5]), Err(KernelError::Shape { .. })));
        assert!(matches!(spatial_warp(&[1, 3, 4], &[1, 2, 4, 5]), Err(KernelError::Rank { .. })));
        assert!(matches!(spatial_warp(&[1, 3, -1, 5], &[1, 2, 4, 5]), Err(KernelError::UnknownDim { .. })));
        assert!(matches!(cost_volume_warp(&[1, 3, 4, 5, 6], &[1, 2, 5, 6]), Err(KernelError::Shape { .. })));
        assert!(matches!(entropy(&[1, 2, 4, 5, 6]), Err(KernelError::Shape { .. })));
        assert!(matches!(disparity_regression(&[1, 2, 4, 5, 6]), Err(KernelError::Shape { .. })));
        assert!(matches!(disparity_regression(&[1, 1, 4, 5]), Err(KernelError::Rank { .. })));
        assert!(matches!(
            entropy_fusion(&[1, 3, 4, 5, 6], &[1, 3, 3, 5, 6], &[1, 2, 5, 6]),
            Err(KernelError::Shape { .. })
        ));
        assert!(matches!(
            entropy_fusion(&[1, 3, 4, 5, 6], &[1, 3, 4, 5, 6], &[1, 1, 5, 6]),
            Err(KernelError::Shape { .. })
        ));
    }
}
