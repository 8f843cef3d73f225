//! `cargo fuzz run profile`: see [`asor_fuzz::profile`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| asor_fuzz::profile(data));
