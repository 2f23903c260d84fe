//! `gcs gains --config FILE`: the gains a configuration flies, checked as `gcs run` checks them
//! (conditions (26), (16), (28) and the stability check at its rate), with the gain design's
//! choice and its trade-off table (docs/disturbance.md §7). Nothing is flown and nothing is
//! bound.

use std::path::PathBuf;

use clap::Args;

use super::Exit;
use crate::law::stability;
use crate::service::{auto, Config};

/// Options of `gcs gains`.
#[derive(Debug, Args)]
pub struct GainsArgs {
    /// The flight configuration (TOML). Its "auto" values (gains.k_theta1, gains.k_theta2,
    /// disturbance.max_mps2, disturbance.model, disturbance.bandwidth_radps) are resolved as
    /// `gcs run` resolves them.
    #[arg(long)]
    pub config: PathBuf,
    /// Print the gain report as JSON, as GET /api/gains carries it (`report`), instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Prints the report; exit 0 when the configuration's gains pass every check the service
/// applies (a (16) or (28) warning included, as `gcs run` flies them), 1 when the configuration
/// cannot be read or its loop fails the stability check at its rate.
pub fn main(args: GainsArgs) -> anyhow::Result<Exit> {
    let mut config = Config::load(&args.config)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.config.display()))?;
    let design_error = auto::fill_trade_off(&mut config);
    let report = crate::service::gain_report(&config);
    let stable = stability::check(
        &config.gains,
        &config.graph,
        &config.models(),
        config.observer.as_ref(),
        config.rate_hz,
    );
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: {} vehicles at {} Hz, disturbance estimate {}",
            args.config.display(),
            config.vehicles.len(),
            config.rate_hz,
            match &config.observer {
                Some(o) => format!(
                    "on ({} model at {} rad/s, max_mps2 = {:.4} m/s²)",
                    o.model.name(),
                    o.bandwidth_radps,
                    o.max_mps2
                ),
                None => "off (no trade-off: the design is for the estimate)".into(),
            }
        );
        println!(
            "flown: k_theta1 = {:.4}, k_theta2 = {:.4}, reference.accel_margin = {:.4}, reference limit \
             sup‖v̇_d‖ ≤ {:.4} m/s²",
            config.gains.k_theta1,
            config.gains.k_theta2,
            config.accel_margin,
            config.accel_limit_mps2()
        );
        if let Some(e) = &design_error {
            println!("gain design: none for this configuration: {e}");
        }
        print!("{report}");
        match &stable {
            Ok(r) => println!(
                "stability at {} Hz: ok (own loop |z| = {:.6}, {:.1} s; couplings up to {:.4} /s², \
                 |z| ≤ {:.6})",
                r.rate_hz,
                r.own_radius,
                r.own_time_constant_s,
                r.mu_max_per_s2,
                r.coupled_radius
            ),
            Err(e) => println!("stability: REFUSED: {e}"),
        }
    }
    Ok(if stable.is_ok() {
        Exit::Ok
    } else {
        Exit::Error
    })
}
