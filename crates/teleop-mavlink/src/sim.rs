//! Software in the loop: a depth camera simulated in a built-in world, rendered at the pose
//! the autopilot reports (behind the `sim` feature; a robot links no simulator).

use nalgebra::Isometry3;
use sensor_types::{PinholeCamera, forward_camera_t_b_c};
use sim_sensors::{DepthCamera, DepthSettings, World};

use crate::{BridgeError, DepthFrame, DepthSource};

/// Settings of a [`SimulatedDepth`]. `Default`: the simulator's depth camera
/// (`teleop_sim::DepthCameraSettings::default()`: D455-like, 0.1 m ahead of the body looking
/// forward, returns to 40 m) at a quarter of its resolution (160 x 120) and 15 Hz.
#[derive(Clone, Debug, PartialEq)]
pub struct SimulatedDepthSettings {
    /// The camera's intrinsics.
    pub camera: PinholeCamera,
    /// Its range and noise.
    pub depth: DepthSettings,
    /// Frames per second, Hz.
    pub rate_hz: f64,
    /// Camera position ahead of the body origin along body x, m.
    pub offset_m: f64,
}

impl Default for SimulatedDepthSettings {
    fn default() -> Self {
        Self {
            camera: PinholeCamera::d455_like().scaled(0.25),
            depth: DepthSettings {
                max_range_m: 40.0,
                ..DepthSettings::default()
            },
            rate_hz: 15.0,
            offset_m: 0.1,
        }
    }
}

/// A depth camera in a simulated world: a frame at its rate, rendered at the pose it is
/// polled with (the autopilot's, in software-in-the-loop flights).
pub struct SimulatedDepth {
    world: World,
    camera: DepthCamera,
    t_b_c: Isometry3<f64>,
    period_s: f64,
    next_s: f64,
}

impl SimulatedDepth {
    /// The camera in `world` (e.g. `sim_sensors::worlds::depot()`).
    ///
    /// # Errors
    /// [`BridgeError::InvalidSetting`] for a rate that is not positive; the camera's settings
    /// errors as [`BridgeError::Depth`].
    pub fn new(world: World, settings: SimulatedDepthSettings) -> Result<Self, BridgeError> {
        if !(settings.rate_hz.is_finite() && settings.rate_hz > 0.0) {
            return Err(BridgeError::InvalidSetting {
                name: "depth.rate_hz",
                value: settings.rate_hz,
                requirement: "finite and > 0",
            });
        }
        let camera = DepthCamera::new(settings.camera, settings.depth)
            .map_err(|e| BridgeError::Depth(e.to_string()))?;
        Ok(Self {
            world,
            camera,
            t_b_c: forward_camera_t_b_c(settings.offset_m),
            period_s: 1.0 / settings.rate_hz,
            next_s: f64::NEG_INFINITY,
        })
    }

    /// The world it renders.
    #[must_use]
    pub fn world(&self) -> &World {
        &self.world
    }
}

impl DepthSource for SimulatedDepth {
    fn poll(
        &mut self,
        t_s: f64,
        t_w_b: &Isometry3<f64>,
    ) -> Result<Option<DepthFrame>, BridgeError> {
        if t_s < self.next_s {
            return Ok(None);
        }
        self.next_s = if self.next_s.is_finite() && t_s - self.next_s < self.period_s {
            self.next_s + self.period_s
        } else {
            t_s + self.period_s
        };
        let depth = self.camera.render(&self.world, &(t_w_b * self.t_b_c));
        Ok(Some(DepthFrame {
            t_s,
            depth,
            camera: *self.camera.camera(),
            t_b_c: self.t_b_c,
        }))
    }
}
