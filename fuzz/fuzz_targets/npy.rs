//! Fuzz target: `covplan::decoders::npy` on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| covplan::decoders::npy(data));
