//! Gains designed for the vehicles (docs/disturbance.md §7): the designed values pass the
//! checks given values pass (the stability check at `rate_hz` for several airframes and rates,
//! (26), (16)); an expected disturbance the thrust cannot cover is refused with the reason; the
//! issue's flight — the paper's four vehicles with masses 10 % off the configuration, drags of
//! 2-4 N/(m/s) and 2 m/s of wind — in lockstep with vehicle-sim (truth), once with
//! `[disturbance] enabled = true` and its defaults and once with every value the design may
//! choose set to `"auto"`; `GET /api/gains` carrying the design and its table, which agrees with
//! what `PUT /api/gains` accepts; and the `gcs gains` command.

#[path = "support/api.rs"]
mod api_support;
mod support;

use std::process::Command;

use api_support::*;
use gcs::law::stability;
use gcs::service::events::EventKind;
use gcs::service::{checks, Config, Service, ServiceOptions};
use nalgebra::Vector3;
use serde_json::json;
use support::lockstep::LockstepFlight;
use vehicle_sim::{SimConfig, WindConfig};

type V3 = Vector3<f64>;

const V_D: [f64; 3] = [0.6, 0.0, -0.3];

/// What the simulator flies; the configuration keeps the nominal 3 kg.
const MASSES_KG: [f64; 4] = [3.3, 2.7, 3.3, 3.3];
const DRAGS_N_PER_MPS: [f64; 4] = [2.0, 2.7, 3.3, 4.0];
const WIND_NED_MPS: [f64; 3] = [2.0, 0.0, 0.0];

/// config/demo.toml (the paper's vehicles, Table I, 50 Hz) on ephemeral ports, climbing at
/// `V_D`, with `[disturbance] enabled = true` and `extra` lines in it; `replace` swaps lines of
/// the file by their key.
fn config_text(extra: &str, replace: &[(&str, &str)]) -> String {
    let mut text = String::new();
    for l in support::DEMO.lines() {
        let key = l.split('=').next().unwrap_or("").trim();
        let line = match replace.iter().find(|(k, _)| *k == key) {
            Some((k, v)) => format!("{k} = {v}"),
            None if key == "kind" => format!("kind = \"constant\"\nvelocity_mps = {V_D:?}"),
            None => l.to_string(),
        };
        text.push_str(&line);
        text.push('\n');
    }
    for i in 0..4 {
        text = text.replace(
            &format!("udpin:127.0.0.1:{}", 14540 + i),
            "udpin:127.0.0.1:0",
        );
    }
    text.push_str("\n[disturbance]\nenabled = true\n");
    text.push_str(extra);
    text
}

fn parse(text: &str) -> Config {
    let mut cfg = Config::parse(text).unwrap_or_else(|e| panic!("{e}\n{text}"));
    cfg.api = None;
    cfg
}

/// The configuration with its disturbance defaults (constant model, 3 rad/s, 1.5 m/s²) and
/// Table I's kθ.
fn defaults() -> Config {
    parse(&config_text("", &[]))
}

/// Every value the design may choose left to it.
fn designed() -> Config {
    parse(&designed_text(&[]))
}

/// The text of [`designed`] with `replace` applied as well, and `extra` lines in
/// `[disturbance]`.
fn designed_text_with(extra: &str, replace: &[(&str, &str)]) -> String {
    let mut r = vec![("k_theta1", "\"auto\""), ("k_theta2", "\"auto\"")];
    r.extend_from_slice(replace);
    config_text(
        &format!("max_mps2 = \"auto\"\nmodel = \"auto\"\nbandwidth_radps = \"auto\"\n{extra}"),
        &r,
    )
}

fn designed_text(replace: &[(&str, &str)]) -> String {
    designed_text_with("", replace)
}

/// The airframes the design is checked on: config/demo.toml's (the paper's 3 kg, 64 N),
/// vehicle-sim's quadrotor (1.5 kg, 30 N), PX4 SIH's (1 kg, 20 N) and a heavy one (8 kg, 120 N:
/// thrust-to-weight 1.53, where (16) rather than (26) binds). Mass, T_max.
const AIRFRAMES: [(&str, f64, f64); 4] = [
    ("paper", 3.0, 64.0),
    ("vehicle-sim quad", 1.5, 30.0),
    ("px4-sih", 1.0, 20.0),
    ("heavy", 8.0, 120.0),
];

