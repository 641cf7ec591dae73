//! Render benches in the depot world: one depth frame, one stereo pair, on one core and on
//! the rayon pool (and the pair's images alone, without the depth, on the pool). Under
//! `debug_assertions` images are scaled down so a debug run stays quick.

#![allow(clippy::unwrap_used, reason = "bench setup with known-valid settings")]

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Point3;
use sensor_types::PinholeCamera;
use sim_sensors::{DepthCamera, DepthSettings, StereoCamera, StereoSettings, World, look_at};

fn camera() -> PinholeCamera {
    if cfg!(debug_assertions) {
        PinholeCamera::d455_like().scaled(0.25)
    } else {
        PinholeCamera::d455_like()
    }
}

fn bench_depth(c: &mut Criterion) {
    let world = World::depot();
    let t_w_c = look_at(&Point3::new(0.0, 0.0, 1.2), &Point3::new(10.0, 1.0, 1.0));
    for (name, parallel) in [
        ("depth_frame_depot_1core", false),
        ("depth_frame_depot_rayon", true),
    ] {
        let cam = DepthCamera::new(
            camera(),
            DepthSettings {
                parallel,
                ..DepthSettings::default()
            },
        )
        .unwrap();
        c.bench_function(name, |b| {
            b.iter(|| black_box(cam.render_frame(&world, &t_w_c, 0)))
        });
    }
}

fn bench_stereo(c: &mut Criterion) {
    let world = World::depot();
    let t_w_c = look_at(&Point3::new(0.0, 0.0, 1.2), &Point3::new(10.0, 1.0, 1.0));
    for (name, parallel) in [
        ("stereo_pair_depot_1core", false),
        ("stereo_pair_depot_rayon", true),
    ] {
        let cam = StereoCamera::new(
            camera(),
            StereoSettings {
                parallel,
                ..StereoSettings::default()
            },
        )
        .unwrap();
        c.bench_function(name, |b| {
            b.iter(|| black_box(cam.render_frame(&world, &t_w_c, 0)))
        });
    }
    // The images alone (as the simulated VIO reads them), on the rayon pool.
    let mut cam = StereoCamera::new(camera(), StereoSettings::default()).unwrap();
    c.bench_function("stereo_images_depot_rayon", |b| {
        b.iter(|| black_box(cam.render_images(&world, &t_w_c)))
    });
}

criterion_group!(benches, bench_depth, bench_stereo);
criterion_main!(benches);
