//! `gcs paper`: the Section VII scenario closed offline in torque mode, with its time series,
//! figures and summary. Deterministic: one thread, no randomness, fixed step.
//!
//! Layout: [`closed_loop`] integrates plant and law together; [`plots`] draws Fig. 1 and Fig. 2;
//! this file runs the scenario, keeps the samples and writes the CSV and the summary.

pub mod closed_loop;
pub mod plots;

use std::fmt;
use std::io::Write;
use std::path::Path;

use nalgebra::Vector3;

use crate::law::{GainReport, LawError};
pub use closed_loop::{measure, table_i, ClosedLoop, Scenario};

type V3 = Vector3<f64>;

/// How to run the scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct PaperOptions {
    pub duration_s: f64,
    pub dt_s: f64,
    /// Interval between recorded samples (CSV rows, figure points), s.
    pub sample_dt_s: f64,
}

impl Default for PaperOptions {
    fn default() -> Self {
        Self {
            duration_s: 60.0,
            dt_s: 1e-3,
            sample_dt_s: 1e-2,
        }
    }
}

/// One vehicle at one recorded instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSample {
    pub p_m: V3,
    /// True velocity, from the plant: for the record, never given to the law.
    pub v_mps: V3,
    /// `[w, x, y, z]`.
    pub q_wxyz: [f64; 4],
    pub w_radps: V3,
    pub thrust_n: f64,
    pub tau_nm: V3,
    pub f_mps2: V3,
    pub theta: V3,
    pub theta_dot: V3,
    pub psi: V3,
    pub xi_hat: V3,
    pub u: V3,
}

/// A recorded instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub t_s: f64,
    pub v_d_mps: V3,
    pub vehicles: Vec<VehicleSample>,
    pub formation_error_m: f64,
}

/// Per-vehicle figures of the summary.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleSummary {
    pub name: String,
    pub final_velocity_error_mps: f64,
    /// From this time on `‖v_j − v_d‖ < 1e-2` (None if it is above at the end).
    pub below_1e2_from_s: Option<f64>,
    pub below_1e3_from_s: Option<f64>,
    pub peak_thrust_n: f64,
    pub peak_f_mps2: f64,
    pub peak_tau_nm: f64,
}

/// What `gcs paper` prints.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub duration_s: f64,
    pub dt_s: f64,
    pub vehicles: Vec<VehicleSummary>,
    pub final_formation_error_m: f64,
    pub formation_below_1e3_from_s: Option<f64>,
    pub peak_formation_error_m: f64,
    pub peak_formation_error_at_s: f64,
    /// Bound (15), m/s².
    pub f_bound_mps2: f64,
    /// `T^b` of (16), N.
    pub thrust_bound_n: f64,
    pub gains: GainReport,
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct PaperRun {
    pub samples: Vec<Sample>,
    pub summary: Summary,
}

/// Tracks the last instant a signal was at or above a threshold.
#[derive(Debug, Clone, Copy, Default)]
struct Settling {
    last_above_s: Option<f64>,
}

impl Settling {
    fn update(&mut self, t_s: f64, value: f64, threshold: f64) {
        if value >= threshold || value.is_nan() {
            self.last_above_s = Some(t_s);
        }
    }

    /// The time from which the signal stayed below, if it is below at the end.
    fn below_from(&self, end_s: f64, end_value: f64, threshold: f64) -> Option<f64> {
        (end_value < threshold).then(|| self.last_above_s.map_or(0.0, |t| t.min(end_s)))
    }
}

