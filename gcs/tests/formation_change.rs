//! Formation changes in flight (lockstep with the simulator, simulated clock): the offsets blend
//! along the septic smoothstep and the law flies the blend itself (`v_dj = v_d + δ̇_j`), so the
//! error against the moving offsets stays near zero during the transition and the thrust within
//! its bound; a step change of the same offsets shows the transient the blend avoids; a change
//! that would bring two vehicles too close is refused with the pair named, and changes nothing.

mod support;

use gcs::plan::preset_offsets;
use gcs::plan::presets::Preset;
use gcs::service::handle::{ErrorKind, FormationChangeSpec};
use nalgebra::Vector3;
use support::demo_config_ephemeral;
use support::lockstep::LockstepFlight;
use vehicle_sim::SimConfig;

type V3 = Vector3<f64>;

fn converged_paper_flight() -> LockstepFlight {
    let mut sim = SimConfig::paper(4).unwrap();
    sim.ready_delay_s = 0.2;
    let mut f = LockstepFlight::new(demo_config_ephemeral(), sim);
    f.engage(5.0);
    f.run_until(25.0, |_| {});
    assert!(
        f.formation_error_m() < 0.03,
        "not converged: {}",
        f.formation_error_m()
    );
    f
}

fn change(f: &mut LockstepFlight, to: Vec<V3>, transition_s: Option<f64>, force: bool) -> f64 {
    let answer = f
        .controller
        .set_formation(FormationChangeSpec {
            offsets_m: Some(to),
            edges: None,
            transition_s,
            force,
            assignment: None,
        })
        .expect("formation change accepted");
    answer.transition_s
}

/// `T^b` of (16) per vehicle for the service's gain check.
fn thrust_bounds(f: &LockstepFlight) -> Vec<f64> {
    gcs::service::gain_report(&f.cfg)
        .thrust
        .iter()
        .map(|t| t.thrust_bound_n)
        .collect()
}

/// Flies a change and returns (worst error during the blend, error at its end + 10 s, peak thrust
/// per vehicle).
fn fly_change(f: &mut LockstepFlight, duration_s: f64) -> (f64, f64, Vec<f64>) {
    let t0 = f.t_law_s().unwrap();
    let mut worst: f64 = 0.0;
    let mut peak = vec![0.0f64; 4];
    f.run_until(t0 + duration_s + 10.0, |f| {
        if f.t_law_s().unwrap() <= t0 + duration_s + 1.0 {
            worst = worst.max(f.formation_error_m());
        }
        for (j, e) in f.controller.law().evals().iter().enumerate() {
            peak[j] = peak[j].max(e.thrust_n);
        }
    });
    (worst, f.formation_error_m(), peak)
}

#[test]
fn square_to_line_and_back_keeps_the_formation_on_the_moving_offsets() {
    let mut f = converged_paper_flight();
    let square = f.controller.plan().offsets.target().to_vec();
    let (line, slots) = preset_offsets(Preset::Line, &square, Some(3.0));
    let mut seen: Vec<usize> = slots.clone();
    seen.sort();
    assert_eq!(seen, vec![0, 1, 2, 3]);
    let d1 = change(&mut f, line.clone(), None, false);
    let (during, after, peak) = fly_change(&mut f, d1);
    eprintln!("square → line over {d1:.1} s: error during {during:.4} m, 10 s after {after:.4} m, peak thrust {peak:.2?} N");
    let bounds = thrust_bounds(&f);
    for j in 0..4 {
        assert!(
            peak[j] <= bounds[j],
            "uav{}: thrust {} N above T^b {} N",
            j + 1,
            peak[j],
            bounds[j]
        );
    }
    assert!(
        during < 0.1,
        "error against the moving offsets {during} m during the blend"
    );
    assert!(after < 0.02, "error {after} m after the blend");
    // The vehicles really are in the line, relative to each other.
    let t = f.truth();
    for j in 0..4 {
        let rel = t[j].p_ned_m - t[0].p_ned_m - (line[j] - line[0]);
        assert!(
            rel.norm() < 0.02,
            "uav{} off its slot by {} m",
            j + 1,
            rel.norm()
        );
    }
    let d2 = change(&mut f, square.clone(), None, false);
    let (during2, after2, _) = fly_change(&mut f, d2);
    eprintln!("line → square over {d2:.1} s: error during {during2:.4} m, after {after2:.4} m");
    assert!(
        during2 < 0.1 && after2 < 0.02,
        "{during2} m during, {after2} m after"
    );
}

#[test]
fn a_step_change_shows_the_transient_that_the_blend_avoids() {
    let mut f = converged_paper_flight();
    let square = f.controller.plan().offsets.target().to_vec();
    let (line, _) = preset_offsets(Preset::Line, &square, Some(3.0));
    // Refused while flying unless forced.
    let e = f
        .controller
        .set_formation(FormationChangeSpec {
            offsets_m: Some(line.clone()),
            edges: None,
            transition_s: Some(0.0),
            force: false,
            assignment: None,
        })
        .unwrap_err();
    assert_eq!(e.kind, ErrorKind::Conflict, "{e}");
    change(&mut f, line, Some(0.0), true);
    let (during, _, _) = fly_change(&mut f, 5.0);
    eprintln!("step square → line: error peaks at {during:.3} m");
    assert!(
        during > 1.0,
        "a step of several metres must show as a transient, saw {during} m"
    );
}

#[test]
fn a_change_that_brings_two_vehicles_too_close_is_refused_and_changes_nothing() {
    let mut f = converged_paper_flight();
    let before = f.controller.formation_state();
    let mut swapped = f.controller.plan().offsets.target().to_vec();
    // uav1 and uav2 swap corners along one side: their straight paths meet half-way.
    swapped.swap(0, 1);
    let e = f
        .controller
        .set_formation(FormationChangeSpec {
            offsets_m: Some(swapped),
            edges: None,
            transition_s: None,
            force: false,
            assignment: None,
        })
        .unwrap_err();
    assert_eq!(e.kind, ErrorKind::Unprocessable);
    assert!(
        e.reason.contains("uav1")
            && e.reason.contains("uav2")
            && e.reason.contains("min_separation_m"),
        "{e}"
    );
    assert_eq!(f.controller.formation_state(), before);
    // The formation keeps flying as before.
    let t = f.t_law_s().unwrap();
    f.run_until(t + 2.0, |_| {});
    assert!(f.formation_error_m() < 0.03);
}
