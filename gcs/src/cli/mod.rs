//! The command-line front ends, one file per subcommand; `main.rs` only parses and dispatches.

pub mod paper;
