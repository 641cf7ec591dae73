//! Bench: place recognition, one keyframe's query against an index of 500 keyframes, and its
//! insertion; the descriptors are those of FAST corners of rendered 640 x 480 depot views
//! (real texture statistics: correlated bits fill some hash buckets more than random ones
//! would).

#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)] // bench set-up code

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use sensor_types::PinholeCamera;
use sim_sensors::{StereoCamera, StereoSettings, World, forward_camera_t_b_c};
use vio_core::frontend::describe::{Describer, Descriptor, DescriptorSettings};
use vio_core::frontend::detect::{DetectorSettings, Grid, detect};
use vio_core::frontend::pyramid::FloatImage;
use vio_core::place::{PlaceIndex, PlaceSettings};

/// The descriptors of the corners of the left image at each of `n` poses along a loop of
/// the depot, turning.
fn keyframes(n: usize) -> Vec<Vec<Descriptor>> {
    let world = World::depot();
    let mut camera =
        StereoCamera::new(PinholeCamera::d455_like(), StereoSettings::default()).unwrap();
    let t_b_c = forward_camera_t_b_c(0.1);
    (0..n)
        .map(|k| {
            let a = k as f64 / n as f64 * std::f64::consts::TAU;
            let t_w_b = Isometry3::from_parts(
                Translation3::new(2.0 * a.cos(), 2.0 * a.sin(), 1.2),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a + 1.2),
            );
            let (left, _) = camera.render_images(&world, &(t_w_b * t_b_c));
            let mut grid = Grid::new(left.width(), left.height(), 32);
            let corners = detect(&left, &mut grid, &DetectorSettings::default());
            let image = FloatImage::from_gray(&left);
            let describer = Describer::new(&image, DescriptorSettings::default());
            corners
                .iter()
                .filter_map(|c| describer.describe(c.x as f32, c.y as f32))
                .collect()
        })
        .collect()
}

fn place(c: &mut Criterion) {
    let frames = keyframes(500);
    let per_frame = frames.iter().map(Vec::len).sum::<usize>() / frames.len();
    let query = &frames[250];
    for bits in [12, 14, 16] {
        let mut index = PlaceIndex::new(PlaceSettings {
            bits_per_key: bits,
            ..PlaceSettings::default()
        });
        for f in &frames {
            index.insert(f.clone());
        }
        c.bench_function(
            &format!("place query, {bits}-bit keys, 500 keyframes of ~{per_frame} descriptors"),
            |b| b.iter(|| std::hint::black_box(index.query(query, 240).len())),
        );
    }
    let mut index = PlaceIndex::new(PlaceSettings::default());
    for f in &frames {
        index.insert(f.clone());
    }
    c.bench_function("place insert one keyframe", |b| {
        b.iter_batched(
            || index.clone(),
            |mut i| std::hint::black_box(i.insert(query.clone())),
            criterion::BatchSize::LargeInput,
        );
    });
    let image = FloatImage::from_vec(640, 480, vec![0.0; 640 * 480]).unwrap();
    c.bench_function("describer of a 640 x 480 image (integral image)", |b| {
        b.iter(|| std::hint::black_box(Describer::new(&image, DescriptorSettings::default())));
    });
}

criterion_group!(benches, place);
criterion_main!(benches);
