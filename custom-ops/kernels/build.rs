//! Marks the vector levels of the machine that builds the tests (`src/cpu.rs`): tests of a
//! level this machine lacks are ignored with the reason instead of passing without running.

// The same detection as the kernels use at run time.
#[allow(dead_code)]
#[path = "src/cpu.rs"]
mod cpu;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(tes_host_avx2)");
    println!("cargo::rustc-check-cfg=cfg(tes_host_avx512)");
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-changed=src/cpu.rs");
    // Only a native build runs its tests on the building machine.
    if std::env::var("HOST").ok() != std::env::var("TARGET").ok() {
        return;
    }
    let level = cpu::level();
    if level >= cpu::Level::Avx2 {
        println!("cargo::rustc-cfg=tes_host_avx2");
    }
    if level >= cpu::Level::Avx512 {
        println!("cargo::rustc-cfg=tes_host_avx512");
    }
}
