//! The closed set of primitives. `Prim` is one enum; `shape`, `vjp` and `lower` are exhaustive
//! matches that forward to the family files, where each primitive's three rules sit side by side
//! (`<prim>_shape`, `<prim>_vjp`, `<prim>_lower`). A new variant does not compile until it has all
//! three, and it appears in `Prim::NAMES`, so the test table fails until it has a row there.
//! Composites (softplus, mean, huber, ...) are not primitives: they live in `nn.rs`.

mod dot;
pub use dot::{dot_backend, with_dot_backend, with_onednn_every_dot, DotBackend};
mod elementwise;
mod layout;
mod misc;
mod reduce;

use crate::aval::{Aval, DType};
use crate::graph::Tensor;
use crate::lower::Emitter;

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

impl Prim {
    /// The shape/dtype rule: the output aval from the input avals, or a message saying what is
    /// wrong.
    pub fn shape(&self, ins: &[Aval]) -> Result<Aval, String> {
        use elementwise as e;
        match self {
            Prim::Neg | Prim::Abs => e::unary_shape(ins, e::Kind::Numeric),
            Prim::Exp
            | Prim::Log
            | Prim::Log1p
            | Prim::Tanh
            | Prim::Logistic
            | Prim::Sqrt
            | Prim::Rsqrt
            | Prim::Cos
            | Prim::Sin => e::unary_shape(ins, e::Kind::Float),
            Prim::Not => e::unary_shape(ins, e::Kind::Logical),
            Prim::Add | Prim::Sub | Prim::Mul | Prim::Div | Prim::Max | Prim::Min => {
                e::binary_shape(ins, e::Kind::Numeric)
            }
            Prim::Pow => e::binary_shape(ins, e::Kind::Float),
            Prim::And | Prim::Or | Prim::Xor => e::binary_shape(ins, e::Kind::Logical),
            Prim::ShiftLeft | Prim::ShiftRightLogical => e::binary_shape(ins, e::Kind::Int),
            Prim::Compare(_) => e::compare_shape(ins),
            Prim::Select => e::select_shape(ins),
            Prim::Clamp => e::clamp_shape(ins),
            Prim::BroadcastInDim { shape, dims } => layout::broadcast_in_dim_shape(ins, shape, dims),
            Prim::Reshape { shape } => layout::reshape_shape(ins, shape),
            Prim::Transpose { perm } => layout::transpose_shape(ins, perm),
            Prim::Slice { start, limit, stride } => layout::slice_shape(ins, start, limit, stride),
            Prim::Pad { low, high, interior } => layout::pad_shape(ins, low, high, interior),
            Prim::Concatenate { axis } => layout::concatenate_shape(ins, *axis),
            Prim::ReduceSum { axes } | Prim::ReduceMax { axes } | Prim::ReduceMin { axes } => {
                reduce::reduce_shape(ins, axes)
            }
            Prim::DotGeneral { lhs_batch, rhs_batch, lhs_contract, rhs_contract } => {
                dot::dot_general_shape(ins, lhs_batch, rhs_batch, lhs_contract, rhs_contract)
            }
            Prim::Constant { dtype, value } => misc::constant_shape(ins, *dtype, value),
            Prim::Iota { dtype, shape, axis } => misc::iota_shape(ins, *dtype, shape, *axis),
            Prim::Convert { dtype } => misc::convert_shape(ins, *dtype),
            Prim::BitcastConvert { dtype } => misc::bitcast_convert_shape(ins, *dtype),
            Prim::Sort { axis } => misc::sort_shape(ins, *axis),
            Prim::GatherRows => misc::gather_rows_shape(ins),
            Prim::ScatterAddRows { rows } => misc::scatter_add_rows_shape(ins, *rows),
            Prim::StopGradient => e::unary_shape(ins, e::Kind::Any),
        }
    }

