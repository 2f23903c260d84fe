//! Fuzz target `api_request`: see fuzz/src/api.rs for the input and the invariants.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    gcs_fuzz::api_request(data);
});
