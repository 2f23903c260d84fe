//! `gcs`: a MAVLink offboard ground-control service that flies a formation of multirotors without
//! measuring their linear velocity, after "Formation Control of VTOL UAVs Without Linear-Velocity
//! Measurements".
//!
//! Layout:
//! - [`law`]: the paper's control law, pure (no I/O, no clock, no MAVLink types): the crate
//!   `gcs-law` (`gcs/law`), re-exported here so that the service and its tests say `gcs::law`.
//! - [`paper`]: the paper's Section VII scenario closed offline with the vehicle model.
//! - [`plan`]: the reference and the formation offsets over time, and the checks on changes.
//! - [`service`]: the MAVLink ground-control service around the law (links, flight sequence,
//!   control tick, recording).
//! - [`api`]: the HTTP/WebSocket API and the embedded dashboard.
//! - [`replay`]: `gcs replay`: a recording served through the same API, read-only.
//! - [`cli`]: the `gcs` subcommands.
//! - [`agent`]: the decentralised mode: one vehicle's law state, its exchange with the
//!   neighbours (in memory, over Zenoh).

pub mod agent;
pub mod api;
pub mod cli;
pub use gcs_law as law;
pub mod paper;
pub mod plan;
pub mod replay;
pub mod service;
