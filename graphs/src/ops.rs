//! The user-facing op API on symbolic tensors: methods, operators and numpy-style implicit
//! broadcasting. Everything here records primitives through `Prim::bind`; no rules live here.

use crate::aval::DType;
use crate::graph::{Graph, Tensor};
use crate::primitive::{Cmp, Prim, Scalar};
use std::cell::Cell;
use std::ops;

/// The operand precision of [`Tensor::matmul`] on f32 tensors, set per thread while tracing
/// (as JAX's `default_matmul_precision`): the layers stay as they are written, and one switch
/// decides for a whole program.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum MatmulPrecision {
    /// f32 operands, f32 accumulation.
    #[default]
    F32,
    /// Operands rounded to bfloat16, products accumulated in f32, an f32 result; the backward
    /// products likewise (`prims/dot.rs`). Parameters, optimiser state and everything outside
    /// the matmuls stay f32.
    Bf16,
}

thread_local! {
    static MATMUL_PRECISION: Cell<MatmulPrecision> = const { Cell::new(MatmulPrecision::F32) };
}

/// Runs `f` (which traces) with `matmul` at `precision` on this thread, restoring the previous
/// precision afterwards, also when `f` panics.
pub fn with_matmul_precision<R>(precision: MatmulPrecision, f: impl FnOnce() -> R) -> R {
    crate::scoped::with_value(&MATMUL_PRECISION, precision, f)
}

/// The precision [`Tensor::matmul`] traces with on this thread now.
pub fn matmul_precision() -> MatmulPrecision {
    MATMUL_PRECISION.with(|p| p.get())
}

impl Graph {
    /// A scalar constant of the given dtype.
    pub fn scalar(&self, value: f64, dtype: DType) -> Tensor {
        let value = match dtype {
            DType::F32 | DType::F64 | DType::BF16 => Scalar::F(value),
            DType::Bool => Scalar::B(value != 0.0),
            _ => Scalar::I(value as i64),
        };
        Prim::Constant { dtype, value }.bind(self, &[])
    }

    /// A scalar integer constant (exact for all 64-bit values).
    pub fn scalar_int(&self, value: i64, dtype: DType) -> Tensor {
        Prim::Constant { dtype, value: Scalar::I(value) }.bind(self, &[])
    }

    /// A tensor filled with one value.
    pub fn full(&self, value: f64, dtype: DType, shape: &[usize]) -> Tensor {
        self.scalar(value, dtype).broadcast_in_dim(shape, &[])
    }

    /// Zeros of the given dtype and shape.
    pub fn zeros(&self, dtype: DType, shape: &[usize]) -> Tensor {
        self.full(0.0, dtype, shape)
    }

    /// 0, 1, 2, ... along `axis` of `shape`.
    pub fn iota(&self, dtype: DType, shape: &[usize], axis: usize) -> Tensor {
        Prim::Iota { dtype, shape: shape.to_vec(), axis }.bind(self, &[])
    }

    /// Join tensors along an axis.
    pub fn concatenate(&self, parts: &[&Tensor], axis: usize) -> Tensor {
        Prim::Concatenate { axis }.bind(self, parts)
    }
}

/// The numpy broadcast of two shapes, or None when they are incompatible.
fn broadcast_shapes(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let n = a.len().max(b.len());
    let mut out = vec![0; n];
    for i in 0..n {
        let da = if i + a.len() >= n { a[i + a.len() - n] } else { 1 };
        let db = if i + b.len() >= n { b[i + b.len() - n] } else { 1 };
        out[i] = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            return None;
        };
    }
    Some(out)
}

impl Tensor {
    fn unary(&self, prim: Prim) -> Tensor {
        prim.bind(&self.graph, &[self])
    }

    /// Apply a binary primitive after numpy-style broadcasting of both operands.
    fn binary(&self, prim: Prim, other: &Tensor) -> Tensor {
        if self.shape() == other.shape() {
            return prim.bind(&self.graph, &[self, other]);
        }
        match broadcast_shapes(self.shape(), other.shape()) {
            Some(shape) => {
                let a = self.broadcast_to(&shape);
                let b = other.broadcast_to(&shape);
                prim.bind(&self.graph, &[&a, &b])
            }
            None => {
                self.graph.fail(format!(
                    "{}: shapes {:?} and {:?} do not broadcast",
                    prim.name(),
                    self.shape(),
                    other.shape()
                ));
                self.clone()
            }
        }
    }

    /// A scalar constant of this tensor's dtype.
    pub fn lit(&self, value: f64) -> Tensor {
        self.graph.scalar(value, self.dtype())
    }

