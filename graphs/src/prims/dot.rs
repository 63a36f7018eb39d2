//! dot_general: batched tensor contraction (every matmul of the project, with the seed axis as
//! a batch axis). Shape rule, VJP (autodiff-rules.md, "dot_general") and lowering.

use crate::aval::{Aval, DType};
use crate::emit::Emitter;
use crate::graph::Tensor;
use std::cell::Cell;

/// Which library runs the dots that qualify: XLA's own dot (Eigen on CPU), or oneDNN through a
/// custom call (`onednn.rs`). Read when a graph is lowered, so it is fixed per compile.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DotBackend {
    /// `stablehlo.dot_general`, XLA's own.
    #[default]
    Xla,
    /// A oneDNN matmul in a typed FFI custom call, for the dots of the common matmul forms
    /// that are large enough to gain; the others stay on XLA's dot.
    OneDnn,
}

thread_local! {
    static DOT_BACKEND: Cell<DotBackend> = const { Cell::new(DotBackend::Xla) };
    static ONEDNN_EVERY_DOT: Cell<bool> = const { Cell::new(false) };
}

/// Run `f` with the `OneDnn` backend taking every dot of a form it supports, whatever its size:
/// for tests of tiny networks, whose dots the size rule ([`ONEDNN_MIN_K`]) would all leave on
/// XLA's dot.
pub fn with_onednn_every_dot<R>(f: impl FnOnce() -> R) -> R {
    crate::scoped::with_value(&ONEDNN_EVERY_DOT, true, f)
}

/// Run `f` (a lowering or a compile) with dots lowered for `backend`; the previous backend is
/// restored afterwards, also on panic.
pub fn with_dot_backend<R>(backend: DotBackend, f: impl FnOnce() -> R) -> R {
    crate::scoped::with_value(&DOT_BACKEND, backend, f)
}

/// The backend dots are lowered for on this thread.
pub fn dot_backend() -> DotBackend {
    DOT_BACKEND.with(|b| b.get())
}

/// Below this contracted size a oneDNN bf16 matmul is slower than XLA's dot (issue 21's
/// single-thread figures: k = 23 lost, 256 and 400 gained).
const ONEDNN_MIN_K: usize = 32;

/// The matmul form of a dot, if it has one: rank 2, or rank 3 with the seed axis as the batch,
/// contracting one of each operand's last two axes; (transpose A, transpose B).
fn matmul_form(in_avals: &[Aval], lb: &[usize], rb: &[usize], lc: &[usize], rc: &[usize]) -> Option<(bool, bool)> {
    let r = in_avals[0].rank();
    let batch = match r {
        2 => lb.is_empty() && rb.is_empty(),
        3 => lb == [0] && rb == [0],
        _ => false,
    };
    let last_two = |x: &[usize]| x.len() == 1 && (x[0] == r - 2 || x[0] == r - 1);
    (batch && in_avals[1].rank() == r && last_two(lc) && last_two(rc)).then_some((lc[0] == r - 2, rc[0] == r - 1))
}

/// The oneDNN form of a dot, if it has one: (transpose A, transpose B).
fn onednn_form(
    in_avals: &[Aval],
    out_aval: &Aval,
    lb: &[usize],
    rb: &[usize],
    lc: &[usize],
    rc: &[usize],
) -> Option<(bool, bool)> {
    let (a, b) = (&in_avals[0], &in_avals[1]);
    let operands = match a.dtype {
        DType::F32 => true,
        DType::BF16 => crate::onednn::bf16_supported(),
        _ => false,
    };
    if a.dtype != b.dtype || !operands || out_aval.dtype != DType::F32 {
        return None;
    }
    let form = matmul_form(in_avals, lb, rb, lc, rc)?;
    let k = a.shape[lc[0]];
    let n = out_aval.shape[a.rank() - 1];
    let gains = k >= ONEDNN_MIN_K && n > 1;
    (gains || ONEDNN_EVERY_DOT.with(|b| b.get())).then_some(form)
}

fn free_axes(rank: usize, batch: &[usize], contract: &[usize]) -> Vec<usize> {
    (0..rank).filter(|a| !batch.contains(a) && !contract.contains(a)).collect()
}

