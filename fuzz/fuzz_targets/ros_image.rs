//! Fuzz target: `covplan::decoders::ros_image` on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| covplan::decoders::ros_image(data));
