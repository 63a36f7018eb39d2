//! Elementwise primitives, each with its shape rule, VJP (autodiff-rules.md, "Elementwise") and
//! lowering together; the same-shape unary and binary ops share their shape rule and lowering.
//! Binary primitives see equal shapes: broadcasting is made explicit by `ops.rs`.

use crate::aval::{Aval, DType};
use crate::emit::Emitter;
use crate::graph::Tensor;
use crate::primitive::Cmp;

// ---- shared by the family: dtype classes, and the same-shape unary and binary rules

/// Which dtypes an elementwise primitive accepts.
#[derive(Clone, Copy)]
pub enum Kind {
    /// f32 / f64
    Float,
    /// floats and integers
    Numeric,
    /// integers
    Int,
    /// bool and integers
    Logical,
    /// anything
    Any,
}

fn kind_ok(kind: Kind, d: DType) -> bool {
    match kind {
        Kind::Float => d.is_float(),
        Kind::Numeric => d.is_float() || d.is_int(),
        Kind::Int => d.is_int(),
        Kind::Logical => d == DType::Bool || d.is_int(),
        Kind::Any => true,
    }
}

fn kind_name(kind: Kind) -> &'static str {
    match kind {
        Kind::Float => "a float dtype",
        Kind::Numeric => "a numeric dtype",
        Kind::Int => "an integer dtype",
        Kind::Logical => "bool or an integer dtype",
        Kind::Any => "any dtype",
    }
}

fn arity(ins: &[Aval], n: usize) -> Result<(), String> {
    if ins.len() != n {
        return Err(format!("expects {n} inputs, got {}", ins.len()));
    }
    Ok(())
}

/// Same aval out; dtype restricted by `kind`.
pub fn unary_shape(ins: &[Aval], kind: Kind) -> Result<Aval, String> {
    arity(ins, 1)?;
    if !kind_ok(kind, ins[0].dtype) {
        return Err(format!("expects {}, got {}", kind_name(kind), ins[0].dtype));
    }
    Ok(ins[0].clone())
}

/// Equal avals in, same aval out.
pub fn binary_shape(ins: &[Aval], kind: Kind) -> Result<Aval, String> {
    arity(ins, 2)?;
    if ins[0] != ins[1] {
        return Err(format!("operands differ: {} vs {}", ins[0], ins[1]));
    }
    unary_shape(&ins[..1], kind)
}

/// `%o = stablehlo.<op> %a : T`
pub fn unary_lower(em: &mut Emitter, op: &str, ins: &[String], out: &str, out_aval: &Aval) {
    em.line(&format!("{out} = stablehlo.{op} {} : {}", ins[0], out_aval.mlir()));
}

/// `%o = stablehlo.<op> %a, %b : T`
pub fn binary_lower(em: &mut Emitter, op: &str, ins: &[String], out: &str, out_aval: &Aval) {
    em.line(&format!("{out} = stablehlo.{op} {}, {} : {}", ins[0], ins[1], out_aval.mlir()));
}

// ---- neg abs exp log log1p tanh logistic sqrt rsqrt cos sin not: `unary_shape` and
// `unary_lower`, so only the VJPs differ (not has none)

/// d(-a) = -ct
pub fn neg_vjp(ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(-ct)]
}
/// d|a| = ct * sign(a), 0 at 0
pub fn abs_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    let a = &ins[0];
    let zero = a.lit(0.0);
    let sign = a.gt(&zero).select(&a.lit(1.0), &a.lt(&zero).select(&a.lit(-1.0), &zero));
    vec![Some(ct * sign)]
}
/// d e^a = ct * y
pub fn exp_vjp(out: &Tensor, ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct * out)]
}
/// d ln a = ct / a
pub fn log_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct / &ins[0])]
}
/// d ln(1+a) = ct / (1 + a)
pub fn log1p_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct / (&ins[0] + 1.0))]
}
/// d tanh a = ct * (1 - y^2)
pub fn tanh_vjp(out: &Tensor, ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct * (1.0 - out * out))]
}
/// d logistic a = ct * y * (1 - y)
pub fn logistic_vjp(out: &Tensor, ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct * out * (1.0 - out))]
}
/// d sqrt a = ct * 0.5 / y
pub fn sqrt_vjp(out: &Tensor, ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct * 0.5 / out)]
}
/// d a^-1/2 = ct * -0.5 * y / a
pub fn rsqrt_vjp(ins: &[Tensor], out: &Tensor, ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct * -0.5 * out / &ins[0])]
}
/// d cos a = -ct * sin a
pub fn cos_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(-(ct * ins[0].sin()))]
}
/// d sin a = ct * cos a
pub fn sin_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct * ins[0].cos())]
}

// ---- add sub mul div max min pow and the bitwise ops: `binary_shape` and `binary_lower`, so
// only the VJPs differ (min is max_vjp with Lt; the bitwise ops have none)

