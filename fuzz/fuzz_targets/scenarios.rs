//! Fuzz target: `covplan::decoders::scenarios` on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| covplan::decoders::scenarios(data));
