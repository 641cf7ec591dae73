//! World tests against analytic geometry.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::worlds::{ClutterSettings, START_POINT, random_clutter};
use crate::*;

type Sdf = Box<dyn Fn(&Point3<f64>) -> f64>;

/// Analytic SDF of an axis-aligned box.
fn sdf_box(p: &Point3<f64>, c: &Point3<f64>, h: &Vector3<f64>) -> f64 {
    let q = (p - c).abs() - h;
    let outside = q.map(|v| v.max(0.0)).norm();
    outside + q.max().min(0.0)
}

fn sdf_cylinder_z(p: &Point3<f64>, base: &Point3<f64>, r: f64, height: f64) -> f64 {
    let d = p - base;
    let rho = d.xy().norm() - r;
    let z = (d.z - height / 2.0).abs() - height / 2.0;
    let outside = (rho.max(0.0).powi(2) + z.max(0.0).powi(2)).sqrt();
    outside + rho.max(z).min(0.0)
}

fn sdf_capsule(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>, r: f64) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm() - r
}

fn random_point(rng: &mut ChaCha8Rng, half: f64) -> Point3<f64> {
    Point3::new(
        rng.random_range(-half..half),
        rng.random_range(-half..half),
        rng.random_range(-half..half),
    )
}

#[test]
fn primitive_signed_distances_match_analytic() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let c = Point3::new(0.3, -0.2, 0.5);
    let h = Vector3::new(0.5, 0.8, 0.3);
    let base = Point3::new(-0.1, 0.2, -0.6);
    let (a, b) = (Point3::new(-0.5, 0.1, 0.0), Point3::new(0.4, 0.6, 0.7));
    let cases: Vec<(World, Sdf)> = vec![
        (
            World::new(vec![Object::cuboid(c, h, 0.0, 0)]).unwrap(),
            Box::new(move |p| sdf_box(p, &c, &h)),
        ),
        (
            World::new(vec![Object::sphere(c, 0.7, 0)]).unwrap(),
            Box::new(move |p| (p - c).norm() - 0.7),
        ),
        (
            World::new(vec![Object::upright_cylinder(base, 0.4, 1.2, 0)]).unwrap(),
            Box::new(move |p| sdf_cylinder_z(p, &base, 0.4, 1.2)),
        ),
        (
            World::new(vec![Object::capsule_between(a, b, 0.25, 0)]).unwrap(),
            Box::new(move |p| sdf_capsule(p, &a, &b, 0.25)),
        ),
    ];
    for (k, (world, sdf)) in cases.iter().enumerate() {
        let mut inside = 0;
        for _ in 0..2000 {
            let p = random_point(&mut rng, 1.5);
            let (want, got) = (sdf(&p), world.distance(&p));
            inside += usize::from(want < 0.0);
            assert!(
                (want - got).abs() < 2e-5,
                "case {k} at {p}: analytic {want}, world {got}"
            );
        }
        assert!(inside > 20, "case {k}: too few inside samples ({inside})");
    }
}

#[test]
fn rotated_box_and_union_match_brute_force() {
    // Oracle: the min over objects of the analytic SDF, outside all objects.
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut objects = Vec::new();
    let mut sdfs: Vec<Sdf> = Vec::new();
    for _ in 0..60 {
        let c = random_point(&mut rng, 8.0);
        if rng.random_bool(0.5) {
            let h = Vector3::new(
                rng.random_range(0.1..0.6),
                rng.random_range(0.1..0.6),
                rng.random_range(0.1..0.6),
            );
            let yaw = rng.random_range(0.0..3.0);
            objects.push(Object::cuboid(c, h, yaw, 0));
            let rot = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
            sdfs.push(Box::new(move |p| {
                sdf_box(
                    &Point3::from(rot.inverse() * (p - c)),
                    &Point3::origin(),
                    &h,
                )
            }));
        } else {
            let r = rng.random_range(0.1..0.6);
            objects.push(Object::sphere(c, r, 0));
            sdfs.push(Box::new(move |p| (p - c).norm() - r));
        }
    }
    let world = World::new(objects).unwrap();
    let mut checked = 0;
    for _ in 0..3000 {
        let p = random_point(&mut rng, 9.0);
        let want = sdfs.iter().map(|f| f(&p)).fold(f64::INFINITY, f64::min);
        if want > 0.0 {
            let got = world.distance(&p);
            assert!(
                (got - want).abs() < 1e-4,
                "at {p}: brute force {want}, world {got}"
            );
            checked += 1;
        } else {
            assert!(world.distance(&p) <= 0.0);
        }
    }
    assert!(checked > 2000);
}