/// Batch and contracting axes pair up with equal sizes; output = batch, lhs free, rhs free.
pub fn dot_general_shape(ins: &[Aval], lb: &[usize], rb: &[usize], lc: &[usize], rc: &[usize]) -> Result<Aval, String> {
    if ins.len() != 2 {
        return Err(format!("expects 2 inputs, got {}", ins.len()));
    }
    let (l, r) = (&ins[0], &ins[1]);
    if l.dtype != r.dtype || !(l.dtype.is_float() || l.dtype.is_int()) {
        return Err(format!("operands need one numeric dtype, got {} and {}", l.dtype, r.dtype));
    }
    if lb.len() != rb.len() || lc.len() != rc.len() {
        return Err(format!("batch dims {lb:?} x {rb:?} or contracting dims {lc:?} x {rc:?} do not pair up"));
    }
    let check_axes = |rank: usize, b: &[usize], c: &[usize], side: &str| -> Result<(), String> {
        let mut seen = vec![false; rank];
        for &a in b.iter().chain(c) {
            if a >= rank || std::mem::replace(&mut seen[a], true) {
                return Err(format!("{side} axes {b:?} + {c:?} must be distinct and < rank {rank}"));
            }
        }
        Ok(())
    };
    check_axes(l.rank(), lb, lc, "lhs")?;
    check_axes(r.rank(), rb, rc, "rhs")?;
    for (&a, &b) in lb.iter().zip(rb).chain(lc.iter().zip(rc)) {
        if l.shape[a] != r.shape[b] {
            return Err(format!("lhs axis {a} (size {}) and rhs axis {b} (size {}) differ", l.shape[a], r.shape[b]));
        }
    }
    let mut shape: Vec<usize> = lb.iter().map(|&a| l.shape[a]).collect();
    shape.extend(free_axes(l.rank(), lb, lc).iter().map(|&a| l.shape[a]));
    shape.extend(free_axes(r.rank(), rb, rc).iter().map(|&a| r.shape[a]));
    // bf16 operands accumulate in f32 (mixed precision): the result is f32.
    let dtype = if l.dtype == DType::BF16 { DType::F32 } else { l.dtype };
    Ok(Aval::new(dtype, &shape))
}

/// Transpose `t`, whose axis j is axis src[j] of the target layout, into the target layout.
fn into_layout(t: Tensor, src: &[usize]) -> Tensor {
    let mut perm = vec![0; src.len()];
    for (j, &s) in src.iter().enumerate() {
        perm[s] = j;
    }
    if perm.iter().enumerate().all(|(i, &p)| i == p) {
        t
    } else {
        t.transpose(&perm)
    }
}

/// ct_l = ct . r over r's free axes, batched; ct_r = ct . l over l's free axes; each then
/// transposed into its operand's axis order.
pub fn dot_general_vjp(
    ins: &[Tensor],
    ct: &Tensor,
    lb: &[usize],
    rb: &[usize],
    lc: &[usize],
    rc: &[usize],
) -> Vec<Option<Tensor>> {
    let (l, r) = (&ins[0], &ins[1]);
    // With bf16 operands the cotangent (f32, as the result) is rounded to bf16 so that both
    // backward products are bf16 x bf16 with f32 accumulation too, and each operand's cotangent
    // is returned in its own dtype, bf16.
    let mixed = l.dtype() == DType::BF16;
    let ct = &if mixed { ct.convert(DType::BF16) } else { ct.clone() };
    let nb = lb.len();
    let lfree = free_axes(l.rank(), lb, lc);
    let rfree = free_axes(r.rank(), rb, rc);
    let (nl, nr) = (lfree.len(), rfree.len());
    let ct_batch: Vec<usize> = (0..nb).collect();

    // ct_l: result axes = batch, l-free, then r's contracted axes in r's own order.
    let ct_rfree: Vec<usize> = (nb + nl..nb + nl + nr).collect();
    let dl = ct.dot_general(r, &ct_batch, rb, &ct_rfree, &rfree);
    let mut rc_sorted: Vec<(usize, usize)> = rc.iter().copied().zip(lc.iter().copied()).collect();
    rc_sorted.sort();
    let mut src_l: Vec<usize> = lb.to_vec();
    src_l.extend(&lfree);
    src_l.extend(rc_sorted.iter().map(|&(_, la)| la));
    let dl = into_layout(dl, &src_l);

    // ct_r, written as l . ct: result axes = batch, then l's contracted axes in l's own order
    // (as the r axes they pair with), then r's free axes. For a weight [S, in, out] that is
    // already its layout, so no transpose is emitted (ct . l would give [S, out, in]).
    let ct_lfree: Vec<usize> = (nb..nb + nl).collect();
    let dr = l.dot_general(ct, lb, &ct_batch, &lfree, &ct_lfree);
    let mut lc_sorted: Vec<(usize, usize)> = lc.iter().copied().zip(rc.iter().copied()).collect();
    lc_sorted.sort();
    let mut src_r: Vec<usize> = rb.to_vec();
    src_r.extend(lc_sorted.iter().map(|&(_, ra)| ra));
    src_r.extend(&rfree);
    let dr = into_layout(dr, &src_r);
    if mixed {
        return vec![Some(dl.convert(DType::BF16)), Some(dr.convert(DType::BF16))];
    }
    vec![Some(dl), Some(dr)]
}

