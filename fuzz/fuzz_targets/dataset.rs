//! `cargo fuzz run dataset`: see [`asor_fuzz::dataset`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| asor_fuzz::dataset(data));
