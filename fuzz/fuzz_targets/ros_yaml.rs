//! Fuzz target: `covplan::decoders::ros_yaml` on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| covplan::decoders::ros_yaml(data));
