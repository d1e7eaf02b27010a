//! The operator table: the one description of each `tes` operator.
//!
//! Every reader of an operator's contract takes it from [`OPERATORS`]: the ONNX Runtime, tract
//! and Python-onnxruntime adapters (declared inputs, shape inference, the call), the runtime's
//! split mode (the call), `tes-model` (names, arity, output types). An entry holds the name,
//! the domain version it is defined in, its inputs' names and ranks, the dimensions that must
//! agree, the fixed sizes, the output's dimensions as a rule over the inputs', and the kernel.
//! Adding an operator is one entry here, its kernel and its torch reference (`export/tes_export/
//! ops.py`). The semantics are in `docs/spec.md` section 2.
//!
//! Shapes come in as `i64` (ONNX Runtime's form; tract's `usize` through [`to_i64`]), with a
//! negative value for a dimension not known yet: [`OpSignature::infer`] checks what is known at
//! graph load, [`OpSignature::check`] needs every dimension at run.

use crate::KernelError;

/// A dimension of one of an operator's inputs: `(input index, axis)`.
pub type Axis = (usize, usize);

/// One dimension of an operator's output, as a rule over its inputs' dimensions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputDim {
    /// The dimension `Axis` of an input.
    Of(Axis),
    /// The dimension `Axis` of an input times a factor (`DisparityRegression`'s upsampling).
    Times(Axis, usize),
}

/// A kernel over plain slices: the inputs in order, the shape of the first input (every kernel
/// is written against it and checks the others' lengths) and the output buffer.
pub type Kernel = fn(inputs: &[&[f32]], first_shape: &[usize], out: &mut [f32]) -> Result<(), KernelError>;

/// A `tes` operator: float32 inputs, one float32 output, no attributes.
#[derive(Debug, Clone, Copy)]
pub struct OpSignature {
    /// The ONNX op type.
    pub name: &'static str,
    /// Where it is in the paper (for docs and `tes inspect`).
    pub paper: &'static str,
    /// The version of domain `tes` that defines it (valid in later ones, ONNX's since-version rule).
    pub since_version: i64,
    /// Input names (as in `docs/contract.md` and the errors) and ranks.
    pub inputs: &'static [(&'static str, usize)],
    /// Output name.
    pub output: &'static str,
    /// Pairs of input dimensions that must be equal.
    pub same: &'static [(Axis, Axis)],
    /// Input dimensions with a fixed size.
    pub fixed: &'static [(Axis, usize)],
    /// The output's dimensions.
    pub output_dims: &'static [OutputDim],
    /// The kernel (one of this crate's, over slices); called through [`Call::run`], which
    /// checks the arity it indexes by.
    kernel: Kernel,
}

/// The operators of domain `tes`.
pub const OPERATORS: &[OpSignature] = &[
    OpSignature {
        name: "SpatialWarp",
        paper: "Eq. 1 (spatial warping W_s)",
        since_version: 1,
        inputs: &[("x", 4), ("flow", 4)],
        output: "warped",
        same: &[((0, 0), (1, 0)), ((0, 2), (1, 2)), ((0, 3), (1, 3))],
        fixed: &[((1, 1), 2)],
        output_dims: &[OutputDim::Of((0, 0)), OutputDim::Of((0, 1)), OutputDim::Of((0, 2)), OutputDim::Of((0, 3))],
        kernel: |i, s, out| crate::spatial_warp(i[0], array(s)?, i[1], out),
    },
    OpSignature {
        name: "CostVolumeWarp",
        paper: "Eq. 2-3 (disparity flow, cost-volume warping W_c)",
        since_version: 1,
        inputs: &[("cost", 5), ("sf", 4)],
        output: "warped_cost",
        // N, H, W of the stereoscopic flow are those of the cost volume.
        same: &[((0, 0), (1, 0)), ((0, 3), (1, 2)), ((0, 4), (1, 3))],
        fixed: &[((1, 1), 4)],
        output_dims: &SAME_AS_FIRST_5D,
        kernel: |i, s, out| crate::cost_volume_warp(i[0], array(s)?, i[1], out),
    },
    OpSignature {
        name: "Entropy",
        paper: "Eq. 4 (entropy map)",
        since_version: 1,
        inputs: &[("logits", 5)],
        output: "entropy",
        same: &[],
        fixed: &[((0, 1), 1)],
        output_dims: &[OutputDim::Of((0, 0)), OutputDim::Of((0, 1)), OutputDim::Of((0, 3)), OutputDim::Of((0, 4))],
        kernel: |i, s, out| crate::entropy(i[0], array(s)?, out),
    },
    OpSignature {
        name: "EntropyFusion",
        paper: "Sec. 3.3 (entropy-weighted fusion of the cost volumes)",
        since_version: 1,
        inputs: &[("cost", 5), ("warped_cost", 5), ("w", 4)],
        output: "fused_cost",
        same: &[
            ((0, 0), (1, 0)),
            ((0, 1), (1, 1)),
            ((0, 2), (1, 2)),
            ((0, 3), (1, 3)),
            ((0, 4), (1, 4)),
            ((0, 0), (2, 0)),
            ((0, 3), (2, 2)),
            ((0, 4), (2, 3)),
        ],
        fixed: &[((2, 1), 2)],
        output_dims: &SAME_AS_FIRST_5D,
        kernel: |i, s, out| crate::entropy_fusion(i[0], i[1], array(s)?, i[2], out),
    },
    OpSignature {
        name: "DisparityRegression",
        paper: "Sec. 3.1, Table B1 Output2 (trilinear upsampling by 4, soft argmin)",
        since_version: 1,
        inputs: &[("logits", 5)],
        output: "disparity",
        same: &[],
        fixed: &[((0, 1), 1)],
        output_dims: &[OutputDim::Of((0, 0)), OutputDim::Times((0, 3), 4), OutputDim::Times((0, 4), 4)],
        kernel: |i, s, out| crate::disparity_regression(i[0], array(s)?, out),
    },
];