/// Runs the scenario; `progress` is called with the fraction done, a hundred times at most.
pub fn run(
    scenario: Scenario,
    opts: &PaperOptions,
    mut progress: impl FnMut(f64),
) -> Result<PaperRun, LawError> {
    let names = scenario.graph.names().to_vec();
    let delta_d = scenario.reference.sup_accel_mps2();
    let vehicles_for_report: Vec<(String, f64, f64)> = names
        .iter()
        .zip(&scenario.vehicles)
        .map(|(n, v)| (n.clone(), v.mass_kg, v.thrust_max_n))
        .collect();
    let gains = GainReport::new(&scenario.gains, delta_d, &vehicles_for_report);
    let mut cl = ClosedLoop::new(scenario)?;
    let n = cl.plants.len();
    let steps = (opts.duration_s / opts.dt_s).round() as u64;
    let sample_every = ((opts.sample_dt_s / opts.dt_s).round() as u64).max(1);
    let mut samples = Vec::with_capacity((steps / sample_every + 2) as usize);
    let mut s2 = vec![Settling::default(); n];
    let mut s3 = vec![Settling::default(); n];
    let mut sf = Settling::default();
    let (mut peak_fe, mut peak_fe_t) = (0.0, 0.0);
    let progress_every = (steps / 100).max(1);
    for step in 0..=steps {
        let t = cl.t_s;
        let fe = cl.formation_error_m();
        if fe > peak_fe {
            peak_fe = fe;
            peak_fe_t = t;
        }
        sf.update(t, fe, 1e-3);
        let v_d = cl.reference.sample(t).v;
        for j in 0..n {
            let ve = (cl.plants[j].v_mps - v_d).norm();
            s2[j].update(t, ve, 1e-2);
            s3[j].update(t, ve, 1e-3);
        }
        let due = step % sample_every == 0;
        if step == steps {
            samples.push(record(&mut cl)?);
            break;
        }
        // A sample's outputs are those the step's first RK4 stage computes at that very state,
        // so recording costs no extra evaluation.
        let before = due.then(|| (cl.plants.clone(), cl.ctrl.clone(), t, fe));
        cl.step(opts.dt_s)?;
        if let Some((plants, ctrl, t0, fe0)) = before {
            samples.push(make_sample(&cl, t0, fe0, &plants, &ctrl, &cl.start_outputs));
        }
        if step % progress_every == 0 {
            progress(step as f64 / steps as f64);
        }
    }
    progress(1.0);
    let end = cl.t_s;
    let vehicles = (0..n)
        .map(|j| {
            let ve = cl.velocity_error_mps(j);
            VehicleSummary {
                name: names[j].clone(),
                final_velocity_error_mps: ve,
                below_1e2_from_s: s2[j].below_from(end, ve, 1e-2),
                below_1e3_from_s: s3[j].below_from(end, ve, 1e-3),
                peak_thrust_n: cl.peaks.thrust_n[j],
                peak_f_mps2: cl.peaks.f_norm_mps2[j],
                peak_tau_nm: cl.peaks.tau_norm_nm[j],
            }
        })
        .collect();
    let fe_end = cl.formation_error_m();
    let g = cl.law.gains();
    let summary = Summary {
        duration_s: end,
        dt_s: opts.dt_s,
        vehicles,
        final_formation_error_m: fe_end,
        formation_below_1e3_from_s: sf.below_from(end, fe_end, 1e-3),
        peak_formation_error_m: peak_fe,
        peak_formation_error_at_s: peak_fe_t,
        f_bound_mps2: crate::law::translational::f_bound(delta_d, g.k_theta1, g.k_theta2),
        thrust_bound_n: gains
            .thrust
            .iter()
            .map(|t| t.thrust_bound_n)
            .fold(0.0, f64::max),
        gains,
    };
    Ok(PaperRun { samples, summary })
}

/// The outputs the law gave at a state: thrust, torque and `F` per vehicle.
type Outputs = [(f64, V3, V3)];

/// A sample of the state `cl` is in now, evaluating the law for its outputs.
fn record(cl: &mut ClosedLoop) -> Result<Sample, LawError> {
    let (plants, ctrl, t_s, fe) = (
        cl.plants.clone(),
        cl.ctrl.clone(),
        cl.t_s,
        cl.formation_error_m(),
    );
    let outputs: Vec<(f64, V3, V3)> = cl
        .evaluate_now()?
        .iter()
        .map(|e| (e.thrust_n, e.tau, e.f))
        .collect();
    Ok(make_sample(cl, t_s, fe, &plants, &ctrl, &outputs))
}

fn make_sample(
    cl: &ClosedLoop,
    t_s: f64,
    formation_error_m: f64,
    plants: &[vehicle_sim::model::RigidBodyState],
    ctrl: &[crate::law::CtrlState],
    outputs: &Outputs,
) -> Sample {
    let vehicles = plants
        .iter()
        .zip(ctrl)
        .zip(outputs)
        .map(|((p, c), &(thrust_n, tau_nm, f_mps2))| VehicleSample {
            p_m: p.p_m,
            v_mps: p.v_mps,
            q_wxyz: [p.q.w, p.q.i, p.q.j, p.q.k],
            w_radps: p.w_radps,
            thrust_n,
            tau_nm,
            f_mps2,
            theta: c.theta,
            theta_dot: c.theta_dot,
            psi: c.psi,
            xi_hat: c.xi_hat,
            u: c.u,
        })
        .collect();
    Sample {
        t_s,
        v_d_mps: cl.reference.sample(t_s).v,
        vehicles,
        formation_error_m,
    }
}

