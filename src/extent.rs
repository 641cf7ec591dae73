//! How the filter accounts for the vehicle's size: one point with an offset, or sample points on
//! the body box (paper, Sec. III-C: "offset the TESDF such that h ≥ d … or apply the CBF
//! condition to a set of sample points on the collision envelope").

use nalgebra::{UnitQuaternion, Vector3};

/// The vehicle's extent as the filter sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub enum VehicleExtent {
    /// The body origin alone, with the offset `d` = the body box's circumscribed radius: the
    /// ball kept clear contains the box at every attitude. Simple and conservative.
    Offset,
    /// A grid of `per_edge x per_edge x per_edge` points over the body box, surface points
    /// only (26 for 3 per edge), turned with the vehicle's attitude at each tick, each with the
    /// offset `d` = the largest distance from a surface point of the box to its nearest sample
    /// point (so a sample point clear by `d` keeps its patch of the surface clear).
    SamplePoints {
        /// Points per box edge, at least 2 (the corners).
        per_edge: usize,
    },
}

impl Default for VehicleExtent {
    /// 26 points on the body box (3 per edge).
    fn default() -> Self {
        Self::SamplePoints { per_edge: 3 }
    }
}

impl VehicleExtent {
    /// The body-frame offsets of the points and the offset `d`, m, for a box of
    /// `half_extents_m`.
    #[must_use]
    pub fn points(&self, half_extents_m: &Vector3<f64>) -> (Vec<Vector3<f64>>, f64) {
        match *self {
            Self::Offset => (vec![Vector3::zeros()], half_extents_m.norm()),
            Self::SamplePoints { per_edge } => {
                let n = per_edge.max(2);
                let step = half_extents_m * (2.0 / (n - 1) as f64);
                let mut points = Vec::with_capacity(n * n * n);
                for i in 0..n {
                    for j in 0..n {
                        for k in 0..n {
                            let on_surface = [i, j, k].iter().any(|&v| v == 0 || v == n - 1);
                            if on_surface {
                                points.push(
                                    Vector3::new(
                                        i as f64 * step.x,
                                        j as f64 * step.y,
                                        k as f64 * step.z,
                                    ) - half_extents_m,
                                );
                            }
                        }
                    }
                }
                // On a face, a point is at most half a grid cell's diagonal (in that face's
                // two directions) from a sample point; the worst face decides.
                let h = step / 2.0;
                let d = (h.x * h.x + h.y * h.y)
                    .max(h.x * h.x + h.z * h.z)
                    .max(h.y * h.y + h.z * h.z)
                    .sqrt();
                (points, d)
            }
        }
    }
}

/// The body-frame `points` turned into world-frame offsets by the attitude `q_w_b`.
pub(crate) fn world_offsets(
    points: &[Vector3<f64>],
    q_w_b: &UnitQuaternion<f64>,
    out: &mut Vec<Vector3<f64>>,
) {
    out.clear();
    out.extend(points.iter().map(|p| q_w_b * p));
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn sample_points_cover_the_box_surface_within_the_offset() {
        let half = Vector3::new(0.19, 0.19, 0.12);
        for per_edge in [2, 3, 5] {
            let (points, d) = VehicleExtent::SamplePoints { per_edge }.points(&half);
            let n = per_edge;
            assert_eq!(points.len(), n * n * n - (n - 2).pow(3));
            // Every sample point lies on the surface.
            for p in &points {
                let on = (0..3).any(|k| (p[k].abs() - half[k]).abs() < 1e-12);
                assert!(on && (0..3).all(|k| p[k].abs() <= half[k] + 1e-12), "{p:?}");
            }
            // Brute force: random surface points are within d of a sample point, and the bound
            // is nearly reached.
            let mut rng = ChaCha8Rng::seed_from_u64(per_edge as u64);
            let mut worst = 0.0f64;
            for _ in 0..20_000 {
                let face = rng.random_range(0..3);
                let mut q = Vector3::new(
                    rng.random_range(-half.x..=half.x),
                    rng.random_range(-half.y..=half.y),
                    rng.random_range(-half.z..=half.z),
                );
                q[face] = if rng.random::<bool>() {
                    half[face]
                } else {
                    -half[face]
                };
                let nearest = points
                    .iter()
                    .map(|p| (p - q).norm())
                    .fold(f64::INFINITY, f64::min);
                worst = worst.max(nearest);
            }
            assert!(worst <= d + 1e-12, "{per_edge}: {worst} > {d}");
            assert!(
                worst > 0.95 * d,
                "{per_edge}: the bound {d} is loose ({worst})"
            );
        }
    }

    #[test]
    fn the_offset_ball_contains_the_box() {
        let half = Vector3::new(0.19, 0.19, 0.12);
        let (points, d) = VehicleExtent::Offset.points(&half);
        assert_eq!(points, vec![Vector3::zeros()]);
        assert!((d - half.norm()).abs() < 1e-15);
    }
}
