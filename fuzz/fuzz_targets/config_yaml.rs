//! Fuzz target: `covplan::decoders::config_yaml` on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| covplan::decoders::config_yaml(data));