/// `stablehlo.dot_general %l, %r, batching_dims = [..] x [..], contracting_dims = [..] x [..]`
/// Batch axes of size 1 (a single seed) are dropped around a plain dot_general: XLA:CPU sends
/// a batched dot through its batch-matmul path, measurably slower than one GEMM.
#[allow(clippy::too_many_arguments)]
pub fn dot_general_lower(
    em: &mut Emitter,
    ins: &[String],
    in_avals: &[Aval],
    out: &str,
    out_aval: &Aval,
    lb: &[usize],
    rb: &[usize],
    lc: &[usize],
    rc: &[usize],
) {
    if !lb.is_empty() && lb.iter().all(|&a| in_avals[0].shape[a] == 1) {
        let squeeze = |em: &mut Emitter, name: &str, a: &Aval, drop: &[usize]| -> (String, Aval) {
            let shape: Vec<usize> = (0..a.rank()).filter(|i| !drop.contains(i)).map(|i| a.shape[i]).collect();
            let sq = Aval::new(a.dtype, &shape);
            let t = em.tmp();
            em.line(&format!("{t} = stablehlo.reshape {name} : ({}) -> {}", a.mlir(), sq.mlir()));
            (t, sq)
        };
        let shift = |axes: &[usize], drop: &[usize]| -> Vec<usize> {
            axes.iter().map(|&a| a - drop.iter().filter(|&&d| d < a).count()).collect()
        };
        let (l2, la) = squeeze(em, &ins[0], &in_avals[0], lb);
        let (r2, ra) = squeeze(em, &ins[1], &in_avals[1], rb);
        let flat_shape: Vec<usize> = out_aval.shape[lb.len()..].to_vec();
        let flat = Aval::new(out_aval.dtype, &flat_shape);
        let t = em.tmp();
        dot_general_lower(em, &[l2, r2], &[la, ra], &t, &flat, &[], &[], &shift(lc, lb), &shift(rc, rb));
        em.line(&format!("{out} = stablehlo.reshape {t} : ({}) -> {}", flat.mlir(), out_aval.mlir()));
        return;
    }
    let f32_operands = in_avals.iter().all(|a| a.dtype == DType::F32);
    let forms = DOT_FORMS.with(|f| f.get());
    let form = matmul_form(in_avals, lb, rb, lc, rc);
    if let Some(form) = form.filter(|_| f32_operands) {
        if (forms.outer_as_multiply || forms.canonical) && rewritten_dot(em, ins, in_avals, out, out_aval, form) {
            return;
        }
    }
    if dot_backend() == DotBackend::OneDnn {
        if let Some((ta, tb)) = onednn_form(in_avals, out_aval, lb, rb, lc, rc) {
            em.line(&format!(
                "{out} = stablehlo.custom_call @{}({}, {}) {{api_version = 4 : i32}} : ({}, {}) -> {}",
                crate::onednn::target_name(ta, tb),
                ins[0],
                ins[1],
                in_avals[0].mlir(),
                in_avals[1].mlir(),
                out_aval.mlir()
            ));
            return;
        }
    }
    if let Some((true, transpose_b)) = form.filter(|_| forms.thread_invariant) {
        untransposed_lhs_dot(em, ins, in_avals, out, out_aval, transpose_b);
        return;
    }
    let l = |v: &[usize]| v.iter().map(|a| a.to_string()).collect::<Vec<_>>().join(", ");
    let batch = if lb.is_empty() { String::new() } else { format!("batching_dims = [{}] x [{}], ", l(lb), l(rb)) };
    em.line(&format!(
        "{out} = stablehlo.dot_general {}, {}, {batch}contracting_dims = [{}] x [{}] : ({}, {}) -> {}",
        ins[0],
        ins[1],
        l(lc),
        l(rc),
        in_avals[0].mlir(),
        in_avals[1].mlir(),
        out_aval.mlir()
    ));
}

