//! Every number a run takes, fed the values that break naive code (NaN, inf, -inf, a negative
//! number, 0, 1e300): each numeric option of the `vehicle-sim` command line (enumerated from its
//! clap definition, so that a new option cannot be left out) and each numeric key of scenario
//! files (enumerated from the documented example file). Each value must be refused with a message
//! that names the option or key and the accepted range, or be accepted where accepting it is
//! documented; an accepted configuration must then run (in lockstep, no sockets) without a panic.

use std::panic::{catch_unwind, AssertUnwindSafe};

use clap::{CommandFactory, Parser};
use vehicle_sim::cli::Cli;
use vehicle_sim::lockstep::Lockstep;
use vehicle_sim::params::PARAMS;
use vehicle_sim::scenario::parse_file;
use vehicle_sim::SimConfig;

/// The probe values, as written on a command line and in TOML.
const PROBES: [(&str, &str); 6] = [
    ("NaN", "nan"),
    ("inf", "inf"),
    ("-inf", "-inf"),
    ("-1", "-1.0"),
    ("0", "0"),
    ("1e300", "1e300"),
];

/// A numeric option: how its value is written (`{}` is the probe) and which probes its help text
/// documents as accepted (0 = "off" or "none", a negative wind component, ...).
struct NumericOption {
    long: &'static str,
    value: &'static str,
    accepts: &'static [&'static str],
}

