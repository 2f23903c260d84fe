//! Fuzz target: one UDP datagram through the service's receive path (frame splitter, checks,
//! telemetry store) exactly as a vehicle's link files it. Invariants: no panic; every decoded
//! frame re-encodes to its own bytes (in MAVLink's canonical form); the store holds only
//! validated values; every frame and every skipped run of bytes is counted once.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    gcs_fuzz::frame_intake(data);
});
