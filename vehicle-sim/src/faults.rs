//! Faults a test can inject: link impairments (loss, latency, jitter, duplication per direction),
//! link cuts, NaN attitude, and what the velocity fields of LOCAL_POSITION_NED carry.
//!
//! A fault is either scheduled in the configuration ([`ScheduledFault`], applied when simulated
//! time reaches `at_s`) or injected while running through [`crate::SimHandle::inject`].

use std::str::FromStr;

use serde::Deserialize;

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

    pub fn validate(&self, what: &str) -> Result<(), String> {
        let p = |v: f64, n: &str| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(format!("{what} {n} must be in [0, 1], got {v}"))
            }
        };
        p(self.loss, "loss")?;
        p(self.duplicate, "duplication")?;
        if !(self.latency_s >= 0.0 && self.latency_s.is_finite()) {
            return Err(format!(
                "{what} latency must be >= 0 s, got {}",
                self.latency_s
            ));
        }
        if !(self.jitter_s >= 0.0 && self.jitter_s.is_finite()) {
            return Err(format!(
                "{what} jitter must be >= 0 s, got {}",
                self.jitter_s
            ));
        }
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

/// Parses the CLI form `K@T` or `K@T+D` (vehicle index, start time, duration in seconds).
pub fn parse_vehicle_at(s: &str) -> Result<(usize, f64, Option<f64>), String> {
    let err =
        || format!("expected VEHICLE@TIME_S or VEHICLE@TIME_S+DURATION_S (e.g. 1@10+5), got {s:?}");
    let (k, rest) = s.split_once('@').ok_or_else(err)?;
    let vehicle = k.trim().parse::<usize>().map_err(|_| err())?;
    let (t, d) = match rest.split_once('+') {
        Some((t, d)) => (t, Some(d)),
        None => (rest, None),
    };
    let at_s = t.trim().parse::<f64>().map_err(|_| err())?;
    let duration_s = d
        .map(|d| d.trim().parse::<f64>().map_err(|_| err()))
        .transpose()?;
    if at_s.is_nan() || at_s < 0.0 || duration_s.is_some_and(|d| d.is_nan() || d <= 0.0) {
        return Err(err());
    }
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