// An operator is its name: the table has one entry a name.
impl PartialEq for OpSignature {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}

impl Eq for OpSignature {}

impl std::hash::Hash for OpSignature {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        self.name.hash(state)
    }
}

const SAME_AS_FIRST_5D: [OutputDim; 5] =
    [OutputDim::Of((0, 0)), OutputDim::Of((0, 1)), OutputDim::Of((0, 2)), OutputDim::Of((0, 3)), OutputDim::Of((0, 4))];

/// The first input's shape as the kernel's array (the table's ranks make this total; checked
/// anyway, so that no call can panic).
fn array<const R: usize>(s: &[usize]) -> Result<[usize; R], KernelError> {
    s.try_into().map_err(|_| KernelError::BufferLength { name: "first input's shape", expected: R, got: s.len() })
}

/// The entry of the operator `name`, if it is one of [`OPERATORS`].
pub fn operator(name: &str) -> Option<&'static OpSignature> {
    OPERATORS.iter().find(|op| op.name == name)
}

/// The operators' names, comma-separated (for error messages).
pub fn operator_names() -> String {
    OPERATORS.iter().map(|op| op.name).collect::<Vec<_>>().join(", ")
}

/// Converts a `usize` shape (tract, ndarray) to the `i64` form the checks take.
pub fn to_i64(shape: &[usize]) -> Vec<i64> {
    shape.iter().map(|&d| i64::try_from(d).unwrap_or(i64::MAX)).collect()
}

/// A call whose input shapes passed [`OpSignature::check`]: the output shape to allocate, then
/// [`Call::run`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Call {
    op: &'static OpSignature,
    first_shape: Vec<usize>,
    /// The output's shape.
    pub output_shape: Vec<usize>,
}

impl Call {
    /// Runs the kernel on the inputs whose shapes were checked, into `out` (of
    /// [`output_shape`](Self::output_shape)); every slice length is checked by the kernel.
    pub fn run(&self, inputs: &[&[f32]], out: &mut [f32]) -> Result<(), KernelError> {
        let op = self.op;
        if inputs.len() != op.arity() {
            return Err(KernelError::Arity { op: op.name, expected: op.arity(), got: inputs.len() });
        }
        (op.kernel)(inputs, &self.first_shape, out)
    }
}

impl OpSignature {
    pub fn arity(&self) -> usize {
        self.inputs.len()
    }

    pub fn output_rank(&self) -> usize {
        self.output_dims.len()
    }

    /// Checks concrete input shapes (every dimension known) and returns the call to make.
    pub fn check(&'static self, shapes: &[&[i64]]) -> Result<Call, KernelError> {
        self.check_ranks(shapes)?;
        for (&(input, _), s) in self.inputs.iter().zip(shapes) {
            if s.iter().any(|&d| d < 0) {
                return Err(KernelError::UnknownDim { op: self.name, input, got: s.to_vec() });
            }
        }
        self.check_agreement(shapes)?;
        let dim = |(i, ax): Axis| shapes[i][ax] as usize;
        let mut output_shape = Vec::with_capacity(self.output_rank());
        for &o in self.output_dims {
            output_shape.push(match o {
                OutputDim::Of(a) => dim(a),
                OutputDim::Times(a, k) => {
                    dim(a).checked_mul(k).ok_or_else(|| KernelError::ShapeOverflow { shape: vec![dim(a), k] })?
                }
            });
        }
        crate::element_count(&output_shape)?;
        let first_shape = shapes[0].iter().map(|&d| d as usize).collect();
        Ok(Call { op: self, first_shape, output_shape })
    }

