//! The `gcs` binary: parses the command line and hands over to `gcs::cli`.

use clap::{Parser, Subcommand};

/// Velocity-free formation flight over MAVLink: the law of "Formation Control of VTOL UAVs
/// Without Linear-Velocity Measurements" as a ground-control service. It reads only position
/// (LOCAL_POSITION_NED x, y, z) and attitude (ATTITUDE_QUATERNION) and sends body-rate + thrust
/// setpoints (SET_ATTITUDE_TARGET).
#[derive(Debug, Parser)]
#[command(name = "gcs", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Fly the formation of a configuration file over MAVLink (PX4 SITL, vehicles, vehicle-sim).
    Run(gcs::cli::run::RunArgs),
    /// Start the bundled simulator and the service together, nothing to edit.
    Demo(gcs::cli::demo::DemoArgs),
    /// Reproduce the paper's Section VII offline (torque mode, Table I): CSV, Fig. 1, Fig. 2 and a
    /// summary.
    Paper(gcs::cli::paper::PaperArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(args) => gcs::cli::run::main(args),
        Command::Demo(args) => gcs::cli::demo::main(args),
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
