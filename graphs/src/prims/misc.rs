//! Everything that is not elementwise, layout, reduction or contraction: constants, iota,
//! conversions, sort, row gather and its transpose scatter-add, stop_gradient. Rules side by
//! side (stop_gradient's shape rule is elementwise `unary_shape`, and its VJP is no cotangent).

use crate::aval::{Aval, DType};
use crate::emit::Emitter;
use crate::graph::Tensor;
use crate::primitive::Scalar;

// ---- constant

/// A scalar of the given dtype; no inputs.
pub fn constant_shape(ins: &[Aval], dtype: DType, value: &Scalar) -> Result<Aval, String> {
    if !ins.is_empty() {
        return Err("takes no inputs".into());
    }
    let ok =
        matches!((dtype, value), (DType::F32 | DType::F64 | DType::BF16, Scalar::F(_)) | (DType::Bool, Scalar::B(_)))
            || (dtype.is_int() && matches!(value, Scalar::I(_)));
    if !ok {
        return Err(format!("value {value:?} does not fit dtype {dtype}"));
    }
    Ok(Aval::new(dtype, &[]))
}
/// Floats are written as hex bit patterns so the constant is exact (and inf/nan work).
pub fn constant_lower(em: &mut Emitter, value: &Scalar, out: &str, out_aval: &Aval) {
    let lit = match (value, out_aval.dtype) {
        (Scalar::F(v), DType::F32) => format!("0x{:08X}", (*v as f32).to_bits()),
        (Scalar::F(v), DType::BF16) => format!("0x{:04X}", bf16_bits(*v as f32)),
        (Scalar::F(v), _) => format!("0x{:016X}", v.to_bits()),
        (Scalar::I(v), DType::U32) => (*v as u32).to_string(),
        (Scalar::I(v), DType::U64) => (*v as u64).to_string(),
        (Scalar::I(v), _) => v.to_string(),
        (Scalar::B(b), _) => b.to_string(),
    };
    em.line(&format!("{out} = stablehlo.constant dense<{lit}> : {}", out_aval.mlir()));
}

/// The bfloat16 nearest to `x` (ties to even), as bits; NaN stays a quiet NaN.
fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) as u16) | 0x0040;
    }
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

// ---- iota

/// 0, 1, ... along `axis` of `shape`; numeric dtype.
pub fn iota_shape(ins: &[Aval], dtype: DType, shape: &[usize], axis: usize) -> Result<Aval, String> {
    if !ins.is_empty() {
        return Err("takes no inputs".into());
    }
    if axis >= shape.len() || dtype == DType::Bool {
        return Err(format!("axis {axis} must be < rank of {shape:?} and the dtype numeric (got {dtype})"));
    }
    Ok(Aval::new(dtype, shape))
}
/// `stablehlo.iota dim = k : T`
pub fn iota_lower(em: &mut Emitter, out: &str, out_aval: &Aval, axis: usize) {
    em.line(&format!("{out} = stablehlo.iota dim = {axis} : {}", out_aval.mlir()));
}

// ---- convert / bitcast_convert

/// Any dtype to any dtype, same shape.
pub fn convert_shape(ins: &[Aval], dtype: DType) -> Result<Aval, String> {
    if ins.len() != 1 {
        return Err(format!("expects 1 input, got {}", ins.len()));
    }
    Ok(Aval::new(dtype, &ins[0].shape))
}
/// Float to float: convert ct back; from or to an integer: no gradient.
pub fn convert_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    if ins[0].dtype().is_float() && ct.dtype().is_float() {
        vec![Some(ct.convert(ins[0].dtype()))]
    } else {
        vec![None]
    }
}
/// Same width only.
pub fn bitcast_convert_shape(ins: &[Aval], dtype: DType) -> Result<Aval, String> {
    let a = convert_shape(ins, dtype)?;
    if ins[0].dtype.size_bytes() != dtype.size_bytes() || ins[0].dtype == DType::Bool || dtype == DType::Bool {
        return Err(format!("cannot reinterpret {} as {dtype}: widths differ", ins[0].dtype));
    }
    Ok(a)
}
/// `stablehlo.convert %x : (A) -> B` (or bitcast_convert)
pub fn convert_lower(em: &mut Emitter, op: &str, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval) {
    em.line(&format!("{out} = stablehlo.{op} {} : ({}) -> {}", ins[0], in_avals[0].mlir(), out_aval.mlir()));
}

// ---- sort

/// Same aval; axis in range.
pub fn sort_shape(ins: &[Aval], axis: usize) -> Result<Aval, String> {
    if ins.len() != 1 || axis >= ins[0].rank() || ins[0].dtype == DType::Bool {
        return Err(format!("expects one numeric input with axis {axis} < its rank"));
    }
    Ok(ins[0].clone())
}
/// Declared not differentiable: TQC sorts only target atoms, which carry no gradient. A
/// cotangent reaching a sort is a modelling error, reported as such.
pub fn sort_vjp(ins: &[Tensor], _ct: &Tensor) -> Vec<Option<Tensor>> {
    ins[0]
        .graph()
        .fail(format!("sort: not differentiable (input {}); apply stop_gradient before sorting", ins[0].aval()));
    vec![None]
}
/// Generic form only: the pretty `stablehlo.sort` is rejected by the parser (pjrt-stablehlo.md).
pub fn sort_lower(em: &mut Emitter, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval, axis: usize) {
    let s = Aval::new(in_avals[0].dtype, &[]).mlir();
    let ty = match in_avals[0].dtype {
        DType::F32 | DType::F64 => "TOTALORDER",
        DType::I32 => "SIGNED",
        _ => "UNSIGNED",
    };
    let (x, y, c) = (em.tmp(), em.tmp(), em.tmp());
    em.line(&format!("{out} = \"stablehlo.sort\"({}) ({{", ins[0]));
    em.line(&format!("  ^bb0({x}: {s}, {y}: {s}):"));
    em.line(&format!("    {c} = stablehlo.compare LT, {x}, {y}, {ty} : ({s}, {s}) -> tensor<i1>"));
    em.line(&format!("    stablehlo.return {c} : tensor<i1>"));
    em.line(&format!(
        "}}) {{dimension = {axis} : i64, is_stable = true}} : ({}) -> {}",
        in_avals[0].mlir(),
        out_aval.mlir()
    ));
}

