//! Marks the vector levels of the machine that builds the tests (`src/cpu.rs`): tests of a
//! level this machine lacks are ignored with the reason instead of passing without running.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(tes_host_avx2)");
    println!("cargo::rustc-check-cfg=cfg(tes_host_avx512)");
    println!("cargo::rerun-if-changed=build.rs");
    // Only a native build runs its tests on the building machine.
    if std::env::var("HOST").ok() != std::env::var("TARGET").ok() {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        if avx2 {
            println!("cargo::rustc-cfg=tes_host_avx2");
            if std::is_x86_feature_detected!("avx512f") {
                println!("cargo::rustc-cfg=tes_host_avx512");
            }
        }
    }
}