    /// Numpy-style broadcast to `shape` (trailing axes aligned).
    pub fn broadcast_to(&self, shape: &[usize]) -> Tensor {
        if self.shape() == shape {
            return self.clone();
        }
        if shape.len() < self.rank() {
            self.graph.fail(format!("broadcast_to: cannot broadcast {:?} to lower-rank {:?}", self.shape(), shape));
            return self.clone();
        }
        let off = shape.len() - self.rank();
        let dims: Vec<usize> = (0..self.rank()).map(|i| i + off).collect();
        self.broadcast_in_dim(shape, &dims)
    }

    /// `stablehlo.broadcast_in_dim`: operand axis i becomes output axis `dims[i]`.
    pub fn broadcast_in_dim(&self, shape: &[usize], dims: &[usize]) -> Tensor {
        self.unary(Prim::BroadcastInDim { shape: shape.to_vec(), dims: dims.to_vec() })
    }

    /// -self
    pub fn neg(&self) -> Tensor {
        self.unary(Prim::Neg)
    }
    /// |self|
    pub fn abs(&self) -> Tensor {
        self.unary(Prim::Abs)
    }
    /// e^self
    pub fn exp(&self) -> Tensor {
        self.unary(Prim::Exp)
    }
    /// ln self
    pub fn log(&self) -> Tensor {
        self.unary(Prim::Log)
    }
    /// ln(1 + self)
    pub fn log1p(&self) -> Tensor {
        self.unary(Prim::Log1p)
    }
    /// tanh self
    pub fn tanh(&self) -> Tensor {
        self.unary(Prim::Tanh)
    }
    /// 1 / (1 + e^-self)
    pub fn logistic(&self) -> Tensor {
        self.unary(Prim::Logistic)
    }
    /// sqrt self
    pub fn sqrt(&self) -> Tensor {
        self.unary(Prim::Sqrt)
    }
    /// 1 / sqrt self
    pub fn rsqrt(&self) -> Tensor {
        self.unary(Prim::Rsqrt)
    }
    /// cos self
    pub fn cos(&self) -> Tensor {
        self.unary(Prim::Cos)
    }
    /// sin self
    pub fn sin(&self) -> Tensor {
        self.unary(Prim::Sin)
    }
    /// Logical (bool) or bitwise (int) not.
    pub fn not(&self) -> Tensor {
        self.unary(Prim::Not)
    }
    /// Identity whose gradient is zero.
    pub fn stop_gradient(&self) -> Tensor {
        self.unary(Prim::StopGradient)
    }

    /// Elementwise maximum (broadcasting).
    pub fn maximum(&self, o: &Tensor) -> Tensor {
        self.binary(Prim::Max, o)
    }
    /// Elementwise minimum (broadcasting).
    pub fn minimum(&self, o: &Tensor) -> Tensor {
        self.binary(Prim::Min, o)
    }
    /// self^o (broadcasting).
    pub fn pow(&self, o: &Tensor) -> Tensor {
        self.binary(Prim::Pow, o)
    }
    /// Logical / bitwise and (broadcasting).
    pub fn and(&self, o: &Tensor) -> Tensor {
        self.binary(Prim::And, o)
    }
    /// Logical / bitwise or (broadcasting).
    pub fn or(&self, o: &Tensor) -> Tensor {
        self.binary(Prim::Or, o)
    }
    /// Bitwise xor (broadcasting).
    pub fn xor(&self, o: &Tensor) -> Tensor {
        self.binary(Prim::Xor, o)
    }
    /// self << o (broadcasting).
    pub fn shift_left(&self, o: &Tensor) -> Tensor {
        self.binary(Prim::ShiftLeft, o)
    }
    /// self >> o, logical (broadcasting).
    pub fn shift_right_logical(&self, o: &Tensor) -> Tensor {
        self.binary(Prim::ShiftRightLogical, o)
    }

    /// Elementwise comparison (broadcasting) -> bool.
    pub fn compare(&self, cmp: Cmp, o: &Tensor) -> Tensor {
        self.binary(Prim::Compare(cmp), o)
    }
    /// self < o
    pub fn lt(&self, o: &Tensor) -> Tensor {
        self.compare(Cmp::Lt, o)
    }
    /// self <= o
    pub fn le(&self, o: &Tensor) -> Tensor {
        self.compare(Cmp::Le, o)
    }
    /// self > o
    pub fn gt(&self, o: &Tensor) -> Tensor {
        self.compare(Cmp::Gt, o)
    }
    /// self >= o
    pub fn ge(&self, o: &Tensor) -> Tensor {
        self.compare(Cmp::Ge, o)
    }
    /// self == o
    pub fn eq(&self, o: &Tensor) -> Tensor {
        self.compare(Cmp::Eq, o)
    }

