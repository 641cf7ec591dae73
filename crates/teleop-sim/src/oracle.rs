//! The ground-truth barrier: the world's exact signed distance, as a perfect map would give it.

use cbf_filter::Barrier;
use nalgebra::{Point3, Vector3};
use sim_sensors::World;
use teleop_safety::Perception;

use crate::SimulatedPerception;

/// The barrier a perfect, fully observed map would give: the world's exact signed distance,
/// truncated at `±truncation_m` like the TESDF (zero gradient where truncated). There is no
/// unknown space in it, so it isolates the filter and the vehicle from perception: the gap
/// between a flight with it and one with the mapped TESDF is the cost of perception.
#[derive(Clone, Copy, Debug)]
pub struct GroundTruthBarrier<'w> {
    world: &'w World,
    truncation_m: f64,
}

/// Step of the central differences of the gradient, m.
const GRADIENT_STEP_M: f64 = 1e-3;

impl<'w> GroundTruthBarrier<'w> {
    /// The world's distance truncated at `truncation_m` (the paper's `h_b`, 0.5 m).
    pub fn new(world: &'w World, truncation_m: f64) -> Self {
        Self {
            world,
            truncation_m,
        }
    }
}

impl Barrier<3> for GroundTruthBarrier<'_> {
    fn value_and_gradient(&self, x: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let p = Point3::from(*x);
        let d = self.world.distance(&p);
        if !d.is_finite() || d.abs() >= self.truncation_m {
            return (
                d.clamp(-self.truncation_m, self.truncation_m),
                Vector3::zeros(),
            );
        }
        let gradient = self
            .world
            .distance_gradient(&p, GRADIENT_STEP_M)
            .unwrap_or_else(Vector3::zeros);
        (d, gradient)
    }
}

/// The truth does not age and needs no sensor.
impl Perception for GroundTruthBarrier<'_> {}

impl SimulatedPerception for GroundTruthBarrier<'_> {}

#[cfg(test)]
mod tests {
    use super::*;
    use sim_sensors::Object;

    #[test]
    fn matches_the_distance_to_a_box_and_truncates() {
        let world = World::new(vec![Object::cuboid(
            Point3::new(2.0, 0.0, 1.0),
            Vector3::new(0.5, 0.5, 0.5),
            0.0,
            0,
        )])
        .unwrap();
        let barrier = GroundTruthBarrier::new(&world, 0.5);
        let (h, g) = barrier.value_and_gradient(&Vector3::new(1.2, 0.0, 1.0));
        assert!((h - 0.3).abs() < 1e-4, "h = {h}");
        assert!((g - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-3, "g = {g}");
        let (h, g) = barrier.value_and_gradient(&Vector3::new(-3.0, 0.0, 1.0));
        assert_eq!((h, g), (0.5, Vector3::zeros()));
        let (h, _) = barrier.value_and_gradient(&Vector3::new(2.0, 0.0, 1.0));
        assert!((h + 0.5).abs() < 1e-12, "truncated: h = {h}");
    }
}
