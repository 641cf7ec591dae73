//! Stereo tests: corners on a textured plane (FAST-9 written here), disparity vs depth.

use nalgebra::{Point3, Vector3};
use sensor_types::{GrayImage, PinholeCamera};

use crate::*;

const CIRCLE: [(i32, i32); 16] = [
    (0, -3),
    (1, -3),
    (2, -2),
    (3, -1),
    (3, 0),
    (3, 1),
    (2, 2),
    (1, 3),
    (0, 3),
    (-1, 3),
    (-2, 2),
    (-3, 1),
    (-3, 0),
    (-3, -1),
    (-2, -2),
    (-1, -3),
];

/// FAST-9 corners with 3 x 3 non-maximum suppression; returns (x, y).
fn fast9(img: &GrayImage, threshold: i32) -> Vec<(usize, usize)> {
    let (w, h) = (img.width(), img.height());
    let at = |x: i32, y: i32| i32::from(*img.get(x as usize, y as usize).unwrap());
    let mut score = vec![0i32; w * h];
    for y in 3..h as i32 - 3 {
        for x in 3..w as i32 - 3 {
            let c = at(x, y);
            let ring: Vec<i32> = CIRCLE.iter().map(|&(dx, dy)| at(x + dx, y + dy)).collect();
            let arc = |pred: &dyn Fn(i32) -> bool| {
                let (mut best, mut run) = (0, 0);
                for k in 0..32 {
                    if pred(ring[k % 16]) {
                        run += 1;
                        best = best.max(run);
                    } else {
                        run = 0;
                    }
                }
                best
            };
            if arc(&|v| v > c + threshold) >= 9 || arc(&|v| v < c - threshold) >= 9 {
                score[y as usize * w + x as usize] = ring.iter().map(|v| (v - c).abs()).sum();
            }
        }
    }
    let mut corners = Vec::new();
    for y in 4..h - 4 {
        for x in 4..w - 4 {
            let s = score[y * w + x];
            if s > 0
                && (-1..=1).all(|dy: i32| {
                    (-1..=1).all(|dx: i32| {
                        (dx == 0 && dy == 0)
                            || score[(y as i32 + dy) as usize * w + (x as i32 + dx) as usize] < s
                    })
                })
            {
                corners.push((x, y));
            }
        }
    }
    corners
}

/// Sum-of-absolute-differences match of a 9 x 9 patch along the row; sub-pixel disparity
/// by a parabola, or `None` if ambiguous.
fn match_disparity(
    left: &GrayImage,
    right: &GrayImage,
    x: usize,
    y: usize,
    max_d: usize,
) -> Option<f64> {
    let r = 4i32;
    let sad = |d: usize| -> Option<i32> {
        let mut s = 0;
        for dy in -r..=r {
            for dx in -r..=r {
                let (xl, yy) = (x as i32 + dx, y as i32 + dy);
                let xr = xl - d as i32;
                let l = i32::from(*left.get(usize::try_from(xl).ok()?, usize::try_from(yy).ok()?)?);
                let rr =
                    i32::from(*right.get(usize::try_from(xr).ok()?, usize::try_from(yy).ok()?)?);
                s += (l - rr).abs();
            }
        }
        Some(s)
    };
    let costs: Vec<Option<i32>> = (0..=max_d).map(sad).collect();
    let (best_d, best) = costs
        .iter()
        .enumerate()
        .filter_map(|(d, c)| c.map(|c| (d, c)))
        .min_by_key(|&(_, c)| c)?;
    let second = costs
        .iter()
        .enumerate()
        .filter(|(d, _)| d.abs_diff(best_d) > 1)
        .filter_map(|(_, c)| *c)
        .min()?;
    if f64::from(second) < 1.3 * f64::from(best) || best_d == 0 || best_d == max_d {
        return None;
    }
    let (c0, c1, c2) = (
        f64::from(costs[best_d - 1]?),
        f64::from(best),
        f64::from(costs[best_d + 1]?),
    );
    let denom = c0 - 2.0 * c1 + c2;
    let off = if denom > 0.0 {
        0.5 * (c0 - c2) / denom
    } else {
        0.0
    };
    Some(best_d as f64 + off)
}

fn wall_world() -> World {
    World::new(vec![Object::cuboid(
        Point3::new(3.5, 0.0, 0.0),
        Vector3::new(0.5, 20.0, 20.0),
        0.0,
        textures_wall(),
    )])
    .unwrap()
}

