#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    gcs::service::frame::parse_datagram(data, |_| {});
});
