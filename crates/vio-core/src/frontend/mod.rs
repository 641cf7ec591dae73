//! The stereo image frontend: FAST corners bucketed on a grid, pyramidal KLT tracking over
//! time guided by the predicted motion and then aligned (affine) with each track's anchor
//! patch so that frame-to-frame errors do not add up, stereo matching along the epipolar
//! curve of the calibrated (distorted, unrectified) rig, triangulation with depth and
//! reprojection checks, and RANSAC of the frame-to-frame motion that removes tracks which
//! jumped.
//!
//! [`Frontend`] turns stereo images into [`StereoObservation`]s for the
//! [`crate::Estimator`]; [`VisualInertialOdometry`] owns both and takes images and IMU.

pub mod describe;
pub mod detect;
pub mod geometry;
pub mod klt;
mod odometry;
pub mod pyramid;

pub use odometry::{FrameOutcome, FrameWarning, VioSettings, VisualInertialOdometry};

use nalgebra::{Isometry3, Matrix2, Point2, Point3};
use sensor_types::{GrayImage, StereoRig};

use crate::estimator::StereoObservation;
use detect::{DetectorSettings, Grid};
use geometry::{Correspondence, ransac_rigid, triangulate};
use klt::{KltSettings, Template};
use pyramid::Pyramid;
use std::sync::Arc;

/// Settings of the [`Frontend`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct FrontendSettings {
    /// Corner detection and bucketing.
    pub detector: DetectorSettings,
    /// KLT tracking.
    pub klt: KltSettings,
    /// Pyramid levels for temporal tracking (level 0 = full resolution).
    pub pyramid_levels: usize,
    /// Most live tracks.
    pub max_features: usize,
    /// New corners are detected when fewer than this fraction of `max_features` are tracked.
    pub redetect_fraction: f64,
    /// Stereo points nearer or further than these are rejected, m.
    pub min_depth_m: f64,
    /// See `min_depth_m`.
    pub max_depth_m: f64,
    /// A stereo match must reproject within this in both images after triangulation, px.
    pub max_stereo_reprojection_px: f64,
    /// Smallest zero-mean normalised cross-correlation accepted by the epipolar search.
    pub min_stereo_zncc: f32,
    /// A temporal track must come back within this when tracked backwards, px.
    pub max_forward_backward_px: f64,
    /// Anchored tracks: each track keeps the patch of the frame where it was detected (its
    /// anchor) and, after the frame-to-frame step, is aligned with it, so that the
    /// frame-to-frame errors do not add up (a random walk of a few pixels over a hundred
    /// frames otherwise). A track whose aligned position differs from the frame-to-frame one
    /// by more than this has slid (an edge, an occlusion) and is dropped, px.
    pub max_anchor_correction_px: f64,
    /// Most Gauss-Newton iterations of the affine alignment with the anchor (it starts
    /// within a fraction of a pixel).
    pub anchor_max_iterations: usize,
    /// When the mean absolute residual against the anchor exceeds this (the view changed),
    /// the current patch becomes the anchor, gray levels.
    pub reanchor_residual: f32,
    /// Check stereo matches found from a depth hint (tracked features) by tracking the right
    /// patch back to the left image too, as the epipolar search's matches are.
    pub check_hinted_stereo: bool,
    /// RANSAC inlier threshold on the reprojection error, px.
    pub ransac_threshold_px: f64,
    /// RANSAC hypotheses per frame.
    pub ransac_iterations: usize,
    /// RANSAC runs only with at least this many stereo-stereo correspondences.
    pub ransac_min_correspondences: usize,
    /// Seed of the RANSAC sampling (mixed with the frame number).
    pub seed: u64,
    /// Track, match and anchor the features on the rayon pool (each feature alone, the
    /// results in their order: the same numbers as one thread gives).
    pub parallel: bool,
}