fn textures_wall() -> u32 {
    worlds::textures::WALL
}

fn half_cam() -> PinholeCamera {
    PinholeCamera::d455_like().scaled(0.5)
}

#[test]
fn textured_plane_gives_hundreds_of_well_spread_corners() {
    let cam = StereoCamera::new(half_cam(), StereoSettings::default()).unwrap();
    let t = look_at(&Point3::new(0.0, 0.0, 0.0), &Point3::new(1.0, 0.3, 0.1));
    let frame = cam.render_frame(&wall_world(), &t, 0);
    for img in [&frame.left, &frame.right] {
        let corners = fast9(img, 20);
        let (w, h) = (img.width(), img.height());
        let mut grid = [[0usize; 4]; 4];
        for &(x, y) in &corners {
            grid[y * 4 / h][x * 4 / w] += 1;
        }
        eprintln!(
            "{} FAST-9 corners at {w} x {h}; per 4 x 4 cell: {grid:?}",
            corners.len()
        );
        assert!(corners.len() >= 300, "{}", corners.len());
        assert!(grid.iter().flatten().all(|&n| n >= 5), "{grid:?}");
    }
    // A blank (untextured) image has none: the detector itself can fail.
    assert!(fast9(&GrayImage::new(64, 48, 100), 20).is_empty());
}

#[test]
fn disparity_of_matched_corners_agrees_with_depth() {
    // A wall seen obliquely, so depth (and disparity) varies across the image.
    let cam = StereoCamera::new(
        half_cam(),
        StereoSettings {
            seed: 4,
            ..StereoSettings::default()
        },
    )
    .unwrap();
    let t = look_at(&Point3::new(0.0, 0.0, 1.0), &Point3::new(3.0, 2.0, 0.8));
    let frame = cam.render_frame(&wall_world(), &t, 0);
    let fx_b = cam.rig().left.fx * cam.rig().baseline_m();
    let corners = fast9(&frame.left, 20);
    let (mut matched, mut good) = (0usize, 0usize);
    let (mut min_d, mut max_d) = (f64::MAX, 0.0f64);
    for &(x, y) in &corners {
        let z = f64::from(*frame.depth.get(x, y).unwrap());
        if z <= 0.0 {
            continue;
        }
        let Some(d) = match_disparity(&frame.left, &frame.right, x, y, 40) else {
            continue;
        };
        matched += 1;
        let want = fx_b / z;
        min_d = min_d.min(want);
        max_d = max_d.max(want);
        if (d - want).abs() < 0.5 {
            good += 1;
        }
    }
    eprintln!(
        "{matched} matched of {} corners, {good} within 0.5 px; true disparity {min_d:.1} - {max_d:.1} px",
        corners.len()
    );
    assert!(matched > 150, "{matched}");
    assert!(good as f64 > 0.9 * matched as f64, "{good}/{matched}");
    assert!(max_d - min_d > 3.0);
}

#[test]
fn depth_is_aligned_with_left_camera() {
    let cam = StereoCamera::new(
        PinholeCamera::d455_like().scaled(0.25),
        StereoSettings::default(),
    )
    .unwrap();
    let depth_cam = DepthCamera::new(
        PinholeCamera::d455_like().scaled(0.25),
        DepthSettings::noise_free(),
    )
    .unwrap();
    let world = World::depot();
    let t = look_at(&Point3::new(1.0, 0.5, 1.5), &Point3::new(8.0, -1.0, 1.0));
    let frame = cam.render_frame(&world, &t, 0);
    let truth = depth_cam.render_true_depth(&world, &t);
    // The depth camera only looks up to max_range_m + 1 m.
    let mut compared = 0;
    for (a, b) in frame.depth.as_slice().iter().zip(truth.as_slice()) {
        if *b > 0.0 {
            assert!((a - b).abs() < 1e-4 * b.max(1.0), "{a} vs {b}");
            compared += 1;
        }
    }
    assert!(compared > truth.as_slice().len() / 4, "{compared}");
}

fn gradient_energy(img: &GrayImage) -> f64 {
    let mut e = 0.0;
    for y in 0..img.height() {
        for x in 1..img.width() {
            let d = f64::from(*img.get(x, y).unwrap()) - f64::from(*img.get(x - 1, y).unwrap());
            e += d * d;
        }
    }
    e
}

