//! One vehicle's law in the decentralised mode: its own measurement and controller state, its
//! neighbours' `ξ` as received, and the five exchanges of a rate-mode step
//! (`FormationLaw::begin_vehicle_step`). No clock and no sockets of its own: the caller says the
//! law time and owns the loop, so the same code runs in lockstep tests and in `gcs agent`.
//!
//! At each exchange the agent uses each neighbour's newest fresh `ξ`, whichever exchange it is
//! from: with no delay that is the neighbour's `ξ` of the same exchange, and the step equals the
//! centralised one to the bit; late or lost messages leave it the newest one it has (a `ξ` held
//! from an earlier exchange or step), and a neighbour with nothing fresher than the allowed age
//! is left out of the sum, as missing telemetry leaves a vehicle out of the law.

use gcs_law::{CtrlState, FormationLaw, LawError, Measurement, Plan, VehicleStep};
use nalgebra::Vector3;

use super::neighbours::Neighbours;
use super::state::{FleetError, LawState, EXCHANGES};
use super::transport::{StateTransport, TransportError};

type V3 = Vector3<f64>;

/// Why an agent's step failed.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Law(#[from] LawError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("fleet id: {0}")]
    Fleet(#[from] FleetError),
    #[error("vehicle {vehicle} is not in a formation of {vehicles}")]
    NoSuchVehicle { vehicle: usize, vehicles: usize },
    #[error("no step under way")]
    NoStep,
}

/// One vehicle's law, stepped from its own entries and its neighbours' messages.
pub struct Agent<T: StateTransport> {
    fleet: String,
    vehicle: usize,
    law: FormationLaw,
    transport: T,
    neighbours: Neighbours,
    /// Only entry `vehicle` is meaningful: the law's per-vehicle step reads no other.
    meas: Vec<Measurement>,
    states: Vec<CtrlState>,
    step: Option<(VehicleStep, u64, f64)>,
    seq: u64,
    scratch: Vec<Option<V3>>,
}

impl<T: StateTransport> Agent<T> {
    /// `law` is the whole formation's law (graph, gains, models, observer) as the centralised
    /// service builds it; the agent steps only `vehicle` with it. A neighbour's state older
    /// than `max_age_s` of law time is treated as missing.
    pub fn new(
        fleet: &str,
        vehicle: usize,
        law: FormationLaw,
        transport: T,
        max_age_s: f64,
    ) -> Result<Self, AgentError> {
        let n = law.len();
        if vehicle >= n {
            return Err(AgentError::NoSuchVehicle {
                vehicle,
                vehicles: n,
            });
        }
        let indices = law
            .graph()
            .neighbours(vehicle)
            .iter()
            .map(|&(k, _)| k)
            .collect();
        let placeholder = Measurement {
            p_m: V3::zeros(),
            q: gcs_law::Quat::IDENTITY,
            omega_radps: V3::zeros(),
            position_age_s: None,
        };
        Ok(Self {
            neighbours: Neighbours::new(fleet, vehicle as u16, indices, max_age_s)?,
            fleet: fleet.to_string(),
            vehicle,
            law,
            transport,
            meas: vec![placeholder; n],
            states: vec![CtrlState::default(); n],
            step: None,
            seq: 0,
            scratch: Vec::new(),
        })
    }

    /// Engages at law time `t_s` and measurement `m`: `θ = 0`, so `ξ = p` (docs/design.md §8),
    /// published as step 0's last exchange so that the neighbours can evaluate their first
    /// setpoints ([`Self::evaluate_engaged`]).
    pub fn engage(&mut self, t_s: f64, m: Measurement) -> Result<(), AgentError> {
        self.meas[self.vehicle] = m;
        self.states[self.vehicle] = CtrlState::engage(&m.p_m);
        self.step = None;
        self.publish(EXCHANGES - 1, t_s, m.p_m)
    }

