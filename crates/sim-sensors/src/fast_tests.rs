//! The renderers' fast path against the reference: parry's BVH ray cast (`World::cast_ray`).

use glam::Vec3;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_types::PinholeCamera;

use crate::convert::{pose_from_isometry, vector_from_vec3};
use crate::fast::{FastHit, TiledRays, View, render_tiles};
use crate::raster::pixel_rays;
use crate::worlds::{ClutterSettings, random_clutter};
use crate::*;

const REL_TOL: f64 = 1e-4;

/// A closed box mesh (12 triangles) and an open quad, as OBJ meshes.
fn mesh_objects(rng: &mut ChaCha8Rng) -> Vec<Object> {
    let h = 0.4;
    let v: Vec<Point3<f64>> = (0..8)
        .map(|i| {
            Point3::new(
                if i & 1 == 0 { -h } else { h },
                if i & 2 == 0 { -h } else { h },
                if i & 4 == 0 { -h } else { h },
            )
        })
        .collect();
    let t = vec![
        [0, 2, 1],
        [1, 2, 3],
        [4, 5, 6],
        [5, 7, 6],
        [0, 1, 4],
        [1, 5, 4],
        [2, 6, 3],
        [3, 6, 7],
        [0, 4, 2],
        [2, 4, 6],
        [1, 3, 5],
        [3, 7, 5],
    ];
    let quad = ShapeKind::Mesh {
        vertices_m: vec![
            Point3::new(-1.0, -1.0, 0.0),
            Point3::new(1.0, -1.0, 0.0),
            Point3::new(1.0, 1.0, 0.0),
            Point3::new(-1.0, 1.0, 0.0),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
    };
    let mut pose = || {
        Isometry3::from_parts(
            Translation3::new(
                rng.random_range(-6.0..6.0),
                rng.random_range(-6.0..6.0),
                rng.random_range(0.5..3.0),
            ),
            UnitQuaternion::from_euler_angles(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            ),
        )
    };
    let mut o = Vec::new();
    for _ in 0..3 {
        o.push(Object {
            shape: ShapeKind::Mesh {
                vertices_m: v.clone(),
                triangles: t.clone(),
            },
            t_w_o: pose(),
            texture_id: 1,
        });
        o.push(Object {
            shape: quad.clone(),
            t_w_o: pose(),
            texture_id: 2,
        });
    }
    o
}

/// Random clutter with arbitrarily rotated primitives and meshes.
fn rotated_clutter(seed: u64) -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut o = random_clutter(&ClutterSettings {
        seed,
        half_extent_m: [8.0, 8.0],
        count: 60,
        ..ClutterSettings::default()
    })
    .objects()
    .to_vec();
    for _ in 0..30 {
        let shape = match rng.random_range(0..4) {
            0 => ShapeKind::Box {
                half_extents_m: Vector3::new(
                    rng.random_range(0.05..1.0),
                    rng.random_range(0.05..1.0),
                    rng.random_range(0.05..1.0),
                ),
            },
            1 => ShapeKind::Cylinder {
                radius_m: rng.random_range(0.05..0.8),
                half_height_m: rng.random_range(0.05..1.5),
            },
            2 => ShapeKind::Capsule {
                radius_m: rng.random_range(0.05..0.5),
                half_height_m: rng.random_range(0.0..1.0),
            },
            _ => ShapeKind::Sphere {
                radius_m: rng.random_range(0.05..0.8),
            },
        };
        o.push(Object {
            shape,
            t_w_o: Isometry3::from_parts(
                Translation3::new(
                    rng.random_range(-8.0..8.0),
                    rng.random_range(-8.0..8.0),
                    rng.random_range(0.0..4.0),
                ),
                UnitQuaternion::from_euler_angles(
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-3.0..3.0),
                ),
            ),
            texture_id: 3,
        });
    }
    o.extend(mesh_objects(&mut rng));
    World::new(o).unwrap()
}

fn worlds() -> Vec<(String, World)> {
    let mut w = vec![
        ("depot".to_string(), World::depot()),
        ("forest".to_string(), World::forest()),
        ("bridge".to_string(), World::bridge()),
    ];
    for seed in 0..3 {
        w.push((format!("clutter {seed}"), rotated_clutter(seed)));
    }
    w
}

