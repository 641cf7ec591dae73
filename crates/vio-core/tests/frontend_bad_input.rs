//! Bad input to the odometry: missing images, corrupt PNGs, images of the wrong size, an IMU
//! gap, a textureless frame, a frame out of order. Each gives a warning and a health status,
//! never a panic, and the odometry goes on with good input afterwards.

// Tests may unwrap: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::path::PathBuf;

use nalgebra::{Isometry3, Point3};
use sensor_types::{GrayImage, ImuSample, Timestamp, png_io};
use sim_sensors::{
    ImuSettings, ImuSimulator, StereoCamera, StereoSettings, TrueState, World, forward_camera_t_b_c,
};
use vio_core::frontend::FrontendError;
use vio_core::{
    EstimatorStatus, FrameWarning, UnreliableReason, VioError, VioSettings, VisualInertialOdometry,
};

/// A hovering camera in the depot (at rest: the odometry initialises from the standstill).
struct Rig {
    vio: VisualInertialOdometry,
    stereo: StereoCamera,
    imu: ImuSimulator,
    world: World,
    t_w_b: Isometry3<f64>,
    k: i64,
}

const IMU_NS: i64 = 5_000_000;

impl Rig {
    fn new() -> Self {
        let stereo = StereoCamera::new(
            sensor_types::PinholeCamera::d455_like().scaled(0.5),
            StereoSettings::default(),
        )
        .unwrap();
        let mut settings = VioSettings::default();
        settings.estimator.rig = *stereo.rig();
        settings.estimator.t_b_c = forward_camera_t_b_c(0.1);
        let t_w_b = Isometry3::translation(0.0, 0.0, 1.2);
        Self {
            vio: VisualInertialOdometry::new(settings).unwrap(),
            stereo,
            imu: ImuSimulator::new(ImuSettings::default()).unwrap(),
            world: World::depot(),
            t_w_b,
            k: 0,
        }
    }

    fn truth(&self) -> TrueState {
        TrueState {
            t_w_b: self.t_w_b,
            velocity_m_s: nalgebra::Vector3::zeros(),
            accel_m_s2: nalgebra::Vector3::zeros(),
            angular_velocity_rad_s: nalgebra::Vector3::zeros(),
        }
    }

    fn imu_sample(&mut self) -> ImuSample {
        let t = Timestamp::from_nanos(self.k * IMU_NS);
        self.k += 1;
        let x = self.truth();
        self.imu.sample(&x, t)
    }

    /// 50 ms of IMU; returns the frame time.
    fn advance(&mut self) -> Timestamp {
        for _ in 0..10 {
            let s = self.imu_sample();
            self.vio.push_imu(s).unwrap();
        }
        Timestamp::from_nanos((self.k - 1) * IMU_NS)
    }

    fn images(&mut self) -> (GrayImage, GrayImage) {
        let f = self
            .stereo
            .render(&self.world, &(self.t_w_b * forward_camera_t_b_c(0.1)));
        (f.left, f.right)
    }

    fn good_frame(&mut self) -> vio_core::FrameOutcome {
        let t = self.advance();
        let (l, r) = self.images();
        self.vio.push_stereo_images(t, &l, &r)
    }
}

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("vio-front-{}-{name}", std::process::id()))
}

