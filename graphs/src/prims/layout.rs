//! Layout primitives: broadcast_in_dim, reshape, transpose, slice, pad, concatenate.
//! Shape rules, VJPs (autodiff-rules.md, "Shapes") and lowerings side by side.

use crate::aval::Aval;
use crate::emit::Emitter;
use crate::graph::Tensor;

fn one(ins: &[Aval]) -> Result<&Aval, String> {
    if ins.len() != 1 {
        return Err(format!("expects 1 input, got {}", ins.len()));
    }
    Ok(&ins[0])
}

fn list(v: &[usize]) -> String {
    v.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
}

// ---- broadcast_in_dim

/// Operand axis i maps to output axis dims[i] (increasing); its size is 1 or the output's.
pub fn broadcast_in_dim_shape(ins: &[Aval], shape: &[usize], dims: &[usize]) -> Result<Aval, String> {
    let x = one(ins)?;
    if dims.len() != x.rank() {
        return Err(format!("dims {dims:?} must name one output axis per operand axis ({})", x.rank()));
    }
    for (i, &d) in dims.iter().enumerate() {
        if d >= shape.len() || (i > 0 && d <= dims[i - 1]) {
            return Err(format!("dims {dims:?} must be increasing output axes of {shape:?}"));
        }
        if x.shape[i] != 1 && x.shape[i] != shape[d] {
            return Err(format!(
                "operand axis {i} of size {} cannot broadcast to size {} in {shape:?}",
                x.shape[i], shape[d]
            ));
        }
    }
    Ok(Aval::new(x.dtype, shape))
}
/// Sum ct over the broadcast axes, then reshape to the operand's shape.
pub fn broadcast_in_dim_vjp(ins: &[Tensor], ct: &Tensor, dims: &[usize]) -> Vec<Option<Tensor>> {
    let x = &ins[0];
    let mut axes = vec![];
    for a in 0..ct.rank() {
        match dims.iter().position(|&d| d == a) {
            None => axes.push(a),
            Some(i) if x.shape()[i] == 1 && ct.shape()[a] != 1 => axes.push(a),
            _ => {}
        }
    }
    let summed = if axes.is_empty() { ct.clone() } else { ct.sum(&axes) };
    vec![Some(summed.reshape(x.shape()))]
}
/// `stablehlo.broadcast_in_dim %x, dims = [..] : (A) -> B`
pub fn broadcast_in_dim_lower(
    em: &mut Emitter,
    ins: &[String],
    in_avals: &[Aval],
    out: &str,
    out_aval: &Aval,
    dims: &[usize],
) {
    em.line(&format!(
        "{out} = stablehlo.broadcast_in_dim {}, dims = [{}] : ({}) -> {}",
        ins[0],
        list(dims),
        in_avals[0].mlir(),
        out_aval.mlir()
    ));
}

// ---- reshape

/// Same number of elements.
pub fn reshape_shape(ins: &[Aval], shape: &[usize]) -> Result<Aval, String> {
    let x = one(ins)?;
    let n: usize = shape.iter().product();
    if n != x.numel() {
        return Err(format!("cannot reshape {} ({} elements) to {shape:?} ({n} elements)", x, x.numel()));
    }
    Ok(Aval::new(x.dtype, shape))
}
/// Reshape ct back.
pub fn reshape_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct.reshape(ins[0].shape()))]
}
/// `stablehlo.reshape %x : (A) -> B`
pub fn reshape_lower(em: &mut Emitter, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval) {
    em.line(&format!("{out} = stablehlo.reshape {} : ({}) -> {}", ins[0], in_avals[0].mlir(), out_aval.mlir()));
}

// ---- transpose