#[test]
fn closed_obj_mesh_is_a_signed_box() {
    let obj = "v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\n\
               f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n";
    let (v, t) = parse_obj(obj).unwrap();
    let world = World::new(vec![Object {
        shape: ShapeKind::Mesh {
            vertices_m: v,
            triangles: t,
        },
        t_w_o: Isometry3::translation(2.0, 0.0, 0.0),
        texture_id: 0,
    }])
    .unwrap();
    let c = Point3::new(2.0, 0.0, 0.0);
    let h = Vector3::new(1.0, 1.0, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..500 {
        let p = c + random_point(&mut rng, 2.0).coords;
        let (want, got) = (sdf_box(&p, &c, &h), world.distance(&p));
        assert!((want - got).abs() < 1e-4, "{p}: {want} vs {got}");
    }
}

#[test]
fn obj_parser_rejects_garbage() {
    assert!(parse_obj("v 0 0 0\nv 1 0 0\nf 1 2 3\n").is_err());
    assert!(parse_obj("v 0 0\n").is_err());
    assert!(parse_obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n").is_err());
    assert!(parse_obj("").is_err());
    let (v, t) =
        parse_obj("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1/1 2//2 -2 -1 # quad\n").unwrap();
    assert_eq!((v.len(), t.len()), (4, 2));
}

#[test]
fn collisions_of_the_body_box() {
    let world = World::new(vec![Object::cuboid(
        Point3::new(0.0, 0.0, -0.5),
        Vector3::new(5.0, 5.0, 0.5),
        0.0,
        0,
    )])
    .unwrap();
    let body = BodyBox::default();
    let at = |z: f64, roll: f64| {
        Isometry3::from_parts(
            Translation3::new(0.0, 0.0, z),
            UnitQuaternion::from_euler_angles(roll, 0.0, 0.0),
        )
    };
    assert!(!world.collides(&body, &at(0.13, 0.0)));
    assert!(world.collides(&body, &at(0.11, 0.0)));
    // Rolled by 90 degrees the box is 0.38 m tall: half 0.19.
    assert!(world.collides(&body, &at(0.18, std::f64::consts::FRAC_PI_2)));
    assert!(!world.collides(&body, &at(0.20, std::f64::consts::FRAC_PI_2)));
    assert!(!World::default().collides(&body, &at(0.0, 0.0)));
}

#[test]
fn ray_cast_hits_sphere_analytically() {
    let world = World::new(vec![Object::sphere(Point3::new(0.0, 0.0, 5.0), 1.0, 9)]).unwrap();
    let hit = world
        .cast_ray(
            &Point3::origin(),
            &Vector3::new(0.0, 0.6, 5.0).normalize(),
            100.0,
        )
        .unwrap();
    // Analytic: |t d - c|^2 = 1.
    let d = Vector3::new(0.0, 0.6, 5.0).normalize();
    let c = Vector3::new(0.0, 0.0, 5.0);
    let bq: f64 = d.dot(&c);
    let t = bq - (bq * bq - (c.norm_squared() - 1.0)).sqrt();
    assert!((hit.toi - t).abs() < 1e-5, "{} vs {t}", hit.toi);
    assert_eq!(hit.texture_id, 9);
    assert!((hit.normal - (hit.point.coords - c).normalize()).norm() < 1e-4);
    assert!(
        world
            .cast_ray(&Point3::origin(), &Vector3::x(), 100.0)
            .is_none()
    );
    assert!(
        world
            .cast_ray(&Point3::origin(), &Vector3::z(), 3.0)
            .is_none()
    );
}

#[test]
fn built_in_worlds_are_sane() {
    for (name, w) in [
        ("depot", World::depot()),
        ("forest", World::forest()),
        ("bridge", World::bridge()),
    ] {
        assert!(w.objects().len() > 10, "{name}");
        let d = w.distance(&START_POINT);
        assert!(
            d > 0.999,
            "{name}: start clearance {d} (the floor is 1 m below)"
        );
        assert!(!w.collides(
            &BodyBox::default(),
            &Isometry3::translation(START_POINT.x, START_POINT.y, START_POINT.z)
        ));
        // The floor top is at z = 0.
        assert!(
            (w.distance(&Point3::new(0.0, 0.0, 0.05)) - 0.05).abs() < 1e-5,
            "{name}"
        );
    }
    // The bridge deck is above the passage: at x = 12, y = 0 the free height ends at 2.4 m.
    let b = World::bridge();
    let hit = b
        .cast_ray(&Point3::new(12.0, 0.0, 1.0), &Vector3::z(), 10.0)
        .unwrap();
    assert!((hit.toi - 1.4).abs() < 1e-5);
}

#[test]
fn random_clutter_is_seeded() {
    let s = ClutterSettings {
        count: 40,
        ..ClutterSettings::default()
    };
    let a = random_clutter(&s);
    let b = random_clutter(&s);
    let c = random_clutter(&ClutterSettings { seed: 1, ..s });
    assert_eq!(a.objects(), b.objects());
    assert_ne!(a.objects(), c.objects());
    assert_eq!(a.objects().len(), 41);
    assert!(a.distance(&START_POINT) > 0.999);
}

#[test]
fn scene_file_loads_and_reports_errors() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("tri.obj"),
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    )
    .unwrap();
    let scene = r#"{ "objects": [
        { "shape": { "type": "box", "half_extents_m": [5.0, 5.0, 0.05] }, "position_m": [0, 0, -0.05] },
        { "shape": { "type": "cylinder", "radius_m": 0.2, "half_height_m": 1.5 }, "position_m": [2, 0, 1.5], "texture": 3 },
        { "shape": { "type": "sphere", "radius_m": 0.4 }, "position_m": [0, 3, 1] },
        { "shape": { "type": "capsule", "radius_m": 0.1, "half_height_m": 0.5 }, "position_m": [0, -2, 1], "rpy_rad": [1.5707963, 0, 0] },
        { "shape": { "type": "mesh", "obj": "tri.obj", "scale": 2.0 }, "position_m": [1, 1, 3] }
    ] }"#;
    let path = dir.path().join("scene.json");
    std::fs::write(&path, scene).unwrap();
    let w = World::load_scene(&path).unwrap();
    assert_eq!(w.objects().len(), 5);
    assert_eq!(w.objects()[1].texture_id, 3);
    assert!((w.distance(&Point3::new(2.5, 0.0, 1.0)) - 0.3).abs() < 1e-5);
    // The capsule was rolled onto the y axis: its end is at y = -2.6 - 0.1.
    assert!((w.distance(&Point3::new(0.0, -3.0, 1.0)) - 0.4).abs() < 1e-5);
    // Open mesh: unsigned distance to the (scaled) triangle in the plane z = 3.
    assert!((w.distance(&Point3::new(1.5, 1.5, 3.5)) - 0.5).abs() < 1e-5);

    let base = dir.path();
    let bad = |s: &str| World::from_scene_json(s, base).unwrap_err();
    assert!(matches!(bad("{"), WorldError::Scene { .. }));
    assert!(matches!(
        bad(r#"{"objects": [{"shape": {"type": "cone"}, "position_m": [0,0,0]}]}"#),
        WorldError::Scene { .. }
    ));
    assert!(matches!(
        bad(r#"{"objects": [], "extra": 1}"#),
        WorldError::Scene { .. }
    ));
    assert!(matches!(
        bad(
            r#"{"objects": [{"shape": {"type": "sphere", "radius_m": -1}, "position_m": [0,0,0]}]}"#
        ),
        WorldError::InvalidObject { index: 0, .. }
    ));
    assert!(matches!(
        bad(
            r#"{"objects": [{"shape": {"type": "mesh", "obj": "missing.obj"}, "position_m": [0,0,0]}]}"#
        ),
        WorldError::Io { .. }
    ));
    std::fs::write(dir.path().join("bad.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
    assert!(matches!(
        bad(
            r#"{"objects": [{"shape": {"type": "mesh", "obj": "bad.obj"}, "position_m": [0,0,0]}]}"#
        ),
        WorldError::Obj { line: 2, .. }
    ));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]
    #[test]
    fn garbage_scene_never_panics(s in r#"[\{\}\[\]":,0-9a-z_\- .]{0,120}"#) {
        let _ = World::from_scene_json(&s, std::path::Path::new("."));
    }

    #[test]
    fn garbage_obj_never_panics(s in "([vf] [0-9 /\\-.e]{0,20}\n){0,8}") {
        let _ = parse_obj(&s);
    }

    #[test]
    fn numeric_garbage_in_valid_scene_never_panics(r in proptest::num::f64::ANY, x in proptest::num::f64::ANY) {
        let s = format!(r#"{{"objects": [{{"shape": {{"type": "cylinder", "radius_m": {r:?}, "half_height_m": 1}}, "position_m": [{x:?},0,0]}}]}}"#);
        let _ = World::from_scene_json(&s, std::path::Path::new("."));
    }
}

#[test]
fn random_clutter_never_panics_on_odd_settings() {
    for s in [
        ClutterSettings {
            max_size_m: 5.0,
            count: 10,
            ..ClutterSettings::default()
        },
        ClutterSettings {
            half_extent_m: [f64::INFINITY, f64::NAN],
            count: 10,
            ..ClutterSettings::default()
        },
        ClutterSettings {
            min_size_m: f64::NAN,
            max_size_m: -1.0,
            count: 10,
            ..ClutterSettings::default()
        },
    ] {
        let world = random_clutter(&s);
        assert!(world.objects().len() > 1, "{s:?}");
    }
}

#[test]
fn clutter_settings_validate_reports_each_bad_setting() {
    assert_eq!(ClutterSettings::default().validate(), Ok(()));
    let d = ClutterSettings::default();
    let cases: [(&str, ClutterSettings); 7] = [
        (
            "half_extent_m[0]",
            ClutterSettings {
                half_extent_m: [0.5, 15.0],
                ..d
            },
        ),
        (
            "half_extent_m[1]",
            ClutterSettings {
                half_extent_m: [15.0, f64::NAN],
                ..d
            },
        ),
        (
            "min_size_m",
            ClutterSettings {
                min_size_m: 0.0,
                ..d
            },
        ),
        (
            "max_size_m",
            ClutterSettings {
                max_size_m: 0.05,
                ..d
            },
        ),
        (
            "max_size_m",
            ClutterSettings {
                max_size_m: 3.0,
                ..d
            },
        ),
        (
            "clear_radius_m",
            ClutterSettings {
                clear_radius_m: f64::INFINITY,
                ..d
            },
        ),
        (
            "count",
            ClutterSettings {
                count: ClutterSettings::MAX_COUNT + 1,
                ..d
            },
        ),
    ];
    for (want, s) in cases {
        match s.validate() {
            Err(crate::SettingsError::Invalid { name, .. }) => assert_eq!(name, want, "{s:?}"),
            other => panic!("{s:?}: {other:?}"),
        }
    }
    // A huge count is clamped, so the generator still ends.
    let world = random_clutter(&ClutterSettings {
        count: usize::MAX,
        half_extent_m: [1.0, 1.0],
        clear_radius_m: 0.0,
        ..d
    });
    assert!(world.objects().len() > 1);
}
