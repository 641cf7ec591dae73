//! The paper's operator script, generated for any world: straight-line references through an
//! obstacle and then sideways into space the forward camera has not seen.

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_sensors::World;

use crate::ScriptedOperator;

/// Settings of [`through_obstacles`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScriptSettings {
    /// Speed of the references along the lines, m/s.
    pub speed_m_s: f64,
    /// The first line ends this far beyond the obstacle's near face, m.
    pub past_obstacle_m: f64,
    /// Nearest and farthest obstacle the first line may aim at, m.
    pub obstacle_range_m: (f64, f64),
    /// Length of the second, sideways line, m.
    pub sideways_m: f64,
    /// The reference leads the vehicle's progress along the path by at most this, m (see
    /// [`ScriptedOperator::with_lead`]); `None`: it runs on at the script's speed.
    pub lead_m: Option<f64>,
    /// After the two lines, this many more waypoints at random free places of the world
    /// (at the start's height, at least 1 m from any surface, 3 to 8 m apart); the straight
    /// lines between them cross obstacles as they may.
    pub extra_waypoints: usize,
    /// With a lead: a blocked leg is given up after this long (see
    /// [`ScriptedOperator::with_patience`]), s.
    pub patience_s: Option<f64>,
}

impl Default for ScriptSettings {
    fn default() -> Self {
        Self {
            speed_m_s: 1.0,
            past_obstacle_m: 1.5,
            obstacle_range_m: (1.8, 12.0),
            sideways_m: 4.0,
            lead_m: Some(1.0),
            extra_waypoints: 4,
            patience_s: Some(3.0),
        }
    }
}

/// The waypoints of the paper's scripted teleoperation in `world` from `start`: a line along
/// the first of 16 headings (rotated by a `seed`-dependent angle, taken in a seeded order)
/// whose ray meets an obstacle within `obstacle_range_m`, ending `past_obstacle_m` beyond it
/// (through it), then a line of `sideways_m` at a right angle (into unmapped space), then
/// `extra_waypoints` random free points. Falls back to a 6 m line along x when no heading
/// meets an obstacle.
#[must_use]
pub fn through_obstacles_waypoints(
    world: &World,
    start: &Point3<f64>,
    seed: u64,
    settings: &ScriptSettings,
) -> Vec<Vector3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let offset = rng.random::<f64>() * std::f64::consts::TAU / 16.0;
    let mut order: Vec<usize> = (0..16).collect();
    for i in (1..order.len()).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let side: f64 = if rng.random::<bool>() { 1.0 } else { -1.0 };
    let (near, far) = settings.obstacle_range_m;
    for k in order {
        let angle = offset + k as f64 * std::f64::consts::TAU / 16.0;
        let direction = Vector3::new(angle.cos(), angle.sin(), 0.0);
        if let Some(hit) = world.cast_ray(start, &direction, far)
            && hit.toi >= near
        {
            let end = start + direction * (hit.toi + settings.past_obstacle_m);
            let sideways = Vector3::new(-direction.y, direction.x, 0.0) * side;
            let last = end + sideways * settings.sideways_m;
            let mut waypoints = vec![start.coords, end.coords, last.coords];
            add_free_waypoints(
                world,
                start.z,
                settings.extra_waypoints,
                &mut rng,
                &mut waypoints,
            );
            return waypoints;
        }
    }
    let mut waypoints = vec![start.coords, start.coords + Vector3::x() * 6.0];
    add_free_waypoints(
        world,
        start.z,
        settings.extra_waypoints,
        &mut rng,
        &mut waypoints,
    );
    waypoints
}

/// Appends up to `n` random points of the world's free space at height `z` (at least 1 m from
/// any surface, 3 to 8 m from the previous point).
fn add_free_waypoints(
    world: &World,
    z: f64,
    n: usize,
    rng: &mut ChaCha8Rng,
    waypoints: &mut Vec<Vector3<f64>>,
) {
    let Some((lo, hi)) = world.bounds() else {
        return;
    };
    for _ in 0..n {
        let Some(previous) = waypoints.last().copied() else {
            return;
        };
        let found = (0..500).find_map(|_| {
            let p = Point3::new(
                rng.random_range(lo.x..=hi.x),
                rng.random_range(lo.y..=hi.y),
                z,
            );
            let gap = (p.coords - previous).norm();
            ((3.0..=8.0).contains(&gap) && world.distance(&p) >= 1.0).then_some(p.coords)
        });
        match found {
            Some(p) => waypoints.push(p),
            None => return,
        }
    }
}

/// [`through_obstacles_waypoints`] as an operator, and the time it needs, s.
#[must_use]
pub fn through_obstacles(
    world: &World,
    start: &Point3<f64>,
    seed: u64,
    settings: &ScriptSettings,
) -> (ScriptedOperator, f64) {
    let waypoints = through_obstacles_waypoints(world, start, seed, settings);
    let length: f64 = waypoints.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    let duration = length / settings.speed_m_s.max(1e-3);
    let operator = ScriptedOperator::new(waypoints, settings.speed_m_s);
    let operator = match (settings.lead_m, settings.patience_s) {
        (Some(lead), Some(patience)) => operator.with_lead(lead).with_patience(patience),
        (Some(lead), None) => operator.with_lead(lead),
        _ => operator,
    };
    (operator, duration)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim_sensors::worlds;

    #[test]
    fn the_first_line_passes_through_an_obstacle_in_every_world() {
        for (name, world) in [
            ("depot", worlds::depot()),
            ("forest", worlds::forest()),
            ("bridge", worlds::bridge()),
        ] {
            for seed in 0..3 {
                let w = through_obstacles_waypoints(
                    &world,
                    &worlds::START_POINT,
                    seed,
                    &ScriptSettings::default(),
                );
                assert!(w.len() >= 3, "{name} seed {seed}: no obstacle found");
                // The random waypoints are in free space, 3 to 8 m apart.
                for pair in w[2..].windows(2) {
                    let gap = (pair[1] - pair[0]).norm();
                    assert!((3.0..=8.0).contains(&gap), "{name}: {gap}");
                    assert!(world.distance(&Point3::from(pair[1])) >= 1.0);
                }
                // Some point on the first line is inside an obstacle (distance ~ 0).
                let inside = (0..=200).any(|i| {
                    let p = w[0] + (w[1] - w[0]) * (f64::from(i) / 200.0);
                    world.distance(&Point3::from(p)) < 0.05
                });
                assert!(inside, "{name} seed {seed}: {w:?}");
                // The second line is at a right angle to the first.
                assert!((w[1] - w[0]).dot(&(w[2] - w[1])).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn seeds_give_different_scripts() {
        let world = worlds::depot();
        let s = ScriptSettings::default();
        let a = through_obstacles_waypoints(&world, &worlds::START_POINT, 1, &s);
        let b = through_obstacles_waypoints(&world, &worlds::START_POINT, 2, &s);
        let c = through_obstacles_waypoints(&world, &worlds::START_POINT, 1, &s);
        assert_ne!(a, b);
        assert_eq!(a, c);
    }
}
