#![doc = include_str!("../README.md")]

mod error;
mod hash;
mod integrate;
#[cfg(test)]
mod integrate_tests;
pub mod io;
mod map;
mod mesh;
mod render;
mod settings;
pub mod seven_scenes;
mod source;
pub mod tum;

pub use error::MapError;
pub use hash::{BlockHashMap, BlockHashSet, BlockHasher};
pub use integrate::IntegrationReport;
pub use map::{NodeSummary, OccupancyMap, RayHit, SUPER_EDGE, SuperIndex, super_of_block};
pub use mesh::Mesh;
pub use render::{DepthAgreement, compare_depth};
pub use settings::MapSettings;
pub use source::{
    BLOCK_EDGE, BLOCK_VOXELS, BlockIndex, BlockMapSource, Occupancy, OccupancySource, VoxelIndex,
    block_of_voxel, voxel_in_block,
};
