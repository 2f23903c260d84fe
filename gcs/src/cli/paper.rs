//! `gcs paper`: reproduce Section VII of the paper offline and write its figures and data.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;

use super::check;
use crate::paper::{self, plots, PaperOptions};
use crate::service::config::Range;

/// Options of `gcs paper`.
#[derive(Debug, Args)]
pub struct PaperArgs {
    /// Directory for the CSV time series and the figures (created if missing).
    #[arg(long, default_value = "out/paper")]
    pub out: PathBuf,
    /// Simulated duration, s, in (0, 1e5].
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Integration step (RK4, plant and controller together), s, in [1e-6, 0.1].
    #[arg(long, default_value_t = 1e-3)]
    pub dt: f64,
    /// Interval between recorded samples (CSV rows, figure points), s, in [--dt, --duration].
    #[arg(long, default_value_t = 1e-2)]
    pub sample_dt: f64,
    /// Skip the figures (CSV and summary only).
    #[arg(long)]
    pub no_figures: bool,
}

impl PaperArgs {
    /// Range-checks every number before anything runs: the run's length, its step, and the
    /// number of steps and samples they imply (which bound its time and memory).
    pub fn validate(&self) -> anyhow::Result<()> {
        check("--duration", self.duration, Range::above(0.0, 1e5))?;
        check("--dt", self.dt, Range::closed(1e-6, 0.1))?;
        check(
            "--sample-dt",
            self.sample_dt,
            Range::closed(self.dt, self.duration.max(self.dt)),
        )?;
        if self.dt > self.duration {
            bail!(
                "--dt ({}) is longer than --duration ({})",
                self.dt,
                self.duration
            );
        }
        let steps = self.duration / self.dt;
        if steps > 1e9 {
            bail!("--duration / --dt = {steps:.3e} steps; at most 1e9 are accepted");
        }
        let samples = self.duration / self.sample_dt;
        if samples > 1e7 {
            bail!(
                "--duration / --sample-dt = {samples:.3e} samples; at most 1e7 are kept in memory"
            );
        }
        Ok(())
    }
}

pub fn main(args: PaperArgs) -> anyhow::Result<()> {
    args.validate()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let opts = PaperOptions {
        duration_s: args.duration,
        dt_s: args.dt,
        sample_dt_s: args.sample_dt,
    };
    let scenario = paper::table_i();
    let names = scenario.graph.names().to_vec();
    let tty = std::io::stderr().is_terminal();
    let mut last_decile = -1;
    let started = Instant::now();
    let run = paper::run(scenario, &opts, |frac| {
        let pct = (frac * 100.0).round() as i64;
        if tty {
            eprint!(
                "\rsimulating {:>5.1} s of {:.1} s [{pct:>3}%]",
                frac * opts.duration_s,
                opts.duration_s
            );
            let _ = std::io::stderr().flush();
        } else if pct / 10 > last_decile {
            last_decile = pct / 10;
            eprintln!("simulating: {pct}%");
        }
    })
    .context("the paper run failed")?;
    let sim_wall = started.elapsed();
    if tty {
        eprintln!();
    }
    let csv = args.out.join("paper_timeseries.csv");
    paper::write_csv(&csv, &names, &run.samples)
        .with_context(|| format!("writing {}", csv.display()))?;
    println!("{}", run.summary);
    println!(
        "simulated {:.1} s in {:.3} s wall ({} steps)",
        run.summary.duration_s,
        sim_wall.as_secs_f64(),
        (opts.duration_s / opts.dt_s).round()
    );
    println!("time series: {}", csv.display());
    if !args.no_figures {
        let figs = plots::write_figures(&args.out, &names, &run.samples)
            .map_err(|e| anyhow::anyhow!("drawing the figures: {e}"))?;
        for f in figs {
            println!("figure: {}", f.display());
        }
    }
    Ok(())
}