impl Default for FrontendSettings {
    fn default() -> Self {
        Self {
            detector: DetectorSettings::default(),
            klt: KltSettings::default(),
            pyramid_levels: 4,
            max_features: 180,
            redetect_fraction: 0.9,
            min_depth_m: 0.3,
            max_depth_m: 30.0,
            max_stereo_reprojection_px: 1.0,
            min_stereo_zncc: 0.8,
            max_forward_backward_px: 1.5,
            max_anchor_correction_px: 1.0,
            anchor_max_iterations: 30,
            reanchor_residual: 30.0,
            check_hinted_stereo: true,
            ransac_threshold_px: 2.0,
            ransac_iterations: 80,
            ransac_min_correspondences: 8,
            seed: 0,
            parallel: true,
        }
    }
}

/// Errors of [`Frontend::process`]: the frame is not used.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum FrontendError {
    /// An image does not have the calibrated size.
    #[error(
        "{camera} image is {width} x {height}, the calibration says {expected_width} x {expected_height}"
    )]
    ImageSize {
        /// `"left"` or `"right"`.
        camera: &'static str,
        /// Width of the image.
        width: usize,
        /// Height of the image.
        height: usize,
        /// Calibrated width.
        expected_width: usize,
        /// Calibrated height.
        expected_height: usize,
    },
}

/// The motion expected between the previous and the current frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotionPrior {
    /// Previous left camera to current left camera, `p_c1 = t_c1_c0 * p_c0`.
    pub t_c1_c0: Isometry3<f64>,
    /// `false` when only the rotation is known (e.g. gyro integration before initialisation):
    /// tracks are then predicted by rotating their rays.
    pub translation_known: bool,
}

impl MotionPrior {
    /// No motion.
    #[must_use]
    pub fn identity() -> Self {
        Self {
            t_c1_c0: Isometry3::identity(),
            translation_known: false,
        }
    }
}

/// One feature of a processed frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Feature {
    /// Track id (the estimator's landmark id).
    pub id: u64,
    /// Left pixel.
    pub left_px: Point2<f64>,
    /// Right pixel, when matched in stereo.
    pub right_px: Option<Point2<f64>>,
    /// Stereo-triangulated point in the left camera frame, when matched.
    pub point_c: Option<Point3<f64>>,
    /// Frames this track has been seen in (1 for a new feature).
    pub age: usize,
}

/// Counts of one processed frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrontendStats {
    /// Tracks carried over from the previous frame by KLT.
    pub tracked: usize,
    /// Tracks lost by KLT (out of view, residual, forward-backward check, anchor check).
    pub lost: usize,
    /// Tracks whose anchor patch was replaced by the current one.
    pub reanchored: usize,
    /// Tracks removed by RANSAC.
    pub rejected: usize,
    /// RANSAC inliers (`None` when RANSAC did not run).
    pub ransac_inliers: Option<usize>,
    /// New corners.
    pub detected: usize,
    /// Features matched in stereo (these are the estimator's observations).
    pub stereo: usize,
    /// Fraction of grid cells holding a feature.
    pub coverage: f64,
}

/// The output of [`Frontend::process`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrontendFrame {
    /// All live features.
    pub features: Vec<Feature>,
    /// Counts.
    pub stats: FrontendStats,
}

impl FrontendFrame {
    /// The stereo-matched features as estimator observations.
    #[must_use]
    pub fn observations(&self) -> Vec<StereoObservation> {
        self.features
            .iter()
            .filter_map(|f| {
                Some(StereoObservation {
                    landmark_id: f.id,
                    left_px: f.left_px,
                    right_px: f.right_px?,
                })
            })
            .collect()
    }
}

#[derive(Clone, Debug, PartialEq)]
struct Track {
    id: u64,
    left: Point2<f64>,
    right: Option<Point2<f64>>,
    point_c: Option<Point3<f64>>,
    age: usize,
    /// The level-0 patch the track is aligned with (`None` when none could be taken).
    anchor: Option<Arc<Template>>,
    /// The linear part of the affine warp from the anchor patch to the current image.
    warp: Matrix2<f64>,
}

/// What became of a track in [`Frontend::track_over_time`].
enum TemporalStep {
    /// Lost: no forward track, the backward check failed, or the anchor pulled it away.
    Lost,
    /// Tracked to its new position (right image and point not matched yet).
    Tracked { track: Track, reanchored: bool },
}

