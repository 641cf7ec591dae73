//! Depth camera tests against analytic geometry and the world's exact distance.

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_types::PinholeCamera;

use crate::*;

/// A wall whose front face is the plane x = `x_m`.
fn wall_at_x(x_m: f64) -> World {
    World::new(vec![Object::cuboid(
        Point3::new(x_m + 0.5, 0.0, 0.0),
        Vector3::new(0.5, 50.0, 50.0),
        0.0,
        0,
    )])
    .unwrap()
}

fn small_cam() -> PinholeCamera {
    // Debug tests stay fast: a quarter-resolution D455.
    PinholeCamera::d455_like().scaled(0.25)
}

#[test]
fn fronto_parallel_plane_is_exact() {
    for &d in &[0.5, 2.0, 5.5] {
        let world = wall_at_x(d);
        let mut cam = DepthCamera::new(small_cam(), DepthSettings::noise_free()).unwrap();
        let depth = cam.render(
            &world,
            &look_at(&Point3::origin(), &Point3::new(1.0, 0.0, 0.0)),
        );
        for &z in depth.as_slice() {
            assert!(
                (f64::from(z) - d).abs() < 2e-6 * d.max(1.0),
                "want {d}, got {z}"
            );
        }
    }
}

#[test]
fn tilted_plane_matches_ray_plane_intersection() {
    // Plane n . p = c in the world, seen by a camera with distortion.
    let n = Vector3::new(1.0, 0.3, -0.2).normalize();
    let c = 3.0;
    let rot = nalgebra::UnitQuaternion::rotation_between(&Vector3::x(), &n).unwrap();
    let world = World::new(vec![Object {
        shape: ShapeKind::Box {
            half_extents_m: Vector3::new(0.5, 40.0, 40.0),
        },
        t_w_o: Isometry3::from_parts((n * (c + 0.5)).into(), rot),
        texture_id: 0,
    }])
    .unwrap();
    let mut camera = small_cam();
    camera.distortion = sensor_types::RadialTangential {
        k1: -0.05,
        k2: 0.01,
        p1: 1e-3,
        p2: -5e-4,
    };
    let t_w_c = look_at(&Point3::new(0.2, -0.1, 0.3), &Point3::new(2.0, 0.5, 0.0));
    let cam = DepthCamera::new(
        camera,
        DepthSettings {
            max_range_m: 20.0,
            ..DepthSettings::noise_free()
        },
    )
    .unwrap();
    let depth = cam.render_frame(&world, &t_w_c, 0);
    let mut checked = 0;
    for (u, v, &z) in depth.enumerate_pixels() {
        let ray_c = camera.unproject(&Point2::new(u as f64, v as f64)).unwrap();
        let o = t_w_c.translation.vector;
        let r_w = t_w_c.rotation * ray_c;
        let want = (c - n.dot(&o)) / n.dot(&r_w);
        if want > 0.3 && want < 20.0 {
            assert!(
                (f64::from(z) - want).abs() < 1e-5 * want,
                "({u},{v}) want {want} got {z}"
            );
            checked += 1;
        }
    }
    assert!(checked > depth.as_slice().len() / 2);
}

#[test]
fn out_of_range_is_invalid() {
    let cam = DepthCamera::new(small_cam(), DepthSettings::noise_free()).unwrap();
    let t = look_at(&Point3::origin(), &Point3::new(1.0, 0.0, 0.0));
    assert!(
        cam.render_frame(&wall_at_x(6.5), &t, 0)
            .as_slice()
            .iter()
            .all(|&z| z == 0.0)
    );
    assert!(
        cam.render_frame(&wall_at_x(0.2), &t, 0)
            .as_slice()
            .iter()
            .all(|&z| z == 0.0)
    );
    assert!(
        cam.render_frame(&World::default(), &t, 0)
            .as_slice()
            .iter()
            .all(|&z| z == 0.0)
    );
}