/// How XLA-lowered dots are written. The default makes every dot's bits independent of XLA's
/// thread count (`thread_invariant`, any dtype); the other forms are f32 rewrites XLA:CPU may
/// run faster (measured by `moderate bench train --dot-forms`), and a dot they rewrite stays on
/// XLA's dot under the `OneDnn` backend too.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DotForms {
    /// A dot contracting one axis of size 1 (an outer product) as a broadcast multiply: the same
    /// products, no GEMM call.
    pub outer_as_multiply: bool,
    /// A dot contracting the lhs's second-last or the rhs's last axis with that operand
    /// transposed first, so XLA's dot sees (.., m, k) x (.., k, n).
    pub canonical: bool,
    /// No dot on XLA's dot contracts its lhs's second-last axis (the (k, m) x (k, n) form of
    /// every weight gradient, k the batch): XLA:CPU keeps that form as its own `dot`, whose
    /// bits change with the thread count at many shapes (as a split of k over threads would;
    /// not traced into XLA), where it sends the (m, k) forms to YNNPACK fusions, whose bits do
    /// not. Measured: `graphs/examples/thread_bits`.
    pub thread_invariant: bool,
}

impl DotForms {
    /// Every dot as it was traced.
    pub const AS_TRACED: DotForms = DotForms { outer_as_multiply: false, canonical: false, thread_invariant: false };
    const DEFAULT: DotForms = DotForms { thread_invariant: true, ..DotForms::AS_TRACED };
}

impl Default for DotForms {
    fn default() -> Self {
        DotForms::DEFAULT
    }
}

thread_local! {
    static DOT_FORMS: Cell<DotForms> = const { Cell::new(DotForms::DEFAULT) };
}

/// Run `f` (a lowering or a compile) with dots written in `forms`; restored afterwards.
pub fn with_dot_forms<R>(forms: DotForms, f: impl FnOnce() -> R) -> R {
    crate::scoped::with_value(&DOT_FORMS, forms, f)
}

/// Writes the dot, of matmul form `(transpose_a, transpose_b)` with f32 operands, in the form
/// [`DotForms`] asks for, if it asks for one for this dot; false if it leaves the dot as it is.
fn rewritten_dot(
    em: &mut Emitter,
    ins: &[String],
    in_avals: &[Aval],
    out: &str,
    out_aval: &Aval,
    form: (bool, bool),
) -> bool {
    let forms = DOT_FORMS.with(|f| f.get());
    let (a, b) = (&in_avals[0], &in_avals[1]);
    let r = a.rank();
    let (transpose_a, transpose_b) = form;
    let (a_contract, b_contract) = (if transpose_a { r - 2 } else { r - 1 }, if transpose_b { r - 1 } else { r - 2 });
    let k = a.shape[a_contract];
    if k == 1 && forms.outer_as_multiply {
        let drop = |x: &Aval, c: usize| -> Aval {
            let shape: Vec<usize> = (0..r).filter(|&i| i != c).map(|i| x.shape[i]).collect();
            Aval::new(DType::F32, &shape)
        };
        let (a2, b2) = (drop(a, a_contract), drop(b, b_contract));
        let (ta, tb) = (em.tmp(), em.tmp());
        em.line(&format!("{ta} = stablehlo.reshape {} : ({}) -> {}", ins[0], a.mlir(), a2.mlir()));
        em.line(&format!("{tb} = stablehlo.reshape {} : ({}) -> {}", ins[1], b.mlir(), b2.mlir()));
        let (da, db) = if r == 2 { ("0", "1") } else { ("0, 1", "0, 2") };
        let (ba, bb) = (em.tmp(), em.tmp());
        em.line(&format!(
            "{ba} = stablehlo.broadcast_in_dim {ta}, dims = [{da}] : ({}) -> {}",
            a2.mlir(),
            out_aval.mlir()
        ));
        em.line(&format!(
            "{bb} = stablehlo.broadcast_in_dim {tb}, dims = [{db}] : ({}) -> {}",
            b2.mlir(),
            out_aval.mlir()
        ));
        em.line(&format!("{out} = stablehlo.multiply {ba}, {bb} : {}", out_aval.mlir()));
        return true;
    }
    if forms.canonical && (transpose_a || transpose_b) && k > 1 {
        let swap_if = |em: &mut Emitter, name: &str, x: &Aval, swap: bool| {
            if swap {
                last_two_swapped(em, name, x)
            } else {
                (name.to_string(), x.clone())
            }
        };
        let (l, la) = swap_if(em, &ins[0], a, transpose_a);
        let (rr, ra) = swap_if(em, &ins[1], b, transpose_b);
        matmul_line(em, out, (&l, &la), (&rr, &ra), out_aval, false);
        return true;
    }
    false
}

