//! Where the depth images come from: a robot's camera driver, or (behind the `sim` feature)
//! a simulated camera in a built-in world.

use nalgebra::Isometry3;
use sensor_types::{DepthImage, PinholeCamera};

use crate::BridgeError;

/// One depth image, as a camera driver gives it.
#[derive(Clone, Debug)]
pub struct DepthFrame {
    /// When it was taken, s, on the bridge's clock.
    pub t_s: f64,
    /// Depth along the optical axis, m.
    pub depth: DepthImage,
    /// The undistorted pinhole it was taken with.
    pub camera: PinholeCamera,
    /// The camera's mount: camera to body (camera z forward, x right, y down; our body x
    /// forward, y left, z up).
    pub t_b_c: Isometry3<f64>,
}

/// A depth camera driver. The bridge polls it at every filter tick with the estimated body
/// pose; a real driver ignores the pose and returns its newest frame once, a simulated one
/// renders at it.
pub trait DepthSource {
    /// The next frame, if one is due at `t_s` (`None` when there is none yet).
    ///
    /// # Errors
    /// [`BridgeError::Depth`] when the camera failed (the bridge logs it and goes on; the map
    /// ages and the fail-safe holds the vehicle when it is too old).
    fn poll(&mut self, t_s: f64, t_w_b: &Isometry3<f64>)
    -> Result<Option<DepthFrame>, BridgeError>;
}

/// No depth camera: the map keeps what it knew (the take-off area).
#[derive(Clone, Copy, Debug, Default)]
pub struct NoDepth;

impl DepthSource for NoDepth {
    fn poll(
        &mut self,
        _t_s: f64,
        _t_w_b: &Isometry3<f64>,
    ) -> Result<Option<DepthFrame>, BridgeError> {
        Ok(None)
    }
}
