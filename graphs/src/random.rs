//! Functional PRNG: explicit keys, counter-based. A key is a u32 tensor `[..., 2]` (a leading
//! seed axis is fine); every draw hashes (key, counter) with Threefry-2x32, 20 rounds
//! (Salmon et al. 2011, "Parallel random numbers: as easy as 1, 2, 3"), built from primitives.
//! Counter-based rather than `rng_bit_generator`: a batch of keys (one per seed) draws in one
//! op, the stream of seed k does not depend on how many seeds run beside it, and nothing
//! stateful hides in the program. Discipline as in JAX: never reuse a key; `split` it.

use crate::aval::DType;
use crate::graph::Tensor;

const ROTATIONS: [u32; 8] = [13, 15, 26, 6, 17, 29, 16, 24];
const PARITY: u32 = 0x1BD1_1BDA;

/// Host reference of Threefry-2x32-20 (the graph version below must agree bit for bit).
pub fn threefry2x32_host(key: [u32; 2], ctr: [u32; 2]) -> [u32; 2] {
    let ks = [key[0], key[1], key[0] ^ key[1] ^ PARITY];
    let (mut x0, mut x1) = (ctr[0].wrapping_add(ks[0]), ctr[1].wrapping_add(ks[1]));
    for i in 0..5 {
        let rot = if i % 2 == 0 { &ROTATIONS[..4] } else { &ROTATIONS[4..] };
        for &r in rot {
            x0 = x0.wrapping_add(x1);
            x1 = x1.rotate_left(r) ^ x0;
        }
        x0 = x0.wrapping_add(ks[(i + 1) % 3]);
        x1 = x1.wrapping_add(ks[(i + 2) % 3]).wrapping_add(i as u32 + 1);
    }
    [x0, x1]
}

/// The two key words of a 64-bit seed, as the host writes them into a key tensor.
pub fn key_words(seed: u64) -> [u32; 2] {
    [(seed >> 32) as u32, seed as u32]
}

fn rotl(x: &Tensor, r: u32) -> Tensor {
    let g = x.graph();
    let left = x.shift_left(&g.scalar_int(r as i64, DType::U32));
    let right = x.shift_right_logical(&g.scalar_int(32 - r as i64, DType::U32));
    left.or(&right)
}

/// Threefry-2x32-20 on u32 tensors of one shape.
fn threefry2x32(k0: &Tensor, k1: &Tensor, c0: &Tensor, c1: &Tensor) -> (Tensor, Tensor) {
    let g = k0.graph();
    let parity = g.scalar_int(PARITY as i64, DType::U32);
    let ks = [k0.clone(), k1.clone(), k0.xor(k1).xor(&parity)];
    let mut x0 = c0 + &ks[0];
    let mut x1 = c1 + &ks[1];
    for i in 0..5 {
        let rot = if i % 2 == 0 { &ROTATIONS[..4] } else { &ROTATIONS[4..] };
        for &r in rot {
            x0 = &x0 + &x1;
            x1 = rotl(&x1, r).xor(&x0);
        }
        x0 = &x0 + &ks[(i + 1) % 3];
        x1 = &(&x1 + &ks[(i + 2) % 3]) + &g.scalar_int(i as i64 + 1, DType::U32);
    }
    (x0, x1)
}

/// Key words broadcast to `batch ++ shape`, and the flat counter over `shape`.
fn key_and_counter(key: &Tensor, shape: &[usize]) -> (Tensor, Tensor, Tensor) {
    let g = key.graph();
    let r = key.rank();
    if r == 0 || key.shape()[r - 1] != 2 || key.dtype() != DType::U32 {
        g.fail(format!("random: a key must be u32[..., 2], got {}", key.aval()));
    }
    let batch: Vec<usize> = key.shape()[..r.saturating_sub(1)].to_vec();
    let mut full = batch.clone();
    full.extend_from_slice(shape);
    let word = |i: usize| {
        let w = key.slice_axis(r - 1, i, i + 1).reshape(&batch);
        w.broadcast_in_dim(&full, &(0..batch.len()).collect::<Vec<_>>())
    };
    let n: usize = shape.iter().product();
    let ctr = g.iota(DType::U32, &[n], 0).reshape(shape);
    let ctr = ctr.broadcast_in_dim(&full, &(batch.len()..full.len()).collect::<Vec<_>>());
    (word(0), word(1), ctr)
}

/// `n` new keys from one: `[..., 2]` -> `[..., n, 2]`.
pub fn split(key: &Tensor, n: usize) -> Tensor {
    let (k0, k1, ctr) = key_and_counter(key, &[n]);
    let one = ctr.graph().scalar_int(1, DType::U32).broadcast_to(ctr.shape());
    let (y0, y1) = threefry2x32(&k0, &k1, &ctr, &one);
    let mut s = y0.shape().to_vec();
    s.push(1);
    let g = key.graph();
    g.concatenate(&[&y0.reshape(&s), &y1.reshape(&s)], s.len() - 1)
}

/// The i-th of `n` split keys: `[..., 2]` -> `[..., 2]`.
pub fn split_at(key: &Tensor, n: usize, i: usize) -> Tensor {
    let ks = split(key, n);
    let r = ks.rank();
    let mut shape = ks.shape().to_vec();
    shape.remove(r - 2);
    ks.slice_axis(r - 2, i, i + 1).reshape(&shape)
}

/// Random u32 bits of `batch ++ shape` from a key `[batch..., 2]`.
pub fn bits(key: &Tensor, shape: &[usize]) -> Tensor {
    let (k0, k1, ctr) = key_and_counter(key, shape);
    let zero = ctr.graph().scalar_int(0, DType::U32).broadcast_to(ctr.shape());
    threefry2x32(&k0, &k1, &ctr, &zero).0
}

/// Uniform floats in [0, 1) with 23 random mantissa bits.
pub fn uniform(key: &Tensor, shape: &[usize], dtype: DType) -> Tensor {
    let b = bits(key, shape);
    let g = key.graph();
    let mantissa = b.shift_right_logical(&g.scalar_int(9, DType::U32));
    let one_bits = mantissa.or(&g.scalar_int(0x3F80_0000, DType::U32));
    let f = one_bits.bitcast(DType::F32) - 1.0;
    f.convert(dtype)
}

/// Uniform floats in [lo, hi).
pub fn uniform_range(key: &Tensor, shape: &[usize], dtype: DType, lo: f64, hi: f64) -> Tensor {
    uniform(key, shape, dtype) * (hi - lo) + lo
}

/// Standard normal floats (Box-Muller on two uniform streams).
pub fn normal(key: &Tensor, shape: &[usize], dtype: DType) -> Tensor {
    let u1 = uniform(&split_at(key, 2, 0), shape, dtype);
    let u2 = uniform(&split_at(key, 2, 1), shape, dtype);
    // 1 - u1 lies in (0, 1], so the log is finite.
    let radius = ((1.0 - &u1).log() * -2.0).sqrt();
    radius * (u2 * std::f64::consts::TAU).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threefry_known_answers() {
        // Known-answer vectors of Threefry-2x32-20 (Random123's kat_vectors).
        assert_eq!(threefry2x32_host([0, 0], [0, 0]), [0x6b20_0159, 0x99ba_4efe]);
        assert_eq!(threefry2x32_host([u32::MAX, u32::MAX], [u32::MAX, u32::MAX]), [0x1cb9_96fc, 0xbb00_2be7]);
        assert_eq!(
            threefry2x32_host([0x1319_8a2e, 0x0370_7344], [0x243f_6a88, 0x85a3_08d3]),
            [0xc492_3a9c, 0x483d_f7a0]
        );
    }
}