fn sim(gust_std_mps: f64) -> SimConfig {
    let mut s = SimConfig::paper(4).unwrap();
    s.ready_delay_s = 0.2;
    s.wind = WindConfig {
        mean_ned_mps: WIND_NED_MPS,
        gust_std_mps,
        gust_tau_s: 2.0,
    };
    for (j, v) in s.vehicles.iter_mut().enumerate() {
        v.airframe.params.mass_kg = MASSES_KG[j];
        v.airframe.drag_n_per_mps = DRAGS_N_PER_MPS[j];
    }
    s
}

/// Truth over the last `window_s` of `t_s` law seconds: the worst pair's formation error and the
/// worst vehicle's `‖v − v_d‖`, their worst and their means; the peak thrust per vehicle; law
/// errors.
struct Flown {
    worst_formation_m: f64,
    worst_velocity_mps: f64,
    mean_formation_m: f64,
    mean_velocity_mps: f64,
    peak_thrust_n: Vec<f64>,
    law_errors: usize,
    all_in_law: bool,
}

fn fly(cfg: Config, sim_cfg: SimConfig, t_s: f64, window_s: f64) -> Flown {
    let mut f = LockstepFlight::new(cfg, sim_cfg);
    f.engage(5.0);
    let (mut wf, mut wv, mut sf, mut sv, mut n) = (0.0f64, 0.0f64, 0.0, 0.0, 0.0);
    let mut peak = vec![0.0f64; 4];
    let mut all_in = true;
    f.run_until(t_s, |f| {
        for (j, e) in f.controller.law().evals().iter().enumerate() {
            peak[j] = peak[j].max(e.thrust_n);
        }
        all_in &= f.controller.in_law().iter().all(|&x| x);
        if f.t_law_s().unwrap() < t_s - window_s {
            return;
        }
        let fe = f.formation_error_m();
        let ve = f
            .truth()
            .iter()
            .map(|t| (t.v_ned_mps - V3::from(V_D)).norm())
            .fold(0.0, f64::max);
        wf = wf.max(fe);
        wv = wv.max(ve);
        sf += fe;
        sv += ve;
        n += 1.0;
    });
    Flown {
        worst_formation_m: wf,
        worst_velocity_mps: wv,
        mean_formation_m: sf / n,
        mean_velocity_mps: sv / n,
        peak_thrust_n: peak,
        law_errors: f
            .events
            .history()
            .iter()
            .filter(|e| matches!(e.kind, EventKind::LawError { .. }))
            .count(),
        all_in_law: all_in,
    }
}

fn show(label: &str, s: &Flown) {
    eprintln!(
        "{label}: over the last window, worst formation error {:.4} m (mean {:.4}), worst velocity \
         error {:.4} m/s (mean {:.4}); peak thrust {:.1?} N",
        s.worst_formation_m,
        s.mean_formation_m,
        s.worst_velocity_mps,
        s.mean_velocity_mps,
        s.peak_thrust_n
    );
}