/// perm is a permutation of the axes; output axis i is operand axis perm[i].
pub fn transpose_shape(ins: &[Aval], perm: &[usize]) -> Result<Aval, String> {
    let x = one(ins)?;
    let mut seen = vec![false; x.rank()];
    if perm.len() != x.rank() || perm.iter().any(|&p| p >= x.rank() || std::mem::replace(&mut seen[p], true)) {
        return Err(format!("{perm:?} is not a permutation of the {} axes", x.rank()));
    }
    Ok(Aval::new(x.dtype, &perm.iter().map(|&p| x.shape[p]).collect::<Vec<_>>()))
}
/// Transpose ct by the inverse permutation.
pub fn transpose_vjp(ct: &Tensor, perm: &[usize]) -> Vec<Option<Tensor>> {
    let mut inv = vec![0; perm.len()];
    for (i, &p) in perm.iter().enumerate() {
        inv[p] = i;
    }
    vec![Some(ct.transpose(&inv))]
}
/// `stablehlo.transpose %x, dims = [..] : (A) -> B`
pub fn transpose_lower(
    em: &mut Emitter,
    ins: &[String],
    in_avals: &[Aval],
    out: &str,
    out_aval: &Aval,
    perm: &[usize],
) {
    em.line(&format!(
        "{out} = stablehlo.transpose {}, dims = [{}] : ({}) -> {}",
        ins[0],
        list(perm),
        in_avals[0].mlir(),
        out_aval.mlir()
    ));
}

// ---- slice

/// start <= limit <= size, stride >= 1; output length ceil((limit - start) / stride).
pub fn slice_shape(ins: &[Aval], start: &[usize], limit: &[usize], stride: &[usize]) -> Result<Aval, String> {
    let x = one(ins)?;
    if start.len() != x.rank() || limit.len() != x.rank() || stride.len() != x.rank() {
        return Err(format!("start/limit/stride need {} entries each", x.rank()));
    }
    let mut shape = vec![];
    for a in 0..x.rank() {
        if start[a] > limit[a] || limit[a] > x.shape[a] || stride[a] == 0 {
            return Err(format!(
                "bad slice on axis {a}: [{}:{}:{}] of size {}",
                start[a], limit[a], stride[a], x.shape[a]
            ));
        }
        shape.push((limit[a] - start[a]).div_ceil(stride[a]));
    }
    Ok(Aval::new(x.dtype, &shape))
}
/// Pad ct with zeros back to the operand's shape.
pub fn slice_vjp(
    ins: &[Tensor],
    ct: &Tensor,
    start: &[usize],
    _limit: &[usize],
    stride: &[usize],
) -> Vec<Option<Tensor>> {
    let x = &ins[0];
    let n = x.rank();
    let mut low = vec![0; n];
    let mut high = vec![0; n];
    let mut interior = vec![0; n];
    for a in 0..n {
        let len = ct.shape()[a];
        low[a] = start[a];
        interior[a] = stride[a] - 1;
        let covered = if len == 0 { start[a] } else { start[a] + (len - 1) * stride[a] + 1 };
        high[a] = x.shape()[a] - covered;
    }
    vec![Some(ct.pad(0.0, &low, &high, &interior))]
}
/// `stablehlo.slice %x [a:b:s, ...] : (A) -> B`
#[allow(clippy::too_many_arguments)]
pub fn slice_lower(
    em: &mut Emitter,
    ins: &[String],
    in_avals: &[Aval],
    out: &str,
    out_aval: &Aval,
    start: &[usize],
    limit: &[usize],
    stride: &[usize],
) {
    let ranges: Vec<String> = (0..start.len())
        .map(|a| {
            if stride[a] == 1 {
                format!("{}:{}", start[a], limit[a])
            } else {
                format!("{}:{}:{}", start[a], limit[a], stride[a])
            }
        })
        .collect();
    em.line(&format!(
        "{out} = stablehlo.slice {} [{}] : ({}) -> {}",
        ins[0],
        ranges.join(", "),
        in_avals[0].mlir(),
        out_aval.mlir()
    ));
}

// ---- pad

