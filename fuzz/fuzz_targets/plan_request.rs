#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| cvp_server::fuzzing::plan_request(data));
