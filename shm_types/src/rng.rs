//! A small seeded pseudo-random generator for reproducible scenes, noise and fuzz inputs
//! (benchmarks, the simulator, experiments, tests). Not for anything that needs
//! unpredictability.
//!
//! Three classic algorithms are offered, each under its own constructor, because results
//! that were fingerprinted or compared across runs depend on the exact sequence a caller
//! draws: a caller keeps its algorithm and its seed.
//!
//! - [`Rng::xorshift64`]: Marsaglia's xorshift with shifts 13, 7, 17; the output is the
//!   state.
//! - [`Rng::xorshift64_star`]: xorshift with shifts 12, 25, 27; the output is the state
//!   times `0x2545_F491_4F6C_DD1D`.
//! - [`Rng::splitmix64`]: the state advances by `0x9E37_79B9_7F4A_7C15`; the output is the
//!   state through the splitmix64 finaliser.
//!
//! The constructors take the initial state as is: any seed mixing is the caller's. The
//! xorshift states must not be zero (zero stays zero).

/// The algorithm of an [`Rng`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Algorithm {
    XorShift64,
    XorShift64Star,
    SplitMix64,
}

/// A seeded generator: raw 64-bit draws, uniform and Gaussian floats.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
    algorithm: Algorithm,
    /// The second value of the last Box-Muller pair, returned by the next [`Rng::normal`].
    spare: Option<f64>,
}

impl Rng {
    const fn with(state: u64, algorithm: Algorithm) -> Self {
        Self {
            state,
            algorithm,
            spare: None,
        }
    }

    /// xorshift64 (13, 7, 17) from `state` (non-zero).
    pub const fn xorshift64(state: u64) -> Self {
        Self::with(state, Algorithm::XorShift64)
    }

    /// xorshift64* (12, 25, 27, multiplier `0x2545_F491_4F6C_DD1D`) from `state`
    /// (non-zero).
    pub const fn xorshift64_star(state: u64) -> Self {
        Self::with(state, Algorithm::XorShift64Star)
    }

    /// splitmix64 from `state`.
    pub const fn splitmix64(state: u64) -> Self {
        Self::with(state, Algorithm::SplitMix64)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        match self.algorithm {
            Algorithm::XorShift64 => {
                let mut x = self.state;
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                self.state = x;
                x
            }
            Algorithm::XorShift64Star => {
                let mut x = self.state;
                x ^= x >> 12;
                x ^= x << 25;
                x ^= x >> 27;
                self.state = x;
                x.wrapping_mul(0x2545_F491_4F6C_DD1D)
            }
            Algorithm::SplitMix64 => {
                self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = self.state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^ (z >> 31)
            }
        }
    }

    /// Uniform in [0, 1): the top 53 bits of [`Rng::next_u64`].
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi): `lo + (hi - lo) * uniform()`.
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// An index in `0..n` (`next_u64() % n`, 0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// A standard normal draw (Box-Muller: each pair of uniforms gives two draws, the
    /// second kept for the next call).
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare = Some(r * s);
        r * c
    }
}

#[cfg(test)]
mod tests {
    use super::Rng;

    /// The first draws of each algorithm are pinned: a change to any of them would change
    /// every fingerprinted or compared sequence drawn from it.
    #[test]
    fn sequences_are_pinned() {
        let draws = |mut r: Rng| [r.next_u64(), r.next_u64(), r.next_u64()];
        assert_eq!(
            draws(Rng::xorshift64(1)),
            [0x4082_2041, 0x1000_4106_0c01_1441, 0x9b1e_842f_6e86_2629]
        );
        assert_eq!(
            draws(Rng::xorshift64_star(1)),
            [
                0x47e4_ce4b_896c_dd1d,
                0xabcf_a6a8_e079_651d,
                0xb9d1_0d8f_eb73_1f57
            ]
        );
        // splitmix64 from 0: the reference implementation's first outputs.
        assert_eq!(
            draws(Rng::splitmix64(0)),
            [
                0xe220_a839_7b1d_cdaf,
                0x6e78_9e6a_a1b9_65f4,
                0x06c4_5d18_8009_454f
            ]
        );
    }

    #[test]
    fn floats_stay_in_range_and_normals_are_standard() {
        let mut r = Rng::splitmix64(7);
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..100_000 {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            let x = r.range(-2.0, 3.0);
            assert!((-2.0..3.0).contains(&x));
            assert!(r.below(5) < 5);
            let g = r.normal();
            s1 += g;
            s2 += g * g;
        }
        assert_eq!(r.below(0), 0);
        assert!((s1 / 1e5).abs() < 0.01 && (s2 / 1e5 - 1.0).abs() < 0.02);
    }
}
