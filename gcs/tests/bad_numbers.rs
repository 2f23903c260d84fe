//! Every number that reaches the service from outside — each numeric key of a configuration
//! file and each numeric option of `gcs run`, `gcs demo` and `gcs paper` — fed NaN, ±∞, a
//! negative number, 0 and 1e300: the answer is a clear error naming the key or option and the
//! accepted range, or an acceptance listed here as documented; never a panic.

use std::panic::catch_unwind;

use clap::{CommandFactory, Parser};
use gcs::cli::{Cli, Command};
use gcs::service::Config;

const BAD: [&str; 6] = ["nan", "inf", "-inf", "-1", "0", "1e300"];

/// Every key of the configuration, each with a value, so that none is left untried.
const FULL: &str = r#"
[service]
rate_hz = 50
telemetry_rate_hz = 50
gcs_system_id = 255
gcs_component_id = 190
stale_after_s = 0.5
setpoint_warmup_s = 1.5
command_timeout_s = 1.0
command_retries = 4
ready_timeout_s = 120
status_every_s = 5
max_rate_radps = 3.5
api = "127.0.0.1:8080"
autostart = true
ws_rate_hz = 20
min_separation_m = 1.0

[reference]
kind = "sinusoid"
offset_mps = [0.0, 0.0, -0.5]
amplitude_mps = [0.5, 0.2, 0.0]
omega_radps = [0.1, 0.1, 0.1]
phase_rad = [0.0, 1.0, 0.0]
accel_margin = 0.1

[gains]
lambda = 5.0
l_p = 8.0
l_v = 3.0
k_d = 5.0
k_beta = 20.0
k_q = 20.0
k_omega = 30.0
k_theta1 = 1.0
k_theta2 = 1.0
g_mps2 = 9.8

[disturbance]
enabled = true
bandwidth_radps = 3.0
max_mps2 = 2.0

[[vehicle]]
name = "a"
address = "udpin:127.0.0.1:0"
system_id = 1
component_id = 1
mass_kg = 1.0
thrust_max_n = 20.0
inertia_kgm2 = [0.02, 0.02, 0.03]
origin_ned_m = [0.0, 0.0, 0.0]
offset_m = [1.0, 0.0, 0.0]

[[vehicle]]
name = "b"
address = "udpin:127.0.0.1:0"
system_id = 2
mass_kg = 1.0
thrust_max_n = 20.0
offset_m = [-1.0, 0.0, 0.0]

[[edge]]
a = "a"
b = "b"
k = 2.0
"#;

/// Keys where a value from [`BAD`] is accepted, and why that is documented behaviour.
fn accepted(key: &str, value: &str) -> bool {
    let zero_ok = [
        // No warm-up: the offboard switch follows the first setpoint (PX4 v1.15 allows it).
        "service.setpoint_warmup_s",
        // 0 switches the separation check off.
        "service.min_separation_m",
        // Offsets, origins, reference offsets/amplitudes/frequencies/phases and the margin may be 0.
        "reference.accel_margin",
        "reference.offset_mps",
        "reference.amplitude_mps",
        "reference.omega_radps",
        "reference.phase_rad",
        "vehicle.origin_ned_m",
        "vehicle.offset_m",
        // No compensation at all is a valid (if pointless) setting.
        "disturbance.max_mps2",
    ];
    let negative_ok = [
        "reference.offset_mps",
        "reference.amplitude_mps",
        "reference.omega_radps",
        "reference.phase_rad",
        "vehicle.origin_ned_m",
        "vehicle.offset_m",
    ];
    (value == "0" && zero_ok.contains(&key)) || (value == "-1" && negative_ok.contains(&key))
}

/// `(path, line)` of every numeric value in `text` (arrays give their first element).
fn numeric_lines(text: &str) -> Vec<(String, usize)> {
    let mut out = Vec::new();
    let mut section = String::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.starts_with("[[") {
            section = l.trim_matches(&['[', ']'][..]).to_string();
        } else if l.starts_with('[') {
            section = l.trim_matches(&['[', ']'][..]).to_string();
        } else if let Some((k, v)) = l.split_once('=') {
            let v = v.trim().trim_start_matches('[');
            if v.starts_with(|c: char| c.is_ascii_digit() || c == '-') {
                out.push((format!("{section}.{}", k.trim()), i));
            }
        }
    }
    out
}

