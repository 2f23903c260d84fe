//! Fuzz target `config_parse`: see fuzz/src/config.rs for the input and the invariants.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    gcs_fuzz::config_parse(data);
});