    /// The reverse-mode rule: cotangents of the inputs (None = symbolic zero) from the inputs,
    /// the output and the output's cotangent. Only called for float outputs with a cotangent.
    pub fn vjp(&self, ins: &[Tensor], out: &Tensor, ct: &Tensor) -> Vec<Option<Tensor>> {
        use elementwise as e;
        match self {
            Prim::Neg => e::neg_vjp(ct),
            Prim::Abs => e::abs_vjp(ins, ct),
            Prim::Exp => e::exp_vjp(out, ct),
            Prim::Log => e::log_vjp(ins, ct),
            Prim::Log1p => e::log1p_vjp(ins, ct),
            Prim::Tanh => e::tanh_vjp(out, ct),
            Prim::Logistic => e::logistic_vjp(out, ct),
            Prim::Sqrt => e::sqrt_vjp(out, ct),
            Prim::Rsqrt => e::rsqrt_vjp(ins, out, ct),
            Prim::Cos => e::cos_vjp(ins, ct),
            Prim::Sin => e::sin_vjp(ins, ct),
            Prim::Add => e::add_vjp(ct),
            Prim::Sub => e::sub_vjp(ct),
            Prim::Mul => e::mul_vjp(ins, ct),
            Prim::Div => e::div_vjp(ins, out, ct),
            Prim::Max => e::max_vjp(ins, ct, Cmp::Gt),
            Prim::Min => e::max_vjp(ins, ct, Cmp::Lt),
            Prim::Pow => e::pow_vjp(ins, out, ct),
            Prim::Select => e::select_vjp(ins, ct),
            Prim::Clamp => e::clamp_vjp(ins, ct),
            Prim::Not
            | Prim::And
            | Prim::Or
            | Prim::Xor
            | Prim::ShiftLeft
            | Prim::ShiftRightLogical
            | Prim::Compare(_) => {
                vec![None; ins.len()]
            }
            Prim::BroadcastInDim { dims, .. } => layout::broadcast_in_dim_vjp(ins, ct, dims),
            Prim::Reshape { .. } => layout::reshape_vjp(ins, ct),
            Prim::Transpose { perm } => layout::transpose_vjp(ct, perm),
            Prim::Slice { start, limit, stride } => layout::slice_vjp(ins, ct, start, limit, stride),
            Prim::Pad { low, high, interior } => layout::pad_vjp(ins, ct, low, high, interior),
            Prim::Concatenate { axis } => layout::concatenate_vjp(ins, ct, *axis),
            Prim::ReduceSum { axes } => reduce::reduce_sum_vjp(ins, ct, axes),
            Prim::ReduceMax { axes } | Prim::ReduceMin { axes } => reduce::reduce_extremum_vjp(ins, out, ct, axes),
            Prim::DotGeneral { lhs_batch, rhs_batch, lhs_contract, rhs_contract } => {
                dot::dot_general_vjp(ins, ct, lhs_batch, rhs_batch, lhs_contract, rhs_contract)
            }
            Prim::Constant { .. } | Prim::Iota { .. } | Prim::BitcastConvert { .. } | Prim::StopGradient => {
                vec![None; ins.len()]
            }
            Prim::Convert { .. } => misc::convert_vjp(ins, ct),
            Prim::Sort { .. } => misc::sort_vjp(ins, ct),
            Prim::GatherRows => misc::gather_rows_vjp(ins, ct),
            Prim::ScatterAddRows { .. } => misc::scatter_add_rows_vjp(ins, ct),
        }
    }

