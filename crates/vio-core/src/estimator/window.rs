//! The frames of the sliding window and the landmarks they observe: opening a frame at the
//! IMU prediction, attaching its observations (triangulating new landmarks), the keyframe
//! choice, outlier removal and dropping frames and landmarks that leave the window.

use std::collections::BTreeSet;

use nalgebra::{Isometry3, Point3};
use sensor_types::Timestamp;

use super::{Estimator, EstimatorStatus, StereoObservation, UnreliableReason};
use crate::error::VioError;
use crate::factors::{StereoFactor, StereoResidual, triangulate_stereo};
use crate::state::NavState;

/// One frame of the window.
#[derive(Clone, Debug)]
pub(super) struct Frame {
    pub(super) state: NavState,
    pub(super) observations: Vec<(u64, StereoFactor)>,
    /// Every landmark id the frame was given (for the covisibility test; observations of
    /// marginalised landmarks leave `observations` but stay here).
    pub(super) seen: BTreeSet<u64>,
    pub(super) keyframe: bool,
}

/// The frame [`Estimator::open_frame`] opened.
pub(super) struct NewFrame {
    /// Its index in the window.
    pub(super) index: usize,
    /// Whether it is the initial state's frame (the first keyframe, moved to the frame's time).
    pub(super) first: bool,
}

impl Estimator {
    /// Opens the window's frame for a stereo frame at `timestamp`: the initial state moved
    /// to it, or a new frame at the IMU prediction from the newest one (a trailing
    /// non-keyframe is dropped first: its observations are discarded, not marginalised).
    /// `Ok(None)` when the window has no frame to predict from. A frame not after the newest
    /// is an error; so is a failed preintegration, which restarts the estimator.
    pub(super) fn open_frame(
        &mut self,
        timestamp: Timestamp,
    ) -> Result<Option<NewFrame>, VioError> {
        let newest = self
            .frames
            .last()
            .map(|f| f.state.timestamp)
            .unwrap_or(timestamp);
        let first_frame = self.frames.len() == 1
            && self.frames[0].observations.is_empty()
            && self.frames[0].state.timestamp <= timestamp;
        if !first_frame && timestamp <= newest {
            return Err(VioError::FrameOutOfOrder {
                newest,
                frame: timestamp,
            });
        }
        // Drop a trailing non-keyframe: its observations are discarded, not marginalised.
        if self.frames.len() > 1 && self.frames.last().is_some_and(|f| !f.keyframe) {
            self.frames.pop();
            self.imu_factors.pop();
            self.imu_info.truncate(self.imu_factors.len());
        }
        let mut new_index = self.frames.len();
        if first_frame {
            // The initial state becomes the first keyframe (moved to the frame's time).
            let s = self.frames[0].state;
            if timestamp > s.timestamp {
                let f = self.preintegrate(&s, timestamp)?;
                let mut p = f.preintegration.predict(&s, self.settings.gravity_m_s2);
                p.timestamp = timestamp;
                self.frames[0].state = p;
                if let Some(prior) = self.priors.first_mut() {
                    prior.stamps[0] = timestamp;
                    prior.lin[0] = p;
                }
            }
            new_index = 0;
        } else {
            let Some(last) = self.frames.last().map(|f| f.state) else {
                return Ok(None);
            };
            let factor = match self.preintegrate(&last, timestamp) {
                Ok(f) => f,
                Err(e) => {
                    log::warn!(
                        "cannot preintegrate to the frame at {timestamp} ns: {e}; restarting"
                    );
                    self.reset();
                    self.status = EstimatorStatus::Unreliable(UnreliableReason::ImuGap);
                    return Err(e);
                }
            };
            let mut predicted = factor
                .preintegration
                .predict(&last, self.settings.gravity_m_s2);
            predicted.timestamp = timestamp;
            self.frames.push(Frame {
                state: predicted,
                observations: Vec::new(),
                seen: BTreeSet::new(),
                keyframe: false,
            });
            self.imu_info.truncate(self.imu_factors.len());
            self.imu_info.push(factor.information());
            self.imu_factors.push(factor);
        }
        Ok(Some(NewFrame {
            index: new_index,
            first: first_frame,
        }))
    }

    /// Gives frame `index` its observations: known landmarks are referenced, new ones
    /// triangulated (repeated ids, non-finite pixels and failed triangulations are skipped).
    pub(super) fn attach_observations(&mut self, index: usize, observations: &[StereoObservation]) {
        let state = self.frames[index].state;
        let t_w_c = state.t_w_b * self.settings.t_b_c;
        let mut seen = BTreeSet::new();
        let mut obs = Vec::with_capacity(observations.len());
        for o in observations {
            if !seen.insert(o.landmark_id) {
                continue;
            }
            let finite = [o.left_px.x, o.left_px.y, o.right_px.x, o.right_px.y]
                .iter()
                .all(|x| x.is_finite());
            if !finite {
                continue;
            }
            if !self.landmarks.contains_key(&o.landmark_id) && !self.triangulate_new(o, &t_w_c) {
                continue;
            }
            obs.push((
                o.landmark_id,
                StereoFactor {
                    left_px: o.left_px,
                    right_px: o.right_px,
                },
            ));
        }
        self.frames[index].observations = obs;
        self.frames[index].seen = seen;
    }