#[test]
fn bad_input_warns_and_never_panics() {
    let mut rig = Rig::new();
    // Hover until trusted.
    let mut trusted = false;
    for _ in 0..20 {
        trusted = rig.good_frame().is_trusted();
    }
    assert!(trusted, "{:?}", rig.vio.status());
    let view = rig.images();

    // A missing image file.
    let t = rig.advance();
    let left_png = temp_path("left.png");
    png_io::write_png_gray8(&left_png, &view.0).unwrap();
    let out = rig
        .vio
        .push_stereo_png(t, &left_png, &temp_path("does-not-exist.png"));
    assert!(
        matches!(
            out.warnings.as_slice(),
            [FrameWarning::ImageUnreadable { .. }]
        ),
        "{:?}",
        out.warnings
    );
    assert!(!out.is_trusted() && out.frontend.is_none());
    assert!(rig.good_frame().is_trusted());

    // A corrupt PNG: a valid file cut in half, and bytes that are no PNG at all.
    let bytes = std::fs::read(&left_png).unwrap();
    let cut = temp_path("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let junk = temp_path("junk.png");
    std::fs::write(&junk, b"definitely not a png").unwrap();
    for bad in [&cut, &junk] {
        let t = rig.advance();
        let out = rig.vio.push_stereo_png(t, &left_png, bad);
        assert!(
            matches!(
                out.warnings.as_slice(),
                [FrameWarning::ImageUnreadable { .. }]
            ),
            "{:?}",
            out.warnings
        );
    }
    // The same good files read back give a trusted frame.
    let t = rig.advance();
    let right_png = temp_path("right.png");
    png_io::write_png_gray8(&right_png, &view.1).unwrap();
    assert!(
        rig.vio
            .push_stereo_png(t, &left_png, &right_png)
            .is_trusted()
    );
    for p in [&left_png, &right_png, &cut, &junk] {
        let _ = std::fs::remove_file(p);
    }

    // Images of the wrong size.
    let t = rig.advance();
    let small = GrayImage::new(100, 80, 128);
    let out = rig.vio.push_stereo_images(t, &view.0, &small);
    assert!(
        matches!(
            out.warnings.as_slice(),
            [FrameWarning::BadImage(FrontendError::ImageSize {
                camera: "right",
                ..
            })]
        ),
        "{:?}",
        out.warnings
    );

    // A frame out of order (before the last processed one).
    let out = rig
        .vio
        .push_stereo_images(t - Timestamp::from_nanos(100_000_000), &view.0, &view.1);
    assert_eq!(out.warnings, vec![FrameWarning::OutOfOrder]);
    assert!(rig.good_frame().is_trusted());

    // A textureless frame (lens cap: uniform gray), then texture again.
    let t = rig.advance();
    let flat = GrayImage::new(view.0.width(), view.0.height(), 90);
    let out = rig.vio.push_stereo_images(t, &flat, &flat);
    assert!(
        out.warnings
            .iter()
            .any(|w| matches!(w, FrameWarning::LowTexture { stereo_features: 0 })),
        "{:?}",
        out.warnings
    );
    assert!(
        matches!(
            out.status,
            EstimatorStatus::Unreliable(UnreliableReason::TooFewObservations { count: 0, .. })
        ),
        "{:?}",
        out.status
    );
    let mut recovered = false;
    for _ in 0..10 {
        recovered |= rig.good_frame().is_trusted();
    }
    assert!(recovered, "{:?}", rig.vio.status());

    // An IMU gap of 0.3 s: the push reports it, the next frame carries the warning and the
    // estimator restarts (from the standstill, since the camera still hovers).
    for _ in 0..60 {
        let _ = rig.imu_sample(); // samples lost
    }
    let s = rig.imu_sample();
    assert!(matches!(rig.vio.push_imu(s), Err(VioError::Gap { .. })));
    let out = rig.good_frame();
    assert!(
        out.warnings
            .iter()
            .any(|w| matches!(w, FrameWarning::Imu(VioError::Gap { .. }))),
        "{:?}",
        out.warnings
    );
    assert!(!out.is_trusted());
    let mut back = false;
    for _ in 0..25 {
        back |= rig.good_frame().is_trusted();
    }
    assert!(back, "{:?}", rig.vio.status());
    let p = rig
        .vio
        .state_at(Timestamp::from_nanos((rig.k - 1) * IMU_NS))
        .unwrap();
    // After the restart the world frame starts again at the hover point.
    assert!(
        p.t_w_b.translation.vector.norm() < 0.05,
        "{}",
        p.t_w_b.translation.vector
    );
    let _ = Point3::<f64>::origin();
}