/// The issue's flight: with the designed gains the formation holds to 5 cm and the velocity to
/// 5 cm/s (truth, worst over the last 10 s of 90 s), where the defaults hold neither; the
/// designed values satisfy (26), (16) and the stability check, and the thrust stays within the
/// report's `T^b`.
///
/// The bound measured: the same designed configuration flown on the nominal vehicles (exact
/// masses, no drag, no wind) sits 8.1 mm off on truth, and the issue's flight within 1 mm of
/// it (measured: 0.03 mm and 0.08 mm/s). That floor is not the law's: the positions the law
/// reads are up to 12 ms apart between vehicles (vehicle-sim's telemetry phases), 12 ms × |v_d|
/// = 8.1 mm, and the error on the positions the law reads is under 1 mm. So the estimate takes the issue's
/// disturbances out to within 1 mm of a flight without them; one that saturates leaves
/// decimetres (the defaults: 0.70 m).
#[test]
fn designed_gains_hold_the_issues_flight_where_the_defaults_hold_neither() {
    let d = designed();
    let design = d.design.design.clone().expect("the autos were designed");
    eprintln!("design: {design:?}");
    let o = d.observer.unwrap();
    assert_eq!(
        (d.gains.k_theta1, d.gains.k_theta2, o.max_mps2, o.model),
        (
            design.k_theta1,
            design.k_theta2,
            design.max_mps2,
            design.model
        )
    );
    let report = gcs::service::gain_report(&d);
    assert!(report.cond26_ok, "{report}");
    assert!(report.thrust.iter().all(|t| t.ok), "{report}");
    stability::check(
        &d.gains,
        &d.graph,
        &d.models(),
        d.observer.as_ref(),
        d.rate_hz,
    )
    .unwrap_or_else(|e| panic!("{e}"));

    let base = defaults();
    assert_eq!(base.observer.unwrap().max_mps2, 1.5);
    let off = fly(base.clone(), sim(0.0), 90.0, 10.0);
    show("defaults", &off);
    let on = fly(d.clone(), sim(0.0), 90.0, 10.0);
    show("designed", &on);
    let mut nominal = SimConfig::paper(4).unwrap();
    nominal.ready_delay_s = 0.2;
    let calm = fly(d.clone(), nominal, 90.0, 10.0);
    show("designed, nominal vehicles in still air", &calm);
    assert!(
        on.worst_formation_m < 0.05 && on.worst_velocity_mps < 0.05,
        "designed: {} m, {} m/s",
        on.worst_formation_m,
        on.worst_velocity_mps
    );
    assert!(
        on.worst_formation_m < calm.worst_formation_m + 0.001
            && on.worst_velocity_mps < calm.worst_velocity_mps + 0.001,
        "designed: {} m, {} m/s against {} m, {} m/s without the disturbances",
        on.worst_formation_m,
        on.worst_velocity_mps,
        calm.worst_formation_m,
        calm.worst_velocity_mps
    );
    assert!(
        off.worst_formation_m > 0.05 && off.worst_velocity_mps > 0.05,
        "defaults: {} m, {} m/s",
        off.worst_formation_m,
        off.worst_velocity_mps
    );
    for (j, t) in report.thrust.iter().enumerate() {
        assert!(
            on.peak_thrust_n[j] <= t.thrust_bound_n,
            "uav{}: {} N above T^b = {} N",
            j + 1,
            on.peak_thrust_n[j],
            t.thrust_bound_n
        );
    }
    assert_eq!(on.law_errors, 0);
    assert!(on.all_in_law);

    // Gusts of 0.3 m/s std (2 s correlation) on top: the designed gains stay well ahead of the
    // defaults (means over the last 30 s of 90 s).
    let off_g = fly(base, sim(0.3), 90.0, 30.0);
    show("defaults in gusts", &off_g);
    let on_g = fly(d, sim(0.3), 90.0, 30.0);
    show("designed in gusts", &on_g);
    assert!(on_g.mean_formation_m < 0.5 * off_g.mean_formation_m);
    assert!(on_g.mean_velocity_mps < 0.5 * off_g.mean_velocity_mps);
    assert_eq!(on_g.law_errors, 0);
}

