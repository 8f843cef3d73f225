//! `cargo fuzz run ssc32`: see [`asor_fuzz::ssc32`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| asor_fuzz::ssc32(data));
