#![doc = include_str!("../README.md")]

mod convert;
mod depth;
mod error;
mod fast;
mod imu;
mod obj;
mod pose;
mod raster;
mod recorder;
mod stereo;
mod world;
pub mod worlds;

#[cfg(test)]
mod depth_tests;
#[cfg(test)]
mod fast_tests;
#[cfg(test)]
mod stereo_tests;
#[cfg(test)]
mod world_tests;

pub use depth::{DepthCamera, DepthSettings};
pub use error::{SettingsError, WorldError};
pub use imu::{
    ImuSettings, ImuSimulator, LissajousTrajectory, Trajectory, TrueState, standard_normal,
};
pub use obj::{ObjMesh, parse_obj};
pub use pose::look_at;
pub use recorder::{RecordError, RecordSummary, RecorderSettings, record_run};
/// Re-exported from `sensor-types`, where the on-board code finds it too.
pub use sensor_types::forward_camera_t_b_c;
pub use stereo::{StereoCamera, StereoFrame, StereoSettings};
pub use world::{BodyBox, Object, RayHit, SceneFile, SceneObject, SceneShape, ShapeKind, World};
