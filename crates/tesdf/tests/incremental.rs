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

/// A short flight through the depot with a small noisy camera (64 x 48), so that classes flip
/// between frames (every kind of change), integrated into a 0.1 m map: calls `each` after
/// every frame with the frame number, the map and the camera position.
fn small_camera_flight(mut each: impl FnMut(usize, &BlockMapSource, &Point3<f64>)) {
    let world = sim_sensors::worlds::depot();
    let settings = DepthSettings {
        max_range_m: 4.0,
        parallel: false,
        ..DepthSettings::default()
    };
    let camera = PinholeCamera::d455_like().scaled(0.1);
    let mut depth_camera = DepthCamera::new(camera, settings).unwrap();
    let mut map = BlockMapSource::new(0.1);
    for k in 0..10 {
        let t = k as f64 * 0.35;
        let eye = Point3::new(t, 0.3 * t.sin(), 1.0 + 0.1 * t);
        let target = eye + Vector3::new(t.cos(), (0.7 * t).sin(), -0.15);
        let t_w_c = look_at(&eye, &target);
        let depth = depth_camera.render(&world, &t_w_c);
        integrate_depth(&mut map, &depth, depth_camera.camera(), &t_w_c, 1);
        each(k, &map, &eye);
    }
}

#[test]
fn incremental_equals_full_along_a_simulated_flight() {
    let field_settings = TesdfSettings::default();
    let mut field = Tesdf::new(field_settings).unwrap();
    // The same on one thread (the default recomputes chunks on the rayon pool).
    let mut serial = Tesdf::new(TesdfSettings {
        parallel: false,
        ..field_settings
    })
    .unwrap();
    let mut total_changed = 0;
    small_camera_flight(|k, map, _| {
        let stats = field.update(map).unwrap();
        assert_eq!(stats.full, k == 0);
        total_changed += stats.class_changed_blocks;
        let reference = full(map, field_settings);
        assert_same(&field, &reference, &format!("frame {k}"));
        assert_same(&reference, &field, &format!("frame {k}"));
        serial.update(map).unwrap();
        assert_same(&serial, &field, &format!("frame {k}, one thread"));
        assert_same(&field, &serial, &format!("frame {k}, one thread"));
    });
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

/// Squared distance, metres, from `p` to the nearest sample (voxel centre `8 t + i`, `i` in
/// `0 ..= 8` per axis) of block `t`, by brute force over the samples.
fn nearest_sample2(p: &Point3<f64>, t: [i32; 3], s: f64) -> f64 {
    let mut best = f64::INFINITY;
    for i in 0..=8 {
        for j in 0..=8 {
            for k in 0..=8 {
                let c = support::centre([8 * t[0] + i, 8 * t[1] + j, 8 * t[2] + k], s);
                best = best.min((c - p).norm_squared());
            }
        }
    }
    best
}

#[test]
fn a_focused_update_is_exact_near_the_focus_and_everywhere_it_is_not_pending() {
    use rand::{Rng, SeedableRng};
    use tesdf::SampleStatus;
    let s = 0.1;
    let radius = 1.2;
    let focused_settings = TesdfSettings {
        focus_radius_m: radius,
        focus_block_budget: 3,
        ..TesdfSettings::default()
    };
    let mut field = Tesdf::new(focused_settings).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let (mut max_pending, mut near_queries, mut pending_queries) = (0, 0, 0);
    let mut last_map = None;
    small_camera_flight(|k, map, eye| {
        let eye = *eye;
        let stats = field.update_around(map, &eye).unwrap();
        assert_eq!(stats.pending_blocks, field.pending_blocks());
        max_pending = max_pending.max(field.pending_blocks());
        let reference = full(map, TesdfSettings::default());
        // Every block that is not pending is the full recomputation's, bit for bit; every
        // block the full recomputation stores is stored or pending.
        for (block, samples) in field.blocks() {
            assert!(!field.is_pending(block));
            let want = reference
                .block_samples(block)
                .unwrap_or_else(|| panic!("frame {k}: {block:?} is not in the full field"));
            assert!(
                samples
                    .iter()
                    .zip(want.iter())
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "frame {k}: block {block:?} differs"
            );
        }
        for (block, _) in reference.blocks() {
            assert!(
                field.block_samples(block).is_some() || field.is_pending(block),
                "frame {k}: {block:?} neither stored nor pending"
            );
            // No pending block has a sample within the radius of the focus.
            if field.is_pending(block) {
                assert!(nearest_sample2(&eye, block, s) > radius * radius);
            }
        }
        // Queries within the radius equal the full field's; on pending blocks they say so.
        for _ in 0..2000 {
            let d = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let p = eye + d * (1.5 * radius);
            let (got, want) = (field.sample(&p), reference.sample(&p));
            if (p - eye).norm() <= radius {
                assert_eq!(got, want, "frame {k}: {p:?}");
                near_queries += 1;
            } else if got.status == SampleStatus::Pending {
                assert_eq!((got.h_m, got.gradient), (-0.5, Vector3::zeros()));
                pending_queries += 1;
            } else {
                assert_eq!(got, want, "frame {k}: {p:?} (not pending)");
            }
        }
        last_map = Some(map.clone());
    });
    let map = last_map.unwrap();
    assert!(
        max_pending > 20,
        "{max_pending}: the test must leave blocks pending"
    );
    assert!(
        near_queries > 2000 && pending_queries > 100,
        "{near_queries} {pending_queries}"
    );
    // A full update brings the rest up to date.
    let stats = field.update(&map).unwrap();
    assert_eq!((stats.pending_blocks, field.pending_blocks()), (0, 0));
    let reference = full(&map, TesdfSettings::default());
    assert_same(&field, &reference, "completed");
    assert_same(&reference, &field, "completed");
}

#[test]
fn extra_blocks_catch_up_nearest_first_without_new_data() {
    let settings = TesdfSettings {
        focus_radius_m: 0.0,
        focus_block_budget: 10,
        ..TesdfSettings::default()
    };
    let mut map = BlockMapSource::new(0.05);
    // A free slab 6 m long in x: one row of chunks.
    classify_box(&mut map, [0, 0, 0], [119, 15, 15], |_| Occupancy::Free);
    let mut field = Tesdf::new(settings).unwrap();
    // The focus far beyond the +x end: nothing is within the radius.
    let focus = Point3::new(100.0, 0.4, 0.4);
    let first = field.update_around(&map, &focus).unwrap();
    assert!(first.full);
    assert_eq!(first.recomputed_blocks, 10);
    let total = first.pending_blocks + 10;
    // The computed blocks lie in the chunk nearest the focus (the +x end).
    let reference = full(&map, TesdfSettings::default());
    assert_eq!(reference.stored_blocks(), total);
    let max_pending_x = reference
        .blocks()
        .filter(|(b, _)| field.is_pending(*b))
        .map(|(b, _)| b[0])
        .max()
        .unwrap();
    for (b, _) in field.blocks() {
        assert!(
            b[0] >= max_pending_x.min(15) - 1,
            "{b:?} computed before x {max_pending_x}"
        );
    }
    // Same revision, no new data: each update computes 10 more until none is left.
    let mut rounds = 1;
    while field.pending_blocks() > 0 {
        let stats = field.update_around(&map, &focus).unwrap();
        assert!(stats.recomputed_blocks <= 10);
        assert!(stats.recomputed_blocks > 0);
        rounds += 1;
        assert!(rounds < 1000);
    }
    assert_eq!(rounds, total.div_ceil(10));
    assert_same(&field, &reference, "caught up");
    assert_same(&reference, &field, "caught up");
    // Then an update with nothing to do does nothing.
    let idle = field.update_around(&map, &focus).unwrap();
    assert_eq!(idle, tesdf::UpdateStats::default());
}

#[test]
fn a_focus_that_is_not_finite_recomputes_only_the_extra_blocks() {
    let settings = TesdfSettings {
        focus_block_budget: 4,
        ..TesdfSettings::default()
    };
    let mut map = BlockMapSource::new(0.05);
    classify_box(&mut map, [0; 3], [31; 3], |_| Occupancy::Free);
    for focus in [
        Point3::new(f64::NAN, 0.0, f64::INFINITY),
        Point3::new(f64::NAN, f64::NAN, f64::NAN),
        Point3::new(f64::NAN, 0.4, 0.4),
        Point3::new(0.4, f64::NEG_INFINITY, 0.4),
    ] {
        let mut field = Tesdf::new(settings).unwrap();
        let stats = field.update_around(&map, &focus).unwrap();
        assert_eq!(stats.recomputed_blocks, 4, "{focus:?}");
        assert!(stats.pending_blocks > 0);
    }
    let bad = Tesdf::new(TesdfSettings {
        focus_radius_m: -1.0,
        ..TesdfSettings::default()
    });
    assert!(
        matches!(bad, Err(tesdf::TesdfError::InvalidFocusRadius(r)) if r.to_bits() == (-1.0f64).to_bits())
    );
    let nan = Tesdf::new(TesdfSettings {
        focus_radius_m: f64::NAN,
        ..TesdfSettings::default()
    });
    assert!(matches!(nan, Err(tesdf::TesdfError::InvalidFocusRadius(_))));
}

#[test]
fn queries_within_the_radius_are_exact_at_its_edge_and_for_any_radius() {
    use tesdf::SampleStatus;
    let mut map = BlockMapSource::new(0.05);
    classify_box(&mut map, [0; 3], [119, 15, 15], |_| Occupancy::Free);
    // A radius ending exactly where a block's samples begin (0.425 m = the centre of voxel 8,
    // the first sample of block 1): rounding must not leave that block pending.
    let edge = TesdfSettings {
        focus_radius_m: 0.425,
        focus_block_budget: 0,
        ..TesdfSettings::default()
    };
    let mut field = Tesdf::new(edge).unwrap();
    field
        .update_around(&map, &Point3::new(0.0, 0.2, 0.2))
        .unwrap();
    let p = Point3::new(0.425, 0.2, 0.2);
    assert_eq!(field.sample(&p).status, SampleStatus::Mapped);
    assert_eq!(field.sample(&p), full(&map, edge).sample(&p));
    // A huge radius (beyond the chunk index range) still covers every block: first all
    // pending (focus at infinity), then everything near the focus is due.
    let huge = TesdfSettings {
        focus_radius_m: 1e10,
        focus_block_budget: 0,
        ..TesdfSettings::default()
    };
    let mut field = Tesdf::new(huge).unwrap();
    let stats = field
        .update_around(&map, &Point3::new(f64::INFINITY, 0.0, 0.0))
        .unwrap();
    assert_eq!(stats.recomputed_blocks, 0);
    field
        .update_around(&map, &Point3::new(0.4, 0.4, 0.4))
        .unwrap();
    assert_eq!(field.pending_blocks(), 0);
    assert_same(&field, &full(&map, huge), "huge radius");
    // An affected block near the focus that was pending is no longer pending once computed.
    let small = TesdfSettings {
        focus_radius_m: 0.5,
        focus_block_budget: 0,
        ..TesdfSettings::default()
    };
    let mut field = Tesdf::new(small).unwrap();
    field
        .update_around(&map, &Point3::new(f64::INFINITY, 0.0, 0.0))
        .unwrap();
    let all = field.pending_blocks();
    map.set_voxel([3, 3, 3], Occupancy::Occupied);
    let stats = field
        .update_around(&map, &Point3::new(0.2, 0.2, 0.2))
        .unwrap();
    assert!(stats.recomputed_blocks > 0);
    assert_eq!(field.pending_blocks(), all - stats.recomputed_blocks);
    for (b, _) in field.blocks() {
        assert!(!field.is_pending(b), "{b:?} stored and pending");
    }
}

#[test]
fn refresh_around_brings_a_second_neighbourhood_up_to_date_from_the_last_update() {
    use rand::{Rng, SeedableRng};
    let settings = TesdfSettings {
        focus_radius_m: 0.6,
        focus_block_budget: 0,
        ..TesdfSettings::default()
    };
    let mut map = BlockMapSource::new(0.05);
    classify_box(&mut map, [0; 3], [119, 15, 15], |c| {
        // A pillar in the corridor.
        if (c.x - 4.0).abs() < 0.2 && (c.y - 0.4).abs() < 0.2 {
            Occupancy::Occupied
        } else {
            Occupancy::Free
        }
    });
    let mut field = Tesdf::new(settings).unwrap();
    field
        .update_around(&map, &Point3::new(0.4, 0.4, 0.4))
        .unwrap();
    let reference = full(&map, settings);
    let other = Point3::new(4.2, 0.4, 0.4);
    assert_eq!(field.sample(&other).status, tesdf::SampleStatus::Pending);
    // A change after the last update is not seen until the next update: the refresh uses the
    // classes of the last update.
    map.set_voxel([84, 8, 8], Occupancy::Occupied);
    let n = field.refresh_around(&other);
    assert!(n > 0);
    assert_eq!(field.refresh_around(&other), 0, "nothing left there");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    for _ in 0..3000 {
        let d = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if d.norm() > 1.0 {
            continue;
        }
        let p = other + d * 0.6;
        assert_eq!(field.sample(&p), reference.sample(&p), "{p:?}");
    }
    for (b, samples) in field.blocks() {
        assert!(!field.is_pending(b));
        let want = reference.block_samples(b).unwrap();
        assert!(
            samples
                .iter()
                .zip(want.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
    }
    // The next update sees the change and leaves its blocks pending (far from its focus): a
    // refresh at the same point as before is not a repeat, and brings them up to date.
    field
        .update_around(&map, &Point3::new(0.4, 0.4, 0.4))
        .unwrap();
    assert_eq!(field.sample(&other).status, tesdf::SampleStatus::Pending);
    assert!(field.refresh_around(&other) > 0);
    assert_eq!(field.refresh_around(&other), 0);
    let changed = full(&map, settings);
    assert_ne!(changed.sample(&other), reference.sample(&other));
    assert_eq!(field.sample(&other), changed.sample(&other));
    // Before any update, and at a point that is not finite: nothing to do.
    let mut empty = Tesdf::new(settings).unwrap();
    assert_eq!(empty.refresh_around(&other), 0);
    assert_eq!(field.refresh_around(&Point3::new(f64::NAN, 0.0, 0.0)), 0);
}
