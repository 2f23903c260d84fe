//! Fuzz target `scenario_parse`: see fuzz/src/scenario.rs for the input and the invariants.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    gcs_fuzz::scenario_parse(data);
});
