//! `cargo fuzz run crafted_recording`: the property is in `tests::fuzz::crafted_recording`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| tests::fuzz::crafted_recording(data));
