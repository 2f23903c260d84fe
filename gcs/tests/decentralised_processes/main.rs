//! The decentralised mode as processes: `vehicle-sim`, four `gcs agent`s over Zenoh on
//! loopback and, in [`station`], `gcs run` as their station; in [`router`] the same through
//! `gcs router`. One test binary, so that its
//! flights (each its own simulator, agents and ports) run side by side: they fly in real time
//! and mostly wait, and one after another they took three minutes of the test run.

#[path = "../support/processes.rs"]
mod processes;

mod agents;
mod api;
mod router;
mod station;
