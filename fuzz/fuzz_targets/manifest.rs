#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| cvp_server::fuzzing::manifest(data));
