//! Rust kernels of the five TES operators (domain `tes`, version 1).
//!
//! The semantics are those of `docs/spec.md` (section 2); each kernel's doc comment
//! gives the paper equation it implements (Cho, Kang, Yoon, ECCV 2024, "Temporal Event Stereo
//! via Joint Learning with Stereoscopic Flow").
//!
//! | kernel | paper | shapes |
//! |---|---|---|
//! | [`spatial_warp`] | Eq. 1, spatial warping function W_s | `x [N,C,H,W]`, `flow [N,2,H,W]` -> `[N,C,H,W]` |
//! | [`cost_volume_warp`] | Eq. 2-3, disparity flow and cost-volume warping W_c | `cost [N,C,D,H,W]`, `sf [N,4,H,W]` -> `[N,C,D,H,W]` |
//! | [`entropy`] | Eq. 4, entropy map | `logits [N,1,D,H,W]` -> `[N,1,H,W]` |
//! | [`entropy_fusion`] | Sec. 3.3, weighted sum of the cost volumes | `cost`, `warped_cost [N,C,D,H,W]`, `w [N,2,H,W]` -> `[N,C,D,H,W]` |
//! | [`disparity_regression`] | Sec. 3.1 / Table B1 Output2, trilinear upsampling by 4 and soft argmin | `logits [N,1,d,h,w]` -> `[N,4h,4w]` |
//!
//! [`operators::OPERATORS`] is the one description of each operator (name, version, inputs,
//! the dimensions that must agree, the output-shape rule, the kernel); the model checker, the
//! runtime's split mode and the ONNX Runtime, tract and Python-onnxruntime adapters read it.
//!
//! Every kernel takes plain row-major `f32` slices plus the shape of its first input, checks
//! every length against that shape ([`KernelError`] on a mismatch, never a panic), and writes
//! into a caller-provided output buffer: nothing is allocated per element (the warps keep
//! their band buffers per thread, reused between calls: about 1 MB per thread for a
//! DSEC-size CostVolumeWarp). Work is split over planes or bands of rows, run by the calling
//! thread and the other threads of rayon's current pool (the global one, or whatever pool the
//! caller installs; `parallel`). The inner loops have AVX-512 and AVX2 versions, chosen at
//! run time from [`cpu::level`] (detected once), and a portable one; the warps' versions give
//! the same bits (`gather`).
//!
//! The runtimes' adapters see shapes of any rank; [`operators::OpSignature::check`] validates
//! those and gives the output shape, so that ONNX Runtime, tract and Python onnxruntime refuse
//! the same inputs with the same message.
//!
//! # Non-finite and out-of-range inputs
//!
//! * Sample coordinates (pixel index plus flow) that are NaN or infinite give an output of 0
//!   (as if every neighbour were outside the image). Coordinates far outside the image give 0
//!   by the zeros-padding rule. No input makes a kernel read outside its input slices.
//! * In [`cost_volume_warp`] the disparity coordinate is clamped to `[0, D-1]` (border), so a
//!   huge disparity flow reads the first or last disparity plane; a NaN disparity coordinate
//!   gives 0.
//! * A neighbour outside the image contributes exactly 0 in both warps, even where the input
//!   holds NaN or infinity (as `grid_sample`'s zeros padding): only the values a sample reads
//!   inside the image can make it non-finite.
//! * [`entropy`] is finite for any finite logits (log-softmax with the maximum subtracted);
//!   a NaN or infinite logit in a pixel's column makes that pixel's entropy NaN.
//! * [`entropy_fusion`] is plain IEEE arithmetic: NaN or infinity in an input propagates.
//! * [`disparity_regression`] is finite for any finite logits (the column maximum is
//!   subtracted); a NaN or `+inf` logit a pixel reads makes its disparity NaN.

mod conv3d;
mod cost_volume_warp;
pub mod cpu;
mod disparity_regression;
mod entropy;
mod entropy_fusion;
mod error;
mod gather;
mod parallel;
pub mod operators;
mod spatial_warp;

pub use conv3d::{
    CONV_OPERATORS, CONV_SINCE_VERSION, Conv3dGeometry, ConvCall, ConvOperator, conv_operator, conv3d, conv3d_direct,
};
pub use cost_volume_warp::cost_volume_warp;
pub use disparity_regression::disparity_regression;
pub use entropy::entropy;
pub use entropy_fusion::entropy_fusion;
pub use error::KernelError;
pub use spatial_warp::spatial_warp;

/// Element count of a shape, or [`KernelError::ShapeOverflow`] if it does not fit `usize`.
pub(crate) fn element_count(shape: &[usize]) -> Result<usize, KernelError> {
    shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| KernelError::ShapeOverflow { shape: shape.to_vec() })
}

/// Checks that `buffer` holds exactly `expected` elements.
pub(crate) fn check_len(name: &'static str, expected: usize, got: usize) -> Result<(), KernelError> {
    if expected == got {
        Ok(())
    } else {
        Err(KernelError::BufferLength { name, expected, got })
    }
}

/// An output buffer that parallel tasks write at disjoint indices.
///
/// The warps compute a pixel's taps once and write that pixel in every channel (and disparity
/// plane), so one task's outputs are strided across the buffer and cannot be a `chunks_mut`
/// piece. Each kernel splits the index space so that no index belongs to two tasks.
#[derive(Clone, Copy)]
pub(crate) struct DisjointOut {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: tasks write disjoint indices (each kernel's contract with `slice`), and the
// buffer outlives the parallel loop, which borrows it mutably through `new`.
unsafe impl Send for DisjointOut {}
// SAFETY: as for `Send`: shared use only ever writes disjoint indices.
unsafe impl Sync for DisjointOut {}

impl DisjointOut {
    pub(crate) fn new(out: &mut [f32]) -> DisjointOut {
        DisjointOut { ptr: out.as_mut_ptr(), len: out.len() }
    }

    /// The first of `count` runs of `len` values, `stride` apart from `start`, all checked to
    /// be in the buffer; for writing through the same contract as [`slice`](Self::slice).
    pub(crate) fn strided_ptr(self, start: usize, stride: usize, count: usize, len: usize) -> *mut f32 {
        let end = match count.checked_sub(1) {
            None => Some(0),
            Some(last) => last.checked_mul(stride).and_then(|v| v.checked_add(start)).and_then(|v| v.checked_add(len)),
        };
        assert!(end.is_some_and(|end| end <= self.len), "DisjointOut: runs out of range");
        self.ptr.wrapping_add(start)
    }

    /// The `len` values from `start`.
    ///
    /// # Safety
    /// No other task reads or writes them while the slice lives.
    #[inline(always)]
    pub(crate) unsafe fn slice<'a>(self, start: usize, len: usize) -> &'a mut [f32] {
        assert!(start <= self.len && len <= self.len - start);
        // SAFETY: in bounds (checked), and exclusive by the caller's contract.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(start), len) }
    }
}
