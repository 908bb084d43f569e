//! NumPy's default generator, bit for bit: `SeedSequence` -> `PCG64` -> `Generator.uniform`.
//!
//! Gymnasium seeds every env with `np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))`
//! and draws reset noise with `uniform`. Reproducing that exactly (rather than using some other
//! RNG with the same law) means `reset(seed)` here gives the very same initial state as
//! `env.reset(seed=seed)` in Gymnasium, so a trajectory can be checked against Gymnasium from its
//! seed alone. The algorithms follow NumPy's `bit_generator.pyx` (SeedSequence), `pcg64.h` and
//! `distributions.c`; `tests/it/parity.rs` checks them against draws NumPy itself recorded.

const POOL_SIZE: usize = 4;
const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;

/// PCG64's 128-bit LCG multiplier (`PCG_DEFAULT_MULTIPLIER_128`).
const PCG_MULT: u128 = (2_549_297_995_355_413_924u128 << 64) | 4_865_540_595_714_422_341u128;

fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut v = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    v = v.wrapping_mul(*hash_const);
    v ^ (v >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L
        .wrapping_mul(x)
        .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

/// `np.random.SeedSequence(seed).generate_state(n_words, np.uint32)` for a non-negative int seed
/// with no spawn key.
fn seed_sequence_state(seed: u64, n_words: usize) -> Vec<u32> {
    // _coerce_to_uint32_array: little-endian 32-bit words, at least one.
    let entropy: Vec<u32> = if seed < (1 << 32) {
        vec![seed as u32]
    } else {
        vec![seed as u32, (seed >> 32) as u32]
    };
    let mut pool = [0u32; POOL_SIZE];
    let mut hash_const = INIT_A;
    for (i, slot) in pool.iter_mut().enumerate() {
        *slot = hashmix(entropy.get(i).copied().unwrap_or(0), &mut hash_const);
    }
    for i_src in 0..POOL_SIZE {
        for i_dst in 0..POOL_SIZE {
            if i_src != i_dst {
                pool[i_dst] = mix(pool[i_dst], hashmix(pool[i_src], &mut hash_const));
            }
        }
    }
    for &word in entropy.iter().skip(POOL_SIZE) {
        for slot in pool.iter_mut() {
            *slot = mix(*slot, hashmix(word, &mut hash_const));
        }
    }
    let mut hash_const = INIT_B;
    (0..n_words)
        .map(|i| {
            let mut v = pool[i % POOL_SIZE] ^ hash_const;
            hash_const = hash_const.wrapping_mul(MULT_B);
            v = v.wrapping_mul(hash_const);
            v ^ (v >> XSHIFT)
        })
        .collect()
}

/// NumPy's `PCG64` bit generator (XSL-RR output on a 128-bit LCG), seeded as Gymnasium seeds it.
#[derive(Clone, Debug)]
pub struct NpRandom {
    state: u128,
    inc: u128,
}

impl NpRandom {
    /// The generator of `gymnasium.utils.seeding.np_random(seed)`.
    pub fn from_seed(seed: u64) -> Self {
        let words = seed_sequence_state(seed, 8);
        // generate_state(4, uint64) views pairs of u32 words as little-endian u64s.
        let w = |k: usize| (words[2 * k] as u64) | ((words[2 * k + 1] as u64) << 32);
        let initstate = ((w(0) as u128) << 64) | w(1) as u128;
        let initseq = ((w(2) as u128) << 64) | w(3) as u128;
        let mut rng = NpRandom {
            state: 0,
            inc: (initseq << 1) | 1,
        };
        rng.step();
        rng.state = rng.state.wrapping_add(initstate);
        rng.step();
        rng
    }

    /// The generator's whole state (state and increment, as four little-endian u64 words), so a
    /// resumed run draws exactly what an uninterrupted one would.
    pub fn to_words(&self) -> [u64; 4] {
        [
            self.state as u64,
            (self.state >> 64) as u64,
            self.inc as u64,
            (self.inc >> 64) as u64,
        ]
    }

    /// The generator [`NpRandom::to_words`] described.
    pub fn from_words(w: [u64; 4]) -> Self {
        NpRandom {
            state: (w[0] as u128) | ((w[1] as u128) << 64),
            inc: (w[2] as u128) | ((w[3] as u128) << 64),
        }
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// `next_uint64`.
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let hi = (self.state >> 64) as u64;
        let lo = self.state as u64;
        (hi ^ lo).rotate_right((self.state >> 122) as u32)
    }

    /// `next_double`: 53 random bits in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// `Generator.uniform(low, high)` with scalar bounds: `low + (high - low) * next_double`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        let range = high - low;
        low + range * self.next_f64()
    }

    /// `Generator.uniform(low, high, size=n)`.
    pub fn uniform_vec(&mut self, low: f64, high: f64, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.uniform(low, high)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_seeds_differ() {
        let mut a = NpRandom::from_seed(7);
        let mut b = NpRandom::from_seed(7);
        let mut c = NpRandom::from_seed(8);
        let xa: Vec<u64> = (0..4).map(|_| a.next_u64()).collect();
        let xb: Vec<u64> = (0..4).map(|_| b.next_u64()).collect();
        let xc: Vec<u64> = (0..4).map(|_| c.next_u64()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
    }

    #[test]
    fn state_words_round_trip() {
        let mut a = NpRandom::from_seed(3);
        a.next_u64();
        let mut b = NpRandom::from_words(a.to_words());
        assert_eq!(
            (0..5).map(|_| a.next_u64()).collect::<Vec<_>>(),
            (0..5).map(|_| b.next_u64()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn uniform_stays_in_range() {
        let mut r = NpRandom::from_seed(1);
        for _ in 0..10_000 {
            let x = r.uniform(-0.3, 0.0);
            assert!((-0.3..0.0).contains(&x), "{x}");
        }
    }
}