#[test]
fn motion_blur_smooths_and_noise_is_seeded() {
    let settings = StereoSettings {
        noise_sigma_gray: 0.0,
        motion_blur_samples: 8,
        ..StereoSettings::default()
    };
    let cam = StereoCamera::new(PinholeCamera::d455_like().scaled(0.25), settings).unwrap();
    let world = wall_world();
    let t0 = look_at(&Point3::origin(), &Point3::new(1.0, 0.0, 0.0));
    let t1 = look_at(&Point3::new(0.0, 0.1, 0.0), &Point3::new(1.0, 0.1, 0.0));
    let sharp = cam.render_blurred(&world, &t0, &t0, 0);
    let blurred = cam.render_blurred(&world, &t0, &t1, 0);
    assert!(gradient_energy(&blurred.left) < 0.7 * gradient_energy(&sharp.left));
    let noisy = StereoCamera::new(
        PinholeCamera::d455_like().scaled(0.25),
        StereoSettings {
            seed: 1,
            ..StereoSettings::default()
        },
    )
    .unwrap();
    // Seeded: a second camera built alone, rendering serially, gives the same frame.
    let serial = StereoCamera::new(
        PinholeCamera::d455_like().scaled(0.25),
        StereoSettings {
            seed: 1,
            parallel: false,
            ..StereoSettings::default()
        },
    )
    .unwrap();
    assert_eq!(
        noisy.render_frame(&world, &t0, 3),
        serial.render_frame(&world, &t0, 3)
    );
    assert_ne!(
        noisy.render_frame(&world, &t0, 3).left,
        noisy.render_frame(&world, &t0, 4).left
    );
    assert!(
        StereoCamera::new(
            half_cam(),
            StereoSettings {
                baseline_m: 0.0,
                ..StereoSettings::default()
            }
        )
        .is_err()
    );
}

#[test]
fn libm_free_rounding_equals_std() {
    use crate::stereo::round_to_u8;
    let mut values = vec![
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.5,
        -0.5,
        1.5,
        2.5,
        254.5,
        255.5,
        -0.49999997,
        0.49999997,
        1e30,
        -1e30,
    ];
    let mut x = -300.0f32;
    while x < 300.0 {
        values.push(x);
        x += 0.013;
    }
    for v in values {
        assert_eq!(round_to_u8(v), v.round().clamp(0.0, 255.0) as u8, "{v}");
    }
}

#[test]
fn albedo_lanes_equal_reference_albedo() {
    use crate::stereo::{albedo, albedo_lanes};
    use glam::Vec3;
    let mut p = Vec3::new(-3.0, 1.0, 0.5);
    for k in 0..20_000u32 {
        p += Vec3::new(0.003, -0.002, 0.001);
        let n = Vec3::new(0.0, 0.6, 0.8);
        let tex = (k / 700) % 3;
        let points = [p, p * 1.7, -p, p + n];
        let normals = [n, -n, n, Vec3::X];
        let textures = [tex, 1, 2, 7];
        let soa = |v: &[Vec3; 4]| {
            std::array::from_fn(|k| glam::Vec4::from_array(std::array::from_fn(|l| v[l][k])))
        };
        let lattice = crate::stereo::Lattice::new(0.1);
        let lanes = albedo_lanes(&soa(&points), &soa(&normals), &textures, &lattice);
        for l in 0..4 {
            let want = albedo(points[l], normals[l], textures[l], 0.1);
            assert_eq!(lanes[l].to_bits(), want.to_bits(), "{k} lane {l}");
        }
    }
}

/// Lattice coordinates (in cells of the coarse and the fine texture lattice) of the point the
/// texture samples for a hit at `p` with normal `n`, with the lattice offset by `phase` cells.
fn lattice_coords(p: glam::Vec3, n: glam::Vec3, cell: f32, phase: f32) -> [glam::Vec3; 2] {
    let q = p - n * (0.25 * cell);
    [q / cell + phase, q / (cell / 3.0) + phase]
}

/// Whether the sampled point of an axis-aligned face lies on a lattice plane along the face's
/// normal: the whole face then sits on a cell boundary and its texture flickers.
fn face_on_lattice_plane(p: glam::Vec3, n: glam::Vec3, cell: f32, phase: f32) -> bool {
    let Some(axis) = (0..3).find(|&k| n[k].abs() > 0.9999) else {
        return false;
    };
    lattice_coords(p, n, cell, phase)
        .iter()
        .any(|c| (c[axis] - c[axis].round()).abs() < 1e-3)
}