#[test]
fn back_projected_pixels_lie_on_surfaces() {
    let world = World::depot();
    let camera = small_cam();
    let cam = DepthCamera::new(camera, DepthSettings::noise_free()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut valid = 0usize;
    let mut total = 0usize;
    let mut worst: f64 = 0.0;
    for _ in 0..6 {
        // Random free viewpoints in the hall's aisle.
        let eye = loop {
            let p = Point3::new(
                rng.random_range(0.0..22.0),
                rng.random_range(-1.5..1.5),
                rng.random_range(0.5..3.0),
            );
            if world.distance(&p) > 0.3 {
                break p;
            }
        };
        let target = eye
            + Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.3..0.3),
            );
        let t_w_c = look_at(&eye, &target);
        let depth = cam.render_frame(&world, &t_w_c, 0);
        for (u, v, &z) in depth.enumerate_pixels() {
            total += 1;
            if z == 0.0 {
                continue;
            }
            valid += 1;
            assert!((0.3..=6.0).contains(&z));
            let p_w = t_w_c
                * camera
                    .unproject_depth(&Point2::new(u as f64, v as f64), f64::from(z))
                    .unwrap();
            let d = world.distance(&p_w);
            worst = worst.max(d.abs());
            assert!(d.abs() < 1e-3, "pixel ({u},{v}) z={z}: distance {d}");
        }
    }
    eprintln!("back-projection: {valid}/{total} valid pixels, worst |d| = {worst:.2e} m");
    assert!(valid > total / 3, "{valid}/{total}");
}

#[test]
fn depth_discontinuities_are_invalid() {
    // A pole 2 m in front of a wall at 5 m: its silhouette pixels are invalid.
    let mut objects = vec![Object::cuboid(
        Point3::new(5.5, 0.0, 0.0),
        Vector3::new(0.5, 50.0, 50.0),
        0.0,
        0,
    )];
    objects.push(Object::upright_cylinder(
        Point3::new(2.0, 0.0, -5.0),
        0.2,
        10.0,
        0,
    ));
    let world = World::new(objects).unwrap();
    let cam = DepthCamera::new(small_cam(), DepthSettings::noise_free()).unwrap();
    let t = look_at(&Point3::origin(), &Point3::new(1.0, 0.0, 0.0));
    let truth = cam.render_true_depth(&world, &t);
    let depth = cam.render_frame(&world, &t, 0);
    let w = depth.width();
    let mut edge_pixels = 0;
    for (x, y, &z) in truth.enumerate_pixels() {
        if x + 1 < w {
            let zr = *truth.get(x + 1, y).unwrap();
            if (zr - z).abs() > 1.0 {
                edge_pixels += 1;
                assert!(*depth.get(x, y).unwrap() == 0.0);
                assert!(*depth.get(x + 1, y).unwrap() == 0.0);
            }
        }
    }
    assert!(edge_pixels >= 2 * depth.height(), "{edge_pixels}");
    let valid = depth.as_slice().iter().filter(|&&z| z > 0.0).count();
    assert!(valid > depth.as_slice().len() * 8 / 10);
}

