//! The incremental field equals a full recomputation after every frame of a simulated flight.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a failed unwrap is a failed test

mod support;

use nalgebra::{Point3, Vector3};
use occmap_octree::{BlockMapSource, Occupancy};
use sensor_types::PinholeCamera;
use sim_sensors::{DepthCamera, DepthSettings, look_at};
use support::{classify_box, integrate_depth};
use tesdf::{Tesdf, TesdfSettings};

/// Asserts that two fields store the same blocks with bit-identical samples.
fn assert_same(a: &Tesdf, b: &Tesdf, what: &str) {
    assert_eq!(a.stored_blocks(), b.stored_blocks(), "{what}: block count");
    for (block, samples) in a.blocks() {
        let other = b
            .block_samples(block)
            .unwrap_or_else(|| panic!("{what}: {block:?} missing"));
        let same = samples
            .iter()
            .zip(other.iter())
            .all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "{what}: block {block:?} differs");
    }
}

fn full(map: &BlockMapSource, settings: TesdfSettings) -> Tesdf {
    let mut field = Tesdf::new(settings).unwrap();
    field.update(map).unwrap();
    field
}

#[test]
fn incremental_equals_full_along_a_simulated_flight() {
    let world = sim_sensors::worlds::depot();
    // A small noisy camera (64 x 48) so that classes flip between frames: every kind of change.
    let settings = DepthSettings {
        max_range_m: 4.0,
        parallel: false,
        ..DepthSettings::default()
    };
    let camera = PinholeCamera::d455_like().scaled(0.1);
    let mut depth_camera = DepthCamera::new(camera, settings).unwrap();
    let mut map = BlockMapSource::new(0.1);
    let field_settings = TesdfSettings::default();
    let mut field = Tesdf::new(field_settings).unwrap();
    // The same on one thread (the default recomputes chunks on the rayon pool).
    let mut serial = Tesdf::new(TesdfSettings {
        parallel: false,
        ..field_settings
    })
    .unwrap();
    let mut total_changed = 0;
    for k in 0..10 {
        let t = f64::from(k) * 0.35;
        let eye = Point3::new(t, 0.3 * t.sin(), 1.0 + 0.1 * t);
        let target = eye + Vector3::new(t.cos(), (0.7 * t).sin(), -0.15);
        let t_w_c = look_at(&eye, &target);
        let depth = depth_camera.render(&world, &t_w_c);
        integrate_depth(&mut map, &depth, depth_camera.camera(), &t_w_c, 1);
        let stats = field.update(&map).unwrap();
        assert_eq!(stats.full, k == 0);
        total_changed += stats.class_changed_blocks;
        let reference = full(&map, field_settings);
        assert_same(&field, &reference, &format!("frame {k}"));
        assert_same(&reference, &field, &format!("frame {k}"));
        serial.update(&map).unwrap();
        assert_same(&serial, &field, &format!("frame {k}, one thread"));
        assert_same(&field, &serial, &format!("frame {k}, one thread"));
    }
    assert!(total_changed > 50, "{total_changed}");
}

#[test]
fn erasing_and_unobserving_blocks_updates_the_field() {
    let settings = TesdfSettings {
        truncation_m: 0.3,
        ..TesdfSettings::default()
    };
    let mut map = BlockMapSource::new(0.1);
    classify_box(&mut map, [-10; 3], [20; 3], |_| Occupancy::Free);
    let mut field = full(&map, settings);
    // A wall, then a whole block back to unknown (the source calls it unobserved), then a
    // free pocket in the wall.
    classify_box(&mut map, [5, -10, -10], [6, 20, 20], |_| {
        Occupancy::Occupied
    });
    let first = field.update(&map).unwrap();
    assert!(!first.full && first.class_changed_blocks > 0);
    assert_same(&field, &full(&map, settings), "wall");
    classify_box(&mut map, [8, 8, 8], [15, 15, 15], |_| Occupancy::Unknown);
    field.update(&map).unwrap();
    assert_same(&field, &full(&map, settings), "unknown block");
    classify_box(&mut map, [5, 0, 0], [6, 2, 2], |_| Occupancy::Free);
    field.update(&map).unwrap();
    assert_same(&field, &full(&map, settings), "pocket");
    // Nothing changed: nothing recomputed.
    let idle = field.update(&map).unwrap();
    assert_eq!(idle.recomputed_blocks, 0);
    // A change of log-odds that keeps the classes (simulated by a set and reset) recomputes
    // nothing either: the classes are compared.
    map.set_voxel([0, 0, 0], Occupancy::Occupied);
    map.set_voxel([0, 0, 0], Occupancy::Free);
    let same = field.update(&map).unwrap();
    assert!(same.reported_blocks > 0);
    assert_eq!((same.class_changed_blocks, same.recomputed_blocks), (0, 0));
    assert_same(&field, &full(&map, settings), "unchanged");
}

#[test]
fn only_blocks_near_a_change_are_recomputed() {
    let settings = TesdfSettings {
        truncation_m: 0.5,
        ..TesdfSettings::default()
    };
    let mut map = BlockMapSource::new(0.05);
    classify_box(&mut map, [-40; 3], [40; 3], |_| Occupancy::Free);
    let mut field = full(&map, settings);
    map.set_voxel([3, 3, 3], Occupancy::Occupied);
    let stats = field.update(&map).unwrap();
    // One changed voxel; its dependants are the blocks with a sample (block t holds samples
    // 8 t ..= 8 t + 8 per axis) within h_b + s/2 = 10.5 voxels of it, the squared radius
    // rounded up to 111 and one more for safety: 112. Counted by brute force over samples.
    let dependants = |v: [i32; 3]| {
        let mut n = 0;
        for t in (-3..=3).flat_map(|x| (-3..=3).flat_map(move |y| (-3..=3).map(move |z| [x, y, z])))
        {
            let near = (0..=8).any(|i| {
                (0..=8).any(|j| {
                    (0..=8).any(|k| {
                        let d = [
                            8 * t[0] + i - v[0],
                            8 * t[1] + j - v[1],
                            8 * t[2] + k - v[2],
                        ];
                        d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= 112
                    })
                })
            });
            n += usize::from(near);
        }
        n
    };
    assert_eq!(stats.class_changed_blocks, 1);
    assert_eq!(stats.recomputed_blocks, dependants([3, 3, 3]), "{stats:?}");
    assert_eq!(stats.recomputed_blocks, 27);
    assert_same(&field, &full(&map, settings), "one voxel");
    // At a block's corner the radius reaches further on that side.
    map.set_voxel([7, 7, 7], Occupancy::Occupied);
    let stats = field.update(&map).unwrap();
    assert_eq!(stats.recomputed_blocks, dependants([7, 7, 7]), "{stats:?}");
    assert_same(&field, &full(&map, settings), "corner voxel");
}

#[test]
fn a_new_voxel_size_rebuilds_from_scratch() {
    let mut field = Tesdf::new(TesdfSettings::default()).unwrap();
    let mut a = BlockMapSource::new(0.05);
    classify_box(&mut a, [0; 3], [9; 3], |_| Occupancy::Free);
    field.update(&a).unwrap();
    let mut b = BlockMapSource::new(0.1);
    classify_box(&mut b, [0; 3], [9; 3], |_| Occupancy::Free);
    let stats = field.update(&b).unwrap();
    assert!(stats.full);
    assert_eq!(field.voxel_size_m(), Some(0.1));
    assert_same(&field, &full(&b, TesdfSettings::default()), "rebuilt");
}
