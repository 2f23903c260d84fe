//! The `gcs` binary: parses the command line and hands over to `gcs::cli`.

use clap::{Parser, Subcommand};

/// Velocity-free formation flight over MAVLink: the law of "Formation Control of VTOL UAVs
/// Without Linear-Velocity Measurements" as a ground-control service.
#[derive(Debug, Parser)]
#[command(name = "gcs", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Reproduce the paper's Section VII offline (torque mode, Table I): CSV, Fig. 1, Fig. 2 and a
    /// summary.
    Paper(gcs::cli::paper::PaperArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Paper(args) => gcs::cli::paper::main(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
