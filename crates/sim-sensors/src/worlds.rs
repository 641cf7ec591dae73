//! Built-in worlds modelled on the paper's Fig. 4, and a seeded random clutter generator.
//!
//! All worlds have a floor whose top is at `z = 0` and keep a free start region around the
//! origin (at least 1.5 m of clearance at 1 m height, see [`START_POINT`]).

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{SettingsError, check_setting};
use crate::world::{Object, World};

/// A start point that is free in every built-in world and in generated clutter.
pub const START_POINT: Point3<f64> = Point3::new(0.0, 0.0, 1.0);

/// Texture ids used by the built-in worlds.
pub mod textures {
    /// Floors and ground.
    pub const FLOOR: u32 = 1;
    /// Walls and ceilings.
    pub const WALL: u32 = 2;
    /// Shelving.
    pub const SHELF: u32 = 3;
    /// Boxes and pallets.
    pub const CRATE: u32 = 4;
    /// Pillars.
    pub const PILLAR: u32 = 5;
    /// Tree trunks.
    pub const BARK: u32 = 6;
    /// Branches.
    pub const BRANCH: u32 = 7;
    /// Concrete (bridge).
    pub const CONCRETE: u32 = 8;
}

use textures::*;

fn floor(half_x: f64, half_y: f64, center_x: f64) -> Object {
    Object::cuboid(
        Point3::new(center_x, 0.0, -0.1),
        Vector3::new(half_x, half_y, 0.1),
        0.0,
        FLOOR,
    )
}

/// Free of obstacles near the start point?
fn clear_of_start(center: Point3<f64>, radius_m: f64, clear_m: f64) -> bool {
    let d = (center.xy() - START_POINT.xy()).norm();
    d > radius_m + clear_m
}

