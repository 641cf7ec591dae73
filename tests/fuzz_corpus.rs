//! Replays the committed fuzz corpus (`fuzz/corpus/<target>/*`) through the fuzz targets'
//! bodies (`fuzz/targets.rs`) on the stable toolchain: every input that cargo-fuzz kept,
//! every crash it found (kept as a regression input), must return without a panic. Fuzzing
//! itself runs on nightly: `cd fuzz && cargo +nightly fuzz run <target>`.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::PathBuf;

#[path = "../fuzz/targets.rs"]
mod targets;

#[test]
fn every_corpus_input_returns_without_a_panic() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    let mut total = 0;
    for name in targets::TARGETS {
        let dir = root.join(name);
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        assert!(!files.is_empty(), "no corpus for {name}");
        for file in &files {
            let data = std::fs::read(file).unwrap();
            let outcome = std::panic::catch_unwind(|| targets::run(name, &data));
            assert!(outcome.is_ok(), "{name}: {} panicked", file.display());
        }
        eprintln!("{name}: {} inputs", files.len());
        total += files.len();
    }
    assert!(total >= targets::TARGETS.len());
}