/// For every airframe of [`AIRFRAMES`] at 50 Hz and at 40, 100, 125 and 200 Hz, `"auto"` gives
/// values that the load accepted by the checks given values pass: the stability check at that
/// rate (`stability::check`, a vehicle 1.25x slower than the plant model), the bandwidth within
/// its model's limit at the rate, (26) and (16) as `PUT /api/gains` checks them. The same
/// numbers written into the file load to the same configuration. At 25 Hz Table I's k_β = 20
/// cannot be flown whatever the design chooses: refused with the stability check's reason.
#[test]
fn designed_values_pass_the_stability_check_at_50_hz_and_other_rates() {
    for (label, m, t) in AIRFRAMES {
        let (m, t) = (format!("{m:?}"), format!("{t:?}"));
        let mut bandwidths = Vec::new();
        for rate in [50.0, 40.0, 100.0, 125.0, 200.0] {
            let r = format!("{rate:?}");
            let text = designed_text(&[
                ("rate_hz", &r),
                ("telemetry_rate_hz", &r),
                ("mass_kg", &m),
                ("thrust_max_n", &t),
            ]);
            let cfg = Config::parse(&text)
                .unwrap_or_else(|e| panic!("{label} at {rate} Hz: refused: {e}"));
            let d = cfg.design.design.clone().expect("designed");
            let o = cfg.observer.unwrap();
            let s = stability::check(&cfg.gains, &cfg.graph, &cfg.models(), Some(&o), cfg.rate_hz)
                .unwrap_or_else(|e| panic!("{label} at {rate} Hz: {e}"));
            assert_eq!(s.rate_hz, rate);
            assert!(s.own_radius < 1.0 && s.coupled_radius < 1.0);
            assert!((s.coupled_radius - d.coupled_radius).abs() < 1e-12);
            assert!(o.bandwidth_radps <= o.model.max_bandwidth_radps(rate));
            o.validate(cfg.gains.g_mps2, rate).unwrap();
            let (limit, report) = checks::check_gains(&cfg.gains, &cfg)
                .unwrap_or_else(|e| panic!("{label} at {rate} Hz: {e:?}"));
            assert!(report.cond26_ok && report.thrust.iter().all(|t| t.ok));
            assert!((limit - d.reference_limit_mps2).abs() < 1e-9);
            assert!(d.max_mps2 > 0.0);
            eprintln!(
                "{label} at {rate} Hz: kθ = {}, max_mps2 = {:.4}, {} at {} rad/s, accel_margin \
                 {:.4}, binding {}, |z| ≤ {:.6}",
                d.k_theta1,
                d.max_mps2,
                d.model.name(),
                d.bandwidth_radps,
                d.accel_margin,
                d.binding,
                s.coupled_radius
            );
            bandwidths.push(o.bandwidth_radps);
            // "auto" is the same as writing its numbers.
            let given = Config::parse(&config_text(
                &format!(
                    "max_mps2 = {:?}\nmodel = \"{}\"\nbandwidth_radps = {:?}\n",
                    d.max_mps2,
                    d.model.name(),
                    d.bandwidth_radps
                ),
                &[
                    ("k_theta1", &format!("{:?}", d.k_theta1)),
                    ("k_theta2", &format!("{:?}", d.k_theta2)),
                    ("rate_hz", &r),
                    ("telemetry_rate_hz", &r),
                    ("mass_kg", &m),
                    ("thrust_max_n", &t),
                    ("accel_margin", &format!("{:?}", d.accel_margin)),
                ],
            ))
            .unwrap_or_else(|e| panic!("{label} at {rate} Hz, the design's numbers given: {e}"));
            assert_eq!(given.gains, cfg.gains);
            assert_eq!(given.observer, cfg.observer);
            assert_eq!(given.accel_margin, cfg.accel_margin);
        }
        // The bandwidth follows the rate's limit (the ramp model's 0.18 rate_hz) up to the cap.
        for (b, want) in bandwidths.iter().zip([9.0, 7.2, 9.0, 9.0, 9.0]) {
            assert!((b - want).abs() < 1e-9, "{label}: {bandwidths:?}");
        }
        let e = Config::parse(&designed_text(&[
            ("rate_hz", "25.0"),
            ("telemetry_rate_hz", "25.0"),
            ("mass_kg", &m),
            ("thrust_max_n", &t),
        ]))
        .unwrap_err();
        assert!(e.reason.contains("25 Hz"), "{label}: {e}");
    }
}

