//! Loop closure beside the odometry: keyframes with descriptors and stereo landmarks, place
//! recognition ([`crate::place`]), geometric verification
//! ([`crate::locate::stereo_pose_ransac`]), a pose graph ([`crate::posegraph`]) and the
//! correction `T_world_odom` it yields.
//!
//! [`LoopCloser`] never touches the odometry: the odometry frame stays continuous (it drifts,
//! it never jumps), and the global pose is `T_world_odom · T_odom_b`. A robot feeds it the
//! odometry's keyframes and runs [`LoopCloser::optimize`] where it likes (another thread owns
//! the closer there); only the small `T_world_odom` crosses back.
//!
//! Three tests guard a closure: the place index's votes, the RANSAC fit of the candidate's
//! landmarks to the frame's stereo observations (at least `ransac.min_inliers` within 3 σ),
//! and a gate on the correction it implies: the frame's global pose from the closure must lie
//! within [`SlamSettings::max_correction_m`] (grown with the path since the last closure) of
//! where the odometry and the last correction put it. The gate is what rejects a
//! geometrically perfect match to a twin place (a shelf unit like the one 4.5 m away).

use nalgebra::{Isometry3, Matrix6, Point3, Vector6};
use sensor_types::{GrayImage, StereoRig, Timestamp};

use crate::factors::StereoFactor;
use crate::frontend::Feature;
use crate::frontend::describe::{Describer, DescriptorSettings};
use crate::frontend::pyramid::FloatImage;
use crate::locate::{PoseFit, RansacSettings, StereoMatch, stereo_pose_ransac};
use crate::place::{PlaceIndex, PlaceSettings};
use crate::posegraph::{EdgeKind, OptimizeReport, PoseGraph, PoseGraphSettings};

/// Settings of a [`LoopCloser`]; distances in m, angles in rad, times in s.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct SlamSettings {
    /// A new keyframe once the odometry has moved this far from the last one.
    pub keyframe_distance_m: f64,
    /// ... or turned this far.
    pub keyframe_angle_rad: f64,
    /// Keyframes newer than this (before the query) are not candidates.
    pub exclude_recent_s: f64,
    /// Candidates verified per keyframe, best score first.
    pub candidates: usize,
    /// The place index.
    pub place: PlaceSettings,
    /// The descriptors.
    pub descriptor: DescriptorSettings,
    /// The geometric verification.
    pub ransac: RansacSettings,
    /// Correction gate at a closure: `max_correction_m + correction_per_m · path` since the
    /// last accepted closure (or the start), at most `max_correction_cap_m`.
    pub max_correction_m: f64,
    /// Growth of the gate with the path flown, m per m.
    pub correction_per_m: f64,
    /// The gate's ceiling, m (below half the spacing of repeated structure).
    pub max_correction_cap_m: f64,
    /// Rotation gate, rad.
    pub max_correction_rad: f64,
    /// Odometry edge σ: `odometry_sigma_m + odometry_sigma_per_m · distance` (translation) and
    /// `odometry_sigma_rad + odometry_sigma_rad_per_m · distance` (rotation).
    pub odometry_sigma_m: f64,
    /// See `odometry_sigma_m`.
    pub odometry_sigma_per_m: f64,
    /// See `odometry_sigma_m`.
    pub odometry_sigma_rad: f64,
    /// See `odometry_sigma_m`.
    pub odometry_sigma_rad_per_m: f64,
    /// Loop edge σ (translation, m).
    pub loop_sigma_m: f64,
    /// Loop edge σ (rotation, rad).
    pub loop_sigma_rad: f64,
    /// The pose graph.
    pub graph: PoseGraphSettings,
}

impl Default for SlamSettings {
    fn default() -> Self {
        Self {
            keyframe_distance_m: 0.4,
            keyframe_angle_rad: 0.3,
            exclude_recent_s: 10.0,
            candidates: 3,
            place: PlaceSettings::default(),
            descriptor: DescriptorSettings::default(),
            ransac: RansacSettings {
                min_inliers: 30,
                ..RansacSettings::default()
            },
            max_correction_m: 0.3,
            correction_per_m: 0.02,
            max_correction_cap_m: 1.5,
            max_correction_rad: 0.15,
            odometry_sigma_m: 0.005,
            odometry_sigma_per_m: 0.02,
            odometry_sigma_rad: 0.002,
            odometry_sigma_rad_per_m: 0.005,
            loop_sigma_m: 0.02,
            loop_sigma_rad: 0.005,
            graph: PoseGraphSettings::default(),
        }
    }
}