// ---- gather_rows / scatter_add_rows

/// x [N, ...] and i32 idx [K] -> [K, ...].
pub fn gather_rows_shape(ins: &[Aval]) -> Result<Aval, String> {
    if ins.len() != 2 {
        return Err(format!("expects 2 inputs (x, idx), got {}", ins.len()));
    }
    let (x, idx) = (&ins[0], &ins[1]);
    if x.rank() == 0 || idx.rank() != 1 || idx.dtype != DType::I32 {
        return Err(format!("expects x of rank >= 1 and idx i32[K], got {x} and {idx}"));
    }
    let mut shape = vec![idx.shape[0]];
    shape.extend(&x.shape[1..]);
    Ok(Aval::new(x.dtype, &shape))
}
/// ct_x = scatter-add of ct into zeros of x's shape at idx; idx has none.
pub fn gather_rows_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct.scatter_add_rows(&ins[1], ins[0].shape()[0])), None]
}
/// Generic gather with a rank-1 index (pjrt-snippets/07b).
pub fn gather_rows_lower(em: &mut Emitter, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval) {
    let x = &in_avals[0];
    let offset: Vec<String> = (1..x.rank()).map(|a| a.to_string()).collect();
    let mut sizes = vec!["1".to_string()];
    sizes.extend(x.shape[1..].iter().map(|d| d.to_string()));
    em.line(&format!(
        "{out} = \"stablehlo.gather\"({}, {}) {{dimension_numbers = #stablehlo.gather<offset_dims = [{}], collapsed_slice_dims = [0], start_index_map = [0], index_vector_dim = 1>, slice_sizes = array<i64: {}>, indices_are_sorted = false}} : ({}, {}) -> {}",
        ins[0], ins[1], offset.join(", "), sizes.join(", "), x.mlir(), in_avals[1].mlir(), out_aval.mlir()
    ));
}
/// upd [K, ...] and i32 idx [K] -> [rows, ...].
pub fn scatter_add_rows_shape(ins: &[Aval], rows: usize) -> Result<Aval, String> {
    if ins.len() != 2 {
        return Err(format!("expects 2 inputs (updates, idx), got {}", ins.len()));
    }
    let (u, idx) = (&ins[0], &ins[1]);
    if u.rank() == 0 || idx.rank() != 1 || idx.dtype != DType::I32 || idx.shape[0] != u.shape[0] {
        return Err(format!("expects updates [K, ...] and idx i32[K], got {u} and {idx}"));
    }
    let mut shape = vec![rows];
    shape.extend(&u.shape[1..]);
    Ok(Aval::new(u.dtype, &shape))
}
/// ct_updates = rows of ct at idx; idx has none.
pub fn scatter_add_rows_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct.gather_rows(&ins[1])), None]
}
/// Generic scatter with an add region into zeros (pjrt-snippets/12), index reshaped to [K, 1].
pub fn scatter_add_rows_lower(em: &mut Emitter, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval) {
    let u = &in_avals[0];
    let k = in_avals[1].shape[0];
    let s = Aval::new(u.dtype, &[]).mlir();
    let (zero, zeros, idx2, a, b, sum) = (em.tmp(), em.tmp(), em.tmp(), em.tmp(), em.tmp(), em.tmp());
    let zlit = if u.dtype.is_float() { "0.0" } else { "0" };
    em.line(&format!("{zero} = stablehlo.constant dense<{zlit}> : {s}"));
    em.line(&format!("{zeros} = stablehlo.broadcast_in_dim {zero}, dims = [] : ({s}) -> {}", out_aval.mlir()));
    em.line(&format!("{idx2} = stablehlo.reshape {} : ({}) -> tensor<{k}x1xi32>", ins[1], in_avals[1].mlir()));
    let window: Vec<String> = (1..u.rank()).map(|a| a.to_string()).collect();
    em.line(&format!("{out} = \"stablehlo.scatter\"({zeros}, {idx2}, {}) ({{", ins[0]));
    em.line(&format!("  ^bb0({a}: {s}, {b}: {s}):"));
    em.line(&format!("    {sum} = stablehlo.add {a}, {b} : {s}"));
    em.line(&format!("    stablehlo.return {sum} : {s}"));
    em.line(&format!(
        "}}) {{scatter_dimension_numbers = #stablehlo.scatter<update_window_dims = [{}], inserted_window_dims = [0], scatter_dims_to_operand_dims = [0], index_vector_dim = 1>, indices_are_sorted = false, unique_indices = false}} : ({}, tensor<{k}x1xi32>, {}) -> {}",
        window.join(", "), out_aval.mlir(), u.mlir(), out_aval.mlir()
    ));
}

// ---- stop_gradient

/// No op is emitted: the output is another name for the input. Its only effect is on autodiff,
/// which the VJP (no cotangent) and `grad`'s activity pass already give.
pub fn stop_gradient_lower(em: &mut Emitter, ins: &[String]) {
    em.alias_output(&ins[0]);
}