/// An expected disturbance is what the estimate must cover, by 25 %: on the heavy airframe
/// (8 kg, 120 N) (16) leaves 4.9 m/s² for the reference, the law's feedback and the estimate
/// together, so 1 m/s² expected is refused naming the key, the thrust that binds and the room
/// left; 0.3 is covered. A given max_mps2 below the expected one is refused too.
#[test]
fn an_expected_disturbance_the_thrust_cannot_cover_is_refused_with_the_reason() {
    let heavy = [("mass_kg", "8.0"), ("thrust_max_n", "120.0")];
    let e = Config::parse(&designed_text_with("expected_mps2 = 1.0\n", &heavy)).unwrap_err();
    eprintln!("{e}");
    assert_eq!(e.key, "disturbance.expected_mps2");
    for needle in [
        "(16) binds",
        "uav1's thrust, 120 N for 8 kg",
        "4.9000 m/s² in all",
    ] {
        assert!(e.reason.contains(needle), "no {needle:?} in {e}");
    }
    let ok = parse(&designed_text_with("expected_mps2 = 0.3\n", &heavy));
    let o = ok.observer.unwrap();
    assert!(o.max_mps2 >= 0.3 * 1.25, "{}", o.max_mps2);
    assert_eq!(ok.gains.k_theta1, ok.gains.k_theta2);
    // The paper's vehicles: (26) binds, and says so.
    let e = Config::parse(&designed_text_with("expected_mps2 = 6.0\n", &[])).unwrap_err();
    assert_eq!(e.key, "disturbance.expected_mps2");
    assert!(e.reason.contains("(26) binds"), "{e}");
    // Given values must cover what they say to expect.
    let e = Config::parse(&config_text("max_mps2 = 1.0\nexpected_mps2 = 1.2\n", &[])).unwrap_err();
    assert_eq!(e.key, "disturbance.max_mps2", "{e}");
    // `gcs gains` refuses the file with the same words.
    let dir = std::env::temp_dir().join(format!("gcs-gains-heavy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("heavy.toml");
    std::fs::write(&file, designed_text_with("expected_mps2 = 1.0\n", &heavy)).unwrap();
    let (code, out, err) = gcs(&["gains", "--config", file.to_str().unwrap()]);
    assert_eq!(code, 1, "{out}");
    assert!(
        err.contains("disturbance.expected_mps2") && err.contains("(16) binds"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `GET /api/gains` carries the design that resolved the `"auto"`s (`report.trade_off`, applied)
/// and its table; the table agrees with the service: a kθ whose row fits ((26), (16) and
/// stable) is accepted by `PUT /api/gains`, one whose row does not is refused. Without
/// `"auto"` the table is what "auto" would choose (`applied` false); without the estimate, null.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_gain_report_carries_the_design_and_its_table_agrees_with_the_service() {
    let cfg = designed();
    let want = cfg.design.design.clone().unwrap();
    let service = Service::start(
        cfg.clone(),
        ServiceOptions {
            status_lines: false,
            ..ServiceOptions::default()
        },
    )
    .await
    .expect("service starts");
    let api = serve_api(service.handle(), None).await;
    let g = api.get_ok("/api/gains").await;
    assert_eq!(keys(&g), set(&["gains", "report"]));
    let t = &g["report"]["trade_off"];
    assert_eq!(t["applied"], true, "{t}");
    assert_eq!(t["rate_hz"], 50.0);
    let d = &t["design"];
    assert_eq!(d["k_theta1"], g["gains"]["k_theta1"]);
    assert_eq!(d["k_theta2"], g["gains"]["k_theta2"]);
    assert_eq!(d["k_theta1"], want.k_theta1);
    assert_eq!(d["max_mps2"], want.max_mps2);
    assert_eq!(d["model"], "ramp");
    assert_eq!(d["bandwidth_radps"], want.bandwidth_radps);
    assert_eq!(
        d["designed"],
        json!([
            "gains.k_theta1",
            "gains.k_theta2",
            "disturbance.max_mps2",
            "disturbance.model",
            "disturbance.bandwidth_radps"
        ])
    );
    assert_eq!(g["report"]["compensation_mps2"], want.max_mps2);
    let rows = t["rows"].as_array().unwrap().clone();
    assert!(rows.len() >= 7);
    assert!(t["gusts"].as_array().unwrap().len() >= 8);
    let mut verdicts = Vec::new();
    for row in &rows {
        let k = row["k_theta"].as_f64().unwrap();
        let fits = !row["reference_limit_mps2"].is_null()
            && row["stable"] == true
            && row["thrust"]
                .as_array()
                .unwrap()
                .iter()
                .all(|t| t["ok"] == true);
        let r = api
            .put("/api/gains", &json!({"k_theta1": k, "k_theta2": k}))
            .await;
        eprintln!(
            "kθ = {k}: row fits {fits}, PUT {} {}",
            r.status, r.body["error"]["reason"]
        );
        assert_eq!(r.status.is_success(), fits, "kθ = {k}: {:?}", r.body);
        verdicts.push(fits);
    }
    assert!(verdicts.contains(&true) && verdicts.contains(&false));
    service.stop().await;

    // Given values: the table of what "auto" would choose beside them.
    let service = Service::start(
        defaults(),
        ServiceOptions {
            status_lines: false,
            ..ServiceOptions::default()
        },
    )
    .await
    .expect("service starts");
    let api = serve_api(service.handle(), None).await;
    let g = api.get_ok("/api/gains").await;
    let t = &g["report"]["trade_off"];
    assert_eq!(t["applied"], false, "{t}");
    assert_eq!(t["design"]["max_mps2"], want.max_mps2);
    assert_eq!(g["gains"]["k_theta1"], 2.0);
    service.stop().await;
}

fn gcs(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_gcs"))
        .args(args)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .output()
        .expect("gcs runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `gcs gains` prints the flown gains, the checks and the design with its table, and exits by the
/// checks: 0 for the shipped configurations and a designed one, 1 for a file it cannot read and
/// for a loop the stability check refuses, 2 for a wrong command line.
#[test]
fn gcs_gains_prints_the_design_and_exits_by_the_checks() {
    let (code, out, err) = gcs(&["gains", "--config", "config/px4-sitl.toml"]);
    assert_eq!(code, 0, "{out}\n{err}");
    for needle in [
        "gain check",
        "(16) uav1",
        "gain design at 100 Hz",
        "kθ trade-off",
        "gust rejection by control rate and bandwidth",
        "stability at 100 Hz: ok",
    ] {
        assert!(out.contains(needle), "no {needle:?} in\n{out}");
    }
    let (code, out, _) = gcs(&["gains", "--config", "config/demo.toml"]);
    assert_eq!(code, 0);
    assert!(out.contains("disturbance estimate off"), "{out}");

    let dir = std::env::temp_dir().join(format!("gcs-gains-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let auto = dir.join("auto.toml");
    std::fs::write(
        &auto,
        config_text(
            "max_mps2 = \"auto\"\n",
            &[("k_theta1", "\"auto\""), ("k_theta2", "\"auto\"")],
        ),
    )
    .unwrap();
    let (code, out, err) = gcs(&["gains", "--config", auto.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{out}\n{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let t = &v["trade_off"];
    assert_eq!(t["applied"], true, "{out}");
    let cfg = Config::load(&auto).unwrap();
    assert_eq!(t["design"]["k_theta1"], cfg.gains.k_theta1);
    assert_eq!(t["design"]["max_mps2"], cfg.observer.unwrap().max_mps2);
    assert_eq!(
        t["design"]["designed"],
        serde_json::json!(["gains.k_theta1", "gains.k_theta2", "disturbance.max_mps2"])
    );
    assert!(t["rows"].as_array().unwrap().len() >= 7);
    assert_eq!(t["gusts"][0]["rate_hz"], 25.0);

    // Every edge at 20 at 50 Hz: the stability check refuses it.
    let stiff = dir.join("stiff.toml");
    std::fs::write(&stiff, config_text("", &[("k", "20.0")])).unwrap();
    let (code, out, err) = gcs(&["gains", "--config", stiff.to_str().unwrap()]);
    assert_eq!(code, 1, "{out}");
    assert!(
        err.contains("edge: ") && err.contains("is refused at 50 Hz"),
        "{err}"
    );

    let (code, _, err) = gcs(&["gains", "--config", "no/such/file.toml"]);
    assert_eq!(code, 1);
    assert!(err.contains("no/such/file.toml"), "{err}");
    let (code, _, _) = gcs(&["gains"]);
    assert_eq!(code, 2);
    let (code, help, _) = gcs(&["gains", "--help"]);
    assert_eq!(code, 0);
    for needle in [
        "--config",
        "--json",
        "Exit status: 0",
        "expected_mps2",
        "§7",
    ] {
        assert!(help.contains(needle), "no {needle:?} in\n{help}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The ground demo's configuration as `gcs demo --scenario ground` builds it on `sim`'s vehicles
/// (designed for an expected 1 m/s², its climb's drag), the same designed for the most authority
/// (no expected disturbance), and what it flew before its gains were designed (Table I's kθ, the
/// constant model at 3 rad/s, 1.5 m/s²).
fn ground_demo(sim: &SimConfig) -> [Config; 3] {
    let origins: Vec<V3> = sim.vehicles.iter().map(|v| v.origin_ned_m).collect();
    let mut demo = gcs::cli::demo::ground_config(0, &origins).unwrap();
    demo.api = None;
    let mut most = demo.clone();
    most.design.expected_mps2 = None;
    most.design.design = None;
    gcs::service::auto::redesign(&mut most).unwrap();
    most.check_derived().unwrap();
    let mut former = demo.clone();
    former.gains.k_theta1 = 2.0;
    former.gains.k_theta2 = 2.0;
    former.observer = Some(gcs::law::ObserverConfig {
        bandwidth_radps: 3.0,
        max_mps2: 1.5,
        model: gcs::law::DisturbanceModel::Constant,
        rate_feedforward: false,
    });
    former.accel_margin = former.design.accel_margin;
    former.design = Default::default();
    former.check_derived().unwrap();
    [demo, most, former]
}

/// Worst formation error, mean climb rate and worst velocity error over law time 20..40 s, from
/// truth.
fn fly_ground(cfg: Config, sim: SimConfig) -> (f64, f64, f64) {
    let mut f = LockstepFlight::new(cfg, sim);
    f.engage(5.0);
    f.run_until(20.0, |_| {});
    let h = |f: &LockstepFlight| -f.truth().iter().map(|t| t.p_ned_m.z).sum::<f64>() / 4.0;
    let h0 = h(&f);
    let (mut fe, mut ve) = (0.0f64, 0.0f64);
    f.run_until(40.0, |f| {
        fe = fe.max(f.formation_error_m());
        ve = ve.max(f.velocity_error_mps());
    });
    (fe, (h(&f) - h0) / 20.0, ve)
}

/// The ground demo (vehicle-sim's quadrotors climbing at 1 m/s) flies gains designed for an
/// expected 1 m/s²: in its own still air it holds the formation and the climb at least as well
/// as the gains it had; in 2 m/s of wind with gusts that expectation is exceeded and its estimate
/// saturates (as the old one did, worse), where the design for the most authority holds.
#[test]
fn the_ground_demo_flies_gains_designed_for_its_quadrotors() {
    let mut flown = Vec::new();
    for wind in [
        WindConfig::default(),
        WindConfig {
            mean_ned_mps: [2.0, 0.0, 0.0],
            gust_std_mps: 0.3,
            gust_tau_s: 2.0,
        },
    ] {
        let sim = SimConfig {
            vehicles: vehicle_sim::scenario::hover(4),
            ready_delay_s: 0.2,
            wind,
            ..SimConfig::default()
        };
        let cfgs = ground_demo(&sim);
        let d = cfgs[0].design.design.as_ref().unwrap();
        assert_eq!(
            (d.k_theta1, d.model),
            (2.0, gcs::law::DisturbanceModel::Ramp)
        );
        assert!(d.max_mps2 > 1.25);
        let r: Vec<(f64, f64, f64)> = cfgs
            .into_iter()
            .map(|c| fly_ground(c, sim.clone()))
            .collect();
        for (label, x) in [
            "demo (designed, expected 1 m/s²)",
            "most authority",
            "former",
        ]
        .iter()
        .zip(&r)
        {
            eprintln!(
                "ground demo, wind {:?} m/s, gusts {} m/s, {label}: worst formation error {:.4} m, \
                 climb {:.4} m/s, worst velocity error {:.4} m/s (law time 20-40 s)",
                wind.mean_ned_mps, wind.gust_std_mps, x.0, x.1, x.2
            );
        }
        flown.push(r);
    }
    let [demo, _, former] = [flown[0][0], flown[0][1], flown[0][2]];
    assert!(
        demo.0 <= former.0 && demo.2 <= former.2,
        "{demo:?} vs {former:?}"
    );
    assert!((demo.1 - 1.0).abs() < 0.005, "climb {}", demo.1);
    let [demo, most, former] = [flown[1][0], flown[1][1], flown[1][2]];
    assert!(demo.0 < former.0 && demo.2 < former.2);
    assert!(
        most.0 < 0.5 * demo.0 && most.2 < 0.5 * demo.2,
        "{most:?} vs {demo:?}"
    );
    assert!((most.1 - 1.0).abs() < 0.01, "climb {}", most.1);
}
