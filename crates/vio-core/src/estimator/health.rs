//! The health verdict after an update: whether the newest estimate can be trusted (solve
//! succeeded, enough observations, plausible biases, bounded velocity uncertainty).

use super::{Estimator, EstimatorStatus, UnreliableReason};

impl Estimator {
    /// The status after an update whose optimisation `solved` (or not) with `observations`
    /// observations of the newest frame.
    pub(super) fn assess(&self, solved: bool, observations: usize) -> EstimatorStatus {
        let st = &self.settings;
        if !solved {
            return EstimatorStatus::Unreliable(UnreliableReason::SolveFailed);
        }
        if observations < st.min_observations {
            return EstimatorStatus::Unreliable(UnreliableReason::TooFewObservations {
                count: observations,
                min: st.min_observations,
            });
        }
        let Some(s) = self.newest_state() else {
            return EstimatorStatus::Initializing;
        };
        if !s.is_finite() {
            return EstimatorStatus::Unreliable(UnreliableReason::SolveFailed);
        }
        let (gb, ab) = (s.gyro_bias.norm(), s.accel_bias.norm());
        if gb > st.max_gyro_bias_rad_s || ab > st.max_accel_bias_m_s2 {
            return EstimatorStatus::Unreliable(UnreliableReason::BiasOutOfRange {
                gyro_bias_rad_s: gb,
                accel_bias_m_s2: ab,
            });
        }
        match self.newest_covariance {
            None => EstimatorStatus::Unreliable(UnreliableReason::SolveFailed),
            Some(c) => {
                let std = (6..9)
                    .map(|i| c[(i, i)].max(0.0).sqrt())
                    .fold(0.0, f64::max);
                if !std.is_finite() || std > st.max_velocity_std_m_s {
                    EstimatorStatus::Unreliable(UnreliableReason::CovarianceTooLarge {
                        velocity_std_m_s: std,
                    })
                } else {
                    EstimatorStatus::Tracking
                }
            }
        }
    }
}