/// The fast path for one ray `origin + t * t_w_c.rotation * r` (`r.z = 1`), through a 1 x 1
/// tiled render.
fn fast_cast(world: &World, t_w_c: &Isometry3<f64>, r: Vec3, max_toi: f32) -> Option<FastHit> {
    let rays = TiledRays::new(vec![Some(r)], 1);
    let view = View::new(world, &pose_from_isometry(t_w_c), &rays, max_toi);
    let mut out = [None];
    render_tiles(&view, &rays, &mut out, false, true, |_, hits, px| {
        px[0] = hits.get(0);
    });
    out[0]
}

/// Whether the reference cast of a ray changes when its origin moves sideways by `eps`: it
/// flips between hit and miss, jumps to another surface (> 1 cm), or (with `normals`) turns
/// its normal: the ray passes near a silhouette or a crease.
fn near_edge(
    world: &World,
    o: &Point3<f64>,
    d: &Vector3<f64>,
    max: f64,
    eps: f64,
    normals: bool,
) -> bool {
    let base = world.cast_ray(o, d, max);
    let u = d.cross(&Vector3::new(0.3, -0.5, 0.8)).normalize();
    let v = d.normalize().cross(&u);
    [u, -u, v, -v].iter().any(|off| {
        let moved = world.cast_ray(&(o + off * eps), d, max);
        match (base, moved) {
            (Some(a), Some(b)) => {
                (a.toi - b.toi).abs() > 0.01 || (normals && (a.normal - b.normal).norm() > 1e-3)
            }
            (None, None) => false,
            _ => true,
        }
    })
}

/// Exact (f64) solid entry of a ray into a z-axis cylinder object: `(toi, outward normal)`.
/// Parry casts rays on cylinders by GJK, whose distances are off by up to ~1e-4 relative and
/// normals by ~1e-2: the test holds cylinder hits to this truth instead.
fn cylinder_truth(
    o: &Object,
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
) -> Option<(f64, Vector3<f64>)> {
    let ShapeKind::Cylinder {
        radius_m: r,
        half_height_m: hh,
    } = o.shape
    else {
        return None;
    };
    let p = o.t_w_o.inverse_transform_point(origin);
    let d = o.t_w_o.inverse_transform_vector(dir);
    let a = d.x * d.x + d.y * d.y;
    let (l0, l1) = if a > 0.0 {
        let b = p.x * d.x + p.y * d.y;
        let disc = b * b - a * (p.x * p.x + p.y * p.y - r * r);
        if disc < 0.0 {
            return None;
        }
        ((-b - disc.sqrt()) / a, (-b + disc.sqrt()) / a)
    } else {
        (f64::NEG_INFINITY, f64::INFINITY)
    };
    let (z0, z1) = if d.z != 0.0 {
        let (u, v) = ((-hh - p.z) / d.z, (hh - p.z) / d.z);
        (u.min(v), u.max(v))
    } else {
        (f64::NEG_INFINITY, f64::INFINITY)
    };
    let (t0, t1) = (l0.max(z0), l1.min(z1));
    if t1 < t0.max(0.0) {
        return None;
    }
    let q = p + d * t0;
    let n = if z0 > l0 {
        Vector3::new(0.0, 0.0, -d.z.signum())
    } else {
        Vector3::new(q.x, q.y, 0.0).normalize()
    };
    Some((t0.max(0.0), o.t_w_o.rotation * n))
}

/// The reference hit: parry's BVH cast, with the distance and normal of a cylinder hit
/// replaced by the exact ones of [`cylinder_truth`]; `true` if parry's hit is a cylinder
/// that the exact ray misses (a grazing ray within GJK's tolerance of the silhouette).
fn reference(world: &World, o: &Point3<f64>, d: &Vector3<f64>, max: f64) -> (Option<RayHit>, bool) {
    let Some(mut hit) = world.cast_ray(o, d, max) else {
        return (None, false);
    };
    let object = &world.objects()[hit.object];
    match cylinder_truth(object, o, d) {
        Some((t, n)) => {
            hit.toi = t;
            hit.normal = n;
        }
        None if matches!(object.shape, ShapeKind::Cylinder { .. }) => return (Some(hit), true),
        None => {}
    }
    (Some(hit), false)
}

