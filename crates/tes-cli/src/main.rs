//! `tes`: convert, inspect, run, evaluate, benchmark and check TES model packages.
//!
//! Each subcommand lives in `cmd/<name>.rs` with its own clap `Args` and a `run` function;
//! this file only dispatches and maps errors to a readable message and a non-zero exit.

use clap::{Parser, Subcommand};

mod cmd;

#[derive(Parser)]
#[command(name = "tes", version, about = "Temporal event stereo: dense disparity from a stereo pair of event cameras")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check an exported ONNX graph, cut it at its custom ops and write a model package
    Convert(cmd::convert::ConvertArgs),
    /// Show a package's (or an ONNX graph's) plan, tensors, op counts, parameters and FLOPs
    Inspect(cmd::inspect::InspectArgs),
    /// Score disparity against ground truth (DSEC / MVSEC metrics) or check a DSEC submission
    Eval(cmd::eval::EvalArgs),
    /// Run a package over a voxel-grid sequence or event recording: disparity PNGs (x256)
    Run(cmd::run::RunArgs),
    /// Voxel grids of an event recording, as `tes run` feeds them: a .npy / .safetensors sequence
    Voxelize(cmd::voxelize::VoxelizeArgs),
    /// Latency per subgraph and custom op, FPS and peak memory; PyTorch and onnxruntime-Python too
    Bench(cmd::bench::BenchArgs),
    /// The package's golden clip through ort and tract, split and fused, against torch
    Conformance(cmd::conformance::ConformanceArgs),
    /// The shipped model on a built-in synthetic sequence: colour disparity beside ground truth, metrics, FPS
    Demo(cmd::demo::DemoArgs),
}

/// A reader that closes the pipe early (`tes inspect --json PKG | head`) ends `tes` quietly, as
/// it ends `cat`: Rust's runtime ignores SIGPIPE, so every later `println!` would panic on the
/// EPIPE error instead.
fn default_sigpipe() {
    // SAFETY: restores the default disposition of one signal before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> std::process::ExitCode {
    // First, before any thread exists: SIGINT / SIGTERM then remove unfinished outputs.
    if let Err(e) = tes_staging::install_interrupt_cleanup() {
        eprintln!("warning: {e}");
    }
    default_sigpipe();
    let cli = Cli::parse();
    let result: anyhow::Result<()> = match cli.command {
        Command::Convert(a) => cmd::convert::run(a),
        Command::Inspect(a) => cmd::inspect::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Run(a) => cmd::run::run(a),
        Command::Voxelize(a) => cmd::voxelize::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Conformance(a) => cmd::conformance::run(a),
        Command::Demo(a) => cmd::demo::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // `{e:#}`, less causes a message already ends with (typed errors that print their source).
            let mut msg = e.to_string();
            for cause in e.chain().skip(1) {
                let c = cause.to_string();
                if !msg.ends_with(&c) {
                    msg.push_str(": ");
                    msg.push_str(&c);
                }
            }
            eprintln!("error: {msg}");
            std::process::ExitCode::FAILURE
        }
    }
}