/// The left image of the stereo renderer computed per pixel the plain way: parry's BVH cast
/// with its normal and the reference albedo; noise-free left image and depth, and per pixel
/// whether the texture's sample point lies within 1e-3 cells of a lattice plane (its cell
/// is then decided by rounding).
fn reference_left(
    world: &World,
    cam: &StereoCamera,
    t_w_l: &nalgebra::Isometry3<f64>,
) -> (Vec<u8>, Vec<f32>, Vec<bool>) {
    use glam::Vec3;
    let s = cam.settings();
    let c = &cam.rig().left;
    let pose = crate::convert::pose_from_isometry(t_w_l);
    let l = &s.light_dir_w;
    let light = Vec3::new(l.x as f32, l.y as f32, l.z as f32).normalize_or_zero();
    let ambient = s.ambient as f32;
    let (mut gray, mut depth, mut on_cell_edge) = (Vec::new(), Vec::new(), Vec::new());
    let cell = s.texture_cell_m as f32;
    for r in crate::raster::pixel_rays(c) {
        let dir = pose.rotation * r.unwrap();
        let ray = parry3d::query::Ray::new(pose.translation, dir);
        match world.cast_ray_f32(&ray, s.max_range_m as f32) {
            Some(hit) => {
                let p = pose.translation + dir * hit.toi;
                let edge = lattice_coords(p, hit.normal, cell, crate::stereo::LATTICE_PHASE)
                    .iter()
                    .any(|c| (*c - c.round()).abs().min_element() < 1e-3);
                on_cell_edge.push(edge);
                let a = crate::stereo::albedo(
                    p,
                    hit.normal,
                    world.texture_of(hit.object),
                    s.texture_cell_m as f32,
                );
                let lambert = hit.normal.dot(light).max(0.0);
                let i = 255.0 * a * (ambient + (1.0 - ambient) * lambert);
                gray.push(i.round().clamp(0.0, 255.0) as u8);
                depth.push(hit.toi);
            }
            None => {
                gray.push(s.background_gray);
                depth.push(0.0);
                on_cell_edge.push(false);
            }
        }
    }
    (gray, depth, on_cell_edge)
}

#[test]
fn fast_stereo_render_equals_reference_render() {
    let world = World::depot();
    let settings = StereoSettings {
        noise_sigma_gray: 0.0,
        ..StereoSettings::default()
    };
    let cam = StereoCamera::new(PinholeCamera::d455_like().scaled(0.25), settings).unwrap();
    for (eye, target) in [
        (Point3::new(0.0, 0.0, 1.2), Point3::new(10.0, 1.0, 1.0)),
        (Point3::new(8.0, -1.0, 2.0), Point3::new(12.0, -6.0, 0.5)),
    ] {
        let t_w_l = look_at(&eye, &target);
        let frame = cam.render_frame(&world, &t_w_l, 0);
        let (gray, depth, on_cell_edge) = reference_left(&world, &cam, &t_w_l);
        let n = gray.len();
        let (mut gray_off, mut depth_off) = (0, 0);
        for i in 0..n {
            let (a, b) = (frame.left.as_slice()[i], gray[i]);
            if a.abs_diff(b) > 1 && !on_cell_edge[i] {
                gray_off += 1;
            }
            let (z, zr) = (frame.depth.as_slice()[i], depth[i]);
            if (z - zr).abs() > 1e-4 * zr.max(1.0) {
                depth_off += 1;
            }
        }
        let edges = on_cell_edge.iter().filter(|&&e| e).count();
        eprintln!(
            "stereo vs reference: {gray_off}/{n} gray > 1 level ({edges} texture-cell-edge \
             pixels not compared), {depth_off}/{n} depth"
        );
        // Differences: silhouette pixels, and the pillars, where parry's GJK cylinder normals
        // are off by ~1e-2 (the fast path's are exact).
        assert!(gray_off * 100 <= n, "{gray_off}/{n}");
        assert!(depth_off * 200 <= n, "{depth_off}/{n}");
        // Only pixels near in-plane cell edges are left uncompared (about 2 x 2 x 1e-3 x 2
        // of them: two lattices, two in-plane axes, both sides of a plane).
        assert!(edges * 50 <= n, "{edges}/{n}");
    }
}