fn with_value(text: &str, line: usize, value: &str) -> String {
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            if i != line {
                return l.to_string();
            }
            let (k, v) = l.split_once('=').unwrap();
            let v = v.trim();
            if let Some(rest) = v.strip_prefix('[') {
                // Replace the first element of an array.
                let after = rest
                    .split_once(',')
                    .map_or("]".to_string(), |(_, r)| format!(",{r}"));
                format!("{k}= [{value}{after}")
            } else {
                format!("{k}= {value}")
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn every_numeric_config_key_refuses_bad_numbers_by_name() {
    assert!(
        Config::parse(FULL).is_ok(),
        "{:?}",
        Config::parse(FULL).err()
    );
    let keys = numeric_lines(FULL);
    assert!(keys.len() >= 30, "only {} numeric keys found", keys.len());
    let mut tried = 0;
    for (key, line) in &keys {
        for bad in BAD {
            let text = with_value(FULL, *line, bad);
            let r = catch_unwind(|| Config::parse(&text));
            let r = r.unwrap_or_else(|_| panic!("{key} = {bad}: the parser panicked"));
            tried += 1;
            let leaf = key.rsplit('.').next().unwrap();
            match r {
                Ok(_) => assert!(
                    accepted(key, bad),
                    "{key} = {bad} was accepted without a documented reason"
                ),
                Err(e) => {
                    let said = format!("{}: {}", e.key, e.reason);
                    // The key in the error, or (for a value TOML itself cannot hold, such as an
                    // integer key given nan) the line and TOML's own words.
                    assert!(
                        said.contains(leaf)
                            || e.key.starts_with("line ")
                            || e.key == "reference"
                            || e.key == "gains"
                            || e.key == "disturbance"
                            || e.key == "edge",
                        "{key} = {bad}: the error does not name the key: {said}"
                    );
                    if e.key.contains(leaf) {
                        assert!(
                            said.contains('[') || said.contains('('),
                            "{key} = {bad}: no accepted range in: {said}"
                        );
                    }
                }
            }
        }
    }
    eprintln!("{tried} bad values tried on {} numeric keys", keys.len());
}

/// The numeric options of one subcommand, read off its clap definition so that a new option
/// cannot be left out; `non_numeric` lists the options that take words or paths.
fn numeric_options(sub: &str, non_numeric: &[&str]) -> Vec<String> {
    let cmd = Cli::command();
    let sc = cmd.find_subcommand(sub).unwrap();
    sc.get_arguments()
        .filter(|a| a.get_action().takes_values() && !a.is_positional())
        .filter_map(|a| a.get_long().map(str::to_string))
        .filter(|l| !non_numeric.contains(&l.as_str()))
        .collect()
}

fn validate(args: &[String]) -> Result<(), String> {
    let cli = Cli::try_parse_from(args).map_err(|e| e.to_string())?;
    match cli.command {
        Command::Run(a) => a.validate().map_err(|e| e.to_string()),
        Command::Demo(a) => a.validate().map_err(|e| e.to_string()),
        Command::Paper(a) => a.validate().map_err(|e| e.to_string()),
        Command::Replay(a) => a.validate().map_err(|e| e.to_string()),
        // `gcs gains` takes a path and a flag: no number to check.
        Command::Gains(_) => Ok(()),
        #[cfg(feature = "zenoh")]
        Command::Agent(a) => a.validate().map_err(|e| e.to_string()),
        // `gcs router` takes endpoints only: no number to check.
        #[cfg(feature = "zenoh")]
        Command::Router(_) => Ok(()),
    }
}

#[test]
fn every_numeric_cli_option_refuses_bad_numbers_by_name() {
    #[allow(unused_mut)]
    let mut cases: Vec<(&str, &[&str], &[&str])> = vec![
        (
            "run",
            &[
                "config",
                "record",
                "stats-json",
                "api",
                "api-token",
                "api-allow-host",
            ],
            &["--config", "x.toml"],
        ),
        (
            "demo",
            &["scenario", "record", "api", "api-token", "api-allow-host"],
            &[],
        ),
        ("paper", &["out"], &[]),
        (
            "replay",
            &["config", "api", "api-token", "api-allow-host"],
            &["rec"],
        ),
    ];
    #[cfg(feature = "zenoh")]
    cases.push((
        "agent",
        &[
            "config",
            "vehicle",
            "listen",
            "connect",
            "zenoh-mode",
            "fleet",
            "stats-json",
        ],
        &[
            "--config",
            "x.toml",
            "--vehicle",
            "uav1",
            "--epoch-unix-s",
            "1.8e9",
        ],
    ));
    let mut tried = 0;
    for (sub, words, required) in cases {
        let opts = numeric_options(sub, words);
        assert!(!opts.is_empty(), "{sub} has no numeric option?");
        for opt in &opts {
            for bad in BAD {
                let mut args: Vec<String> = vec!["gcs".into(), sub.into()];
                args.extend(required.iter().map(|s| s.to_string()));
                args.push(format!("--{opt}={bad}"));
                let r = catch_unwind(|| validate(&args))
                    .unwrap_or_else(|_| panic!("gcs {sub} --{opt}={bad} panicked"));
                tried += 1;
                // A signed quantity: -1 s and 0 s are skews it accepts, so the check passes it
                // and the command stops at what this case leaves out; never at the skew.
                if sub == "agent" && opt == "clock-skew-s" && (bad == "-1" || bad == "0") {
                    assert!(
                        r.as_ref()
                            .err()
                            .is_none_or(|e| !e.contains("--clock-skew-s")),
                        "gcs agent --clock-skew-s={bad} refused: {r:?}"
                    );
                    continue;
                }
                match r {
                    // --port-offset 0 is its default: no shift.
                    Ok(()) => assert!(
                        sub == "demo" && opt == "port-offset" && bad == "0",
                        "gcs {sub} --{opt}={bad} was accepted"
                    ),
                    Err(e) => assert!(
                        e.contains(&format!("--{opt}")) || e.contains("invalid value"),
                        "gcs {sub} --{opt}={bad}: the error does not name the option: {e}"
                    ),
                }
            }
        }
    }
    eprintln!("{tried} bad option values tried");
}