    /// The first setpoints after [`Self::engage`] and [`Self::receive`], in
    /// [`Self::law`]`.evals()[vehicle]`.
    pub fn evaluate_engaged<P: Plan + ?Sized>(
        &mut self,
        t_s: f64,
        plan: &P,
    ) -> Result<(), AgentError> {
        self.gather(t_s);
        self.law.evaluate_vehicle(
            self.vehicle,
            t_s,
            plan,
            &self.meas,
            &self.states,
            &self.scratch,
        )?;
        Ok(())
    }

    /// Each neighbour's newest fresh `ξ` at law time `t_s` into `scratch`, `None` for one
    /// missing, late or out of the law.
    fn gather(&mut self, t_s: f64) {
        self.scratch.clear();
        for slot in 0..self.neighbours.indices().len() {
            let xi = self
                .neighbours
                .fresh(slot, t_s)
                .filter(|s| s.active)
                .map(|s| s.xi_m);
            self.scratch.push(xi);
        }
    }

    /// Starts the step from law time `t_s` by `dt_s` with the measurement `m` and publishes the
    /// first exchange's `ξ`.
    pub fn begin_step<P: Plan + ?Sized>(
        &mut self,
        t_s: f64,
        dt_s: f64,
        plan: &P,
        m: Measurement,
    ) -> Result<(), AgentError> {
        self.meas[self.vehicle] = m;
        let (step, xi) =
            self.law
                .begin_vehicle_step(self.vehicle, t_s, dt_s, plan, &self.meas, &self.states)?;
        self.seq += 1;
        self.step = Some((step, self.seq, t_s));
        self.publish(0, t_s, xi)
    }

    /// Takes in what the transport has received (before [`Self::exchange`], so that a lockstep
    /// driver can let every agent receive before any publishes the next exchange).
    pub fn receive(&mut self) {
        let table = &mut self.neighbours;
        self.transport.poll(&mut |b| {
            table.receive_bytes(b);
        });
    }

    /// Advances the step by one exchange with the neighbours' newest fresh `ξ` and publishes
    /// the next exchange's own `ξ`. Returns true when the step is done: the new state is
    /// committed and [`Self::law`]`.evals()[vehicle]` holds the setpoints.
    pub fn exchange(&mut self) -> Result<bool, AgentError> {
        let Some((mut step, _, t_s)) = self.step else {
            return Err(AgentError::NoStep);
        };
        self.gather(t_s);
        let r =
            self.law
                .advance_vehicle_step(&mut step, &self.meas, &mut self.states, &self.scratch);
        let next = match r {
            Ok(next) => next,
            Err(e) => {
                self.step = None;
                return Err(e.into());
            }
        };
        let exchange = (EXCHANGES as usize - step.remaining_exchanges()) as u8;
        match next {
            Some(xi) => {
                self.step = Some((step, self.seq, t_s));
                self.publish(exchange, t_s, xi)?;
                Ok(false)
            }
            None => {
                self.step = None;
                Ok(true)
            }
        }
    }

    fn publish(&mut self, exchange: u8, t_s: f64, xi: V3) -> Result<(), AgentError> {
        let msg = LawState {
            fleet: self.fleet.clone(),
            vehicle: self.vehicle as u16,
            seq: self.seq,
            exchange,
            law_time_s: t_s,
            sent_unix_ns: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64),
            active: true,
            xi_m: xi,
            torque: None,
        };
        self.transport.publish(&msg)?;
        Ok(())
    }

    pub fn law(&self) -> &FormationLaw {
        &self.law
    }

    pub fn vehicle(&self) -> usize {
        self.vehicle
    }

    /// The vehicle's controller state.
    pub fn state(&self) -> &CtrlState {
        &self.states[self.vehicle]
    }

    pub fn neighbours(&self) -> &Neighbours {
        &self.neighbours
    }

    pub fn transport(&self) -> &T {
        &self.transport
    }
}
