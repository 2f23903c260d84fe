//! The decentralised mode (docs/design.md, "Decentralised mode"): one vehicle's law next to its
//! autopilot, exchanging law states with its neighbours instead of a central service stepping
//! every vehicle.
//!
//! - [`state`]: the law-state message a vehicle publishes each tick, and its key.
//! - [`neighbours`]: what a vehicle keeps of its neighbours' messages, and what it drops.
//! - [`transport`]: the neighbour-state transport, in memory (lockstep tests) and over Zenoh.
//! - [`step`]: one vehicle's law stepped from its own entries and its neighbours' messages.
//! - [`plan`]: the plan message the operator's station publishes, and an agent's plan that
//!   applies each at its switch-over law time.
//! - [`station`]: the operator's station: every agent's state shown, plans published.

pub mod clock;
pub mod neighbours;
pub mod plan;
pub mod state;
pub mod station;
pub mod step;
pub mod transport;
