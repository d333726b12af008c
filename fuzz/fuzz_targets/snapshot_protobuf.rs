//! Fuzz target: `covplan::decoders::snapshot_protobuf` on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| covplan::decoders::snapshot_protobuf(data));