impl SlamSettings {
    /// True when `t_odom_b` has moved [`keyframe_distance_m`](Self::keyframe_distance_m) or
    /// turned [`keyframe_angle_rad`](Self::keyframe_angle_rad) from the last keyframe's pose
    /// (always when there is none): how a caller that runs the closer elsewhere picks the
    /// keyframes it hands over.
    #[must_use]
    pub fn keyframe_due(&self, last: Option<&Isometry3<f64>>, t_odom_b: &Isometry3<f64>) -> bool {
        last.is_none_or(|k| {
            let d = k.inverse() * t_odom_b;
            d.translation.vector.norm() >= self.keyframe_distance_m
                || d.rotation.angle() >= self.keyframe_angle_rad
        })
    }
}

/// An accepted loop closure.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopClosure {
    /// The keyframe that closed the loop.
    pub query: usize,
    /// The earlier keyframe it matched.
    pub matched: usize,
    /// Their times.
    pub query_time: Timestamp,
    /// See `query_time`.
    pub matched_time: Timestamp,
    /// `T_matched_query`: the query's body pose in the matched keyframe's body frame.
    pub t_matched_query: Isometry3<f64>,
    /// Verified matches and their RMS reprojection error, px.
    pub inliers: usize,
    /// See `inliers`.
    pub rms_px: f64,
}

/// The closures as CSV with a header: `query,matched,query_time_s,matched_time_s` (the
/// keyframes and their times), `x_m,y_m,z_m,qx,qy,qz,qw` (`T_matched_query`),
/// `inliers,rms_px` (the verification).
#[must_use]
pub fn closures_csv(closures: &[LoopClosure]) -> String {
    use std::fmt::Write as _;
    let mut csv = String::from(
        "query,matched,query_time_s,matched_time_s,x_m,y_m,z_m,qx,qy,qz,qw,inliers,rms_px\n",
    );
    for c in closures {
        let (t, q) = (
            c.t_matched_query.translation.vector,
            c.t_matched_query.rotation.coords,
        );
        let _ = writeln!(
            csv,
            "{},{},{:.9},{:.9},{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9},{},{:.3}",
            c.query,
            c.matched,
            c.query_time.as_secs_f64(),
            c.matched_time.as_secs_f64(),
            t.x,
            t.y,
            t.z,
            q.x,
            q.y,
            q.z,
            q.w,
            c.inliers,
            c.rms_px
        );
    }
    csv
}

/// Why a keyframe's candidates did not close a loop (for logs and tuning).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct KeyframeCounts {
    /// Candidates from the place index.
    pub candidates: usize,
    /// Candidates the geometric verification refused.
    pub unverified: usize,
    /// Verified candidates the correction gate refused.
    pub gated: usize,
}

/// Where a keyframe's time went, s (wall clock).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct KeyframeTiming {
    /// The descriptors (the image's integral image and each stereo feature's descriptor).
    pub describe_s: f64,
    /// The place query.
    pub query_s: f64,
    /// The geometric verification of the candidates tried.
    pub verify_s: f64,
    /// The whole call.
    pub total_s: f64,
}

/// What [`LoopCloser::add_keyframe`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframeOutcome {
    /// The keyframe's number.
    pub keyframe: usize,
    /// Its described stereo landmarks.
    pub landmarks: usize,
    /// The closure it made, if any (the graph is not optimised yet: call
    /// [`LoopCloser::optimize`]).
    pub closure: Option<LoopClosure>,
    /// Candidates and refusals.
    pub counts: KeyframeCounts,
    /// Where the time went.
    pub timing: KeyframeTiming,
}

#[derive(Clone, Debug)]
struct Keyframe {
    timestamp: Timestamp,
    t_odom_b: Isometry3<f64>,
    /// Stereo landmarks, body frame, in descriptor order.
    points_b: Vec<Point3<f64>>,
    /// Odometry path length from the first keyframe, m.
    path_m: f64,
}

/// Keyframes, place recognition, verification and the pose graph (see the module docs).
#[derive(Clone, Debug)]
pub struct LoopCloser {
    rig: StereoRig,
    t_b_c: Isometry3<f64>,
    settings: SlamSettings,
    index: PlaceIndex,
    keyframes: Vec<Keyframe>,
    graph: PoseGraph,
    closures: Vec<LoopClosure>,
    /// Path length at the last accepted closure, m.
    closed_at_m: f64,
    t_world_odom: Isometry3<f64>,
}

