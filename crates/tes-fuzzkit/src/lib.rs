//! What the stable-Rust mutation fuzzers of the parsers share (crates/tes-events/tests/fuzz.rs,
//! crates/tes-model/tests/fuzz.rs, crates/tes-runtime/tests/fuzz_load.rs): a seeded generator,
//! so every failure reproduces from its seed, and byte-level mutation of a valid input.
//! docs/robustness.md says how to run them long.

/// xorshift64*: small, fast and reproducible from its seed (not for cryptography).
pub struct Rng(pub u64);

impl Rng {
    // A generator's draw, not an iterator: it never ends.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }

    /// True one time in `k`.
    pub fn chance(&mut self, k: usize) -> bool {
        self.below(k) == 0
    }
}

/// Values that break length arithmetic.
pub const INTERESTING: &[u64] =
    &[0, 1, 2, 3, 4, 7, 8, 255, 256, 0x7fff, 0xffff, 0x7fff_ffff, 0xffff_ffff, 1 << 40, i64::MAX as u64, u64::MAX];

/// One to six byte-level mutations of `b`: bit flips, truncation, insertion, deletion, an
/// interesting little-endian u32 / u64 over a length-like field, an ASCII number (header text:
/// shapes, sizes) replaced by another, a random byte.
pub fn mutate(rng: &mut Rng, b: &mut Vec<u8>) {
    for _ in 0..1 + rng.below(6) {
        match rng.below(7) {
            0 if !b.is_empty() => {
                let k = rng.below(b.len());
                b[k] ^= 1 << rng.below(8);
            }
            1 => {
                let k = rng.below(b.len() + 1);
                b.truncate(k);
            }
            2 => {
                let k = rng.below(b.len() + 1);
                b.insert(k, rng.next() as u8);
            }
            3 if !b.is_empty() => {
                let k = rng.below(b.len());
                b.remove(k);
            }
            4 if b.len() >= 8 => {
                let v = INTERESTING[rng.below(INTERESTING.len())];
                let w = if rng.chance(2) { 4 } else { 8 };
                let k = rng.below(b.len() - w + 1);
                b[k..k + w].copy_from_slice(&v.to_le_bytes()[..w]);
            }
            5 if !b.is_empty() => {
                let k = rng.below(b.len());
                if b[k].is_ascii_digit() {
                    let n = INTERESTING[rng.below(INTERESTING.len())].to_string();
                    let end = (k..b.len()).find(|&i| !b[i].is_ascii_digit()).unwrap_or(b.len());
                    b.splice(k..end, n.bytes());
                }
            }
            _ if !b.is_empty() => {
                let k = rng.below(b.len());
                b[k] = rng.next() as u8;
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reproducible_and_in_range() {
        let (mut a, mut b) = (Rng(7), Rng(7));
        let xs: Vec<u64> = (0..100).map(|_| a.next()).collect();
        assert_eq!(xs, (0..100).map(|_| b.next()).collect::<Vec<_>>());
        assert!((0..1000).all(|_| a.below(5) < 5) && a.below(0) == 0);
        let mut v = b"hello 123 world".to_vec();
        let mut changed = 0;
        for _ in 0..50 {
            let mut w = v.clone();
            mutate(&mut a, &mut w);
            changed += (w != v) as usize;
            v = w;
        }
        assert!(changed > 25, "mutate changed only {changed} of 50 inputs");
    }
}