#[test]
fn fast_path_equals_parry_reference_on_random_rays() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for (name, world) in worlds() {
        let (lo, hi) = world.bounds().unwrap();
        let (mut hits, mut edge, mut normal_checked, mut normal_bad) = (0, 0, 0, 0);
        let n = 3000;
        for _ in 0..n {
            let origin = Point3::new(
                rng.random_range(lo.x..hi.x),
                rng.random_range(lo.y..hi.y),
                rng.random_range(lo.z..hi.z.min(lo.z + 6.0)),
            );
            let t_w_c = Isometry3::from_parts(
                Translation3::from(origin.coords),
                UnitQuaternion::from_euler_angles(
                    rng.random_range(-3.2..3.2),
                    rng.random_range(-3.2..3.2),
                    rng.random_range(-3.2..3.2),
                ),
            );
            let r = Vec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                1.0,
            );
            let dir = t_w_c.rotation * vector_from_vec3(r);
            let max = rng.random_range(1.0..30.0);
            let (reference, grazing) = reference(&world, &origin, &dir, max);
            let fast = fast_cast(&world, &t_w_c, r, max as f32);
            let agree = match (&reference, &fast) {
                (None, None) => true,
                (Some(a), Some(b)) => (a.toi - f64::from(b.toi)).abs() <= REL_TOL * a.toi.max(1.0),
                _ => false,
            };
            if !agree {
                assert!(
                    grazing || near_edge(&world, &origin, &dir, max, 1e-4, false),
                    "{name}: ray from {origin:?} along {dir:?} (max {max}): parry {reference:?}, fast {fast:?}"
                );
                edge += 1;
                continue;
            }
            if let (Some(a), Some(b)) = (reference, fast) {
                hits += 1;
                if a.toi > 1e-3 && !near_edge(&world, &origin, &dir, max, 1e-3, true) {
                    normal_checked += 1;
                    if (a.normal - vector_from_vec3(b.normal)).norm() > 1e-3 {
                        normal_bad += 1;
                    }
                }
            }
        }
        eprintln!(
            "{name}: {hits}/{n} hits agree, {edge} silhouette-edge differences, \
             {normal_bad}/{normal_checked} normals differ"
        );
        assert!(hits > n / 4, "{name}: only {hits} hits");
        assert!(edge <= n / 100, "{name}: {edge} edge differences");
        // Normals differ only where two faces meet within the tolerance (edges, coplanar
        // contacts of touching objects).
        assert!(
            normal_bad * 200 <= normal_checked,
            "{name}: {normal_bad} normals differ"
        );
    }
}

#[test]
fn tiled_depth_render_equals_per_pixel_parry_casts() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let camera = PinholeCamera::d455_like().scaled(0.25);
    let rays = pixel_rays(&camera);
    for (name, world) in worlds() {
        let cam = DepthCamera::new(camera, DepthSettings::noise_free()).unwrap();
        for _ in 0..2 {
            let eye = loop {
                let p = Point3::new(
                    rng.random_range(-4.0..20.0),
                    rng.random_range(-4.0..4.0),
                    rng.random_range(0.5..3.0),
                );
                if world.distance(&p) > 0.2 {
                    break p;
                }
            };
            let target = eye
                + Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.5..0.5),
                );
            let t_w_c = look_at(&eye, &target);
            let depth = cam.render_true_depth(&world, &t_w_c);
            let mut edge = 0;
            for (i, (&z, r)) in depth.as_slice().iter().zip(&rays).enumerate() {
                let r = r.unwrap();
                let dir = t_w_c.rotation * vector_from_vec3(r);
                let max = 7.0;
                let (hit, grazing) = reference(&world, &eye, &dir, max);
                let reference = hit.map_or(0.0, |h| h.toi);
                let ok = (reference - f64::from(z)).abs() <= REL_TOL * reference.max(1.0);
                if !ok {
                    assert!(
                        grazing || near_edge(&world, &eye, &dir, max, 1e-4, false),
                        "{name}: pixel {i}: parry {reference}, tiled {z}"
                    );
                    edge += 1;
                }
            }
            assert!(
                edge * 1000 <= depth.as_slice().len(),
                "{name}: {edge} edges"
            );
        }
    }
}
