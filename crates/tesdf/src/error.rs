//! Errors of the crate.

/// What can go wrong building, updating or exporting a field.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TesdfError {
    /// The truncation bound is not a positive finite number.
    #[error("truncation bound {0} m must be positive and finite")]
    InvalidTruncation(f64),
    /// The focus radius of [`Tesdf::update_around`](crate::Tesdf::update_around) is negative
    /// or not finite.
    #[error("focus radius {0} m must be finite and non-negative")]
    InvalidFocusRadius(f64),
    /// The source's voxel size is not a positive finite number.
    #[error("voxel size {0} m must be positive and finite")]
    InvalidVoxelSize(f64),
    /// The truncation bound is smaller than one voxel.
    #[error("truncation bound {truncation_m} m is below the voxel size {voxel_size_m} m")]
    TruncationBelowVoxel {
        /// The truncation bound, metres.
        truncation_m: f64,
        /// The voxel size, metres.
        voxel_size_m: f64,
    },
    /// The truncation bound spans more voxels than the field supports (its margin, and the
    /// memory of a region, grow with `h_b / s`).
    #[error(
        "truncation bound {truncation_m} m is more than {max_voxels} voxels of {voxel_size_m} m"
    )]
    TruncationTooWide {
        /// The truncation bound, metres.
        truncation_m: f64,
        /// The voxel size, metres.
        voxel_size_m: f64,
        /// The largest supported `h_b / s`.
        max_voxels: f64,
    },
    /// A slice request that cannot be drawn (empty or huge extent, bad pixel size).
    #[error("invalid slice: {0}")]
    InvalidSlice(String),
    /// Reading or writing a file failed.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// What failed.
        message: String,
    },
}
