#![doc = include_str!("../README.md")]

mod edt;
mod error;
mod field;
mod pending;
mod query;
mod slice;

pub use error::TesdfError;
pub use field::{MAX_TRUNCATION_VOXELS, Tesdf, TesdfSettings, UpdateStats, signed_value};
pub use query::{Cursor, Sample, SampleStatus};
pub use slice::{
    RgbImage, SliceSpec, field_colour, occupancy_colour, render_slice, write_slice_png,
};

/// Samples per stored block edge (a block's 8 voxels plus one apron voxel of the next block).
pub const APRON_EDGE: usize = field::APRON_EDGE;
/// Samples per stored block, `9^3`.
pub const APRON_SAMPLES: usize = field::APRON_SAMPLES;
