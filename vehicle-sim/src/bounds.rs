//! The accepted range of every number a run is started with: one [`Bound`] (reals) or
//! [`IntBound`] (integers) per quantity, shared by the command line (`cli.rs`),
//! [`crate::SimConfig::validate`] and scenario files (`scenario.rs`), so that all three refuse the
//! same values with the same words: the option or key, the accepted range and the value given.
//!
//! Every bound is finite: a number that later becomes a `Duration`, an interval, a rate, a count
//! or an index can then never overflow or turn into NaN downstream.

use std::fmt;

/// A number for a message: plain for everyday magnitudes, scientific for huge or tiny ones (so
/// that 1e300 does not print as 301 digits).
pub fn num(v: f64) -> String {
    let a = v.abs();
    if v.is_finite() && a != 0.0 && !(1e-4..1e7).contains(&a) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// A closed (or left-open) interval of accepted reals with its unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bound {
    pub min: f64,
    pub max: f64,
    /// `(min, max]` instead of `[min, max]`.
    pub min_open: bool,
    pub unit: &'static str,
}

impl Bound {
    pub const fn closed(min: f64, max: f64, unit: &'static str) -> Self {
        Self {
            min,
            max,
            min_open: false,
            unit,
        }
    }

    pub const fn left_open(min: f64, max: f64, unit: &'static str) -> Self {
        Self {
            min,
            max,
            min_open: true,
            unit,
        }
    }

    /// False for NaN and for both infinities, whatever the bound.
    pub fn contains(&self, v: f64) -> bool {
        let above = if self.min_open {
            v > self.min
        } else {
            v >= self.min
        };
        above && v <= self.max
    }

    /// `v` if it is in range, else "`what` must be in [min, max] unit, got v".
    pub fn check(&self, what: &str, v: f64) -> Result<f64, String> {
        if self.contains(v) {
            Ok(v)
        } else {
            Err(format!("{what} must be in {self}, got {}", num(v)))
        }
    }

    /// Parses a command-line value; clap puts the option's name in front of the error.
    pub fn parse(&self, s: &str) -> Result<f64, String> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("expected a number in {self}, got {s:?}"))?;
        if self.contains(v) {
            Ok(v)
        } else {
            Err(format!("expected a number in {self}, got {}", num(v)))
        }
    }

    /// A clap value parser for this bound.
    pub fn parser(self) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
        move |s| self.parse(s)
    }
}

impl fmt::Display for Bound {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let open = if self.min_open { "(" } else { "[" };
        write!(f, "{open}{}, {}]", num(self.min), num(self.max))?;
        if !self.unit.is_empty() {
            write!(f, " {}", self.unit)?;
        }
        Ok(())
    }
}

/// An inclusive range of accepted integers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IntBound {
    pub min: u64,
    pub max: u64,
}

impl IntBound {
    pub const fn new(min: u64, max: u64) -> Self {
        Self { min, max }
    }

    pub fn contains(&self, v: u64) -> bool {
        (self.min..=self.max).contains(&v)
    }

    /// `v` if it is in range, else "`what` must be an integer in min..=max, got v".
    pub fn check(&self, what: &str, v: u64) -> Result<u64, String> {
        if self.contains(v) {
            Ok(v)
        } else {
            Err(format!("{what} must be an integer in {self}, got {v}"))
        }
    }

    /// Parses a command-line value into `T` (whose range must hold the bound).
    pub fn parse<T: TryFrom<u64>>(&self, s: &str) -> Result<T, String> {
        let err = || format!("expected an integer in {self}, got {s:?}");
        let v: u64 = s.trim().parse().map_err(|_| err())?;
        if !self.contains(v) {
            return Err(err());
        }
        T::try_from(v).map_err(|_| err())
    }

    /// A clap value parser for this bound.
    pub fn parser<T: TryFrom<u64> + Clone + Send + Sync + 'static>(
        self,
    ) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static {
        move |s| self.parse::<T>(s)
    }
}

impl fmt::Display for IntBound {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}..={}", self.min, self.max)
    }
}

/// Checks a scenario-file value given as a float that must be an integer in `b` (TOML readers
/// turn a negative or fractional index into a type error without the key; this keeps the key).
pub fn check_index(what: &str, v: f64, b: IntBound) -> Result<usize, String> {
    if v.fract() == 0.0 && v >= b.min as f64 && v <= b.max as f64 {
        Ok(v as usize)
    } else {
        Err(format!("{what} must be an integer in {b}, got {}", num(v)))
    }
}

// --- the run -------------------------------------------------------------------------------

pub const VEHICLES: IntBound = IntBound::new(1, 65_000);
/// `--grid-first`: the index of this process's first vehicle on a larger fleet's grid.
pub const GRID_FIRST: IntBound = IntBound::new(0, 64_999);
pub const PHYSICS_HZ: Bound = Bound::closed(50.0, 20_000.0, "Hz");
/// Slower than 1/100 of real time a step would wait for more than a second.
pub const SPEED: Bound = Bound::closed(0.01, 1000.0, "");
pub const DURATION_S: Bound = Bound::left_open(0.0, 1e9, "s");
pub const READY_DELAY_S: Bound = Bound::closed(0.0, 1e6, "s");
/// Message rates; 0 switches a stream off. Also at most the physics rate (checked in config).
pub const RATE_HZ: Bound = Bound::closed(0.0, 20_000.0, "Hz");
/// A port to bind (0 = the OS chooses) or an offset added to every port.
pub const LOCAL_PORT: IntBound = IntBound::new(0, 65_535);
/// A port to send to: never 0.
pub const REMOTE_PORT: IntBound = IntBound::new(1, 65_535);
/// First system id; ids repeat every 254 vehicles (see [`crate::config::system_id_for`]).
pub const SYSTEM_ID_BASE: IntBound = IntBound::new(1, 254);
pub const SEED: IntBound = IntBound::new(0, u64::MAX);
pub const TRUTH_LOG_EVERY: IntBound = IntBound::new(1, 1_000_000);
/// Status line period when given (the command line's 0 means "never").
pub const STATUS_PERIOD_S: Bound = Bound::left_open(0.0, 1e6, "s");
pub const STATUS_MAX_VEHICLES: IntBound = IntBound::new(0, 65_000);

