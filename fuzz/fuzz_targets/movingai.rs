//! Fuzz target: `covplan::decoders::movingai` on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| covplan::decoders::movingai(data));