#[test]
fn noise_std_follows_z_squared_model() {
    let settings = DepthSettings {
        seed: 11,
        parallel: false,
        ..DepthSettings::default()
    };
    let t = look_at(&Point3::origin(), &Point3::new(1.0, 0.0, 0.0));
    for &d in &[1.5, 4.0, 5.8] {
        let world = wall_at_x(d);
        let mut cam = DepthCamera::new(small_cam(), settings).unwrap();
        let mut residuals = Vec::new();
        for _ in 0..3 {
            let img = cam.render(&world, &t);
            residuals.extend(
                img.as_slice()
                    .iter()
                    .filter(|&&z| z > 0.0)
                    .map(|&z| f64::from(z) - d),
            );
        }
        let n = residuals.len() as f64;
        assert!(n > 50_000.0);
        let mean = residuals.iter().sum::<f64>() / n;
        let std = (residuals.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let model = settings.noise_sigma_at_1m_m * d * d;
        assert!(
            (std / model - 1.0).abs() < 0.1,
            "d={d}: std {std}, model {model}"
        );
        assert!(mean.abs() < 0.05 * model, "d={d}: bias {mean}");
    }
}

#[test]
fn noise_is_seeded_and_varies_per_frame() {
    let world = wall_at_x(3.0);
    let t = look_at(&Point3::origin(), &Point3::new(1.0, 0.0, 0.0));
    let a = DepthCamera::new(
        small_cam(),
        DepthSettings {
            seed: 3,
            ..DepthSettings::default()
        },
    )
    .unwrap();
    let b = DepthCamera::new(
        small_cam(),
        DepthSettings {
            seed: 3,
            parallel: false,
            ..DepthSettings::default()
        },
    )
    .unwrap();
    let c = DepthCamera::new(
        small_cam(),
        DepthSettings {
            seed: 4,
            ..DepthSettings::default()
        },
    )
    .unwrap();
    assert_eq!(a.render_frame(&world, &t, 0), b.render_frame(&world, &t, 0));
    assert_ne!(a.render_frame(&world, &t, 0), a.render_frame(&world, &t, 1));
    assert_ne!(a.render_frame(&world, &t, 0), c.render_frame(&world, &t, 0));
}

#[test]
fn invalid_settings_are_rejected() {
    let bad = [
        DepthSettings {
            min_range_m: -1.0,
            ..DepthSettings::default()
        },
        DepthSettings {
            max_range_m: 0.1,
            ..DepthSettings::default()
        },
        DepthSettings {
            noise_sigma_at_1m_m: f64::NAN,
            ..DepthSettings::default()
        },
    ];
    assert_eq!(DepthSettings::default().validate(), Ok(()));
    for s in bad {
        assert!(s.validate().is_err());
        assert!(DepthCamera::new(small_cam(), s).is_err());
    }
    assert!(
        DepthCamera::new(
            PinholeCamera::ideal(0, 1, 1.0, 1.0, 0.0, 0.0),
            DepthSettings::default()
        )
        .is_err()
    );
}

#[test]
fn a_longer_range_adds_far_returns_and_keeps_the_near_pixels() {
    // Down the depot's hall: the default 6 m range leaves the far shelves and walls at 0;
    // 30 m returns them, and every pixel valid at 6 m is unchanged, noise included (a pixel's
    // noise depends only on the seed, the frame and the pixel).
    let world = World::depot();
    let t = look_at(&Point3::new(0.0, 0.0, 1.2), &Point3::new(10.0, 1.0, 1.0));
    let near_cam = DepthCamera::new(small_cam(), DepthSettings::default()).unwrap();
    let far_cam = DepthCamera::new(
        small_cam(),
        DepthSettings {
            max_range_m: 30.0,
            ..DepthSettings::default()
        },
    )
    .unwrap();
    let (near, far) = (
        near_cam.render_frame(&world, &t, 5),
        far_cam.render_frame(&world, &t, 5),
    );
    let truth = far_cam.render_true_depth(&world, &t);
    let (mut kept, mut far_returns) = (0usize, 0usize);
    for ((&a, &b), &z) in near
        .as_slice()
        .iter()
        .zip(far.as_slice())
        .zip(truth.as_slice())
    {
        if a > 0.0 {
            assert_eq!(a.to_bits(), b.to_bits());
            kept += 1;
        } else if b > 0.0 && z > 6.0 {
            far_returns += 1;
            assert!((b - z).abs() < 6.0 * 0.0022 * z * z, "{b} vs {z}");
        }
    }
    let n = near.as_slice().len();
    assert!(kept > n / 10, "{kept}/{n}");
    assert!(far_returns > n / 10, "{far_returns}/{n}");
}
