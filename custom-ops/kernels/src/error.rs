use thiserror::Error;

/// Why a kernel refused its inputs. No kernel panics on user input; each of these is returned
/// before any output is written.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KernelError {
    /// An input or output slice does not hold the number of elements its shape implies.
    #[error("{name}: expected {expected} elements, got {got}")]
    BufferLength { name: &'static str, expected: usize, got: usize },
    /// An input has the wrong number of dimensions.
    #[error("{op}: input `{input}` must have rank {expected}, got shape {got:?}")]
    Rank { op: &'static str, input: &'static str, expected: usize, got: Vec<i64> },
    /// Two inputs (or one input and the operator's fixed layout) disagree on a dimension.
    #[error("{op}: input `{input}` must have shape {expected}, got {got:?}")]
    Shape { op: &'static str, input: &'static str, expected: String, got: Vec<i64> },
    /// A dimension is negative or unknown (dynamic) where a concrete size is needed.
    #[error("{op}: input `{input}` has a negative or unknown dimension: {got:?}")]
    UnknownDim { op: &'static str, input: &'static str, got: Vec<i64> },
    /// The element count of a shape overflows `usize`.
    #[error("shape {shape:?} has more elements than fit in memory")]
    ShapeOverflow { shape: Vec<usize> },
    /// An input has an element type other than f32.
    #[error("{op}: input `{input}` must be float32, got {got}")]
    DataType { op: &'static str, input: &'static str, got: String },
    /// A convolution's attributes do not fit its inputs (or each other).
    #[error("{op}: {message}")]
    Geometry { op: &'static str, message: String },
    /// An attribute is missing or has the wrong length or value.
    #[error("{op}: attribute `{name}`: {message}")]
    Attribute { op: &'static str, name: &'static str, message: String },
    /// The operator received a different number of inputs than it takes.
    #[error("{op}: expected {expected} inputs, got {got}")]
    Arity { op: &'static str, expected: usize, got: usize },
}
