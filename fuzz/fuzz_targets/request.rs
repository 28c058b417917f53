//! Request path: see `air2_core::fuzz_checks::request`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    air2_core::fuzz_checks::request(data);
});
