//! Reductions over axes: sum, max, min. Shape rule, VJP and lowering side by side.

use crate::aval::{Aval, DType};
use crate::emit::Emitter;
use crate::graph::Tensor;

/// Axes increasing and in range; they are removed from the shape.
pub fn reduce_shape(ins: &[Aval], axes: &[usize]) -> Result<Aval, String> {
    if ins.len() != 1 {
        return Err(format!("expects 1 input, got {}", ins.len()));
    }
    let x = &ins[0];
    if x.dtype == DType::Bool {
        return Err("cannot reduce a bool tensor (convert it first)".into());
    }
    for (i, &a) in axes.iter().enumerate() {
        if a >= x.rank() || (i > 0 && a <= axes[i - 1]) {
            return Err(format!("axes {axes:?} must be increasing and < rank {}", x.rank()));
        }
    }
    let shape: Vec<usize> = (0..x.rank()).filter(|a| !axes.contains(a)).map(|a| x.shape[a]).collect();
    Ok(Aval::new(x.dtype, &shape))
}

fn kept_dims(rank: usize, axes: &[usize]) -> Vec<usize> {
    (0..rank).filter(|a| !axes.contains(a)).collect()
}

/// Broadcast ct back over the reduced axes.
pub fn reduce_sum_vjp(ins: &[Tensor], ct: &Tensor, axes: &[usize]) -> Vec<Option<Tensor>> {
    let x = &ins[0];
    vec![Some(ct.broadcast_in_dim(x.shape(), &kept_dims(x.rank(), axes)))]
}

/// Max / min: the positions equal to the result share ct equally (JAX's tie rule).
pub fn reduce_extremum_vjp(ins: &[Tensor], out: &Tensor, ct: &Tensor, axes: &[usize]) -> Vec<Option<Tensor>> {
    let x = &ins[0];
    let dims = kept_dims(x.rank(), axes);
    let y = out.broadcast_in_dim(x.shape(), &dims);
    let hit = x.eq(&y).select(&x.lit(1.0), &x.lit(0.0));
    let count = hit.sum(axes).broadcast_in_dim(x.shape(), &dims);
    let ctb = ct.broadcast_in_dim(x.shape(), &dims);
    vec![Some(ctb * hit / count)]
}

/// `stablehlo.reduce(%x init: %i) applies stablehlo.<op> across dimensions = [..]`
pub fn reduce_lower(
    em: &mut Emitter,
    op: &str,
    ins: &[String],
    in_avals: &[Aval],
    out: &str,
    out_aval: &Aval,
    axes: &[usize],
) {
    let x = &in_avals[0];
    let scalar = Aval::new(x.dtype, &[]);
    let init = em.tmp();
    let init_lit = match (op, x.dtype) {
        ("add", DType::F32) | ("add", DType::F64) => "0.0".to_string(),
        ("add", _) => "0".to_string(),
        ("maximum", DType::F32) => "0xFF800000".to_string(),
        ("minimum", DType::F32) => "0x7F800000".to_string(),
        ("maximum", DType::F64) => "0xFFF0000000000000".to_string(),
        ("minimum", DType::F64) => "0x7FF0000000000000".to_string(),
        ("maximum", DType::I32) => i32::MIN.to_string(),
        ("minimum", DType::I32) => i32::MAX.to_string(),
        ("maximum", _) => "0".to_string(),
        ("minimum", DType::U32) => u32::MAX.to_string(),
        _ => u64::MAX.to_string(),
    };
    em.line(&format!("{init} = stablehlo.constant dense<{init_lit}> : {}", scalar.mlir()));
    let dims = axes.iter().map(|a| a.to_string()).collect::<Vec<_>>().join(", ");
    em.line(&format!(
        "{out} = stablehlo.reduce({} init: {init}) applies stablehlo.{op} across dimensions = [{dims}] : ({}, {}) -> {}",
        ins[0],
        x.mlir(),
        scalar.mlir(),
        out_aval.mlir()
    ));
}
