//! The barrier function `h(x)` and its gradient.

use nalgebra::SVector;

/// A control barrier function `h: ℝᴺ → ℝ` with its gradient: `h ≥ 0` on the safe set, `h < 0`
/// outside it.
///
/// One method to implement. Closures `Fn(&SVector<f64, N>) -> (f64, SVector<f64, N>)` implement
/// it, so an analytic barrier needs no type of its own:
///
/// ```
/// use cbf_filter::Barrier;
/// use nalgebra::Vector2;
///
/// // Outside the unit disc at the origin.
/// let disc = |x: &Vector2<f64>| (x.norm() - 1.0, x / x.norm());
/// let (h, grad) = disc.value_and_gradient(&Vector2::new(3.0, 0.0));
/// assert_eq!(h, 2.0);
/// assert_eq!(grad, Vector2::new(1.0, 0.0));
/// assert_eq!(disc.value(&Vector2::new(0.0, 2.0)), 1.0);
/// ```
///
/// The filter evaluates the barrier at every point of the collision envelope, each tick; a
/// value or gradient that is NaN or infinite is reported as
/// [`FilterError::NonFiniteBarrier`](crate::FilterError::NonFiniteBarrier), never used.
pub trait Barrier<const N: usize> {
    /// `h(x)` and `∇h(x)`.
    fn value_and_gradient(&self, x: &SVector<f64, N>) -> (f64, SVector<f64, N>);

    /// `h(x)` alone.
    fn value(&self, x: &SVector<f64, N>) -> f64 {
        self.value_and_gradient(x).0
    }

    /// The smallest `h` over `points` (`+∞` for none), `−∞` when `h` is not finite at one
    /// of them or more. The path check reads a whole collision envelope, a few tens of nearby
    /// points, through it. The default reads [`value`](Self::value) point by point; a barrier
    /// that reads nearby points faster together (a map that keeps the block it read last)
    /// overrides it, with the same values.
    fn min_value(&self, points: &[SVector<f64, N>]) -> f64 {
        let mut worst = f64::INFINITY;
        for x in points {
            let h = self.value(x);
            if !h.is_finite() {
                return f64::NEG_INFINITY;
            }
            worst = worst.min(h);
        }
        worst
    }
}

impl<const N: usize, F> Barrier<N> for F
where
    F: Fn(&SVector<f64, N>) -> (f64, SVector<f64, N>),
{
    fn value_and_gradient(&self, x: &SVector<f64, N>) -> (f64, SVector<f64, N>) {
        self(x)
    }
}
