//! The IMU side of the window: the sample buffer (pruned to what the window and the start
//! still need) and the preintegrated factors between consecutive frames, with their cached
//! information matrices.

use sensor_types::Timestamp;

use super::Estimator;
use crate::error::VioError;
use crate::factors::{ImuFactor, Matrix15};
use crate::preintegration::Preintegration;
use crate::state::NavState;

impl Estimator {
    /// Drops the IMU samples older than the window's oldest frame (before initialisation:
    /// older than the standstill or moving start could use), keeping one for interpolation.
    pub(super) fn prune_imu(&mut self) {
        let keep_from = match self.frames.first() {
            Some(f) => f.state.timestamp,
            None => match self.imu.last() {
                Some(l) => {
                    let st = &self.settings;
                    let keep_s =
                        (st.standstill_duration_s * 2.0).max(st.moving_init_duration_s + 0.5) + 0.1;
                    l.timestamp - Timestamp::from_secs_f64(keep_s)
                }
                None => return,
            },
        };
        let idx = self.imu.partition_point(|s| s.timestamp < keep_from);
        // Keep one sample before `keep_from` for interpolation.
        if idx > 1 {
            self.imu.drain(..idx - 1);
        }
    }

    /// The IMU factor from `from` to `to`, preintegrated at `from`'s biases.
    pub(super) fn preintegrate(
        &self,
        from: &NavState,
        to: Timestamp,
    ) -> Result<ImuFactor, VioError> {
        let pre = Preintegration::between(
            &self.imu,
            from.timestamp,
            to,
            from.gyro_bias,
            from.accel_bias,
            self.settings.imu_noise,
            self.settings.max_imu_gap_ns,
        )?;
        Ok(ImuFactor {
            preintegration: pre,
            gravity_m_s2: self.settings.gravity_m_s2,
        })
    }

    /// Preintegrates again the factors whose frame's biases moved too far from the
    /// linearisation biases, and refreshes the information cache.
    pub(super) fn refresh_preintegrations(&mut self) -> Result<(), VioError> {
        for k in 0..self.imu_factors.len() {
            let s = self.frames[k].state;
            let (bg, ba) = self.imu_factors[k].preintegration.linearisation_biases();
            if (s.gyro_bias - bg).norm() > 0.005 || (s.accel_bias - ba).norm() > 0.05 {
                self.imu_factors[k] = self.preintegrate(&s, self.frames[k + 1].state.timestamp)?;
            }
        }
        self.imu_info = self
            .imu_factors
            .iter()
            .map(ImuFactor::information)
            .collect();
        Ok(())
    }

    /// The cached information of IMU factor `k` (computed when the cache is stale).
    pub(super) fn imu_information(&self, k: usize, f: &ImuFactor) -> Matrix15 {
        match self.imu_info.get(k) {
            Some(i) if self.imu_info.len() == self.imu_factors.len() => *i,
            _ => f.information(),
        }
    }
}
