//! `vehicle-sim`: runs the simulator in the main thread until Ctrl-C or `--duration-s`.

use std::process::ExitCode;

use clap::Parser;
use vehicle_sim::cli::{origin_text, Cli};
use vehicle_sim::{shutdown, Simulator};

fn main() -> ExitCode {
    let cli = Cli::parse();
    let config = match cli.to_config() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("vehicle-sim: {e}");
            return ExitCode::from(2);
        }
    };
    shutdown::install();
    let n = config.vehicles.len();
    let result = Simulator::run_blocking(config, &shutdown::STOP, |endpoints| {
        let first = &endpoints[0];
        let last = &endpoints[n - 1];
        let ids = if usize::from(first.system_id) + n - 1 > vehicle_sim::config::SYSTEM_ID_PERIOD {
            format!(
                "system ids {}..254 then again from 1 (they repeat every 254 vehicles)",
                first.system_id
            )
        } else {
            format!("system ids {}..{}", first.system_id, last.system_id)
        };
        println!(
            "vehicle-sim: {n} vehicle(s), {ids}; onboard {}..{} -> {}..{}{}",
            first.onboard_local,
            last.onboard_local.port(),
            first.onboard_remote,
            last.onboard_remote.port(),
            match (first.gcs_local, first.gcs_remote, last.gcs_local) {
                (Some(l), Some(r), Some(ll)) => format!("; monitoring {l}..{} -> {r}", ll.port()),
                _ => String::new(),
            }
        );
        if n <= 16 {
            for e in endpoints {
                println!(
                    "  vehicle {} (sys {}): {} <-> {}, local origin {}",
                    e.index,
                    e.system_id,
                    e.onboard_local,
                    e.onboard_remote,
                    origin_text(&e.origin_ned_m)
                );
            }
        }
    });
    match result {
        Ok(report) => {
            if cli.report {
                println!("{report}");
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("vehicle-sim: {e:#}");
            ExitCode::FAILURE
        }
    }
}