    /// Checks what is known of the input shapes at graph load (a negative dimension is not
    /// known yet) and returns the output shape, negative where it depends on an unknown one.
    pub fn infer(&self, shapes: &[&[i64]]) -> Result<Vec<i64>, KernelError> {
        self.check_ranks(shapes)?;
        self.check_agreement(shapes)?;
        Ok(self
            .output_dims
            .iter()
            .map(|&o| match o {
                OutputDim::Of((i, ax)) => shapes[i][ax],
                OutputDim::Times((i, ax), k) => {
                    let d = shapes[i][ax];
                    if d < 0 { -1 } else { d.saturating_mul(k as i64) }
                }
            })
            .collect())
    }

    fn check_ranks(&self, shapes: &[&[i64]]) -> Result<(), KernelError> {
        if shapes.len() != self.arity() {
            return Err(KernelError::Arity { op: self.name, expected: self.arity(), got: shapes.len() });
        }
        for (&(input, rank), s) in self.inputs.iter().zip(shapes) {
            if s.len() != rank {
                return Err(KernelError::Rank { op: self.name, input, expected: rank, got: s.to_vec() });
            }
        }
        Ok(())
    }

    /// The `same` and `fixed` rules, where both sides are known. The error names the later
    /// input and gives the shape it should have: its own with the rules' values put in.
    fn check_agreement(&self, shapes: &[&[i64]]) -> Result<(), KernelError> {
        let known = |d: i64| d >= 0;
        let broken = |i: usize| {
            self.same.iter().any(|&((a, ax), (b, bx))| {
                b == i && known(shapes[a][ax]) && known(shapes[b][bx]) && shapes[a][ax] != shapes[b][bx]
            }) || self.fixed.iter().any(|&((j, ax), size)| j == i && known(shapes[j][ax]) && shapes[j][ax] != size as i64)
        };
        for (i, &(input, _)) in self.inputs.iter().enumerate() {
            if !broken(i) {
                continue;
            }
            let mut expected: Vec<String> = shapes[i].iter().map(|d| d.to_string()).collect();
            for &((a, ax), (b, bx)) in self.same {
                if b == i {
                    expected[bx] = shapes[a][ax].to_string();
                }
            }
            for &((j, ax), size) in self.fixed {
                if j == i {
                    expected[ax] = size.to_string();
                }
            }
            return Err(KernelError::Shape {
                op: self.name,
                input,
                expected: format!("[{}]", expected.join(", ")),
                got: shapes[i].to_vec(),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn out(name: &str, shapes: &[&[i64]]) -> Result<Vec<usize>, KernelError> {
        operator(name).unwrap().check(shapes).map(|c| c.output_shape)
    }

    #[test]
    fn accepts_contract_shapes() {
        assert_eq!(out("SpatialWarp", &[&[1, 12, 66, 87], &[1, 2, 66, 87]]).unwrap(), [1, 12, 66, 87]);
        assert_eq!(out("CostVolumeWarp", &[&[1, 3, 4, 5, 6], &[1, 4, 5, 6]]).unwrap(), [1, 3, 4, 5, 6]);
        assert_eq!(out("Entropy", &[&[2, 1, 4, 5, 6]]).unwrap(), [2, 1, 5, 6]);
        assert_eq!(out("DisparityRegression", &[&[2, 1, 12, 5, 6]]).unwrap(), [2, 20, 24]);
        assert_eq!(out("EntropyFusion", &[&[1, 3, 4, 5, 6], &[1, 3, 4, 5, 6], &[1, 2, 5, 6]]).unwrap(), [1, 3, 4, 5, 6]);
    }

    #[test]
    fn operator_table() {
        assert_eq!(operator("Entropy").unwrap().arity(), 1);
        assert_eq!(operator("EntropyFusion").unwrap().inputs[2], ("w", 4));
        assert_eq!(operator("DisparityRegression").unwrap().output_rank(), 3);
        assert!(operator("entropy").is_none());
        assert!(operator_names().ends_with("EntropyFusion, DisparityRegression"));
        // Every rule names an input and an axis the operator has, and every kernel takes the
        // first input's rank (what `array` converts to).
        for op in OPERATORS {
            let rank = |i: usize| op.inputs[i].1;
            for &((a, ax), (b, bx)) in op.same {
                assert!(ax < rank(a) && bx < rank(b) && a < b, "{}", op.name);
            }
            for &((i, ax), _) in op.fixed {
                assert!(ax < rank(i), "{}", op.name);
            }
            for &o in op.output_dims {
                let (OutputDim::Of((i, ax)) | OutputDim::Times((i, ax), _)) = o;
                assert!(ax < rank(i), "{}", op.name);
            }
        }
    }

    #[test]
    fn rejects_mismatches_with_the_shape_it_expected() {
        let e = out("SpatialWarp", &[&[1, 3, 4, 5], &[1, 2, 5, 4]]).unwrap_err();
        assert_eq!(e.to_string(), "SpatialWarp: input `flow` must have shape [1, 2, 4, 5], got [1, 2, 5, 4]");
        let e = out("SpatialWarp", &[&[1, 3, 4, 5], &[1, 3, 4, 5]]).unwrap_err();
        assert_eq!(e.to_string(), "SpatialWarp: input `flow` must have shape [1, 2, 4, 5], got [1, 3, 4, 5]");
        assert!(matches!(out("SpatialWarp", &[&[1, 3, 4], &[1, 2, 4, 5]]), Err(KernelError::Rank { .. })));
        assert!(matches!(out("SpatialWarp", &[&[1, 3, -1, 5], &[1, 2, 4, 5]]), Err(KernelError::UnknownDim { .. })));
        assert!(matches!(out("SpatialWarp", &[&[1, 3, 4, 5]]), Err(KernelError::Arity { .. })));
        assert!(matches!(out("CostVolumeWarp", &[&[1, 3, 4, 5, 6], &[1, 2, 5, 6]]), Err(KernelError::Shape { .. })));
        let e = out("Entropy", &[&[1, 2, 4, 5, 6]]).unwrap_err();
        assert_eq!(e.to_string(), "Entropy: input `logits` must have shape [1, 1, 4, 5, 6], got [1, 2, 4, 5, 6]");
        assert!(matches!(out("DisparityRegression", &[&[1, 2, 4, 5, 6]]), Err(KernelError::Shape { .. })));
        assert!(matches!(out("DisparityRegression", &[&[1, 1, 4, 5]]), Err(KernelError::Rank { .. })));
        let e = out("EntropyFusion", &[&[1, 3, 4, 5, 6], &[1, 3, 3, 5, 6], &[1, 2, 5, 6]]).unwrap_err();
        assert_eq!(e.to_string(), "EntropyFusion: input `warped_cost` must have shape [1, 3, 4, 5, 6], got [1, 3, 3, 5, 6]");
        let e = out("EntropyFusion", &[&[1, 3, 4, 5, 6], &[1, 3, 4, 5, 6], &[1, 1, 5, 6]]).unwrap_err();
        assert_eq!(e.to_string(), "EntropyFusion: input `w` must have shape [1, 2, 5, 6], got [1, 1, 5, 6]");
        let huge = i64::MAX / 2;
        assert!(matches!(out("DisparityRegression", &[&[1, 1, 1, huge, huge]]), Err(KernelError::ShapeOverflow { .. })));
    }

    #[test]
    fn infers_what_is_known() {
        let dr = operator("DisparityRegression").unwrap();
        assert_eq!(dr.infer(&[&[-1, 1, 12, 5, -1]]).unwrap(), [-1, 20, -1]);
        let sw = operator("SpatialWarp").unwrap();
        assert_eq!(sw.infer(&[&[-1, 3, 4, -1], &[1, 2, -1, 5]]).unwrap(), [-1, 3, 4, -1]);
        assert!(sw.infer(&[&[1, 3, 4, 5], &[1, 3, -1, -1]]).is_err());
        assert!(sw.infer(&[&[1, 3, 4, 5], &[2, -1, -1, -1]]).is_err());
        let en = operator("Entropy").unwrap();
        assert_eq!(en.infer(&[&[2, -1, 48, 6, 8]]).unwrap(), [2, -1, 6, 8]);
    }

    #[test]
    fn a_call_runs_its_kernel() {
        // Entropy of a uniform column of D logits is ln D (Eq. 4).
        let call = operator("Entropy").unwrap().check(&[&[1, 1, 4, 1, 2]]).unwrap();
        assert_eq!(call.output_shape, [1, 1, 1, 2]);
        let mut y = vec![0.0; 2];
        call.run(&[&[0.0; 8]], &mut y).unwrap();
        assert!(y.iter().all(|v| (v - 4f32.ln()).abs() < 1e-6), "{y:?}");
        assert!(matches!(call.run(&[&[0.0; 7]], &mut y), Err(KernelError::BufferLength { .. })));
        assert!(matches!(call.run(&[], &mut y), Err(KernelError::Arity { .. })));
    }
}