/// d(a + b) = (ct, ct)
pub fn add_vjp(ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct.clone()), Some(ct.clone())]
}
/// d(a - b) = (ct, -ct)
pub fn sub_vjp(ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct.clone()), Some(-ct)]
}
/// d(a b) = (ct b, ct a)
pub fn mul_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    vec![Some(ct * &ins[1]), Some(ct * &ins[0])]
}
/// d(a / b) = (ct / b, -ct y / b)
pub fn div_vjp(ins: &[Tensor], out: &Tensor, ct: &Tensor) -> Vec<Option<Tensor>> {
    let da = ct / &ins[1];
    let db = -(&da * out);
    vec![Some(da), Some(db)]
}
/// max (cmp = Gt) / min (cmp = Lt): the winner takes ct, a tie splits it in halves (JAX).
pub fn max_vjp(ins: &[Tensor], ct: &Tensor, cmp: Cmp) -> Vec<Option<Tensor>> {
    let (a, b) = (&ins[0], &ins[1]);
    let zero = ct.lit(0.0);
    let half = ct * 0.5;
    let tie = a.eq(b);
    let a_wins = a.compare(cmp, b);
    let b_wins = b.compare(cmp, a);
    let da = a_wins.select(ct, &tie.select(&half, &zero));
    let db = b_wins.select(ct, &tie.select(&half, &zero));
    vec![Some(da), Some(db)]
}
/// d a^b = (ct b a^(b-1), ct y ln a) with the second only where a > 0.
pub fn pow_vjp(ins: &[Tensor], out: &Tensor, ct: &Tensor) -> Vec<Option<Tensor>> {
    let (a, b) = (&ins[0], &ins[1]);
    let da = ct * b * a.pow(&(b - 1.0));
    let zero = a.lit(0.0);
    let pos = a.gt(&zero);
    let safe_a = pos.select(a, &a.lit(1.0));
    let db = pos.select(&(ct * out * safe_a.log()), &zero);
    vec![Some(da), Some(db)]
}

// ---- compare

/// Equal avals in, bool of the same shape out.
pub fn compare_shape(ins: &[Aval]) -> Result<Aval, String> {
    let a = binary_shape(ins, Kind::Any)?;
    Ok(Aval::new(DType::Bool, &a.shape))
}

/// `stablehlo.compare DIR, %a, %b, TYPE : (T, T) -> Tbool`
pub fn compare_lower(em: &mut Emitter, c: Cmp, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval) {
    let dir = match c {
        Cmp::Lt => "LT",
        Cmp::Le => "LE",
        Cmp::Gt => "GT",
        Cmp::Ge => "GE",
        Cmp::Eq => "EQ",
        Cmp::Ne => "NE",
    };
    let ty = match in_avals[0].dtype {
        DType::F32 | DType::F64 | DType::BF16 => "FLOAT",
        DType::I32 => "SIGNED",
        DType::U32 | DType::U64 | DType::Bool => "UNSIGNED",
    };
    let t = in_avals[0].mlir();
    em.line(&format!(
        "{out} = stablehlo.compare {dir}, {}, {}, {ty} : ({t}, {t}) -> {}",
        ins[0],
        ins[1],
        out_aval.mlir()
    ));
}

// ---- select

/// bool pred and two equal avals of its shape.
pub fn select_shape(ins: &[Aval]) -> Result<Aval, String> {
    arity(ins, 3)?;
    if ins[0].dtype != DType::Bool {
        return Err(format!("predicate must be bool, got {}", ins[0].dtype));
    }
    if ins[1] != ins[2] || ins[0].shape != ins[1].shape {
        return Err(format!("predicate and branches must have one shape: {}, {}, {}", ins[0], ins[1], ins[2]));
    }
    Ok(ins[1].clone())
}

/// select(p, a, b): (none, select(p, ct, 0), select(p, 0, ct))
pub fn select_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    let zero = ct.lit(0.0);
    vec![None, Some(ins[0].select(ct, &zero)), Some(ins[0].select(&zero, ct))]
}

/// `stablehlo.select %p, %a, %b : (Tp, T, T) -> T`
pub fn select_lower(em: &mut Emitter, ins: &[String], in_avals: &[Aval], out: &str, out_aval: &Aval) {
    let t = out_aval.mlir();
    em.line(&format!(
        "{out} = stablehlo.select {}, {}, {} : ({}, {t}, {t}) -> {t}",
        ins[0],
        ins[1],
        ins[2],
        in_avals[0].mlir()
    ));
}

// ---- clamp

/// (lo, x, hi) of one aval.
pub fn clamp_shape(ins: &[Aval]) -> Result<Aval, String> {
    arity(ins, 3)?;
    if ins[0] != ins[1] || ins[2] != ins[1] {
        return Err(format!("lo, x and hi must have one aval: {}, {}, {}", ins[0], ins[1], ins[2]));
    }
    unary_shape(&ins[1..2], Kind::Numeric)
}

/// clamp(lo, x, hi): x gets ct where lo <= x <= hi (ties count as inside, so a value sitting
/// exactly on a bound still learns); lo gets ct where x < lo; hi where x > hi.
pub fn clamp_vjp(ins: &[Tensor], ct: &Tensor) -> Vec<Option<Tensor>> {
    let (lo, x, hi) = (&ins[0], &ins[1], &ins[2]);
    let zero = ct.lit(0.0);
    let inside = x.ge(lo).and(&x.le(hi));
    vec![Some(x.lt(lo).select(ct, &zero)), Some(inside.select(ct, &zero)), Some(x.gt(hi).select(ct, &zero))]
}

/// `stablehlo.clamp %lo, %x, %hi : (T, T, T) -> T`
pub fn clamp_lower(em: &mut Emitter, ins: &[String], out: &str, out_aval: &Aval) {
    let t = out_aval.mlir();
    em.line(&format!("{out} = stablehlo.clamp {}, {}, {} : ({t}, {t}, {t}) -> {t}", ins[0], ins[1], ins[2]));
}
