//! numpy-exact arithmetic: the few reductions whose rounding decides bit-parity with Gymnasium.
//!
//! A reward is only *exactly* Gymnasium's if its floating-point operations happen in numpy's
//! order. numpy's `sum` of a contiguous float64 array is a pairwise sum with an 8-way unrolled
//! base case (`pairwise_sum_DOUBLE` in numpy's `loops_utils.h`); `np.linalg.norm` of a 2-vector is
//! `sqrt(dot(x, x))`, and the BLAS `ddot` on x86-64 with FMA fuses the second product. These were
//! checked against numpy 2 in the fixture venv (random arrays of length 1..500, exact equality).
//! Next: `tasks/` (where these are used).

/// `np.sum(a)` for a contiguous float64 array, bit for bit.
pub fn sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &x in a {
            res += x;
        }
        res
    } else if n <= 128 {
        let mut r = [0.0f64; 8];
        r.copy_from_slice(&a[..8]);
        let mut i = 8;
        while i < n - n % 8 {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += a[i];
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        sum(&a[..n2]) + sum(&a[n2..])
    }
}

/// `np.sum(np.square(a))`, bit for bit (squares are exact-rounded products, then [`sum`]).
pub fn sum_sq(a: &[f64]) -> f64 {
    let sq: Vec<f64> = a.iter().map(|x| x * x).collect();
    sum(&sq)
}

/// `np.linalg.norm([x, y], ord=2)` as computed on an FMA-capable x86-64 (OpenBLAS `ddot`):
/// `sqrt(fma(y, y, x * x))`. `f64::mul_add` is a correctly rounded fused multiply-add everywhere.
pub fn norm2(x: f64, y: f64) -> f64 {
    y.mul_add(y, x * x).sqrt()
}

/// `a % b` for numpy float64 scalars (`npy_divmod`): the result takes the sign of `b`.
pub fn remainder(a: f64, b: f64) -> f64 {
    let m = a % b; // C fmod
    if m != 0.0 {
        if (b < 0.0) != (m < 0.0) {
            m + b
        } else {
            m
        }
    } else {
        0.0f64.copysign(b)
    }
}

/// `np.clip(x, lo, hi)` for one element.
pub fn clip(x: f64, lo: f64, hi: f64) -> f64 {
    // numpy's clip is min(max(x, lo), hi) and propagates NaN; f64::clamp panics on lo > hi.
    if x.is_nan() {
        x
    } else if x < lo {
        lo
    } else if x > hi {
        hi
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairwise_sum_differs_from_naive_where_numpy_does() {
        // 1e16 + 1 + 1 + ... : naive left-to-right loses every 1, the 8-way unroll keeps some.
        let mut a = vec![1.0; 16];
        a[0] = 1e16;
        let naive: f64 = a.iter().fold(0.0, |s, x| s + x);
        assert_eq!(naive, 1e16);
        assert_eq!(sum(&a), 1e16 + 14.0); // np.sum(a) - 1e16 == 14.0
        assert_eq!(sum(&[]), 0.0);
        assert_eq!(sum(&[1.5, 2.0]), 3.5);
    }

    #[test]
    fn remainder_takes_the_divisor_sign() {
        let two_pi = 2.0 * std::f64::consts::PI;
        assert_eq!(remainder(-1.0, two_pi), -1.0 + two_pi);
        assert_eq!(remainder(1.0, two_pi), 1.0);
        assert_eq!(remainder(-1.0, -3.0), -1.0);
        assert!(remainder(0.0, two_pi).is_sign_positive());
    }

    #[test]
    fn clip_keeps_nan_and_bounds() {
        assert_eq!(clip(5.0, -1.0, 1.0), 1.0);
        assert_eq!(clip(-5.0, -1.0, 1.0), -1.0);
        assert!(clip(f64::NAN, -1.0, 1.0).is_nan());
    }
}
