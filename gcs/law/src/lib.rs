//! The paper's formation law as a pure library: no I/O, no clock, no MAVLink or tokio types.
//!
//! Layout, stage by stage (docs/design.md §6; equation numbers of the paper):
//! - [`quat`]: the paper's quaternion `(q, η)`, its product and `R(q)` (Section II).
//! - [`translational`]: `Θ`, `F`, `θ̈`, `ψ̇` (13)-(14), bound (15), `Ḟ` and `F̈` (Appendix).
//! - [`extraction`]: thrust and desired attitude (6)-(8), `Ξ(F)` (9) and `Ξ̇`.
//! - [`attitude`]: `q̃`, `ω̃` (17), (19), `β` (27) and `β̇`, `Ψ1`, `Ψ2` (A-1)-(A-2), `χ`, `H`, `τ` (24).
//! - [`formation`]: every stage for every vehicle, in torque or rate mode, and the RK4 step.
//! - [`disturbance`]: the velocity-free disturbance estimate, an extension beyond the paper.
//! - [`graph`]: the validated formation graph (`kjk`, `δ_j`).
//! - [`gains`]: the gains and the checker of (26), (16), (28).
//! - [`reference`]: `v_d` and its derivatives, with C³ blends that keep (26).
//! - [`stability`]: whether the closed loop is stable at the control rate, per gain and edge.
//! - [`design`]: `kθ` and the disturbance estimate's settings chosen for the vehicles, and the
//!   trade-off behind them.

pub mod attitude;
pub mod design;
pub mod disturbance;
pub mod extraction;
pub mod formation;
pub mod gains;
pub mod graph;
pub mod quat;
pub mod reference;
pub mod stability;
pub mod translational;

pub use disturbance::{DisturbanceModel, ObserverConfig, ObserverState};
pub use formation::{
    Common, CtrlState, Eval, FormationLaw, LawError, Measurement, OutputMode, Plan, VehicleModel,
    VehicleStep, VEHICLE_STEP_EXCHANGES,
};
pub use gains::{GainReport, Gains};
pub use graph::{Edge, FormationGraph, GraphError};
pub use quat::Quat;
pub use reference::{RefSample, ReferenceError, ReferenceGenerator, ReferenceKind};
pub use stability::{Bound, Parameter, PlantModel, Reason, StabilityError, StabilityReport};
