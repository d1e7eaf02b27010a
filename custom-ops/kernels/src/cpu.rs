//! The vector instructions this CPU has, detected once per process; every kernel picks its
//! inner loop from [`level`].
//!
//! Tests of one level's code run only on a machine that has it. The build script sets
//! `tes_host_avx2` / `tes_host_avx512` when the machine building the tests has the level, and
//! those tests are `#[ignore]`d with the reason otherwise, so a run on a CPU without AVX-512
//! lists them as not run instead of passing them.

use std::sync::OnceLock;

/// A set of vector instructions, each including the ones before.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Level {
    /// Portable Rust, no intrinsics.
    #[default]
    Scalar,
    /// AVX2 with FMA (x86-64): eight lanes.
    Avx2,
    /// AVX-512F (x86-64), with AVX2 and FMA: sixteen lanes and masks.
    Avx512,
}

/// The best level of this CPU (detected on the first call).
pub fn level() -> Level {
    static LEVEL: OnceLock<Level> = OnceLock::new();
    *LEVEL.get_or_init(detect)
}

/// Every level this CPU can run, from [`Level::Scalar`] up (for tests that compare them).
pub fn levels() -> Vec<Level> {
    [Level::Scalar, Level::Avx2, Level::Avx512].into_iter().filter(|&l| l <= level()).collect()
}

fn detect() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        if avx2 && std::is_x86_feature_detected!("avx512f") {
            return Level::Avx512;
        }
        if avx2 {
            return Level::Avx2;
        }
    }
    Level::Scalar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_are_ordered_and_include_scalar() {
        let l = levels();
        assert_eq!(l[0], Level::Scalar);
        assert_eq!(*l.last().unwrap(), level());
        assert!(l.windows(2).all(|p| p[0] < p[1]));
    }

    /// The build script's view of the machine agrees with the run-time detection (a target
    /// directory built on another CPU would mark the wrong tests not run).
    #[test]
    fn build_time_levels_match_this_cpu() {
        assert_eq!(cfg!(tes_host_avx2), level() >= Level::Avx2, "rebuild: the tests were built on another CPU");
        assert_eq!(cfg!(tes_host_avx512), level() >= Level::Avx512, "rebuild: the tests were built on another CPU");
    }

    #[test]
    #[cfg_attr(not(tes_host_avx512), ignore = "not run: this CPU has no AVX-512")]
    fn avx512_is_among_the_levels_the_tests_compare() {
        assert!(levels().contains(&Level::Avx512));
    }
}
