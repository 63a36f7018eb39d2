//! The seeded random stream behind reset noise: xoshiro256++ seeded through SplitMix64.
//!
//! Gymnasium draws reset noise from numpy's `Generator(PCG64)`; bit-matching that stream is
//! deliberately not a goal (issue 3): parity is checked from recorded states, and what must match
//! is the *distribution* and the *draw order* (qpos noise first, then qvel noise). Uniform draws
//! use numpy's formula `low + (high - low) * u` with `u` a 53-bit double in [0, 1); normal draws
//! use Box–Muller (one normal per pair of uniforms, so the stream stays simple to reason about).
//! Next: `numpy.rs` (numpy-exact arithmetic), `lib.rs` (where resets are seeded).

/// SplitMix64's increment (2^64 / golden ratio, odd).
pub const SPLITMIX64_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output function (Steele, Lea & Flood 2014): a bijection of u64 with full
/// avalanche. Public because the checkpoint checksum mixes with it too.
pub fn splitmix64_mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// SplitMix64 itself as a stream: it expands a seed into xoshiro256++'s state here, and the
/// report's bootstrap resamples with it (`moderate`'s `report/stats.rs`).
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// The stream of `seed`.
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }

    /// The next output.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(SPLITMIX64_GAMMA);
        splitmix64_mix(self.0)
    }
}

/// A small, fast, seedable generator (xoshiro256++, Blackman & Vigna 2019). Its whole state is
/// four u64s ([`Rng::state`] / [`Rng::from_state`]), so a checkpoint restores the exact stream;
/// the trainer's replay sampling and exploration use it too.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

impl Rng {
    /// A generator whose whole stream is a function of `seed`.
    pub fn new(seed: u64) -> Rng {
        // SplitMix64 expands the seed: recommended by the xoshiro authors so that nearby seeds
        // (0, 1, 2, ...) give unrelated streams.
        let mut x = SplitMix64::new(seed);
        Rng { s: [x.next_u64(), x.next_u64(), x.next_u64(), x.next_u64()] }
    }

    /// An independent stream for (`seed`, `stream`): one seed's consumers (replay sampling,
    /// exploration, ...) each get their own, so changing how many draws one makes never shifts
    /// another's.
    pub fn from_stream(seed: u64, stream: u64) -> Rng {
        let mixed = Rng::new(stream);
        Rng::new(seed ^ mixed.s[0])
    }

    /// The full state, for checkpoints.
    pub fn state(&self) -> [u64; 4] {
        self.s
    }

    /// Restores a state from [`Rng::state`]; the all-zero state (a fixed point) is an error.
    pub fn from_state(s: [u64; 4]) -> anyhow::Result<Rng> {
        if s == [0; 4] {
            anyhow::bail!("the all-zero xoshiro256++ state is invalid");
        }
        Ok(Rng { s })
    }

    /// Uniform integer in [0, n), without modulo bias (Lemire's multiply-and-reject). `n > 0`.
    pub fn below(&mut self, n: u64) -> u64 {
        assert!(n > 0, "Rng::below(0)");
        let mut m = (self.next_u64() as u128) * (n as u128);
        if (m as u64) < n {
            let threshold = n.wrapping_neg() % n;
            while (m as u64) < threshold {
                m = (self.next_u64() as u128) * (n as u128);
            }
        }
        (m >> 64) as u64
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// A double uniform in [0, 1) with 53 random bits (numpy's `random()` construction).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// One draw of U(low, high), computed as numpy's `Generator.uniform` does.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.next_f64()
    }

    /// One standard normal draw (Box–Muller, cosine branch).
    pub fn standard_normal(&mut self) -> f64 {
        // 1 - u lies in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.next_f64();
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_different_seeds_differ() {
        let (mut a, mut b, mut c) = (Rng::new(7), Rng::new(7), Rng::new(8));
        let xa: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        let xb: Vec<u64> = (0..8).map(|_| b.next_u64()).collect();
        let xc: Vec<u64> = (0..8).map(|_| c.next_u64()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
    }

    #[test]
    fn uniform_and_normal_moments() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let u: Vec<f64> = (0..n).map(|_| r.uniform(-2.0, 4.0)).collect();
        assert!(u.iter().all(|&x| (-2.0..4.0).contains(&x)));
        let mean = u.iter().sum::<f64>() / n as f64;
        let var = u.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!((mean - 1.0).abs() < 0.02, "{mean}");
        assert!((var - 3.0).abs() < 0.03, "{var}"); // (b-a)^2/12 = 3
        let z: Vec<f64> = (0..n).map(|_| r.standard_normal()).collect();
        let mean = z.iter().sum::<f64>() / n as f64;
        let var = z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
    }

    #[test]
    fn reference_values_and_state_round_trip() {
        // xoshiro256++ from state [1, 2, 3, 4]: first outputs of the reference C code.
        let mut r = Rng::from_state([1, 2, 3, 4]).unwrap();
        let first: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(first, [41943041, 58720359, 3588806011781223]);

        let mut a = Rng::new(42);
        for _ in 0..10 {
            a.next_u64();
        }
        let mut b = Rng::from_state(a.state()).unwrap();
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        assert!(Rng::from_state([0; 4]).is_err());
        assert_ne!(Rng::from_stream(1, 2).state(), Rng::from_stream(1, 3).state());
    }

    #[test]
    fn below_is_uniform_and_bounded() {
        let mut r = Rng::new(7);
        let mut counts = [0usize; 10];
        for _ in 0..100_000 {
            counts[r.below(10) as usize] += 1;
        }
        for c in counts {
            assert!((9_500..10_500).contains(&c), "{counts:?}");
        }
        assert_eq!(r.below(1), 0);
    }
}
