//! Calibrations shared by the unit tests.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use sensor_types::{PinholeCamera, RadialTangential};

/// EuRoC V1_01's cam0 (intrinsics and distortion of its `sensor.yaml`).
pub(crate) fn euroc_cam0() -> PinholeCamera {
    PinholeCamera {
        width: 752,
        height: 480,
        fx: 458.654,
        fy: 457.296,
        cx: 367.215,
        cy: 248.375,
        distortion: RadialTangential {
            k1: -0.28340811,
            k2: 0.07395907,
            p1: 0.00019359,
            p2: 1.76187114e-05,
        },
    }
}

/// EuRoC V1_01's cam1.
pub(crate) fn euroc_cam1() -> PinholeCamera {
    PinholeCamera {
        width: 752,
        height: 480,
        fx: 457.587,
        fy: 456.134,
        cx: 379.999,
        cy: 255.238,
        distortion: RadialTangential {
            k1: -0.28368365,
            k2: 0.07451284,
            p1: -0.00010473,
            p2: -3.55590700e-05,
        },
    }
}

/// EuRoC V1_01's right camera in the left camera's frame (rounded).
pub(crate) fn euroc_t_l_r() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.110_074, -0.000_156, 0.000_889),
        UnitQuaternion::from_euler_angles(0.0007, -0.0025, 0.0004),
    )
}
