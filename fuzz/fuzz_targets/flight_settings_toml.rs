#![no_main]
//! Fuzz target `flight_settings_toml`: see `../targets.rs`.

// `TARGETS` is for the corpus replay test.
#[allow(dead_code)]
#[path = "../targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::run("flight_settings_toml", data));
