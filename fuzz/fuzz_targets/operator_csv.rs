#![no_main]
//! Fuzz target `operator_csv`: see `../targets.rs`.

#[path = "../targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::run("operator_csv", data));