/// A warehouse hall (30 x 20 x 8 m) with shelf rows, pallets with boxes, pillars and loose boxes.
#[must_use]
pub fn depot() -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(0xDE907);
    let (hx, hy, h) = (15.0, 10.0, 8.0);
    let cx = 10.0; // the hall spans x in [-5, 25], y in [-10, 10]
    let mut o = vec![floor(hx, hy, cx)];
    // Walls and ceiling.
    o.push(Object::cuboid(
        Point3::new(cx - hx - 0.1, 0.0, h / 2.0),
        Vector3::new(0.1, hy, h / 2.0),
        0.0,
        WALL,
    ));
    o.push(Object::cuboid(
        Point3::new(cx + hx + 0.1, 0.0, h / 2.0),
        Vector3::new(0.1, hy, h / 2.0),
        0.0,
        WALL,
    ));
    o.push(Object::cuboid(
        Point3::new(cx, -hy - 0.1, h / 2.0),
        Vector3::new(hx, 0.1, h / 2.0),
        0.0,
        WALL,
    ));
    o.push(Object::cuboid(
        Point3::new(cx, hy + 0.1, h / 2.0),
        Vector3::new(hx, 0.1, h / 2.0),
        0.0,
        WALL,
    ));
    o.push(Object::cuboid(
        Point3::new(cx, 0.0, h + 0.1),
        Vector3::new(hx, hy, 0.1),
        0.0,
        WALL,
    ));
    // Shelf rows along x: posts and boards.
    for &row_y in &[-7.0, -3.5, 3.5, 7.0] {
        for unit in 0..4 {
            let x0 = 3.0 + f64::from(unit) * 4.5;
            let (len, depth, height) = (4.0, 1.0, 4.0);
            for &px in &[x0, x0 + len] {
                for &py in &[row_y - depth / 2.0, row_y + depth / 2.0] {
                    o.push(Object::cuboid(
                        Point3::new(px, py, height / 2.0),
                        Vector3::new(0.04, 0.04, height / 2.0),
                        0.0,
                        SHELF,
                    ));
                }
            }
            for level in 0..4 {
                let z = 0.15 + f64::from(level) * 1.25;
                o.push(Object::cuboid(
                    Point3::new(x0 + len / 2.0, row_y, z),
                    Vector3::new(len / 2.0, depth / 2.0, 0.025),
                    0.0,
                    SHELF,
                ));
                // Goods on the boards.
                for _ in 0..rng.random_range(0..3) {
                    let s = rng.random_range(0.15..0.35);
                    let gx = x0 + rng.random_range(0.4..len - 0.4);
                    o.push(Object::cuboid(
                        Point3::new(gx, row_y, z + 0.025 + s),
                        Vector3::new(s, s.min(0.45), s),
                        0.0,
                        CRATE,
                    ));
                }
            }
        }
    }
    // Pillars.
    for &(px, py) in &[
        (5.0, 0.0),
        (12.5, 0.0),
        (20.0, 0.0),
        (5.0, -5.25),
        (12.5, 5.25),
        (20.0, -5.25),
    ] {
        o.push(Object::upright_cylinder(
            Point3::new(px, py, 0.0),
            0.3,
            h,
            PILLAR,
        ));
    }
    // Pallets with stacked boxes, and loose boxes, in the aisles.
    let mut placed = 0;
    while placed < 14 {
        let c = Point3::new(
            rng.random_range(1.0..23.0),
            rng.random_range(-1.5..1.5),
            0.0,
        );
        if !clear_of_start(c, 1.0, 1.5) {
            continue;
        }
        let yaw = rng.random_range(-0.4..0.4);
        if placed % 2 == 0 {
            o.push(Object::cuboid(
                c + Vector3::new(0.0, 0.0, 0.075),
                Vector3::new(0.6, 0.4, 0.075),
                yaw,
                CRATE,
            ));
            let stack = rng.random_range(1..4);
            for k in 0..stack {
                let s = rng.random_range(0.25..0.4);
                o.push(Object::cuboid(
                    c + Vector3::new(0.0, 0.0, 0.15 + s + f64::from(k) * 0.8),
                    Vector3::new(s, s, s),
                    yaw,
                    CRATE,
                ));
            }
        } else {
            let s = rng.random_range(0.2..0.5);
            o.push(Object::cuboid(
                c + Vector3::new(0.0, 0.0, s),
                Vector3::new(s, s * 1.2, s),
                yaw,
                CRATE,
            ));
        }
        placed += 1;
    }
    World::from_trusted(o)
}

/// A dense forest (40 x 40 m) of poles and trunks with low branches.
#[must_use]
pub fn forest() -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(0xF0_4E57);
    let mut o = vec![floor(20.0, 20.0, 0.0)];
    let mut trunks: Vec<(Point3<f64>, f64)> = Vec::new();
    let mut attempts = 0;
    while trunks.len() < 220 && attempts < 20_000 {
        attempts += 1;
        let c = Point3::new(
            rng.random_range(-19.0..19.0),
            rng.random_range(-19.0..19.0),
            0.0,
        );
        let r = if rng.random_bool(0.3) {
            rng.random_range(0.04..0.08)
        } else {
            rng.random_range(0.1..0.3)
        };
        if !clear_of_start(c, r, 2.0) || trunks.iter().any(|(t, tr)| (t - c).norm() < tr + r + 0.9)
        {
            continue;
        }
        trunks.push((c, r));
    }
    for (c, r) in trunks {
        let height = rng.random_range(4.0..10.0);
        o.push(Object::upright_cylinder(c, r, height, BARK));
        if r > 0.09 {
            for _ in 0..rng.random_range(0..4) {
                let z = rng.random_range(0.8..2.6);
                let a = rng.random_range(0.0..std::f64::consts::TAU);
                let len = rng.random_range(0.5..1.5);
                let dir = Vector3::new(a.cos(), a.sin(), rng.random_range(0.0..0.4));
                let start = Point3::new(c.x, c.y, z);
                let end = start + dir.normalize() * (len + r);
                if clear_of_start(end, 0.05, 1.5) {
                    o.push(Object::capsule_between(
                        start,
                        end,
                        rng.random_range(0.02..0.06),
                        BRANCH,
                    ));
                }
            }
        }
    }
    World::from_trusted(o)
}