/// `f(0), f(1), ..., f(n - 1)` in that order, on the rayon pool when `parallel` (each call
/// alone, so the results do not depend on the threads).
fn map_in_order<R: Send>(n: usize, parallel: bool, f: impl Fn(usize) -> R + Sync + Send) -> Vec<R> {
    if parallel {
        use rayon::prelude::*;
        (0..n).into_par_iter().with_min_len(16).map(f).collect()
    } else {
        (0..n).map(f).collect()
    }
}

/// The stereo frontend (see the module docs).
#[derive(Clone, Debug)]
pub struct Frontend {
    rig: StereoRig,
    settings: FrontendSettings,
    previous: Option<Pyramid>,
    tracks: Vec<Track>,
    next_id: u64,
    frame: u64,
}

fn f32p(p: &Point2<f64>) -> (f32, f32) {
    (p.x as f32, p.y as f32)
}

/// Zero-mean normalised cross-correlation of two patches of equal length.
fn zncc(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len() as f32;
    let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
    for (&pa, &pb) in a.iter().zip(b) {
        sa += pa;
        sb += pb;
        saa += pa * pa;
        sbb += pb * pb;
        sab += pa * pb;
    }
    let va = saa - sa * sa / n;
    let vb = sbb - sb * sb / n;
    if va <= 1e-3 || vb <= 1e-3 {
        return -1.0;
    }
    (sab - sa * sb / n) / (va * vb).sqrt()
}