    /// `self ? on_true : on_false` with self a bool tensor (all three broadcast together).
    pub fn select(&self, on_true: &Tensor, on_false: &Tensor) -> Tensor {
        let shape =
            broadcast_shapes(self.shape(), on_true.shape()).and_then(|s| broadcast_shapes(&s, on_false.shape()));
        match shape {
            Some(s) => {
                let p = self.broadcast_to(&s);
                let a = on_true.broadcast_to(&s);
                let b = on_false.broadcast_to(&s);
                Prim::Select.bind(&self.graph, &[&p, &a, &b])
            }
            None => {
                self.graph.fail(format!(
                    "select: shapes {:?}, {:?}, {:?} do not broadcast",
                    self.shape(),
                    on_true.shape(),
                    on_false.shape()
                ));
                on_true.clone()
            }
        }
    }

    /// Clamp into [lo, hi] (scalar bounds of this tensor's dtype).
    pub fn clamp(&self, lo: f64, hi: f64) -> Tensor {
        let lo = self.lit(lo).broadcast_to(self.shape());
        let hi = self.lit(hi).broadcast_to(self.shape());
        Prim::Clamp.bind(&self.graph, &[&lo, self, &hi])
    }

    /// Clamp into [lo, hi] with tensor bounds (broadcasting to self's shape).
    pub fn clamp_t(&self, lo: &Tensor, hi: &Tensor) -> Tensor {
        let lo = lo.broadcast_to(self.shape());
        let hi = hi.broadcast_to(self.shape());
        Prim::Clamp.bind(&self.graph, &[&lo, self, &hi])
    }

    /// Same elements in a new shape (row-major).
    pub fn reshape(&self, shape: &[usize]) -> Tensor {
        if self.shape() == shape {
            return self.clone();
        }
        self.unary(Prim::Reshape { shape: shape.to_vec() })
    }

    /// Output axis i is input axis perm[i].
    pub fn transpose(&self, perm: &[usize]) -> Tensor {
        self.unary(Prim::Transpose { perm: perm.to_vec() })
    }

    /// Strided slice.
    pub fn slice(&self, start: &[usize], limit: &[usize], stride: &[usize]) -> Tensor {
        self.unary(Prim::Slice { start: start.to_vec(), limit: limit.to_vec(), stride: stride.to_vec() })
    }

    /// Slice `[start, end)` of one axis, all of the others.
    pub fn slice_axis(&self, axis: usize, start: usize, end: usize) -> Tensor {
        let mut s = vec![0; self.rank()];
        let mut l = self.shape().to_vec();
        if axis >= self.rank() {
            self.graph.fail(format!("slice_axis: axis {axis} out of range for shape {:?}", self.shape()));
            return self.clone();
        }
        s[axis] = start;
        l[axis] = end;
        self.slice(&s, &l, &vec![1; self.rank()])
    }

    /// Pad with a scalar value.
    pub fn pad(&self, value: f64, low: &[usize], high: &[usize], interior: &[usize]) -> Tensor {
        let v = self.lit(value);
        Prim::Pad { low: low.to_vec(), high: high.to_vec(), interior: interior.to_vec() }.bind(&self.graph, &[self, &v])
    }

    /// Sum over axes (removed).
    pub fn sum(&self, axes: &[usize]) -> Tensor {
        self.unary(Prim::ReduceSum { axes: axes.to_vec() })
    }
    /// Sum of all elements -> scalar.
    pub fn sum_all(&self) -> Tensor {
        self.sum(&(0..self.rank()).collect::<Vec<_>>())
    }
    /// Max over axes (removed).
    pub fn max_over(&self, axes: &[usize]) -> Tensor {
        self.unary(Prim::ReduceMax { axes: axes.to_vec() })
    }
    /// Min over axes (removed).
    pub fn min_over(&self, axes: &[usize]) -> Tensor {
        self.unary(Prim::ReduceMin { axes: axes.to_vec() })
    }

    /// `stablehlo.dot_general`.
    pub fn dot_general(
        &self,
        rhs: &Tensor,
        lhs_batch: &[usize],
        rhs_batch: &[usize],
        lhs_contract: &[usize],
        rhs_contract: &[usize],
    ) -> Tensor {
        Prim::DotGeneral {
            lhs_batch: lhs_batch.to_vec(),
            rhs_batch: rhs_batch.to_vec(),
            lhs_contract: lhs_contract.to_vec(),
            rhs_contract: rhs_contract.to_vec(),
        }
        .bind(&self.graph, &[self, rhs])
    }

