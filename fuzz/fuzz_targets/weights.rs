//! Fuzz target: `covplan::decoders::weights` on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| covplan::decoders::weights(data));