#[test]
fn no_axis_aligned_face_of_the_built_in_worlds_lies_on_a_texture_cell_boundary() {
    // Every hit of the left camera in views of the three built-in worlds: with the lattice
    // offset no face's sample point is on a lattice plane along its normal; without it
    // (phase 0, the first texture), the faces at heights k * 0.1 - 0.025 m are, and their
    // texture flickered with the last bit of the hit point.
    let cam = StereoCamera::new(
        PinholeCamera::d455_like().scaled(0.25),
        StereoSettings::default(),
    )
    .unwrap();
    let cell = cam.settings().texture_cell_m as f32;
    let views = [
        (
            World::depot(),
            Point3::new(0.0, 0.0, 1.2),
            Point3::new(10.0, 1.0, 1.0),
        ),
        (
            World::depot(),
            Point3::new(8.0, -1.0, 2.0),
            Point3::new(12.0, -6.0, 0.5),
        ),
        (
            World::forest(),
            Point3::new(0.0, 0.0, 1.5),
            Point3::new(10.0, 2.0, 0.5),
        ),
        (
            World::bridge(),
            Point3::new(0.0, 0.0, 1.5),
            Point3::new(10.0, 0.0, 2.0),
        ),
    ];
    let (mut hits, mut on_plane_new, mut on_plane_old) = (0usize, 0usize, 0usize);
    for (world, eye, target) in &views {
        let pose = crate::convert::pose_from_isometry(&look_at(eye, target));
        for r in crate::raster::pixel_rays(&cam.rig().left) {
            let dir = pose.rotation * r.unwrap();
            let ray = parry3d::query::Ray::new(pose.translation, dir);
            if let Some(hit) = world.cast_ray_f32(&ray, 30.0) {
                let p = pose.translation + dir * hit.toi;
                hits += 1;
                on_plane_new += usize::from(face_on_lattice_plane(
                    p,
                    hit.normal,
                    cell,
                    crate::stereo::LATTICE_PHASE,
                ));
                on_plane_old += usize::from(face_on_lattice_plane(p, hit.normal, cell, 0.0));
            }
        }
    }
    eprintln!("{hits} hits: {on_plane_new} on a lattice plane now, {on_plane_old} with phase 0");
    assert!(hits > 10_000, "{hits}");
    assert_eq!(on_plane_new, 0);
    assert!(on_plane_old * 50 > hits, "{on_plane_old}/{hits}");
}

#[test]
fn stereo_settings_validate_reports_each_bad_setting() {
    let d = StereoSettings::default();
    assert_eq!(d.validate(), Ok(()));
    let cases: [(&str, StereoSettings); 6] = [
        (
            "baseline_m",
            StereoSettings {
                baseline_m: -0.1,
                ..d
            },
        ),
        (
            "texture_cell_m",
            StereoSettings {
                texture_cell_m: f64::NAN,
                ..d
            },
        ),
        ("ambient", StereoSettings { ambient: 1.5, ..d }),
        (
            "noise_sigma_gray",
            StereoSettings {
                noise_sigma_gray: -1.0,
                ..d
            },
        ),
        (
            "max_range_m",
            StereoSettings {
                max_range_m: 0.0,
                ..d
            },
        ),
        (
            "light_dir_w",
            StereoSettings {
                light_dir_w: Vector3::zeros(),
                ..d
            },
        ),
    ];
    for (want, s) in cases {
        match s.validate() {
            Err(SettingsError::Invalid { name, .. }) => assert_eq!(name, want),
            other => panic!("{want}: {other:?}"),
        }
        assert!(StereoCamera::new(half_cam(), s).is_err());
    }
}

#[test]
fn the_images_alone_are_the_frames_images() {
    let settings = StereoSettings {
        seed: 3,
        ..StereoSettings::default()
    };
    let mut with_depth =
        StereoCamera::new(PinholeCamera::d455_like().scaled(0.25), settings).unwrap();
    let mut images_only = with_depth.clone();
    let world = wall_world();
    for k in 0..3 {
        let t = look_at(
            &Point3::new(0.0, 0.05 * f64::from(k), 0.0),
            &Point3::new(1.0, 0.0, 0.0),
        );
        let frame = with_depth.render(&world, &t);
        let (left, right) = images_only.render_images(&world, &t);
        // The same noise stream too: the frame counters advance alike.
        assert_eq!((left, right), (frame.left, frame.right), "frame {k}");
        assert!(frame.depth.width() > 0);
    }
}
