//! `cargo fuzz run recording`: the property is in `tests::fuzz::recording`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| tests::fuzz::recording(data));