/// Ground, two long walls and a bridge to pass under (Fig. 1 of the paper), with some debris.
#[must_use]
pub fn bridge() -> World {
    let mut o = vec![floor(25.0, 10.0, 15.0)];
    // Long walls along x at y = +-6.
    for &y in &[-6.0, 6.0] {
        o.push(Object::cuboid(
            Point3::new(15.0, y, 2.0),
            Vector3::new(25.0, 0.15, 2.0),
            0.0,
            WALL,
        ));
    }
    // The bridge at x = 12: deck from z = 2.4 to 3.0 across the gap, on two piers, with railings.
    o.push(Object::cuboid(
        Point3::new(12.0, 0.0, 2.7),
        Vector3::new(1.5, 5.85, 0.3),
        0.0,
        CONCRETE,
    ));
    for &y in &[-4.5, 4.5] {
        o.push(Object::cuboid(
            Point3::new(12.0, y, 1.2),
            Vector3::new(0.6, 0.4, 1.2),
            0.0,
            CONCRETE,
        ));
    }
    for &x in &[10.6, 13.4] {
        o.push(Object::cuboid(
            Point3::new(x, 0.0, 3.5),
            Vector3::new(0.05, 5.85, 0.5),
            0.0,
            CONCRETE,
        ));
    }
    // Debris and a few barrels.
    o.push(Object::cuboid(
        Point3::new(6.0, -2.5, 0.5),
        Vector3::new(0.5, 0.7, 0.5),
        0.3,
        CRATE,
    ));
    o.push(Object::cuboid(
        Point3::new(18.0, 2.0, 0.4),
        Vector3::new(0.8, 0.4, 0.4),
        -0.2,
        CRATE,
    ));
    for &(x, y) in &[(8.0, 3.5), (16.0, -3.0), (22.0, 0.5)] {
        o.push(Object::upright_cylinder(
            Point3::new(x, y, 0.0),
            0.3,
            0.9,
            PILLAR,
        ));
    }
    World::from_trusted(o)
}

/// Settings of [`random_clutter`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClutterSettings {
    /// RNG seed: the same seed gives the same world.
    pub seed: u64,
    /// Half sizes of the cluttered area around the origin (x, y), metres.
    pub half_extent_m: [f64; 2],
    /// Number of obstacles.
    pub count: usize,
    /// Smallest obstacle half size, metres.
    pub min_size_m: f64,
    /// Largest obstacle half size, metres.
    pub max_size_m: f64,
    /// Obstacle-free radius around [`START_POINT`], metres.
    pub clear_radius_m: f64,
}

impl ClutterSettings {
    /// Largest accepted [`count`](Self::count).
    pub const MAX_COUNT: usize = 100_000;

    /// Checks every setting: the ranges [`random_clutter`] would otherwise clamp to (half
    /// extents in `[1, 10⁴]` m, `0.01 <= min_size_m < max_size_m <= 2.5` m, a finite
    /// `clear_radius_m >= 0`, `count <= MAX_COUNT`).
    pub fn validate(&self) -> Result<(), SettingsError> {
        let check = |name, value: f64, ok: bool, reason| check_setting(name, value, ok, reason);
        for (name, v) in [
            ("half_extent_m[0]", self.half_extent_m[0]),
            ("half_extent_m[1]", self.half_extent_m[1]),
        ] {
            check(name, v, (1.0..=1e4).contains(&v), "must be in [1, 1e4] m")?;
        }
        check(
            "min_size_m",
            self.min_size_m,
            (0.01..=2.5).contains(&self.min_size_m),
            "must be in [0.01, 2.5] m",
        )?;
        check(
            "max_size_m",
            self.max_size_m,
            self.max_size_m > self.min_size_m && self.max_size_m <= 2.5,
            "must be in (min_size_m, 2.5] m",
        )?;
        check(
            "clear_radius_m",
            self.clear_radius_m,
            self.clear_radius_m.is_finite() && self.clear_radius_m >= 0.0,
            "must be finite and >= 0",
        )?;
        check(
            "count",
            self.count as f64,
            self.count <= Self::MAX_COUNT,
            "must be at most ClutterSettings::MAX_COUNT",
        )
    }
}