const fn opt(long: &'static str, accepts: &'static [&'static str]) -> NumericOption {
    NumericOption {
        long,
        value: "{}",
        accepts,
    }
}

const NONE: &[&str] = &[];
const ZERO: &[&str] = &["0"];
const ZERO_AND_NEGATIVE: &[&str] = &["-1", "0"];

const NUMERIC_OPTIONS: &[NumericOption] = &[
    opt("vehicles", NONE),
    opt("physics-hz", NONE),
    opt("speed", NONE),
    opt("duration-s", NONE),
    opt("ready-delay-s", ZERO),
    opt("telemetry-hz", ZERO),
    opt("gcs-telemetry-hz", ZERO),
    opt("sys-status-hz", ZERO),
    opt("extended-sys-state-hz", ZERO),
    opt("home-position-hz", ZERO),
    opt("port-offset", ZERO),
    opt("onboard-local-base", ZERO),
    opt("onboard-remote-base", NONE),
    opt("gcs-local-base", ZERO),
    opt("gcs-port", NONE),
    opt("system-id-base", NONE),
    opt("velocity-noise-std-mps", ZERO),
    opt("position-noise-std-m", ZERO),
    opt("position-drift-std-m", ZERO),
    opt("position-drift-down-std-m", ZERO),
    opt("position-drift-tau-s", NONE),
    opt("attitude-noise-std-rad", ZERO),
    opt("rate-noise-std-radps", ZERO),
    opt("up-loss", ZERO),
    opt("up-latency-s", ZERO),
    opt("up-jitter-s", ZERO),
    opt("up-duplicate", ZERO),
    opt("down-loss", ZERO),
    opt("down-latency-s", ZERO),
    opt("down-jitter-s", ZERO),
    opt("down-duplicate", ZERO),
    NumericOption {
        long: "link-cut",
        value: "{}@1+1",
        accepts: ZERO,
    },
    NumericOption {
        long: "link-cut",
        value: "0@{}+1",
        accepts: ZERO,
    },
    NumericOption {
        long: "link-cut",
        value: "0@1+{}",
        accepts: NONE,
    },
    NumericOption {
        long: "nan-attitude",
        value: "{}@1+1",
        accepts: ZERO,
    },
    NumericOption {
        long: "nan-attitude",
        value: "0@{}+1",
        accepts: ZERO,
    },
    NumericOption {
        long: "nan-attitude",
        value: "0@1+{}",
        accepts: NONE,
    },
    NumericOption {
        long: "wind-ned-mps",
        value: "{},0,0",
        accepts: ZERO_AND_NEGATIVE,
    },
    NumericOption {
        long: "wind-ned-mps",
        value: "0,0,{}",
        accepts: ZERO_AND_NEGATIVE,
    },
    opt("gust-std-mps", ZERO),
    opt("gust-tau-s", NONE),
    opt("drag-n-per-mps", ZERO),
    opt("truth-log-every", NONE),
    opt("status-period-s", ZERO),
    opt("status-max-vehicles", ZERO),
    opt("seed", ZERO),
    opt("grid-vehicles", NONE),
    opt("grid-first", ZERO),
];

/// Options that take a value that is not a number.
const OTHER_VALUED_OPTIONS: &[&str] = &[
    "scenario",
    "airframe",
    "bind-ip",
    "remote-ip",
    "local-origin",
    "velocity-fields",
    "truth-log",
    "signing-key-dir",
    "signing-key-file",
];

/// `--param NAME=VALUE` is numeric too, once per parameter (see the test below).
const PARAM_OPTION: &str = "param";

/// Runs an accepted configuration for a simulated second and a half, in lockstep.
fn fly_briefly(cfg: SimConfig, what: &str) {
    let mut sim = Lockstep::new(cfg).unwrap_or_else(|e| panic!("{what}: accepted but {e}"));
    let mut datagrams = 0usize;
    while sim.t_s() < 1.5 {
        sim.step();
        sim.drain_outgoing(|_, _| datagrams += 1);
    }
    assert!(
        sim.truth()
            .iter()
            .all(|t| t.p_ned_m.iter().all(|x| x.is_finite())),
        "{what}: the truth became non-finite"
    );
}

/// Parses and validates `args`; returns the config or the error text, and catches a panic.
fn outcome(args: &[String]) -> Result<Result<SimConfig, String>, String> {
    let mut full = vec!["vehicle-sim".to_string()];
    full.extend_from_slice(args);
    catch_unwind(AssertUnwindSafe(|| match Cli::try_parse_from(&full) {
        Err(e) => Err(e.to_string()),
        Ok(cli) => cli.to_config(),
    }))
    .map_err(|_| format!("{args:?} panicked"))
}

fn states_a_range(message: &str) -> bool {
    message.contains('[') || message.contains("..=") || message.contains("(0,")
}

#[test]
fn the_tables_name_every_option_that_takes_a_value_and_nothing_else() {
    let cmd = Cli::command();
    let mut valued: Vec<String> = cmd
        .get_arguments()
        .filter(|a| a.get_action().takes_values())
        .filter_map(|a| a.get_long().map(str::to_string))
        .collect();
    valued.sort();
    let mut listed: Vec<String> = NUMERIC_OPTIONS
        .iter()
        .map(|o| o.long.to_string())
        .chain(OTHER_VALUED_OPTIONS.iter().map(|s| s.to_string()))
        .chain([PARAM_OPTION.to_string()])
        .collect();
    listed.sort();
    listed.dedup();
    assert_eq!(
        valued, listed,
        "every option with a value must be classified here, and only those"
    );
}

#[test]
fn every_numeric_option_refuses_bad_values_by_name_or_accepts_as_documented() {
    for o in NUMERIC_OPTIONS {
        for (probe, _) in PROBES {
            let arg = format!("--{}={}", o.long, o.value.replace("{}", probe));
            let what = arg.clone();
            let result = outcome(&[arg]).unwrap_or_else(|p| panic!("{p}"));
            let documented = o.accepts.contains(&probe);
            match result {
                Ok(cfg) => {
                    assert!(
                        documented,
                        "{what} was accepted, but that is not documented"
                    );
                    fly_briefly(cfg, &what);
                }
                Err(e) => {
                    assert!(!documented, "{what} is documented as accepted but: {e}");
                    assert!(
                        e.contains(&format!("--{}", o.long)) && states_a_range(&e),
                        "{what}: the error must name the option and the accepted range: {e}"
                    );
                }
            }
        }
    }
}

#[test]
fn every_parameter_given_with_param_is_checked_against_its_range() {
    for def in PARAMS {
        for (probe, _) in PROBES {
            let arg = format!("--param={}={probe}", def.name);
            let value: f64 = probe.parse().unwrap();
            let in_range = !def.read_only && value >= def.min && value <= def.max;
            match outcome(std::slice::from_ref(&arg)).unwrap_or_else(|p| panic!("{p}")) {
                Ok(cfg) => {
                    assert!(
                        in_range,
                        "{arg} was accepted outside [{}, {}]",
                        def.min, def.max
                    );
                    fly_briefly(cfg, &arg);
                }
                Err(e) => {
                    assert!(!in_range, "{arg} is in range but: {e}");
                    assert!(e.contains("--param") && e.contains(def.name), "{arg}: {e}");
                    if !def.read_only {
                        assert!(states_a_range(&e), "{arg}: {e}");
                    }
                }
            }
        }
    }
}

/// Where a scenario key lives and which probes its documentation accepts.
struct Key {
    name: &'static str,
    table: Table,
    /// An array key takes the probe in its first element.
    array: bool,
    accepts: &'static [&'static str],
}

