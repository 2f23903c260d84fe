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
#[command(after_help = concat!(
    "Prints the gains flown, the gain check ((26), (16) per vehicle, (28)), the stability check ",
    "at service.rate_hz (a vehicle 1.25x slower than the plant model) and, with [disturbance] ",
    "enabled, the gain design and its trade-off table (kθ against the estimate's authority, the ",
    "reference's limit and each vehicle's thrust headroom; gust rejection by control rate and ",
    "bandwidth). Without \"auto\" values the design is what \"auto\" everywhere would choose, ",
    "shown beside the values flown (`applied` false). docs/disturbance.md §7 states the rule.\n\n",
    "Exit status: 0 the configuration is accepted as `gcs run` accepts it (a (16) or (28) ",
    "warning on given gains included: the service flies them); 1 it is refused, with the key at ",
    "fault and why: unreadable, a value out of range, a loop the stability check refuses at its ",
    "rate, or an \"auto\" the design cannot meet (e.g. an expected_mps2 the thrust cannot cover); ",
    "2 a command-line error."
))]
pub struct GainsArgs {
    /// The flight configuration (TOML). Its "auto" values (gains.k_theta1, gains.k_theta2,
    /// disturbance.max_mps2, disturbance.model, disturbance.bandwidth_radps) are resolved as
    /// `gcs run` resolves them, and checked as given values are.
    #[arg(long)]
    pub config: PathBuf,
    /// Print the gain report as JSON, as GET /api/gains carries it (`report`, with the design's
    /// `trade_off`), instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Prints the report; exit 0 when the configuration loads as `gcs run` loads it (a (16) or (28)
/// warning on given gains included, as `gcs run` flies them), an error (exit 1) when it does not:
/// loading runs every check, the stability check at its rate included.
pub fn main(args: GainsArgs) -> anyhow::Result<Exit> {
    let mut config = Config::load(&args.config)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.config.display()))?;
    let design_error = auto::fill_trade_off(&mut config);
    let report = crate::service::gain_report(&config);
    // Loading passed this check; it is run again for its figures.
    let stable = stability::check(
        &config.gains,
        &config.graph,
        &config.models(),
        config.observer.as_ref(),
        config.rate_hz,
    )
    .map_err(|e| anyhow::anyhow!("{}: stability: {e}", args.config.display()))?;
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
        println!(
            "stability at {} Hz: ok (own loop |z| = {:.6}, {:.1} s; couplings up to {:.4} /s², \
             |z| ≤ {:.6})",
            stable.rate_hz,
            stable.own_radius,
            stable.own_time_constant_s,
            stable.mu_max_per_s2,
            stable.coupled_radius
        );
    }
    Ok(Exit::Ok)
}
