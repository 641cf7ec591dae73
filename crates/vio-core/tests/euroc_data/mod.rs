//! The real EuRoC V1_01 excerpt beside the checkout (`../shared/data`), shared by the EuRoC
//! tests: `None` with a message when it is missing, a failure then if `CI=true`.

use std::path::PathBuf;

use sensor_types::EurocDataset;

/// The excerpt, or `None` (after printing why) when it is not there.
// Tests report a skip on stdout.
#[allow(clippy::print_stdout, clippy::unwrap_used)]
pub(crate) fn dataset() -> Option<EurocDataset> {
    let root =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/euroc_v1_01_micro");
    if !root.is_dir() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "EuRoC excerpt missing at {} on CI",
            root.display()
        );
        println!("skipping: EuRoC excerpt not found at {}", root.display());
        return None;
    }
    Some(EurocDataset::read(&root).unwrap())
}