/// (operand, scalar value of its dtype); size' = low + high + size + (size - 1) * interior.
pub fn pad_shape(ins: &[Aval], low: &[usize], high: &[usize], interior: &[usize]) -> Result<Aval, String> {
    if ins.len() != 2 {
        return Err(format!("expects 2 inputs (operand, value), got {}", ins.len()));
    }
    let (x, v) = (&ins[0], &ins[1]);
    if v.rank() != 0 || v.dtype != x.dtype {
        return Err(format!("padding value must be a scalar of {}, got {v}", x.dtype));
    }
    if low.len() != x.rank() || high.len() != x.rank() || interior.len() != x.rank() {
        return Err(format!("low/high/interior need {} entries each", x.rank()));
    }
    let shape: Vec<usize> =
        (0..x.rank()).map(|a| low[a] + high[a] + x.shape[a] + x.shape[a].saturating_sub(1) * interior[a]).collect();
    Ok(Aval::new(x.dtype, &shape))
}
/// The operand's cotangent is the strided slice of ct at its positions; the padding value
/// gets the sum of ct over the padded positions.
pub fn pad_vjp(ins: &[Tensor], ct: &Tensor, low: &[usize], _high: &[usize], interior: &[usize]) -> Vec<Option<Tensor>> {
    let x = &ins[0];
    let n = x.rank();
    let start: Vec<usize> = low.to_vec();
    let stride: Vec<usize> = interior.iter().map(|i| i + 1).collect();
    let limit: Vec<usize> =
        (0..n).map(|a| if x.shape()[a] == 0 { low[a] } else { low[a] + (x.shape()[a] - 1) * stride[a] + 1 }).collect();
    let dx = ct.slice(&start, &limit, &stride);
    let dv = ct.sum_all() - dx.sum_all();
    vec![Some(dx), Some(dv)]
}
/// `stablehlo.pad %x, %v, low = [..], high = [..], interior = [..] : (A, S) -> B`
#[allow(clippy::too_many_arguments)]
pub fn pad_lower(
    em: &mut Emitter,
    ins: &[String],
    in_avals: &[Aval],
    out: &str,
    out_aval: &Aval,
    low: &[usize],
    high: &[usize],
    interior: &[usize],
) {
    em.line(&format!(
        "{out} = stablehlo.pad {}, {}, low = [{}], high = [{}], interior = [{}] : ({}, {}) -> {}",
        ins[0],
        ins[1],
        list(low),
        list(high),
        list(interior),
        in_avals[0].mlir(),
        in_avals[1].mlir(),
        out_aval.mlir()
    ));
}

// ---- concatenate

/// Same dtype and rank, equal sizes off `axis`.
pub fn concatenate_shape(ins: &[Aval], axis: usize) -> Result<Aval, String> {
    let first = ins.first().ok_or("expects at least one input")?;
    if axis >= first.rank() {
        return Err(format!("axis {axis} out of range for rank {}", first.rank()));
    }
    let mut shape = first.shape.clone();
    shape[axis] = 0;
    for x in ins {
        let same = x.dtype == first.dtype
            && x.rank() == first.rank()
            && (0..x.rank()).all(|a| a == axis || x.shape[a] == first.shape[a]);
        if !same {
            return Err(format!("inputs must agree off axis {axis}: {first} vs {x}"));
        }
        shape[axis] += x.shape[axis];
    }
    Ok(Aval::new(first.dtype, &shape))
}
/// Slice ct into the pieces.
pub fn concatenate_vjp(ins: &[Tensor], ct: &Tensor, axis: usize) -> Vec<Option<Tensor>> {
    let mut at = 0;
    ins.iter()
        .map(|x| {
            let len = x.shape()[axis];
            let piece = ct.slice_axis(axis, at, at + len);
            at += len;
            Some(piece)
        })
        .collect()
}
/// `stablehlo.concatenate %a, %b, dim = k : (A, B) -> C`
pub fn concatenate_lower(em: &mut Emitter, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval, axis: usize) {
    let tys: Vec<String> = in_avals.iter().map(|a| a.mlir()).collect();
    em.line(&format!(
        "{out} = stablehlo.concatenate {}, dim = {axis} : ({}) -> {}",
        ins.join(", "),
        tys.join(", "),
        out_aval.mlir()
    ));
}
