//! Every vehicle's phase as the control tick last published it, for whoever is not the tick
//! (the command line's summary, `Service::land_all`, the tests). Only the tick writes it, once
//! per tick and after every operator command; the phases themselves change in
//! [`super::machine`] and nowhere else.

use std::sync::Mutex;

use super::machine::Machine;
pub use super::machine::{HoldCause, Phase};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VehicleState {
    pub phase: Phase,
    pub hold: Option<HoldCause>,
    /// Reached Flying at least once.
    pub flown: bool,
    /// Was lost or failed at least once.
    pub troubled: bool,
}

/// The published phases under one lock.
#[derive(Debug)]
pub struct Fleet {
    v: Mutex<Vec<VehicleState>>,
}

impl Fleet {
    pub fn new(n: usize) -> Self {
        Self {
            v: Mutex::new(vec![
                VehicleState {
                    phase: Phase::Connecting,
                    hold: None,
                    flown: false,
                    troubled: false,
                };
                n
            ]),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<VehicleState>> {
        self.v.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The tick's copy of the machines' phases.
    pub(crate) fn publish(&self, machines: &[Machine]) {
        let mut g = self.lock();
        for (v, m) in g.iter_mut().zip(machines) {
            *v = VehicleState {
                phase: m.phase(),
                hold: m.hold_cause(),
                flown: m.flown(),
                troubled: m.troubled(),
            };
        }
    }

    pub fn phase(&self, j: usize) -> Phase {
        self.lock()[j].phase
    }

    pub fn get(&self, j: usize) -> VehicleState {
        self.lock()[j]
    }

    pub fn phases(&self) -> Vec<Phase> {
        self.lock().iter().map(|v| v.phase).collect()
    }

    /// True when no vehicle can still be in the air under a sequence of ours.
    pub fn all_settled(&self) -> bool {
        self.lock().iter().all(|v| !v.phase.airborne_possible())
    }

    /// Vehicles that were lost or failed at some point, or never flew.
    pub fn troubled(&self) -> Vec<usize> {
        self.lock()
            .iter()
            .enumerate()
            .filter(|(_, v)| v.troubled || !v.flown)
            .map(|(j, _)| j)
            .collect()
    }

    /// How many vehicles reached Flying at least once.
    pub fn ever_flown(&self) -> usize {
        self.lock().iter().filter(|v| v.flown).count()
    }
}