// --- measurement noise and link impairments ------------------------------------------------

pub const POSITION_NOISE_STD_M: Bound = Bound::closed(0.0, 1000.0, "m");
pub const ATTITUDE_NOISE_STD_RAD: Bound = Bound::closed(0.0, std::f64::consts::PI, "rad");
pub const RATE_NOISE_STD_RADPS: Bound = Bound::closed(0.0, 100.0, "rad/s");
pub const DRIFT_TAU_S: Bound = Bound::closed(0.01, 1e4, "s");
pub const VELOCITY_NOISE_STD_MPS: Bound = Bound::closed(0.0, 1000.0, "m/s");
pub const PROBABILITY: Bound = Bound::closed(0.0, 1.0, "");
pub const LATENCY_S: Bound = Bound::closed(0.0, 60.0, "s");
pub const FAULT_AT_S: Bound = Bound::closed(0.0, 1e9, "s");
pub const FAULT_DURATION_S: Bound = Bound::left_open(0.0, 1e9, "s");

// --- wind ----------------------------------------------------------------------------------

pub const WIND_MPS: Bound = Bound::closed(-100.0, 100.0, "m/s");
pub const GUST_STD_MPS: Bound = Bound::closed(0.0, 100.0, "m/s");
pub const GUST_TAU_S: Bound = Bound::closed(0.01, 1e4, "s");

// --- airframes (the SIM_* parameters use the same ranges) ----------------------------------

pub const MASS_KG: Bound = Bound::closed(0.05, 100.0, "kg");
pub const INERTIA_KGM2: Bound = Bound::closed(1e-6, 1000.0, "kg m^2");
pub const THRUST_MAX_N: Bound = Bound::closed(0.1, 2000.0, "N");
pub const TORQUE_MAX_NM: Bound = Bound::closed(0.001, 500.0, "N m");
pub const MOTOR_TAU_S: Bound = Bound::closed(0.0, 1.0, "s");
pub const DRAG_N_PER_MPS: Bound = Bound::closed(0.0, 100.0, "N/(m/s)");
pub const ANGULAR_DRAG_NM_PER_RADPS: Bound = Bound::closed(0.0, 10.0, "N m/(rad/s)");
pub const GRAVITY_MPS2: Bound = Bound::closed(0.0, 100.0, "m/s^2");
pub const GROUND_Z_M: Bound = Bound::closed(-1e4, 1e4, "m");
pub const RATE_P: Bound = Bound::closed(0.0, 500.0, "rad/s^2 per rad/s");
pub const RATE_I: Bound = Bound::closed(0.0, 500.0, "rad/s^2 per rad");
pub const RATE_D: Bound = Bound::closed(0.0, 5.0, "rad/s^2 per rad/s^2");
pub const RATE_FF: Bound = Bound::closed(0.0, 50.0, "rad/s^2 per rad/s");

// --- spawn states --------------------------------------------------------------------------

pub const POSITION_M: Bound = Bound::closed(-1e6, 1e6, "m");
pub const VELOCITY_MPS: Bound = Bound::closed(-1000.0, 1000.0, "m/s");
pub const YAW_DEG: Bound = Bound::closed(-360.0, 360.0, "deg");
pub const BODY_RATE_RADPS: Bound = Bound::closed(-50.0, 50.0, "rad/s");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_values_are_outside_every_bound() {
        for b in [PHYSICS_HZ, DURATION_S, WIND_MPS, PROBABILITY] {
            for v in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300] {
                assert!(!b.contains(v), "{b} contains {v}");
            }
        }
    }

    #[test]
    fn messages_name_the_quantity_the_range_and_the_value() {
        let e = PHYSICS_HZ.check("--physics-hz", 5.0).unwrap_err();
        assert_eq!(e, "--physics-hz must be in [50, 20000] Hz, got 5");
        let e = DURATION_S.parse("0").unwrap_err();
        assert!(e.contains("(0, 1e9] s"), "{e}");
        let e = PHYSICS_HZ.check("--physics-hz", 1e300).unwrap_err();
        assert!(e.ends_with("got 1e300"), "{e}");
        let e = SYSTEM_ID_BASE.parse::<u8>("255").unwrap_err();
        assert!(e.contains("1..=254"), "{e}");
        assert_eq!(SYSTEM_ID_BASE.parse::<u8>("254"), Ok(254));
        assert!(REMOTE_PORT.parse::<u16>("-1").is_err());
    }

    #[test]
    fn indices_must_be_whole_and_in_range() {
        let b = IntBound::new(0, 3);
        assert_eq!(check_index("vehicle", 2.0, b), Ok(2));
        for v in [-1.0, 1.5, 4.0, f64::NAN, f64::INFINITY, 1e300] {
            let e = check_index("vehicle", v, b).unwrap_err();
            assert!(e.contains("vehicle") && e.contains("0..=3"), "{e}");
        }
    }
}
