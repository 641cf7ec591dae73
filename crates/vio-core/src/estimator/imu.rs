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
            accel_bias_released: false,
        })
    }

    /// Preintegrates again the factors whose frame's biases moved too far from the
    /// linearisation biases, and refreshes the information cache.
    pub(super) fn refresh_preintegrations(&mut self) -> Result<(), VioError> {
        for k in 0..self.imu_factors.len() {
            let s = self.frames[k].state;
            let (bg, ba) = self.imu_factors[k].preintegration.linearisation_biases();
            if (s.gyro_bias - bg).norm() > 0.005 || (s.accel_bias - ba).norm() > 0.05 {
                let released = self.imu_factors[k].accel_bias_released;
                self.imu_factors[k] = self.preintegrate(&s, self.frames[k + 1].state.timestamp)?;
                self.imu_factors[k].accel_bias_released = released;
            }
        }
        self.imu_info = self
            .imu_factors
            .iter()
            .map(ImuFactor::information)
            .collect();
        Ok(())
    }

    /// The motion chi-square of the newest IMU interval at the current states (0 without
    /// one).
    pub(super) fn newest_motion_chi2(&self) -> f64 {
        let Some(k) = self.imu_factors.len().checked_sub(1) else {
            return 0.0;
        };
        match (self.frames.get(k), self.frames.get(k + 1)) {
            (Some(i), Some(j)) => self.imu_factors[k].motion_chi2(&i.state, &j.state),
            _ => 0.0,
        }
    }

    /// When the newest IMU interval's motion chi-square exceeds the gate and its
    /// accelerometer bias is not released yet, releases it (refreshing the cached
    /// information) and returns the chi-square.
    pub(super) fn release_inconsistent_bias(&mut self) -> Option<f64> {
        let k = self.imu_factors.len().checked_sub(1)?;
        let chi2 = self.newest_motion_chi2();
        let f = &self.imu_factors[k];
        log::debug!("newest IMU interval: motion chi2 {chi2:.1}");
        let before = k
            .checked_sub(1)
            .is_none_or(|q| self.imu_factors[q].accel_bias_released);
        // (A NaN chi-square releases nothing.)
        let beyond = chi2 > self.settings.imu_consistency_gate;
        if (f.accel_bias_released && before) || !beyond {
            return None;
        }
        log::info!(
            "the IMU disagrees with the images (motion chi2 {chi2:.0} over {:.3} s): the accelerometer bias is released",
            f.preintegration.dt_s()
        );
        // The newest interval is preintegrated at its first frame's bias: that bias must be
        // free to move, so the walk into that frame is released too (and the walk out of it,
        // for a jump inside the newest interval).
        for q in k.saturating_sub(1)..=k {
            self.imu_factors[q].accel_bias_released = true;
            let info = self.imu_factors[q].information();
            if let Some(cached) = self.imu_info.get_mut(q) {
                *cached = info;
            }
        }
        Some(chi2)
    }

    /// The cached information of IMU factor `k` (computed when the cache is stale).
    pub(super) fn imu_information(&self, k: usize, f: &ImuFactor) -> Matrix15 {
        match self.imu_info.get(k) {
            Some(i) if self.imu_info.len() == self.imu_factors.len() => *i,
            _ => f.information(),
        }
    }
}