/// Writes the time series: one row per sample, every vehicle's plant and controller state.
pub fn write_csv(path: &Path, names: &[String], samples: &[Sample]) -> std::io::Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut header = vec!["t_s".to_string()];
    header.extend(["vd_x_mps", "vd_y_mps", "vd_z_mps", "formation_error_m"].map(String::from));
    let groups: [(&str, &[&str]); 12] = [
        ("p", &["x_m", "y_m", "z_m"]),
        ("v_true", &["x_mps", "y_mps", "z_mps"]),
        ("q", &["w", "x", "y", "z"]),
        ("omega", &["x_radps", "y_radps", "z_radps"]),
        ("thrust", &["n"]),
        ("tau", &["x_nm", "y_nm", "z_nm"]),
        ("F", &["x_mps2", "y_mps2", "z_mps2"]),
        ("theta", &["x", "y", "z"]),
        ("theta_dot", &["x", "y", "z"]),
        ("psi", &["x", "y", "z"]),
        ("xi_hat", &["x", "y", "z"]),
        ("u", &["x", "y", "z"]),
    ];
    for name in names {
        for (g, comps) in groups {
            for c in comps {
                header.push(format!("{name}_{g}_{c}"));
            }
        }
    }
    writeln!(w, "{}", header.join(","))?;
    let mut line = String::new();
    for s in samples {
        line.clear();
        push(&mut line, &[s.t_s]);
        push(&mut line, s.v_d_mps.as_slice());
        push(&mut line, &[s.formation_error_m]);
        for v in &s.vehicles {
            for part in [
                v.p_m.as_slice(),
                v.v_mps.as_slice(),
                &v.q_wxyz,
                v.w_radps.as_slice(),
            ] {
                push(&mut line, part);
            }
            push(&mut line, &[v.thrust_n]);
            for part in [
                &v.tau_nm,
                &v.f_mps2,
                &v.theta,
                &v.theta_dot,
                &v.psi,
                &v.xi_hat,
                &v.u,
            ] {
                push(&mut line, part.as_slice());
            }
        }
        writeln!(w, "{line}")?;
    }
    w.flush()
}

fn push(line: &mut String, xs: &[f64]) {
    use std::fmt::Write as _;
    for x in xs {
        if !line.is_empty() {
            line.push(',');
        }
        let _ = write!(line, "{x}");
    }
}

fn opt_s(x: Option<f64>) -> String {
    x.map_or_else(|| "never".to_string(), |t| format!("{t:.3} s"))
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "paper scenario (Section VII, Table I): {:.1} s at dt = {} s, torque mode",
            self.duration_s, self.dt_s
        )?;
        writeln!(
            f,
            "{:<6} {:>14} {:>14} {:>14} {:>10} {:>14} {:>12}",
            "vehicle", "final‖v−v_d‖", "<1e-2 from", "<1e-3 from", "peak T", "peak ‖F‖", "peak ‖τ‖"
        )?;
        for v in &self.vehicles {
            writeln!(
                f,
                "{:<7} {:>11.3e} m/s {:>14} {:>14} {:>8.2} N {:>9.3} m/s² {:>9.1} N·m",
                v.name,
                v.final_velocity_error_mps,
                opt_s(v.below_1e2_from_s),
                opt_s(v.below_1e3_from_s),
                v.peak_thrust_n,
                v.peak_f_mps2,
                v.peak_tau_nm
            )?;
        }
        writeln!(
            f,
            "bounds: ‖F‖ ≤ {:.3} m/s² (15), T ≤ T^b = {:.2} N (16)",
            self.f_bound_mps2, self.thrust_bound_n
        )?;
        writeln!(
            f,
            "formation error max‖p_j − p_k − δ_jk‖: {:.3e} m at the end, below 1e-3 from {}, peak {:.3} m at t = {:.2} s",
            self.final_formation_error_m,
            opt_s(self.formation_below_1e3_from_s),
            self.peak_formation_error_m,
            self.peak_formation_error_at_s
        )?;
        write!(f, "{}", self.gains)
    }
}
