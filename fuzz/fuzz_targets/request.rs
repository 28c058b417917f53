//! Request path: see `air2::fuzz_checks::request`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    air2::fuzz_checks::request(data);
});
