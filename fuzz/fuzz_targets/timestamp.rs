#![no_main]
//! Fuzz target `timestamp`: see `../targets.rs`.

#[path = "../targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::run("timestamp", data));
