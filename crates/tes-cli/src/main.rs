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
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result: anyhow::Result<()> = match cli.command {
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
