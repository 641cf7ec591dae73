#![no_main]
//! Fuzz target `mavlink`: see `../targets.rs`.

// `TARGETS` is for the corpus replay test.
#[allow(dead_code)]
#[path = "../targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::run("mavlink", data));
