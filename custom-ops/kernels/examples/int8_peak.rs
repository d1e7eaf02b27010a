//! The multiply-add peak of this CPU in fp32 and in the integer forms an int8 convolution
//! could use, register-resident (no memory traffic), on every thread of the pool: the ceiling
//! an int8 kernel can reach against the fp32 one, which docs/runtime.md ("int8") compares with
//! the frame. On AVX2 without VNNI an 8-bit product needs three instructions
//! (`vpmaddubsw` u8 x s8 -> s16 pair sums, saturating; `vpmaddwd` by ones -> s32; `vpaddd`);
//! with 16-bit values (what Winograd's transformed tiles need) two (`vpmaddwd`, `vpaddd`).
//!
//! ```text
//! cargo run --release -p tes-kernels --example int8_peak
//! ```

#[cfg(target_arch = "x86_64")]
mod peak {
    //! Written in `asm!`: with intrinsics the compiler hoists the loop-invariant products out of
    //! the loop and leaves the additions, which is not the instruction mix being measured.
    use std::arch::asm;
    use std::arch::x86_64::*;
    use std::hint::black_box;

    /// fp32: `vfmadd231ps`, 8 multiply-adds each; 10 accumulators cover the FMA latency on 2 ports.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fp32(iters: usize) -> usize {
        let (a, b) = (_mm256_set1_ps(black_box(1.000_001)), _mm256_set1_ps(black_box(0.999_999)));
        let mut c = [_mm256_setzero_ps(); 10];
        for _ in 0..iters {
            // SAFETY: registers only (`nomem`); the enclosing function enables the instructions' features.
            unsafe { asm!(
                "vfmadd231ps {c0}, {a}, {b}", "vfmadd231ps {c1}, {a}, {b}", "vfmadd231ps {c2}, {a}, {b}",
                "vfmadd231ps {c3}, {a}, {b}", "vfmadd231ps {c4}, {a}, {b}", "vfmadd231ps {c5}, {a}, {b}",
                "vfmadd231ps {c6}, {a}, {b}", "vfmadd231ps {c7}, {a}, {b}", "vfmadd231ps {c8}, {a}, {b}",
                "vfmadd231ps {c9}, {a}, {b}",
                a = in(ymm_reg) a, b = in(ymm_reg) b,
                c0 = inout(ymm_reg) c[0], c1 = inout(ymm_reg) c[1], c2 = inout(ymm_reg) c[2],
                c3 = inout(ymm_reg) c[3], c4 = inout(ymm_reg) c[4], c5 = inout(ymm_reg) c[5],
                c6 = inout(ymm_reg) c[6], c7 = inout(ymm_reg) c[7], c8 = inout(ymm_reg) c[8],
                c9 = inout(ymm_reg) c[9],
                options(nomem, nostack),
            ) };
        }
        black_box(c);
        iters * 10 * 8
    }

    /// u8 x s8: `vpmaddubsw` + `vpmaddwd` (by ones) + `vpaddd`, 32 multiply-adds per triple.
    #[target_feature(enable = "avx2")]
    pub unsafe fn u8s8(iters: usize) -> usize {
        let (a, b) = (_mm256_set1_epi8(black_box(3)), _mm256_set1_epi8(black_box(-2)));
        let ones = _mm256_set1_epi16(1);
        let mut c = [_mm256_setzero_si256(); 5];
        for _ in 0..iters {
            // SAFETY: registers only (`nomem`); the enclosing function enables the instructions' features.
            unsafe { asm!(
                "vpmaddubsw {t0}, {a}, {b}", "vpmaddubsw {t1}, {a}, {b}", "vpmaddubsw {t2}, {a}, {b}",
                "vpmaddubsw {t3}, {a}, {b}", "vpmaddubsw {t4}, {a}, {b}",
                "vpmaddwd {t0}, {t0}, {o}", "vpmaddwd {t1}, {t1}, {o}", "vpmaddwd {t2}, {t2}, {o}",
                "vpmaddwd {t3}, {t3}, {o}", "vpmaddwd {t4}, {t4}, {o}",
                "vpaddd {c0}, {c0}, {t0}", "vpaddd {c1}, {c1}, {t1}", "vpaddd {c2}, {c2}, {t2}",
                "vpaddd {c3}, {c3}, {t3}", "vpaddd {c4}, {c4}, {t4}",
                a = in(ymm_reg) a, b = in(ymm_reg) b, o = in(ymm_reg) ones,
                c0 = inout(ymm_reg) c[0], c1 = inout(ymm_reg) c[1], c2 = inout(ymm_reg) c[2],
                c3 = inout(ymm_reg) c[3], c4 = inout(ymm_reg) c[4],
                t0 = out(ymm_reg) _, t1 = out(ymm_reg) _, t2 = out(ymm_reg) _, t3 = out(ymm_reg) _,
                t4 = out(ymm_reg) _,
                options(nomem, nostack),
            ) };
        }
        black_box(c);
        iters * 5 * 32
    }

    /// s16 x s16: `vpmaddwd` + `vpaddd`, 16 multiply-adds per pair. (The same registers as
    /// [`u8s8`] without its first instruction; `asm!` takes its template and operands as
    /// literals, so the two lists are written out.)
    #[target_feature(enable = "avx2")]
    pub unsafe fn s16(iters: usize) -> usize {
        let (a, b) = (_mm256_set1_epi16(black_box(3)), _mm256_set1_epi16(black_box(-2)));
        let mut c = [_mm256_setzero_si256(); 5];
        for _ in 0..iters {
            // SAFETY: registers only (`nomem`); the enclosing function enables the instructions' features.
            unsafe { asm!(
                "vpmaddwd {t0}, {a}, {b}", "vpmaddwd {t1}, {a}, {b}", "vpmaddwd {t2}, {a}, {b}",
                "vpmaddwd {t3}, {a}, {b}", "vpmaddwd {t4}, {a}, {b}",
                "vpaddd {c0}, {c0}, {t0}", "vpaddd {c1}, {c1}, {t1}", "vpaddd {c2}, {c2}, {t2}",
                "vpaddd {c3}, {c3}, {t3}", "vpaddd {c4}, {c4}, {t4}",
                a = in(ymm_reg) a, b = in(ymm_reg) b,
                c0 = inout(ymm_reg) c[0], c1 = inout(ymm_reg) c[1], c2 = inout(ymm_reg) c[2],
                c3 = inout(ymm_reg) c[3], c4 = inout(ymm_reg) c[4],
                t0 = out(ymm_reg) _, t1 = out(ymm_reg) _, t2 = out(ymm_reg) _, t3 = out(ymm_reg) _,
                t4 = out(ymm_reg) _,
                options(nomem, nostack),
            ) };
        }
        black_box(c);
        iters * 5 * 16
    }
}

