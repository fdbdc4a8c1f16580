//! `cargo fuzz run robot`: the property is in `tests::fuzz::robot`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| tests::fuzz::robot(data));