impl Frontend {
    /// A frontend for `rig`.
    #[must_use]
    pub fn new(rig: StereoRig, settings: FrontendSettings) -> Self {
        Self {
            rig,
            settings,
            previous: None,
            tracks: Vec::new(),
            next_id: 0,
            frame: 0,
        }
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &FrontendSettings {
        &self.settings
    }

    /// Tracks the features on the rayon pool or on the calling thread from the next frame on
    /// (see [`FrontendSettings::parallel`]; the results are the same).
    pub fn set_parallel(&mut self, parallel: bool) {
        self.settings.parallel = parallel;
    }

    /// Forgets the previous frame and every track (new tracks get new ids).
    pub fn reset(&mut self) {
        self.previous = None;
        self.tracks.clear();
    }

    /// Number of live tracks.
    #[must_use]
    pub fn track_count(&self) -> usize {
        self.tracks.len()
    }

    fn check_size(&self, camera: &'static str, img: &GrayImage) -> Result<(), FrontendError> {
        let cam = if camera == "left" {
            &self.rig.left
        } else {
            &self.rig.right
        };
        if img.width() != cam.width || img.height() != cam.height {
            return Err(FrontendError::ImageSize {
                camera,
                width: img.width(),
                height: img.height(),
                expected_width: cam.width,
                expected_height: cam.height,
            });
        }
        Ok(())
    }

    /// Processes one stereo pair given the motion expected since the previous pair.
    pub fn process(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
        prior: &MotionPrior,
    ) -> Result<FrontendFrame, FrontendError> {
        self.check_size("left", left)?;
        self.check_size("right", right)?;
        let s = self.settings;
        let levels = s.pyramid_levels.max(1);
        let left_pyr = Pyramid::new(left, levels);
        let right_pyr = Pyramid::new(right, levels);
        let mut stats = FrontendStats::default();
        self.frame += 1;

        // 1. Temporal tracking of the previous frame's tracks.
        let mut tracks = Vec::with_capacity(self.tracks.len());
        let mut previous_tracks = Vec::with_capacity(self.tracks.len());
        if let Some(prev) = &self.previous {
            let stepped = map_in_order(self.tracks.len(), s.parallel, |i| {
                self.track_over_time(&self.tracks[i], prev, &left_pyr, prior)
            });
            for (t, step) in self.tracks.iter().zip(stepped) {
                match step {
                    TemporalStep::Lost => stats.lost += 1,
                    TemporalStep::Tracked { track, reanchored } => {
                        stats.reanchored += usize::from(reanchored);
                        previous_tracks.push(t.clone());
                        tracks.push(track);
                    }
                }
            }
        }
        stats.tracked = tracks.len();

        // 2. Stereo matching of the tracked features (seeded by the predicted depth).
        let matches = map_in_order(tracks.len(), s.parallel, |i| {
            let hint = previous_tracks[i].point_c.map(|pc| {
                let p1 = prior.t_c1_c0 * pc;
                if prior.translation_known { p1.z } else { pc.z }
            });
            self.match_stereo(&left_pyr, &right_pyr, &tracks[i].left, hint)
        });
        for (t, m) in tracks.iter_mut().zip(matches) {
            if let Some((r, pc)) = m {
                t.right = Some(r);
                t.point_c = Some(pc);
            }
        }

        // 3. RANSAC over the stereo-stereo correspondences.
        let mut keep = vec![true; tracks.len()];
        let corr_idx: Vec<usize> = (0..tracks.len())
            .filter(|&i| tracks[i].point_c.is_some() && previous_tracks[i].point_c.is_some())
            .collect();
        if corr_idx.len() >= s.ransac_min_correspondences {
            let corr: Vec<Correspondence> = corr_idx
                .iter()
                .filter_map(|&i| {
                    Some(Correspondence {
                        p0: previous_tracks[i].point_c?,
                        p1: tracks[i].point_c?,
                        px0: previous_tracks[i].left,
                        px1: tracks[i].left,
                    })
                })
                .collect();
            let seed = s.seed ^ self.frame.wrapping_mul(0x9E37_79B9_7F4A_7C15);
            match ransac_rigid(
                &self.rig.left,
                &corr,
                s.ransac_threshold_px,
                s.ransac_iterations,
                seed,
            ) {
                Some(res) => {
                    stats.ransac_inliers = Some(res.inliers.iter().filter(|&&f| f).count());
                    for (&i, &inlier) in corr_idx.iter().zip(&res.inliers) {
                        keep[i] = inlier;
                    }
                    // Tracks with a stereo point on one side only: check that side.
                    let t_inv = res.t_c1_c0.inverse();
                    let th = s.ransac_threshold_px;
                    for i in 0..tracks.len() {
                        let err = match (previous_tracks[i].point_c, tracks[i].point_c) {
                            (Some(_), Some(_)) => continue,
                            (Some(p0), None) => self
                                .rig
                                .left
                                .project(&(res.t_c1_c0 * p0))
                                .map(|q| (q - tracks[i].left).norm()),
                            (None, Some(p1)) => self
                                .rig
                                .left
                                .project(&(t_inv * p1))
                                .map(|q| (q - previous_tracks[i].left).norm()),
                            (None, None) => continue,
                        };
                        keep[i] = err.is_some_and(|e| e <= th);
                    }
                }
                None => log::debug!("frontend: RANSAC found no consistent motion"),
            }
        }
        let before = tracks.len();
        let mut k = 0;
        tracks.retain(|_| {
            k += 1;
            keep[k - 1]
        });
        stats.rejected = before - tracks.len();

        // 4. New corners in the free cells.
        let mut grid = Grid::new(left.width(), left.height(), s.detector.cell_px);
        for t in &tracks {
            grid.occupy(t.left.x, t.left.y);
        }
        let want = (s.max_features as f64 * s.redetect_fraction.clamp(0.0, 1.0)) as usize;
        if tracks.len() < want.max(1) {
            let corners = detect::detect(left, &mut grid, &s.detector);
            let corners: Vec<_> = corners
                .into_iter()
                .take(s.max_features.saturating_sub(tracks.len()))
                .collect();
            let new_tracks = map_in_order(corners.len(), s.parallel, |i| {
                let c = corners[i];
                let px = Point2::new(c.x as f64, c.y as f64);
                let (right_px, point_c) = match self.match_stereo(&left_pyr, &right_pyr, &px, None)
                {
                    Some((r, p)) => (Some(r), Some(p)),
                    None => (None, None),
                };
                let anchor = Template::anchor(
                    left_pyr.base(),
                    px.x as f32,
                    px.y as f32,
                    s.klt.half_window,
                    s.klt.min_eigenvalue,
                )
                .map(Arc::new);
                Track {
                    id: 0,
                    left: px,
                    right: right_px,
                    point_c,
                    age: 1,
                    anchor,
                    warp: Matrix2::identity(),
                }
            });
            for mut track in new_tracks {
                track.id = self.next_id;
                tracks.push(track);
                self.next_id += 1;
                stats.detected += 1;
            }
        }
        stats.coverage = grid.coverage();
        stats.stereo = tracks.iter().filter(|t| t.right.is_some()).count();
        let features = tracks
            .iter()
            .map(|t| Feature {
                id: t.id,
                left_px: t.left,
                right_px: t.right,
                point_c: t.point_c,
                age: t.age,
            })
            .collect();
        self.tracks = tracks;
        self.previous = Some(left_pyr);
        Ok(FrontendFrame { features, stats })
    }

    /// One track from the previous frame into the current one: the pyramidal KLT step
    /// from its predicted position, checked by tracking back, then aligned (affine) with its
    /// anchor patch; re-anchored where the view has changed.
    fn track_over_time(
        &self,
        t: &Track,
        prev: &Pyramid,
        left_pyr: &Pyramid,
        prior: &MotionPrior,
    ) -> TemporalStep {
        let s = &self.settings;
        let levels = s.pyramid_levels.max(1);
        let base = left_pyr.base();
        let guess = self.predict(t, prior);
        let (x0, y0) = f32p(&t.left);
        let fwd = klt::track(prev, left_pyr, x0, y0, guess.0, guess.1, levels, &s.klt);
        let checked = fwd.filter(|f| {
            klt::track(left_pyr, prev, f.x, f.y, x0, y0, levels, &s.klt).is_some_and(|b| {
                f64::from(b.x - x0).hypot(f64::from(b.y - y0)) <= s.max_forward_backward_px
            })
        });
        let Some(f) = checked else {
            return TemporalStep::Lost;
        };
        // Align with the anchor patch (affine); re-anchor when the view has changed.
        let (mut x, mut y) = (f.x, f.y);
        let mut anchor = t.anchor.clone();
        let mut warp = t.warp;
        let mut reanchor = anchor.is_none();
        if let Some(a) = &t.anchor {
            let affine_klt = KltSettings {
                max_iterations: s.anchor_max_iterations.max(1),
                ..s.klt
            };
            match a.track_affine(base, f.x, f.y, &t.warp, &affine_klt) {
                Some(r)
                    if f64::from(r.x - f.x).hypot(f64::from(r.y - f.y))
                        > s.max_anchor_correction_px =>
                {
                    return TemporalStep::Lost;
                }
                Some(r) => {
                    (x, y, warp) = (r.x, r.y, r.a);
                    let det = warp.determinant();
                    reanchor = r.residual > s.reanchor_residual
                        || !(0.4..=2.5).contains(&det)
                        || warp.iter().any(|v| v.abs() > 2.0);
                }
                None => reanchor = true,
            }
        }
        if reanchor {
            anchor =
                Template::anchor(base, x, y, s.klt.half_window, s.klt.min_eigenvalue).map(Arc::new);
            warp = Matrix2::identity();
        }
        TemporalStep::Tracked {
            track: Track {
                id: t.id,
                left: Point2::new(f64::from(x), f64::from(y)),
                right: None,
                point_c: None,
                age: t.age + 1,
                anchor,
                warp,
            },
            reanchored: reanchor,
        }
    }

    /// Where a track is expected in the current left image.
    fn predict(&self, t: &Track, prior: &MotionPrior) -> (f32, f32) {
        let cam = &self.rig.left;
        let predicted = match (prior.translation_known, t.point_c) {
            (true, Some(p)) => cam.project(&(prior.t_c1_c0 * p)),
            _ => cam
                .unproject(&t.left)
                .and_then(|ray| cam.project(&Point3::from(prior.t_c1_c0.rotation * ray))),
        };
        match predicted {
            Some(p) if cam.contains(&p) => f32p(&p),
            _ => f32p(&t.left),
        }
    }

    /// Matches a left pixel in the right image: from the depth hint when given, else by a
    /// search along the epipolar curve (inverse-depth samples, ZNCC), refined by KLT and
    /// checked by triangulation.
    fn match_stereo(
        &self,
        left: &Pyramid,
        right: &Pyramid,
        px: &Point2<f64>,
        depth_hint: Option<f64>,
    ) -> Option<(Point2<f64>, Point3<f64>)> {
        let s = &self.settings;
        let ray = self.rig.left.unproject(px)?;
        let t_r_l = self.rig.t_l_r.inverse();
        let project_at = |z: f64| self.rig.right.project(&(t_r_l * Point3::from(ray * z)));
        let (lx, ly) = f32p(px);
        let refine = |guess: Point2<f64>, levels: usize| -> Option<(Point2<f64>, Point3<f64>)> {
            let r = klt::track(
                left,
                right,
                lx,
                ly,
                guess.x as f32,
                guess.y as f32,
                levels,
                &s.klt,
            )?;
            let rp = Point2::new(f64::from(r.x), f64::from(r.y));
            let p = triangulate(
                &self.rig,
                px,
                &rp,
                s.min_depth_m,
                s.max_depth_m,
                s.max_stereo_reprojection_px,
            )?;
            Some((rp, p))
        };
        // Left-right consistency: the right patch tracked back lands on the left pixel.
        let consistent = |(rp, p): (Point2<f64>, Point3<f64>)| {
            let back = klt::track(right, left, rp.x as f32, rp.y as f32, lx, ly, 1, &s.klt)?;
            let d = (f64::from(back.x) - px.x).hypot(f64::from(back.y) - px.y);
            (d <= s.max_forward_backward_px).then_some((rp, p))
        };
        if let Some(z) = depth_hint.filter(|z| z.is_finite() && *z > 0.0)
            && let Some(g) = project_at(z.clamp(s.min_depth_m, s.max_depth_m))
            && let Some(m) = refine(g, 2).and_then(|m| {
                if s.check_hinted_stereo {
                    consistent(m)
                } else {
                    Some(m)
                }
            })
        {
            return Some(m);
        }
        // Epipolar search at pyramid level 1, about one level-1 pixel per step.
        let level = 1.min(left.levels().len() - 1).min(right.levels().len() - 1);
        let (li, ri) = (&left.levels()[level], &right.levels()[level]);
        let near = project_at(s.min_depth_m)?;
        let far = project_at(s.max_depth_m)?;
        let span = (near - far).norm() / f64::from(1u32 << level);
        let steps = (span.ceil() as usize).clamp(2, 256);
        let (inv_near, inv_far) = (1.0 / s.min_depth_m, 1.0 / s.max_depth_m);
        let half = 3usize;
        let (llx, lly) = (pyramid::to_level(lx, level), pyramid::to_level(ly, level));
        let mut lpatch = [0.0f32; 49];
        let mut rpatch = [0.0f32; 49];
        if !li.patch(llx, lly, half, &mut lpatch) {
            return None;
        }
        let mut best: Option<(f32, Point2<f64>)> = None;
        for k in 0..=steps {
            let inv = inv_far + (inv_near - inv_far) * k as f64 / steps as f64;
            let Some(g) = project_at(1.0 / inv) else {
                continue;
            };
            let (gx, gy) = (
                pyramid::to_level(g.x as f32, level),
                pyramid::to_level(g.y as f32, level),
            );
            if !ri.patch(gx, gy, half, &mut rpatch) {
                continue;
            }
            let score = zncc(&lpatch, &rpatch);
            if best.is_none_or(|(b, _)| score > b) {
                best = Some((score, g));
            }
        }
        let (score, g) = best?;
        if score < s.min_stereo_zncc {
            return None;
        }
        refine(g, 2).and_then(consistent)
    }
}