#[derive(Clone, Copy)]
enum Table {
    Defaults,
    Vehicle,
    Wind,
    Fault,
}

const fn key(name: &'static str, table: Table, accepts: &'static [&'static str]) -> Key {
    Key {
        name,
        table,
        array: false,
        accepts,
    }
}

const fn key3(name: &'static str, table: Table, accepts: &'static [&'static str]) -> Key {
    Key {
        name,
        table,
        array: true,
        accepts,
    }
}

const NUMERIC_KEYS: &[Key] = &[
    key("mass_kg", Table::Defaults, NONE),
    key3("inertia_kgm2", Table::Defaults, NONE),
    key("thrust_max_n", Table::Defaults, NONE),
    key3("torque_max_nm", Table::Defaults, NONE),
    key("motor_tau_s", Table::Defaults, ZERO),
    key("drag_n_per_mps", Table::Defaults, ZERO),
    key("angular_drag_nm_per_radps", Table::Defaults, ZERO),
    key("ground_z_m", Table::Defaults, ZERO_AND_NEGATIVE),
    key("gravity_mps2", Table::Defaults, ZERO),
    key3("rate_p", Table::Defaults, ZERO),
    key3("rate_i", Table::Defaults, ZERO),
    key3("rate_d", Table::Defaults, ZERO),
    key3("rate_ff", Table::Defaults, ZERO),
    key3("position_ned_m", Table::Vehicle, ZERO_AND_NEGATIVE),
    key3("velocity_ned_mps", Table::Vehicle, ZERO_AND_NEGATIVE),
    key("yaw_deg", Table::Vehicle, ZERO_AND_NEGATIVE),
    key3("rates_radps", Table::Vehicle, ZERO_AND_NEGATIVE),
    key3("origin_ned_m", Table::Vehicle, ZERO_AND_NEGATIVE),
    key3("mean_ned_mps", Table::Wind, ZERO_AND_NEGATIVE),
    key("gust_std_mps", Table::Wind, ZERO),
    key("gust_tau_s", Table::Wind, NONE),
    key("vehicle", Table::Fault, ZERO),
    key("at_s", Table::Fault, ZERO),
    key("duration_s", Table::Fault, NONE),
];

/// Keys of scenario files whose values are not numbers.
const OTHER_KEYS: &[&str] = &[
    "local_origin",
    "airframe",
    "ground",
    "frozen_until_offboard",
    "armed",
    "mode",
    "kind",
];

/// A one-vehicle scenario with a wind and a fault, `line` added to `table`.
fn scenario_with(table: Table, line: &str) -> String {
    let pick = |t: Table| {
        if std::mem::discriminant(&t) == std::mem::discriminant(&table) {
            line
        } else {
            ""
        }
    };
    let position = if line.starts_with("position_ned_m") {
        ""
    } else {
        "position_ned_m = [0.0, 0.0, 0.0]"
    };
    let fault_defaults: String = ["vehicle = 0", "at_s = 1.0", "duration_s = 1.0"]
        .iter()
        .filter(|l| !line.starts_with(l.split(' ').next().unwrap()))
        .map(|l| format!("{l}\n"))
        .collect();
    format!(
        "[defaults]\n{}\n[[vehicle]]\n{position}\n{}\n[wind]\n{}\n[[fault]]\nkind = \"link_cut\"\n{fault_defaults}{}\n",
        pick(Table::Defaults),
        pick(Table::Vehicle),
        pick(Table::Wind),
        pick(Table::Fault),
    )
}

#[test]
fn the_key_table_covers_every_key_the_example_file_documents() {
    let text = include_str!("../scenarios/example.toml");
    let mut documented: Vec<&str> = text
        .lines()
        .filter_map(|l| {
            let l = l.trim_start_matches(['#', ' ']);
            let (k, _) = l.split_once('=')?;
            let k = k.trim();
            (!k.is_empty()
                && k.chars()
                    .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_'))
            .then_some(k)
        })
        .collect();
    documented.sort();
    documented.dedup();
    let mut listed: Vec<&str> = NUMERIC_KEYS
        .iter()
        .map(|k| k.name)
        .chain(OTHER_KEYS.iter().copied())
        .collect();
    listed.sort();
    assert_eq!(
        documented, listed,
        "document every key in example.toml and list it here"
    );
}

#[test]
fn every_numeric_scenario_key_refuses_bad_values_by_name_or_accepts_as_documented() {
    for k in NUMERIC_KEYS {
        for (probe, toml_value) in PROBES {
            let value = if k.array {
                format!("[{toml_value}, 0.0, 0.0]")
            } else {
                toml_value.to_string()
            };
            let text = scenario_with(k.table, &format!("{} = {value}", k.name));
            let what = format!("{} = {value}", k.name);
            let parsed = catch_unwind(AssertUnwindSafe(|| parse_file(&text)))
                .unwrap_or_else(|_| panic!("{what} panicked"));
            let documented = k.accepts.contains(&probe);
            match parsed {
                Ok(f) => {
                    assert!(
                        documented,
                        "{what} was accepted, but that is not documented"
                    );
                    let cfg = SimConfig {
                        vehicles: f.vehicles,
                        wind: f.wind.unwrap_or_default(),
                        faults: f.faults,
                        ..SimConfig::default()
                    };
                    cfg.validate_simulation()
                        .unwrap_or_else(|e| panic!("{what}: parsed but {e}"));
                    fly_briefly(cfg, &what);
                }
                Err(e) => {
                    assert!(!documented, "{what} is documented as accepted but: {e}");
                    assert!(
                        e.contains(k.name) && states_a_range(&e),
                        "{what}: the error must name the key and the accepted range: {e}"
                    );
                }
            }
        }
    }
}

#[test]
fn an_accepted_extreme_run_is_still_paced_without_a_panic() {
    // The slowest accepted speed and the fastest physics: the paced loop's Duration arithmetic
    // (step time / speed) must stay representable.
    let cli = Cli::parse_from([
        "vehicle-sim",
        "--speed",
        "0.01",
        "--physics-hz",
        "20000",
        "--duration-s",
        "0.0002",
        "--onboard-local-base",
        "0",
        "--gcs-local-base",
        "0",
        "--no-gcs-link",
        "--status-period-s",
        "0",
    ]);
    let cfg = cli.to_config().unwrap();
    let report = vehicle_sim::Simulator::spawn(cfg).unwrap().join().unwrap();
    assert!(report.sim_time_s > 0.0, "{report}");
}
