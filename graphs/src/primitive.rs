//! The closed set of primitives, as data: `Prim` is one enum whose variants carry their static
//! parameters. The graph records them (`graph.rs`); their rules (shape, VJP, lowering) are in
//! `prims/`, which matches on this enum exhaustively, so a new variant does not compile until it
//! has all three. Composites (softplus, mean, huber, ...) are not primitives: they live in `nn.rs`.

use crate::aval::DType;

/// Comparison direction of `Prim::Compare`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Cmp {
    /// a < b
    Lt,
    /// a <= b
    Le,
    /// a > b
    Gt,
    /// a >= b
    Ge,
    /// a == b
    Eq,
    /// a != b
    Ne,
}

/// A scalar literal of a constant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Scalar {
    /// A float (stored exactly as f64; an f32 constant is rounded once, at lowering).
    F(f64),
    /// An integer.
    I(i64),
    /// A boolean.
    B(bool),
}

/// Declares `Prim` and, from the same list, `Prim::name` and `Prim::NAMES`. Writing the names in
/// the declaration is what lets the test table (`graphs/tests/prims.rs`) see every variant: a
/// hand-kept list of variants would compile fine with a new one missing from it.
macro_rules! prims {
    ($(
        $(#[$doc:meta])*
        $variant:ident $(($($tuple:ty),*))? $({ $($(#[$field_doc:meta])* $field:ident: $field_ty:ty),* $(,)? })? => $name:literal,
    )*) => {
        /// A primitive with its static parameters.
        #[derive(Clone, Debug, PartialEq)]
        pub enum Prim {
            $($(#[$doc])* $variant $(($($tuple),*))? $({ $($(#[$field_doc])* $field: $field_ty),* })?,)*
        }

        impl Prim {
            /// The name of every primitive, in declaration order.
            pub const NAMES: &'static [&'static str] = &[$($name),*];

            /// The name used in errors and in the IR text.
            pub fn name(&self) -> &'static str {
                match self {
                    $(Prim::$variant { .. } => $name,)*
                }
            }
        }
    };
}

prims! {
    // --- elementwise, unary (elementwise.rs)
    /// -a
    Neg => "neg",
    /// |a|
    Abs => "abs",
    /// e^a
    Exp => "exp",
    /// ln a
    Log => "log",
    /// ln(1 + a), accurate near 0
    Log1p => "log1p",
    /// tanh a
    Tanh => "tanh",
    /// 1 / (1 + e^-a)
    Logistic => "logistic",
    /// sqrt a
    Sqrt => "sqrt",
    /// 1 / sqrt a
    Rsqrt => "rsqrt",
    /// cos a (Box-Muller normals)
    Cos => "cos",
    /// sin a
    Sin => "sin",
    /// logical / bitwise not
    Not => "not",
    // --- elementwise, binary (equal shapes; broadcasting is explicit)
    /// a + b
    Add => "add",
    /// a - b
    Sub => "sub",
    /// a * b
    Mul => "mul",
    /// a / b
    Div => "div",
    /// max(a, b)
    Max => "max",
    /// min(a, b)
    Min => "min",
    /// a^b
    Pow => "pow",
    /// logical / bitwise and
    And => "and",
    /// logical / bitwise or
    Or => "or",
    /// bitwise xor (PRNG)
    Xor => "xor",
    /// a << b (PRNG)
    ShiftLeft => "shift_left",
    /// a >> b, logical (PRNG)
    ShiftRightLogical => "shift_right_logical",
    /// a (cmp) b -> bool
    Compare(Cmp) => "compare",
    /// pred ? a : b
    Select => "select",
    /// min(max(a, lo), hi)
    Clamp => "clamp",
    // --- layout (layout.rs)
    /// Broadcast: operand axis i becomes output axis dims[i].
    BroadcastInDim {
        /// Output shape.
        shape: Vec<usize>,
        /// Output axis of each operand axis (increasing).
        dims: Vec<usize>,
    } => "broadcast_in_dim",
    /// Same elements, new shape (row-major).
    Reshape {
        /// Output shape.
        shape: Vec<usize>,
    } => "reshape",
    /// Output axis i is operand axis perm[i].
    Transpose {
        /// The permutation.
        perm: Vec<usize>,
    } => "transpose",
    /// Strided slice [start, limit) with stride, per axis.
    Slice {
        /// First index per axis.
        start: Vec<usize>,
        /// One past the last index per axis.
        limit: Vec<usize>,
        /// Stride per axis (>= 1).
        stride: Vec<usize>,
    } => "slice",
    /// Pad with a scalar value (second input): low/high edges and interior gaps per axis.
    Pad {
        /// Elements added before each axis.
        low: Vec<usize>,
        /// Elements added after each axis.
        high: Vec<usize>,
        /// Elements added between neighbours on each axis.
        interior: Vec<usize>,
    } => "pad",
    /// Join the inputs along an axis.
    Concatenate {
        /// The axis.
        axis: usize,
    } => "concatenate",
    // --- reductions (reduce.rs)
    /// Sum over the given axes (removed).
    ReduceSum {
        /// Axes reduced, increasing.
        axes: Vec<usize>,
    } => "reduce_sum",
    /// Max over the given axes (removed).
    ReduceMax {
        /// Axes reduced, increasing.
        axes: Vec<usize>,
    } => "reduce_max",
    /// Min over the given axes (removed).
    ReduceMin {
        /// Axes reduced, increasing.
        axes: Vec<usize>,
    } => "reduce_min",
    // --- contraction (dot.rs)
    /// Batched tensor contraction; output axes are batch, lhs-free, rhs-free.
    DotGeneral {
        /// Batch axes of the lhs.
        lhs_batch: Vec<usize>,
        /// Batch axes of the rhs.
        rhs_batch: Vec<usize>,
        /// Contracting axes of the lhs.
        lhs_contract: Vec<usize>,
        /// Contracting axes of the rhs.
        rhs_contract: Vec<usize>,
    } => "dot_general",
    // --- everything else (misc.rs)
    /// A scalar constant.
    Constant {
        /// Its dtype.
        dtype: DType,
        /// Its value.
        value: Scalar,
    } => "constant",
    /// 0, 1, 2, ... along one axis of the given shape.
    Iota {
        /// Its dtype.
        dtype: DType,
        /// Output shape.
        shape: Vec<usize>,
        /// The counting axis.
        axis: usize,
    } => "iota",
    /// Numeric conversion (float -> int truncates toward zero).
    Convert {
        /// Target dtype.
        dtype: DType,
    } => "convert",
    /// Reinterpret the bits as another dtype of the same width (PRNG: u32 -> f32).
    BitcastConvert {
        /// Target dtype.
        dtype: DType,
    } => "bitcast_convert",
    /// Ascending sort along one axis (stable, total order). Not differentiable.
    Sort {
        /// The axis.
        axis: usize,
    } => "sort",
    /// Rows of x at i32 indices: x [N, ...], idx [K] -> [K, ...].
    GatherRows => "gather_rows",
    /// Scatter-add rows into zeros: upd [K, ...], idx [K] -> [rows, ...] (VJP of GatherRows).
    ScatterAddRows {
        /// Number of rows of the output.
        rows: usize,
    } => "scatter_add_rows",
    /// Identity whose cotangent is zero.
    StopGradient => "stop_gradient",
}
