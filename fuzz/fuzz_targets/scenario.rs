//! `cargo fuzz run scenario`: the property is in `tests::fuzz::scenario`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| tests::fuzz::scenario(data));