    /// Matrix product over the last axis of self and the first non-batch axis of rhs.
    /// Rank 2 x rank 2: [m, k] x [k, n]. Rank 3 x rank 3: batched [s, m, k] x [s, k, n].
    /// f32 operands are rounded to bf16 first under [`MatmulPrecision::Bf16`].
    pub fn matmul(&self, rhs: &Tensor) -> Tensor {
        if matmul_precision() == MatmulPrecision::Bf16 && self.dtype() == DType::F32 && rhs.dtype() == DType::F32 {
            let (l, r) = (self.convert(DType::BF16), rhs.convert(DType::BF16));
            return with_matmul_precision(MatmulPrecision::F32, || l.matmul(&r));
        }
        match (self.rank(), rhs.rank()) {
            (2, 2) => self.dot_general(rhs, &[], &[], &[1], &[0]),
            (3, 3) => self.dot_general(rhs, &[0], &[0], &[2], &[1]),
            _ => {
                self.graph.fail(format!(
                    "matmul: expects rank 2 x 2 or 3 x 3, got {:?} x {:?}",
                    self.shape(),
                    rhs.shape()
                ));
                self.clone()
            }
        }
    }

    /// Numeric conversion.
    pub fn convert(&self, dtype: DType) -> Tensor {
        if self.dtype() == dtype {
            return self.clone();
        }
        self.unary(Prim::Convert { dtype })
    }
    /// Reinterpret bits as a same-width dtype.
    pub fn bitcast(&self, dtype: DType) -> Tensor {
        self.unary(Prim::BitcastConvert { dtype })
    }
    /// Ascending sort along an axis (not differentiable).
    pub fn sort(&self, axis: usize) -> Tensor {
        self.unary(Prim::Sort { axis })
    }
    /// Rows at i32 indices: self [N, ...], idx [K] -> [K, ...].
    pub fn gather_rows(&self, idx: &Tensor) -> Tensor {
        Prim::GatherRows.bind(&self.graph, &[self, idx])
    }
    /// Scatter-add rows of self ([K, ...]) at idx ([K]) into zeros of [rows, ...].
    pub fn scatter_add_rows(&self, idx: &Tensor, rows: usize) -> Tensor {
        Prim::ScatterAddRows { rows }.bind(&self.graph, &[self, idx])
    }
}

/// Implements an arithmetic operator for every mix of `&Tensor`, `Tensor` and `f64`.
macro_rules! arith_op {
    ($trait:ident, $method:ident, $prim:expr) => {
        impl ops::$trait<&Tensor> for &Tensor {
            type Output = Tensor;
            fn $method(self, o: &Tensor) -> Tensor {
                self.binary($prim, o)
            }
        }
        impl ops::$trait<Tensor> for Tensor {
            type Output = Tensor;
            fn $method(self, o: Tensor) -> Tensor {
                self.binary($prim, &o)
            }
        }
        impl ops::$trait<&Tensor> for Tensor {
            type Output = Tensor;
            fn $method(self, o: &Tensor) -> Tensor {
                self.binary($prim, o)
            }
        }
        impl ops::$trait<Tensor> for &Tensor {
            type Output = Tensor;
            fn $method(self, o: Tensor) -> Tensor {
                self.binary($prim, &o)
            }
        }
        impl ops::$trait<f64> for &Tensor {
            type Output = Tensor;
            fn $method(self, o: f64) -> Tensor {
                self.binary($prim, &self.lit(o))
            }
        }
        impl ops::$trait<f64> for Tensor {
            type Output = Tensor;
            fn $method(self, o: f64) -> Tensor {
                self.binary($prim, &self.lit(o))
            }
        }
        impl ops::$trait<&Tensor> for f64 {
            type Output = Tensor;
            fn $method(self, o: &Tensor) -> Tensor {
                o.lit(self).binary($prim, o)
            }
        }
        impl ops::$trait<Tensor> for f64 {
            type Output = Tensor;
            fn $method(self, o: Tensor) -> Tensor {
                o.lit(self).binary($prim, &o)
            }
        }
    };
}
arith_op!(Add, add, Prim::Add);
arith_op!(Sub, sub, Prim::Sub);
arith_op!(Mul, mul, Prim::Mul);
arith_op!(Div, div, Prim::Div);

impl ops::Neg for &Tensor {
    type Output = Tensor;
    fn neg(self) -> Tensor {
        Tensor::neg(self)
    }
}
impl ops::Neg for Tensor {
    type Output = Tensor;
    fn neg(self) -> Tensor {
        Tensor::neg(&self)
    }
}
