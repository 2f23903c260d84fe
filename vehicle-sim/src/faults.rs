//! Faults a test can inject: link impairments (loss, latency, jitter, duplication per direction),
//! link cuts, NaN attitude, and what the velocity fields of LOCAL_POSITION_NED carry.
//!
//! A fault is either scheduled in the configuration ([`ScheduledFault`], applied when simulated
//! time reaches `at_s`) or injected while running through [`crate::SimHandle::inject`].

use std::str::FromStr;

use serde::Deserialize;

use crate::bounds;

/// What `vx, vy, vz` of LOCAL_POSITION_NED publish. The truth log always has the true velocity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VelocityFields {
    /// The true velocity (plus nothing: PX4's estimate, idealised).
    #[default]
    Real,
    /// Always 0.
    Zero,
    /// Always NaN.
    Nan,
    /// Zero-mean Gaussian noise unrelated to the motion (std from the noise settings).
    Noise,
}

impl FromStr for VelocityFields {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "real" => Ok(Self::Real),
            "zero" => Ok(Self::Zero),
            "nan" => Ok(Self::Nan),
            "noise" => Ok(Self::Noise),
            _ => Err(format!(
                "unknown velocity fields mode {s:?}: expected real, zero, nan or noise"
            )),
        }
    }
}

/// Impairment of one direction of every link.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Impairment {
    /// Probability that a datagram is dropped, 0..1.
    pub loss: f64,
    /// Fixed delay, s.
    pub latency_s: f64,
    /// Extra delay drawn uniformly in [0, jitter_s) per datagram (so datagrams may reorder), s.
    pub jitter_s: f64,
    /// Probability that a datagram is delivered twice, 0..1.
    pub duplicate: f64,
}

impl Impairment {
    pub fn is_none(&self) -> bool {
        self.loss <= 0.0 && self.latency_s <= 0.0 && self.jitter_s <= 0.0 && self.duplicate <= 0.0
    }

    /// Checks every value; `prefix` names the direction as the command line does (`--up`,
    /// `--down`), so the messages name the options `--up-loss`, `--up-latency-s`, ...
    pub fn validate(&self, prefix: &str) -> Result<(), String> {
        bounds::PROBABILITY.check(&format!("{prefix}-loss"), self.loss)?;
        bounds::LATENCY_S.check(&format!("{prefix}-latency-s"), self.latency_s)?;
        bounds::LATENCY_S.check(&format!("{prefix}-jitter-s"), self.jitter_s)?;
        bounds::PROBABILITY.check(&format!("{prefix}-duplicate"), self.duplicate)?;
        Ok(())
    }
}

/// A fault, addressed to a vehicle by its index (from 0; system id − 1) where it has one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// Both links of the vehicle go silent both ways, for `duration_s` or until restored.
    LinkCut {
        vehicle: usize,
        duration_s: Option<f64>,
    },
    LinkRestore {
        vehicle: usize,
    },
    /// ATTITUDE_QUATERNION and ATTITUDE carry NaN attitude for `duration_s`.
    NanAttitude {
        vehicle: usize,
        duration_s: f64,
    },
    /// Replaces the impairments of every link.
    Impair {
        uplink: Impairment,
        downlink: Impairment,
    },
    /// Changes what every vehicle publishes in LOCAL_POSITION_NED's velocity fields.
    VelocityFields(VelocityFields),
}

impl Fault {
    pub fn vehicle(&self) -> Option<usize> {
        match *self {
            Fault::LinkCut { vehicle, .. }
            | Fault::LinkRestore { vehicle }
            | Fault::NanAttitude { vehicle, .. } => Some(vehicle),
            Fault::Impair { .. } | Fault::VelocityFields(_) => None,
        }
    }
}

/// A fault applied when the simulated time reaches `at_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScheduledFault {
    pub at_s: f64,
    pub fault: Fault,
}

impl Fault {
    /// Checks the vehicle index against a fleet of `n` and every duration and impairment.
    pub fn validate(&self, n: usize) -> Result<(), String> {
        if let Some(k) = self.vehicle() {
            if k >= n {
                return Err(format!(
                    "a fault names vehicle {k}, but there are {n} (indices in 0..={})",
                    n.saturating_sub(1)
                ));
            }
        }
        match *self {
            Fault::LinkCut {
                duration_s: Some(d),
                ..
            }
            | Fault::NanAttitude { duration_s: d, .. } => {
                bounds::FAULT_DURATION_S.check("a fault's duration", d)?;
            }
            Fault::Impair { uplink, downlink } => {
                uplink.validate("--up")?;
                downlink.validate("--down")?;
            }
            _ => {}
        }
        Ok(())
    }
}

impl ScheduledFault {
    /// [`Fault::validate`] plus the start time.
    pub fn validate(&self, n: usize) -> Result<(), String> {
        bounds::FAULT_AT_S.check("a fault's start time", self.at_s)?;
        self.fault
            .validate(n)
            .map_err(|e| format!("fault at {} s: {e}", self.at_s))
    }
}

/// Parses the CLI form `K@T` or `K@T+D` (vehicle index, start time, duration in seconds), each
/// number checked against its range.
pub fn parse_vehicle_at(s: &str) -> Result<(usize, f64, Option<f64>), String> {
    let form = "VEHICLE@TIME_S or VEHICLE@TIME_S+DURATION_S (e.g. 1@10+5)";
    let (k, rest) = s
        .split_once('@')
        .ok_or_else(|| format!("expected {form}, got {s:?}"))?;
    let vehicle = k.trim().parse::<usize>().map_err(|_| {
        format!("the vehicle index must be an integer in 0..=(vehicles - 1) (in {form}), got {k:?}")
    })?;
    let (t, d) = match rest.split_once('+') {
        Some((t, d)) => (t, Some(d)),
        None => (rest, None),
    };
    let at_s = bounds::FAULT_AT_S
        .parse(t)
        .map_err(|e| format!("the start time: {e} (in {form})"))?;
    let duration_s = d
        .map(|d| {
            bounds::FAULT_DURATION_S
                .parse(d)
                .map_err(|e| format!("the duration: {e} (in {form})"))
        })
        .transpose()?;
    Ok((vehicle, at_s, duration_s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vehicle_at_forms() {
        assert_eq!(parse_vehicle_at("1@10+5"), Ok((1, 10.0, Some(5.0))));
        assert_eq!(parse_vehicle_at("0@2.5"), Ok((0, 2.5, None)));
        assert!(parse_vehicle_at("x@1").is_err());
        assert!(parse_vehicle_at("1@-1").is_err());
        assert!(parse_vehicle_at("1@1+0").is_err());
    }

    #[test]
    fn impairment_validation() {
        assert!(Impairment::default().validate("up").is_ok());
        let bad = Impairment {
            loss: 1.5,
            ..Impairment::default()
        };
        assert!(bad.validate("up").unwrap_err().contains("loss"));
    }
}