impl Default for ClutterSettings {
    fn default() -> Self {
        Self {
            seed: 0,
            half_extent_m: [15.0, 15.0],
            count: 120,
            min_size_m: 0.1,
            max_size_m: 0.8,
            clear_radius_m: 2.0,
        }
    }
}

/// A seeded random world of boxes, cylinders, spheres and capsules on a floor.
///
/// Settings out of range never panic: the extent is clamped to `[1, 10⁴]` m, sizes to
/// `[0.01, 2.5]` m (non-finite values fall back to the defaults), the count to
/// [`ClutterSettings::MAX_COUNT`]; [`ClutterSettings::validate`] reports such settings.
#[must_use]
pub fn random_clutter(settings: &ClutterSettings) -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let defaults = ClutterSettings::default();
    let finite_or = |v: f64, d: f64| if v.is_finite() { v } else { d };
    let [ex, ey] = settings.half_extent_m;
    let (ex, ey) = (
        finite_or(ex, defaults.half_extent_m[0]).clamp(1.0, 1e4),
        finite_or(ey, defaults.half_extent_m[1]).clamp(1.0, 1e4),
    );
    let lo = finite_or(settings.min_size_m, defaults.min_size_m).clamp(0.01, 2.5);
    let hi = finite_or(settings.max_size_m, defaults.max_size_m).clamp(lo * 1.0001, 2.5001);
    let mut o = vec![floor(ex + 1.0, ey + 1.0, 0.0)];
    let count = settings.count.min(ClutterSettings::MAX_COUNT);
    let mut attempts = 0;
    while o.len() <= count && attempts < count * 100 {
        attempts += 1;
        let s = rng.random_range(lo..hi);
        let c = Point3::new(rng.random_range(-ex..ex), rng.random_range(-ey..ey), 0.0);
        if !clear_of_start(c, 1.5 * s, settings.clear_radius_m) {
            continue;
        }
        let tex = rng.random_range(1..9);
        let kind = rng.random_range(0..4);
        let obj = match kind {
            0 => Object::cuboid(
                c + Vector3::new(0.0, 0.0, rng.random_range(s..3.0)),
                Vector3::new(s, rng.random_range(lo..hi), s),
                rng.random_range(0.0..3.2),
                tex,
            ),
            1 => Object::upright_cylinder(c, s, rng.random_range(0.5..5.0), tex),
            2 => Object::sphere(c + Vector3::new(0.0, 0.0, rng.random_range(s..3.0)), s, tex),
            _ => {
                let a = c + Vector3::new(0.0, 0.0, rng.random_range(0.3..2.5));
                let b = a + Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.5..0.5),
                );
                if (b - a).norm() < 1e-3 || !clear_of_start(b, s, settings.clear_radius_m) {
                    continue;
                }
                Object::capsule_between(a, b, s.min(0.3), tex)
            }
        };
        o.push(obj);
    }
    World::from_trusted(o)
}

impl World {
    /// The `depot` world ([`depot`]).
    #[must_use]
    pub fn depot() -> Self {
        depot()
    }

    /// The `forest` world ([`forest`]).
    #[must_use]
    pub fn forest() -> Self {
        forest()
    }

    /// The `bridge` world ([`bridge`]).
    #[must_use]
    pub fn bridge() -> Self {
        bridge()
    }
}