#[cfg(target_arch = "x86_64")]
fn main() {
    use rayon::prelude::*;
    use std::time::Instant;

    let threads = std::env::var("PROBE_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2);
    rayon::ThreadPoolBuilder::new().num_threads(threads).build_global().unwrap();
    if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
        println!("this CPU has no AVX2 + FMA: nothing to measure");
        return;
    }
    let vnni = is_x86_feature_detected!("avx512vnni") || is_x86_feature_detected!("avxvnni");
    type Kernel = unsafe fn(usize) -> usize;
    let kernels: [(&str, Kernel); 3] = [("fp32 FMA", peak::fp32), ("u8 x s8 (AVX2)", peak::u8s8), ("s16 x s16 (AVX2)", peak::s16)];
    let iters = 50_000_000;
    let mut rates = Vec::new();
    for (name, k) in kernels {
        let mut best = f64::MAX;
        let mut macs = 0;
        for _ in 0..5 {
            let t0 = Instant::now();
            // SAFETY: AVX2 and FMA were detected above.
            macs = (0..threads).into_par_iter().map(|_| unsafe { k(iters) }).sum::<usize>();
            best = best.min(t0.elapsed().as_secs_f64());
        }
        let rate = macs as f64 / best / 1e9;
        rates.push(rate);
        println!("{name}: {rate:.1} G multiply-adds/s on {threads} threads ({:.2}x fp32)", rate / rates[0]);
    }
    println!(
        "VNNI (AVX-512 VNNI or AVX-VNNI: vpdpbusd, one instruction per 32 u8 x s8 products): {}",
        if vnni { "present, not measured by this probe" } else { "not on this CPU: not run" }
    );
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("int8_peak measures x86-64 instructions: not run on this architecture");
}