/// A dot of form (k, m) x (k, n), or (k, m) x (n, k), written without that lhs form: with the
/// lhs transposed first, or, where fewer elements move, as the transpose of B' A (B' = B^T, or
/// B itself when it is (n, k)), a dot with the (n, k) operand as its lhs. Batch axis, if any:
/// the first.
fn untransposed_lhs_dot(
    em: &mut Emitter,
    ins: &[String],
    in_avals: &[Aval],
    out: &str,
    out_aval: &Aval,
    transpose_b: bool,
) {
    let (a, b) = (&in_avals[0], &in_avals[1]);
    let r = a.rank();
    let (k, m) = (a.shape[r - 2], a.shape[r - 1]);
    let n = out_aval.shape[r - 1];
    let rhs_moved = if transpose_b { m * n } else { k * n + m * n };
    if k * m <= rhs_moved {
        let (l, la) = last_two_swapped(em, &ins[0], a);
        matmul_line(em, out, (&l, &la), (&ins[1], b), out_aval, transpose_b);
        return;
    }
    let (lhs, lhs_aval) = if transpose_b { (ins[1].clone(), b.clone()) } else { last_two_swapped(em, &ins[1], b) };
    let mut swapped_shape = out_aval.shape.clone();
    swapped_shape.swap(r - 2, r - 1);
    let swapped = Aval::new(out_aval.dtype, &swapped_shape);
    let product = em.tmp();
    matmul_line(em, &product, (&lhs, &lhs_aval), (&ins[0], a), &swapped, false);
    // The barrier keeps XLA from folding the transpose into the dot as an output layout.
    let held = em.tmp();
    em.line(&format!("{held} = stablehlo.optimization_barrier {product} : {}", swapped.mlir()));
    em.line(&format!(
        "{out} = stablehlo.transpose {held}, dims = [{}] : ({}) -> {}",
        swap_perm(r),
        swapped.mlir(),
        out_aval.mlir()
    ));
}

fn swap_perm(rank: usize) -> &'static str {
    if rank == 2 {
        "1, 0"
    } else {
        "0, 2, 1"
    }
}

/// `x` with its last two axes swapped, behind an optimization barrier: without it XLA folds the
/// transpose back into the dot that reads it, as the contracted axis.
fn last_two_swapped(em: &mut Emitter, name: &str, x: &Aval) -> (String, Aval) {
    let r = x.rank();
    let mut shape = x.shape.clone();
    shape.swap(r - 2, r - 1);
    let t = Aval::new(x.dtype, &shape);
    let (swapped, held) = (em.tmp(), em.tmp());
    em.line(&format!(
        "{swapped} = stablehlo.transpose {name}, dims = [{}] : ({}) -> {}",
        swap_perm(r),
        x.mlir(),
        t.mlir()
    ));
    em.line(&format!("{held} = stablehlo.optimization_barrier {swapped} : {}", t.mlir()));
    (held, t)
}

/// `out = l r` with the lhs contracted on its last axis and the rhs on its second-last, or on
/// its last if `transpose_b`; a rank-3 pair batched on its first axis.
fn matmul_line(
    em: &mut Emitter,
    out: &str,
    (l, la): (&str, &Aval),
    (rr, ra): (&str, &Aval),
    out_aval: &Aval,
    transpose_b: bool,
) {
    let r = la.rank();
    let batch = if r == 3 { "batching_dims = [0] x [0], " } else { "" };
    let rhs_contract = if transpose_b { r - 1 } else { r - 2 };
    em.line(&format!(
        "{out} = stablehlo.dot_general {l}, {rr}, {batch}contracting_dims = [{}] x [{rhs_contract}] : ({}, {}) -> {}",
        r - 1,
        la.mlir(),
        ra.mlir(),
        out_aval.mlir()
    ));
}