    /// The StableHLO lowering: emit the text computing `out` from `ins`.
    pub fn lower(&self, em: &mut Emitter, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval) {
        use elementwise as e;
        match self {
            Prim::Neg => e::unary_lower(em, "negate", ins, out, out_aval),
            Prim::Abs => e::unary_lower(em, "abs", ins, out, out_aval),
            Prim::Exp => e::unary_lower(em, "exponential", ins, out, out_aval),
            Prim::Log => e::unary_lower(em, "log", ins, out, out_aval),
            Prim::Log1p => e::unary_lower(em, "log_plus_one", ins, out, out_aval),
            Prim::Tanh => e::unary_lower(em, "tanh", ins, out, out_aval),
            Prim::Logistic => e::unary_lower(em, "logistic", ins, out, out_aval),
            Prim::Sqrt => e::unary_lower(em, "sqrt", ins, out, out_aval),
            Prim::Rsqrt => e::unary_lower(em, "rsqrt", ins, out, out_aval),
            Prim::Cos => e::unary_lower(em, "cosine", ins, out, out_aval),
            Prim::Sin => e::unary_lower(em, "sine", ins, out, out_aval),
            Prim::Not => e::unary_lower(em, "not", ins, out, out_aval),
            Prim::Add => e::binary_lower(em, "add", ins, out, out_aval),
            Prim::Sub => e::binary_lower(em, "subtract", ins, out, out_aval),
            Prim::Mul => e::binary_lower(em, "multiply", ins, out, out_aval),
            Prim::Div => e::binary_lower(em, "divide", ins, out, out_aval),
            Prim::Max => e::binary_lower(em, "maximum", ins, out, out_aval),
            Prim::Min => e::binary_lower(em, "minimum", ins, out, out_aval),
            Prim::Pow => e::binary_lower(em, "power", ins, out, out_aval),
            Prim::And => e::binary_lower(em, "and", ins, out, out_aval),
            Prim::Or => e::binary_lower(em, "or", ins, out, out_aval),
            Prim::Xor => e::binary_lower(em, "xor", ins, out, out_aval),
            Prim::ShiftLeft => e::binary_lower(em, "shift_left", ins, out, out_aval),
            Prim::ShiftRightLogical => e::binary_lower(em, "shift_right_logical", ins, out, out_aval),
            Prim::Compare(c) => e::compare_lower(em, *c, ins, in_avals, out, out_aval),
            Prim::Select => e::select_lower(em, ins, in_avals, out, out_aval),
            Prim::Clamp => e::clamp_lower(em, ins, out, out_aval),
            Prim::BroadcastInDim { dims, .. } => layout::broadcast_in_dim_lower(em, ins, in_avals, out, out_aval, dims),
            Prim::Reshape { .. } => layout::reshape_lower(em, ins, in_avals, out, out_aval),
            Prim::Transpose { perm } => layout::transpose_lower(em, ins, in_avals, out, out_aval, perm),
            Prim::Slice { start, limit, stride } => {
                layout::slice_lower(em, ins, in_avals, out, out_aval, start, limit, stride)
            }
            Prim::Pad { low, high, interior } => {
                layout::pad_lower(em, ins, in_avals, out, out_aval, low, high, interior)
            }
            Prim::Concatenate { axis } => layout::concatenate_lower(em, ins, in_avals, out, out_aval, *axis),
            Prim::ReduceSum { axes } => reduce::reduce_lower(em, "add", ins, in_avals, out, out_aval, axes),
            Prim::ReduceMax { axes } => reduce::reduce_lower(em, "maximum", ins, in_avals, out, out_aval, axes),
            Prim::ReduceMin { axes } => reduce::reduce_lower(em, "minimum", ins, in_avals, out, out_aval, axes),
            Prim::DotGeneral { lhs_batch, rhs_batch, lhs_contract, rhs_contract } => dot::dot_general_lower(
                em,
                ins,
                in_avals,
                out,
                out_aval,
                lhs_batch,
                rhs_batch,
                lhs_contract,
                rhs_contract,
            ),
            Prim::Constant { value, .. } => misc::constant_lower(em, value, out, out_aval),
            Prim::Iota { axis, .. } => misc::iota_lower(em, out, out_aval, *axis),
            Prim::Convert { .. } => misc::convert_lower(em, "convert", ins, in_avals, out, out_aval),
            Prim::BitcastConvert { .. } => misc::convert_lower(em, "bitcast_convert", ins, in_avals, out, out_aval),
            Prim::Sort { axis } => misc::sort_lower(em, ins, in_avals, out, out_aval, *axis),
            Prim::GatherRows => misc::gather_rows_lower(em, ins, in_avals, out, out_aval),
            Prim::ScatterAddRows { .. } => misc::scatter_add_rows_lower(em, ins, in_avals, out, out_aval),
            Prim::StopGradient => misc::stop_gradient_lower(em, ins),
        }
    }
}
