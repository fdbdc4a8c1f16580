//! `cargo fuzz run kernel_page`: the property is in `tests::fuzz::kernel_page`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| tests::fuzz::kernel_page(data));