fn information(sigma_rad: f64, sigma_m: f64) -> Matrix6<f64> {
    let (r, t) = (sigma_rad.max(1e-9).powi(-2), sigma_m.max(1e-9).powi(-2));
    Matrix6::from_diagonal(&Vector6::new(r, r, r, t, t, t))
}

impl LoopCloser {
    /// A closer for a stereo rig with the left camera at `t_b_c` in the body.
    #[must_use]
    pub fn new(rig: StereoRig, t_b_c: Isometry3<f64>, settings: SlamSettings) -> Self {
        Self {
            rig,
            t_b_c,
            index: PlaceIndex::new(settings.place),
            graph: PoseGraph::new(settings.graph),
            settings,
            keyframes: Vec::new(),
            closures: Vec::new(),
            closed_at_m: 0.0,
            t_world_odom: Isometry3::identity(),
        }
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &SlamSettings {
        &self.settings
    }

    /// True when the odometry pose `t_odom_b` is far enough from the last keyframe's for a
    /// new keyframe (always for the first): [`SlamSettings::keyframe_due`].
    #[must_use]
    pub fn wants_keyframe(&self, t_odom_b: &Isometry3<f64>) -> bool {
        self.settings
            .keyframe_due(self.keyframes.last().map(|k| &k.t_odom_b), t_odom_b)
    }

    /// Adds a keyframe: the odometry's body pose at `timestamp`, the left image and the
    /// frontend's features of that frame (those with a stereo point are described and kept as
    /// landmarks). Queries the earlier keyframes and, when one verifies and passes the gate,
    /// adds the loop edge. Keyframes must come in time order; one out of order is refused
    /// (`None`).
    pub fn add_keyframe(
        &mut self,
        timestamp: Timestamp,
        t_odom_b: Isometry3<f64>,
        left: &GrayImage,
        features: &[Feature],
    ) -> Option<KeyframeOutcome> {
        if self
            .keyframes
            .last()
            .is_some_and(|k| k.timestamp >= timestamp)
        {
            return None;
        }
        let started = std::time::Instant::now();
        let image = FloatImage::from_gray(left);
        let describer = Describer::new(&image, self.settings.descriptor);
        let (mut descriptors, mut points_b, mut factors) = (Vec::new(), Vec::new(), Vec::new());
        for f in features {
            let (Some(right), Some(p_c)) = (f.right_px, f.point_c) else {
                continue;
            };
            let Some(d) = describer.describe(f.left_px.x as f32, f.left_px.y as f32) else {
                continue;
            };
            descriptors.push(d);
            points_b.push(self.t_b_c * p_c);
            factors.push(StereoFactor {
                left_px: f.left_px,
                right_px: right,
            });
        }
        let landmarks = descriptors.len();
        let described = started.elapsed().as_secs_f64();
        let cutoff = timestamp.as_secs_f64() - self.settings.exclude_recent_s;
        let before = self
            .keyframes
            .partition_point(|k| k.timestamp.as_secs_f64() < cutoff);
        let candidates = self.index.query(&descriptors, before);
        let queried = started.elapsed().as_secs_f64();
        let number = self.keyframes.len();
        // The pose graph node, where the odometry and the current correction put it.
        let global_guess = self.t_world_odom * t_odom_b;
        let path = self.keyframes.last().map_or(0.0, |k| {
            k.path_m + (k.t_odom_b.inverse() * t_odom_b).translation.vector.norm()
        });
        let mut counts = KeyframeCounts {
            candidates: candidates.len(),
            ..KeyframeCounts::default()
        };
        let mut closure = None;
        for c in candidates.iter().take(self.settings.candidates) {
            let Some(fit) = self.verify(c.keyframe, &c.matches, &points_b, &factors) else {
                counts.unverified += 1;
                continue;
            };
            let matched_global = self.graph.poses()[c.keyframe];
            let implied = matched_global * fit.t_w_b;
            let gate = (self.settings.max_correction_m
                + self.settings.correction_per_m * (path - self.closed_at_m))
                .min(self.settings.max_correction_cap_m);
            let moved = implied.inverse() * global_guess;
            if moved.translation.vector.norm() > gate
                || moved.rotation.angle() > self.settings.max_correction_rad
            {
                counts.gated += 1;
                continue;
            }
            closure = Some(LoopClosure {
                query: number,
                matched: c.keyframe,
                query_time: timestamp,
                matched_time: self.keyframes[c.keyframe].timestamp,
                t_matched_query: fit.t_w_b,
                inliers: fit.inliers,
                rms_px: fit.rms_px,
            });
            break;
        }
        let verified = started.elapsed().as_secs_f64();
        // Record the keyframe, its odometry edge and the loop edge.
        self.index.insert(descriptors);
        let node = self.graph.add_pose(global_guess);
        debug_assert_eq!(node, number);
        if let Some(previous) = self.keyframes.last() {
            let measurement = previous.t_odom_b.inverse() * t_odom_b;
            let d = measurement.translation.vector.norm();
            let s = &self.settings;
            let info = information(
                s.odometry_sigma_rad + s.odometry_sigma_rad_per_m * d,
                s.odometry_sigma_m + s.odometry_sigma_per_m * d,
            );
            // Consecutive nodes with a finite, positive-definite information: cannot fail.
            if let Err(e) =
                self.graph
                    .add_edge(number - 1, number, measurement, info, EdgeKind::Odometry)
            {
                log::warn!("keyframe {number}: odometry edge refused: {e}");
            }
        }
        if let Some(c) = &closure {
            let info = information(self.settings.loop_sigma_rad, self.settings.loop_sigma_m);
            match self
                .graph
                .add_edge(c.matched, c.query, c.t_matched_query, info, EdgeKind::Loop)
            {
                Ok(()) => {
                    self.closures.push(*c);
                    self.closed_at_m = path;
                }
                Err(e) => {
                    log::warn!("keyframe {number}: loop edge refused: {e}");
                    closure = None;
                }
            }
        }
        self.keyframes.push(Keyframe {
            timestamp,
            t_odom_b,
            points_b,
            path_m: path,
        });
        Some(KeyframeOutcome {
            keyframe: number,
            landmarks,
            closure,
            counts,
            timing: KeyframeTiming {
                describe_s: described,
                query_s: queried - described,
                verify_s: verified - queried,
                total_s: started.elapsed().as_secs_f64(),
            },
        })
    }

    /// The query's body pose in keyframe `matched`'s body frame from descriptor matches
    /// `(query, matched)`.
    fn verify(
        &self,
        matched: usize,
        matches: &[(usize, usize)],
        points_b: &[Point3<f64>],
        factors: &[StereoFactor],
    ) -> Option<PoseFit> {
        let known = &self.keyframes.get(matched)?.points_b;
        let pairs: Vec<StereoMatch> = matches
            .iter()
            .filter_map(|&(q, m)| {
                Some(StereoMatch {
                    factor: *factors.get(q)?,
                    point_b: *points_b.get(q)?,
                    point_ref: *known.get(m)?,
                })
            })
            .collect();
        stereo_pose_ransac(&self.rig, &self.t_b_c, &pairs, &self.settings.ransac)
    }

    /// Optimises the pose graph and updates `T_world_odom` from the newest keyframe
    /// (`None` with fewer than two keyframes).
    pub fn optimize(&mut self) -> Option<OptimizeReport> {
        let report = self.graph.optimize()?;
        let (last, kf) = (self.keyframes.len() - 1, self.keyframes.last()?);
        self.t_world_odom = self.graph.poses()[last] * kf.t_odom_b.inverse();
        Some(report)
    }

    /// The correction: the global pose is `t_world_odom() · T_odom_b`.
    #[must_use]
    pub fn t_world_odom(&self) -> Isometry3<f64> {
        self.t_world_odom
    }

    /// The keyframes' global poses (after the last [`Self::optimize`]; a keyframe added
    /// since sits where the odometry and the correction put it).
    #[must_use]
    pub fn global_keyframes(&self) -> Vec<(Timestamp, Isometry3<f64>)> {
        self.keyframes
            .iter()
            .zip(self.graph.poses())
            .map(|(k, p)| (k.timestamp, *p))
            .collect()
    }

    /// The keyframes' odometry poses.
    #[must_use]
    pub fn odometry_keyframes(&self) -> Vec<(Timestamp, Isometry3<f64>)> {
        self.keyframes
            .iter()
            .map(|k| (k.timestamp, k.t_odom_b))
            .collect()
    }

    /// The accepted closures.
    #[must_use]
    pub fn closures(&self) -> &[LoopClosure] {
        &self.closures
    }

    /// Keyframes so far.
    #[must_use]
    pub fn keyframe_count(&self) -> usize {
        self.keyframes.len()
    }

    /// The pose graph.
    #[must_use]
    pub fn graph(&self) -> &PoseGraph {
        &self.graph
    }
}
