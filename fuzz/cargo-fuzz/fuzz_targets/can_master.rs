#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| rehab_fuzz::can_master(data));
