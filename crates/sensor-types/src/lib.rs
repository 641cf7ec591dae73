#![doc = include_str!("../README.md")]

mod camera;
mod error;
pub mod euroc;
mod image;
mod imu;
pub mod png_io;
pub mod seven_scenes;
mod text;
mod time;
pub mod tum;
mod yaml;

#[cfg(test)]
mod euroc_tests;

pub use camera::{PinholeCamera, RadialTangential, StereoRig, forward_camera_t_b_c};
pub use error::{CameraError, DatasetError, ImageError};
pub use euroc::{
    CameraCalibration, CameraId, CameraStream, DepthStream, EurocDataset, EurocWriter,
    GroundTruthState, ImageEntry, ImuCalibration, LeicaPosition,
};
pub use image::{DepthImage, GrayImage, Image};
pub use imu::{ImuNoise, ImuSample};
pub use text::{ReadOptions, SkippedRow};
pub use time::Timestamp;
pub use tum::StampedPose;
