//! The fuzz targets' bodies (fuzz_targets/*.rs are one-line wrappers): each feeds its input to
//! the service or the simulator through their public entry points and asserts the invariants
//! named in fuzz/README.md. A failed assertion is a crash for libFuzzer, like a panic inside.

pub mod api;
pub mod config;
pub mod frame;
pub mod scenario;

pub use api::api_request;
pub use config::config_parse;
pub use frame::frame_intake;
pub use scenario::scenario_parse;
