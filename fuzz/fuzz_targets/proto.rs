//! `cargo fuzz run proto`: see [`asor_fuzz::proto`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| asor_fuzz::proto(data));