    /// Triangulates the new landmark of `o` from its stereo pair and adds it in the world
    /// (left camera pose `t_w_c`); false when the pair gives no depth in range.
    fn triangulate_new(&mut self, o: &StereoObservation, t_w_c: &Isometry3<f64>) -> bool {
        let Some(p_c) = triangulate_stereo(
            &self.settings.rig,
            &o.left_px,
            &o.right_px,
            self.settings.min_depth_m,
            self.settings.max_depth_m,
        ) else {
            return false;
        };
        self.landmarks.insert(o.landmark_id, t_w_c * p_c);
        true
    }

    /// After the optimisation: marks the newest frame a keyframe (always when it is the
    /// initial state's frame) or not, and marginalises the oldest keyframe when there are
    /// more than `max_keyframes`. Returns (keyframe, marginalised).
    pub(super) fn close_frame(&mut self, first_frame: bool) -> (bool, bool) {
        let is_kf = first_frame || self.is_keyframe();
        if let Some(f) = self.frames.last_mut() {
            f.keyframe = is_kf;
        }
        let marginalised =
            self.frames.iter().filter(|f| f.keyframe).count() > self.settings.max_keyframes;
        if marginalised {
            self.marginalize_oldest();
        }
        (is_kf, marginalised)
    }

    /// Whether the newest frame moved, turned or lost enough covisibility since the last
    /// keyframe (or is old enough) to become a keyframe.
    fn is_keyframe(&self) -> bool {
        let Some(newest) = self.frames.last() else {
            return false;
        };
        let Some(last_kf) = self.frames.iter().rev().skip(1).find(|f| f.keyframe) else {
            return true;
        };
        let st = &self.settings;
        let dt = newest.state.timestamp.secs_since(last_kf.state.timestamp);
        let dp =
            (newest.state.t_w_b.translation.vector - last_kf.state.t_w_b.translation.vector).norm();
        let dr = newest
            .state
            .t_w_b
            .rotation
            .angle_to(&last_kf.state.t_w_b.rotation);
        let shared = newest.seen.intersection(&last_kf.seen).count();
        let ratio = if newest.seen.is_empty() {
            0.0
        } else {
            shared as f64 / newest.seen.len() as f64
        };
        dt >= st.keyframe_max_interval_s
            || dp >= st.keyframe_min_translation_m
            || dr >= st.keyframe_min_rotation_rad
            || ratio < st.keyframe_covisibility_ratio
    }

    /// Removes the observations whose whitened reprojection error exceeds the outlier gate
    /// (or that no longer project).
    pub(super) fn remove_outliers(&mut self) {
        let gate = self.settings.outlier_gate_sigma;
        let rig = self.settings.rig;
        let t_b_c = self.settings.t_b_c;
        let sigma = self.settings.pixel_sigma_px;
        let lms = &self.landmarks;
        for fr in &mut self.frames {
            let state = fr.state;
            fr.observations.retain(|(id, f)| {
                lms.get(id).is_some_and(|p| {
                    f.evaluate(&rig, &t_b_c, &state.t_w_b, p, 0.05)
                        .is_some_and(|r| r.residual.norm() / sigma <= gate)
                })
            });
        }
    }

    /// Forgets the landmarks no frame observes any more.
    pub(super) fn drop_unobserved_landmarks(&mut self) {
        let observed: BTreeSet<u64> = self
            .frames
            .iter()
            .flat_map(|f| f.observations.iter().map(|(id, _)| *id))
            .collect();
        self.landmarks.retain(|id, _| observed.contains(id));
    }

    /// Removes the oldest frame and the IMU factor from it (no prior is made here).
    pub(super) fn drop_oldest(&mut self) {
        self.frames.remove(0);
        if !self.imu_factors.is_empty() {
            self.imu_factors.remove(0);
        }
        if !self.imu_info.is_empty() {
            self.imu_info.remove(0);
        }
    }

    /// The index of the window's frame at `stamp`.
    pub(super) fn frame_index(&self, stamp: Timestamp) -> Option<usize> {
        self.frames.iter().position(|f| f.state.timestamp == stamp)
    }

    /// Whitened residual norm and weight of an observation.
    pub(super) fn reprojection(
        &self,
        state: &NavState,
        point: &Point3<f64>,
        f: &StereoFactor,
    ) -> Option<(StereoResidual, f64, f64)> {
        let r = f.evaluate(
            &self.settings.rig,
            &self.settings.t_b_c,
            &state.t_w_b,
            point,
            0.05,
        )?;
        let s = r.residual.norm() / self.settings.pixel_sigma_px;
        Some((r, s, self.settings.robust_loss.weight(s)))
    }
}
