//! The VIO of `vio-core` as the pipeline's state estimator, solved inline or on a worker
//! thread.

use std::collections::BTreeMap;
use std::sync::mpsc;
use std::thread::JoinHandle;

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use sensor_types::{GrayImage, ImuSample, StereoRig, Timestamp};
use vio_core::factors::{StereoFactor, triangulate_stereo};
use vio_core::frontend::Feature;
use vio_core::locate::stereo_pose;
use vio_core::slam::{LoopCloser, SlamSettings};
use vio_core::{
    Estimator, EstimatorSettings, EstimatorStatus, NavState, StereoObservation, VioSettings,
    VisualInertialOdometry, lie::yaw_of,
};

use crate::PipelineError;
use crate::estimation::{EstimatorHealth, StateEstimate, StateEstimator};
use crate::slam::{GlobalMap, LoopClosing};

/// Where a [`VioEstimator`] solves its frames. `Default`: [`VioThreading::Inline`].
///
/// On the worker the call sequence the VIO sees is the inline one (every IMU sample up to a
/// frame, the frame, the samples after it), so its solutions are the same bit for bit; only
/// the estimates *between* a frame and its solution differ: they are the previous solution
/// propagated with the IMU, as a VIO's IMU-rate output is on a robot.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub enum VioThreading {
    /// Each frame is solved inside `push_stereo` / `push_features`; the caller waits, and the
    /// next estimate is the new solution.
    #[default]
    Inline,
    /// Each frame is solved on the estimator's worker thread while the caller goes on. Its
    /// solution is applied with the first IMU sample later than the frame's time +
    /// `latency_s` (or with the next frame, when that comes first), waiting for the worker if
    /// it has not finished. The same data give the same estimates on any machine at any load:
    /// the choice of a simulator and of a replay.
    Worker {
        /// The VIO's modelled answer time, s (≥ 0): a frame's solution is used from this long
        /// after the frame.
        latency_s: f64,
    },
    /// On the worker thread, each solution applied with the first IMU sample after the worker
    /// has it: no waiting, the latency is what the computer takes (a robot's choice; not
    /// deterministic).
    WorkerWhenReady,
}

/// `vio-core`'s visual-inertial odometry as the pipeline's state: the sliding-window estimator
/// fed by IMU samples and either stereo feature observations ([`VioEstimator::new`], through
/// [`push_features`](StateEstimator::push_features)) or stereo images through the image
/// frontend ([`VioEstimator::from_images`], through
/// [`push_stereo`](StateEstimator::push_stereo)), solved inline or on a worker thread
/// ([`VioEstimator::with_threading`]).
///
/// The estimator initialises itself while the vehicle stands at its known take-off pose;
/// its world frame is then anchored there (position and yaw; gravity fixes the rest), as a
/// map frame is anchored at the take-off pad. Until it tracks, the pipeline holds the vehicle.
///
/// ```
/// use nalgebra::{Isometry3, Vector3};
/// use teleop_safety::{StateEstimator, VioEstimator, VioThreading};
/// use vio_core::EstimatorSettings;
///
/// let take_off = Isometry3::translation(0.0, 0.0, 1.0);
/// let vio = VioEstimator::new(EstimatorSettings::default(), take_off)
///     .unwrap()
///     .with_threading(VioThreading::Worker { latency_s: 0.05 })
///     .unwrap();
/// // No state before the VIO has initialised at a standstill.
/// assert!(vio.estimate(0.0).is_none());
/// ```
pub struct VioEstimator {
    /// The VIO; `None` while a frame is on the worker.
    source: Option<Source>,
    threading: VioThreading,
    worker: Option<Worker>,
    /// The frame on the worker.
    in_flight: Option<InFlight>,
    /// The VIO's settings (its noise, gravity and gap limit propagate in-flight estimates).
    settings: EstimatorSettings,
    feature_rig: Option<(StereoRig, Isometry3<f64>)>,
    /// The VIO's status and newest solved state, as of the last frame handed back.
    status: EstimatorStatus,
    newest: Option<NavState>,
    /// With a worker: the IMU samples (in time order) since the newest solved state.
    recent_imu: Vec<ImuSample>,
    take_off_w: Isometry3<f64>,
    /// Estimator world → pipeline world: at the take-off pose for the first trusted state, by
    /// the landmarks seen before for the states after a restart; `None` until then.
    gauge: Option<Isometry3<f64>>,
    /// The estimator's epoch (world frame) the gauge is for.
    gauge_epoch: u64,
    /// Whether a gauge was ever found (a restart then needs the landmarks, not the take-off).
    anchored: bool,
    /// The landmarks of the newest trusted solution, in the pipeline's world, by id; after a
    /// restart, grown frame by frame with the tracks the frames place among them.
    anchors: BTreeMap<u64, Anchor>,
    /// The newest trusted solution's landmarks in the estimator's frame (id order), kept
    /// at every trusted frame into a reused buffer; turned into `anchors` (with `gauge`) only
    /// when a restart loses the frame.
    trusted_landmarks: Vec<(u64, Point3<f64>)>,
    /// The body pose (pipeline world) of the newest trusted solution, or while lost after a
    /// restart of the newest frame placed among the anchors.
    placed_pose: Option<Isometry3<f64>>,
    /// Why the estimate is not tied to the pipeline's world after a restart, if it is not.
    unanchored: Option<String>,
    last_imu: Option<Timestamp>,
    /// The newest IMU sample's specific force, body frame, m/s².
    last_specific_force: Option<Vector3<f64>>,
    error: Option<String>,
    /// The loop closer fed the trusted keyframes ([`VioEstimator::with_loop_closure`]).
    loop_closing: Option<LoopClosing>,
}

enum Source {
    Features(Box<Estimator>),
    Images(Box<VisualInertialOdometry>),
}

impl Source {
    fn estimator(&self) -> &Estimator {
        match self {
            Self::Features(e) => e,
            Self::Images(v) => v.estimator(),
        }
    }

    /// Forgets the window: the estimator starts again in a new frame.
    fn restart(&mut self) {
        match self {
            Self::Features(e) => e.restart(),
            Self::Images(v) => v.restart(),
        }
    }

    fn push_imu(&mut self, sample: ImuSample) -> Result<(), String> {
        match self {
            Self::Features(e) => e.push_imu(sample),
            Self::Images(v) => v.push_imu(sample),
        }
        .map_err(|e| e.to_string())
    }

    /// Solves a frame: the error it leaves (`None` when it went well) and, for images, the
    /// frontend's stereo observations (a frame of features is its own) and features.
    fn solve(
        &mut self,
        t: Timestamp,
        frame: FrameData<'_>,
    ) -> (Option<String>, Option<Vec<StereoObservation>>, Vec<Feature>) {
        match (self, frame) {
            (Self::Features(e), FrameData::Features(observations)) => (
                e.push_stereo(t, observations).err().map(|e| e.to_string()),
                None,
                Vec::new(),
            ),
            (Self::Images(v), FrameData::Images(left, right)) => {
                let outcome = v.push_stereo_images(t, left, right);
                let frontend = outcome.frontend.unwrap_or_default();
                (
                    (!outcome.warnings.is_empty()).then(|| format!("{:?}", outcome.warnings)),
                    Some(frontend.observations()),
                    frontend.features,
                )
            }
            // The push methods only hand a source the frames it takes.
            _ => (None, None, Vec::new()),
        }
    }
}

/// A frame as `Source::solve` takes it.
#[derive(Clone, Copy)]
enum FrameData<'a> {
    Features(&'a [StereoObservation]),
    Images(&'a GrayImage, &'a GrayImage),
}

/// A frame owned by a job.
enum OwnedFrame {
    Features(Vec<StereoObservation>),
    Images(GrayImage, GrayImage),
}

impl OwnedFrame {
    fn data(&self) -> FrameData<'_> {
        match self {
            Self::Features(o) => FrameData::Features(o),
            Self::Images(l, r) => FrameData::Images(l, r),
        }
    }
}

struct Job {
    source: Source,
    t: Timestamp,
    frame: OwnedFrame,
}

struct Solved {
    source: Source,
    error: Option<String>,
    observations: Vec<StereoObservation>,
    /// The image frontend's features and the left image (for the loop closer).
    features: Vec<Feature>,
    left: Option<GrayImage>,
}

/// The worker thread: takes the VIO with a frame, hands it back solved.
struct Worker {
    jobs: Option<mpsc::Sender<Job>>,
    solved: mpsc::Receiver<Solved>,
    thread: Option<JoinHandle<()>>,
}

impl Worker {
    fn spawn() -> Result<Self, PipelineError> {
        let (jobs, job_rx) = mpsc::channel::<Job>();
        let (solved_tx, solved) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("vio-worker".into())
            .spawn(move || {
                for mut job in job_rx {
                    let (error, observations, features) = job.source.solve(job.t, job.frame.data());
                    let (observations, left) = match job.frame {
                        OwnedFrame::Features(o) => (observations.unwrap_or(o), None),
                        OwnedFrame::Images(left, _) => {
                            (observations.unwrap_or_default(), Some(left))
                        }
                    };
                    let solved = Solved {
                        source: job.source,
                        error,
                        observations,
                        features,
                        left,
                    };
                    if solved_tx.send(solved).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| PipelineError::Estimator(format!("cannot start the VIO worker: {e}")))?;
        Ok(Self {
            jobs: Some(jobs),
            solved,
            thread: Some(thread),
        })
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        // Closing the queue ends the thread after its job, if it has one.
        self.jobs = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// A landmark a restarted VIO's frame is tied to the map by.
#[derive(Clone, Copy, Debug)]
struct Anchor {
    /// In the pipeline's world, m.
    p_w: Point3<f64>,
    /// A landmark of a trusted window (kept as it is), or one placed with the frames while
    /// lost, triangulated again from all their rays: the point nearest to the rays, each
    /// weighed by the inverse square of its range (a pixel's error across the ray grows with
    /// the range), `Σ wᵢ (I - dᵢ dᵢᵀ) p = Σ wᵢ (I - dᵢ dᵢᵀ) cᵢ`; the parallax of the frames'
    /// motion soon beats the stereo baseline's.
    rays: Option<(Matrix3<f64>, Vector3<f64>)>,
}

impl Anchor {
    fn fixed(p_w: Point3<f64>) -> Self {
        Self { p_w, rays: None }
    }

    fn placed(p_w: Point3<f64>) -> Self {
        Self {
            p_w,
            rays: Some((Matrix3::zeros(), Vector3::zeros())),
        }
    }

    /// Adds the rays `(origin, unit direction)` of a placed frame's observation.
    fn observe(&mut self, rays: &[(Vector3<f64>, Vector3<f64>)]) {
        let Some((a, b)) = self.rays.as_mut() else {
            return;
        };
        for (c, d) in rays {
            let range2 = (self.p_w.coords - c).norm_squared().max(0.01);
            let m = (Matrix3::identity() - d * d.transpose()) / range2;
            *a += m;
            *b += m * c;
        }
        // Two rays that (nearly) coincide leave the depth along them undetermined.
        if let Some(p) = a.try_inverse().map(|inv| inv * *b)
            && p.iter().all(|x| x.is_finite())
            && a.symmetric_eigenvalues().min() > 1e-9
        {
            self.p_w = Point3::from(p);
        }
    }
}

struct InFlight {
    /// The frame's time.
    t: Timestamp,
    /// The IMU sample after which the solution is applied (`None`: when the worker has it).
    apply_after: Option<Timestamp>,
    /// IMU samples that came while it was away, for the VIO when it is back.
    imu: Vec<ImuSample>,
}

/// A lost frame is placed among the known landmarks by at least this many of them.
const MIN_PLACED_LANDMARKS: usize = 12;

/// The tilt between a restarted VIO's gravity and the map's that a re-anchoring accepts, rad
/// (both frames are gravity-aligned; a larger tilt means a wrong placement).
const MAX_RELOCATION_TILT_RAD: f64 = 0.05;

/// At most this many landmarks are kept to tie a restarted VIO's frame to the map (the oldest
/// ids go first).
const MAX_ANCHORS: usize = 4096;

/// At most this many IMU samples are kept for in-flight estimates (minutes at 200 Hz: a
/// frame's solution is never that far from its state).
const MAX_RECENT_IMU: usize = 1 << 15;

impl VioEstimator {
    /// An estimator with `settings`, anchored at the take-off pose `take_off_w` (body to
    /// world).
    ///
    /// # Errors
    /// [`PipelineError::Estimator`] for invalid settings.
    pub fn new(
        settings: EstimatorSettings,
        take_off_w: Isometry3<f64>,
    ) -> Result<Self, PipelineError> {
        let estimator =
            Estimator::new(settings).map_err(|e| PipelineError::Estimator(e.to_string()))?;
        Ok(Self::with_source(
            Source::Features(Box::new(estimator)),
            take_off_w,
        ))
    }

    /// The odometry of stereo images (the image frontend and the estimator), anchored at
    /// `take_off_w`. The rig and camera pose of `settings.estimator` must be the cameras'.
    ///
    /// # Errors
    /// [`PipelineError::Estimator`] for invalid settings.
    pub fn from_images(
        settings: VioSettings,
        take_off_w: Isometry3<f64>,
    ) -> Result<Self, PipelineError> {
        let vio = VisualInertialOdometry::new(settings)
            .map_err(|e| PipelineError::Estimator(e.to_string()))?;
        Ok(Self::with_source(Source::Images(Box::new(vio)), take_off_w))
    }

    fn with_source(source: Source, take_off_w: Isometry3<f64>) -> Self {
        let estimator = source.estimator();
        let settings = *estimator.settings();
        let feature_rig =
            matches!(source, Source::Features(_)).then_some((settings.rig, settings.t_b_c));
        Self {
            status: estimator.status(),
            newest: estimator.newest_state(),
            source: Some(source),
            threading: VioThreading::Inline,
            worker: None,
            in_flight: None,
            settings,
            feature_rig,
            recent_imu: Vec::new(),
            take_off_w,
            gauge: None,
            gauge_epoch: 0,
            anchored: false,
            anchors: BTreeMap::new(),
            trusted_landmarks: Vec::new(),
            placed_pose: None,
            unanchored: None,
            last_imu: None,
            last_specific_force: None,
            error: None,
            loop_closing: None,
        }
    }

    /// Solves the frames as `threading` says (inline until told otherwise). Call it before the
    /// first data.
    ///
    /// # Errors
    /// [`PipelineError::Estimator`] for a negative or non-finite latency, or when the worker
    /// thread cannot be started.
    pub fn with_threading(mut self, threading: VioThreading) -> Result<Self, PipelineError> {
        if let VioThreading::Worker { latency_s } = threading
            && !(latency_s.is_finite() && latency_s >= 0.0)
        {
            return Err(PipelineError::Estimator(format!(
                "the VIO worker's latency must be finite and >= 0 s, not {latency_s}"
            )));
        }
        self.sync()?;
        self.worker = match threading {
            VioThreading::Inline => None,
            _ => Some(Worker::spawn()?),
        };
        self.threading = threading;
        Ok(self)
    }

    /// Closes loops beside the odometry (the image VIO only): each trusted frame that has moved
    /// or turned far enough is a keyframe for `vio-core`'s [`LoopCloser`], which runs inline
    /// with [`VioThreading::Inline`] and on its own thread otherwise (with
    /// [`VioThreading::Worker`] each keyframe's result is taken when the next keyframe is
    /// handed over, so that a flight is repeatable; with [`VioThreading::WorkerWhenReady`] as
    /// soon as it is ready). The result is published as
    /// [`global_map`](StateEstimator::global_map); [`estimate`](StateEstimator::estimate)
    /// stays the odometry's, in the frame the map and the filter work in. Call it after
    /// [`Self::with_threading`].
    ///
    /// # Errors
    /// [`PipelineError::Estimator`] for the feature VIO (it has no images to describe), or
    /// when the loop closer's thread cannot be started.
    pub fn with_loop_closure(mut self, settings: SlamSettings) -> Result<Self, PipelineError> {
        if self.feature_rig.is_some() {
            return Err(PipelineError::Estimator(
                "loop closure needs the image VIO (VioEstimator::from_images)".into(),
            ));
        }
        let closer = LoopCloser::new(self.settings.rig, self.settings.t_b_c, settings);
        let threaded = self.threading != VioThreading::Inline;
        let wait = matches!(self.threading, VioThreading::Worker { .. });
        self.loop_closing = Some(LoopClosing::new(closer, threaded, wait)?);
        Ok(self)
    }

    /// Waits for the loop closer to finish the keyframes handed to it (before its map is
    /// read at the end of a flight); nothing without loop closure.
    pub fn sync_loop_closure(&mut self) {
        if let Some(closing) = self.loop_closing.as_mut() {
            closing.sync();
        }
    }

    /// Where the frames are solved.
    #[must_use]
    pub fn threading(&self) -> VioThreading {
        self.threading
    }

    /// The wrapped estimator; `None` while a frame is on the worker ([`Self::sync`] brings it
    /// back).
    #[must_use]
    pub fn estimator(&self) -> Option<&Estimator> {
        self.source.as_ref().map(Source::estimator)
    }

    /// Waits for the frame on the worker, if there is one, and applies its solution.
    ///
    /// # Errors
    /// [`PipelineError::Estimator`] when the worker thread has stopped.
    pub fn sync(&mut self) -> Result<(), PipelineError> {
        if self.in_flight.is_none() {
            return Ok(());
        }
        let solved = self
            .worker
            .as_ref()
            .ok_or_else(worker_stopped)?
            .solved
            .recv()
            .map_err(|_| worker_stopped())?;
        self.take_back(solved);
        Ok(())
    }

    /// The estimator's world in the pipeline's (fixed at the first trusted state; `None`
    /// before).
    #[must_use]
    pub fn gauge(&self) -> Option<Isometry3<f64>> {
        self.gauge
    }

    /// The stereo rig and its pose in the body frame (left camera to body) when the estimator
    /// takes feature observations ([`VioEstimator::new`]); `None` when it takes images
    /// ([`VioEstimator::from_images`]). Tells the robot's drivers (or a simulator) what to feed.
    #[must_use]
    pub fn feature_rig(&self) -> Option<(StereoRig, Isometry3<f64>)> {
        self.feature_rig
    }

    /// The solution of the frame on the worker: the VIO back, then the IMU samples that came
    /// meanwhile, in order.
    fn take_back(&mut self, solved: Solved) {
        let Some(in_flight) = self.in_flight.take() else {
            return;
        };
        let mut source = solved.source;
        self.error = solved.error;
        for sample in in_flight.imu {
            self.error = source.push_imu(sample).err().or(self.error.take());
        }
        self.source = Some(source);
        self.after_frame(
            in_flight.t,
            &solved.observations,
            &solved.features,
            solved.left.as_ref(),
        );
    }

    /// After the frame at `t` is solved: the cached status; the gauge at the first trusted
    /// state, or found again after a restart; the landmarks and pose of a trusted solution
    /// kept to find it by; a trusted frame offered to the loop closer as a keyframe.
    fn after_frame(
        &mut self,
        t: Timestamp,
        observations: &[StereoObservation],
        features: &[Feature],
        left: Option<&GrayImage>,
    ) {
        let Some(mut source) = self.source.take() else {
            return;
        };
        let mut restart = false;
        let estimator = source.estimator();
        self.status = estimator.status();
        self.newest = estimator.newest_state();
        let epoch = estimator.epoch();
        if let Some(gauge) = self.gauge
            && epoch != self.gauge_epoch
        {
            self.anchors = self
                .trusted_landmarks
                .iter()
                .map(|&(id, p)| (id, Anchor::fixed(gauge * p)))
                .collect();
            log::warn!(
                "the VIO restarted in a new frame: holding until its frames, placed among the \
                 landmarks seen before, tie it to the map's"
            );
            self.gauge = None;
            self.unanchored = Some("the VIO restarted; no trusted state since".into());
        }
        let placed = if self.anchored && self.gauge.is_none() {
            self.bridge(observations)
        } else {
            None
        };
        if self.gauge.is_none()
            && self.status.is_trusted()
            && let Some(state) = self.newest
        {
            let gauge = if !self.anchored {
                Some(take_off_gauge(&self.take_off_w, &state))
            } else if let Some(t_w_b) = placed
                && state.timestamp == t
            {
                let gauge = relocated_gauge(&t_w_b, &state);
                // A new frame whose gravity disagrees with the map's (an initialisation while
                // the vehicle still moved) is started again rather than kept.
                restart = gauge.is_none();
                gauge
            } else {
                None
            };
            if let Some(gauge) = gauge {
                self.gauge = Some(gauge);
                self.gauge_epoch = epoch;
                self.anchored = true;
                self.unanchored = None;
            } else if self.anchored {
                self.unanchored = Some(format!(
                    "the VIO restarted; its new frame is not tied to the map's yet ({} \
                     landmarks known, the frame {}placed among them)",
                    self.anchors.len(),
                    if placed.is_some() { "" } else { "not " }
                ));
            }
        }
        if let Some(gauge) = self.gauge
            && self.status.is_trusted()
        {
            self.anchors.clear();
            self.trusted_landmarks.clear();
            self.trusted_landmarks.extend(estimator.landmarks());
            self.placed_pose = self.newest.map(|s| gauge * s.t_w_b);
            // The odometry frame the loop closer works in is the pipeline's world.
            if let (Some(closing), Some(state), Some(left)) =
                (self.loop_closing.as_mut(), self.newest, left)
                && state.timestamp == t
            {
                closing.offer(t, gauge * state.t_w_b, features, left);
            }
        }
        if restart {
            log::warn!("the restarted VIO's gravity disagrees with the map's: starting it again");
            source.restart();
            self.status = source.estimator().status();
            self.newest = None;
        }
        self.source = Some(source);
    }

    /// While the estimate is lost after a restart: the frame's body pose in the pipeline's
    /// world from the pixels of its known landmarks (3D-2D, from the pose of the frame
    /// placed before), and its other tracks placed with it, so that the landmarks stay tied
    /// to the map however the tracks turn over until the new frame can be tied to them.
    /// `None` (and nothing placed) when the frame does not fit.
    fn bridge(&mut self, observations: &[StereoObservation]) -> Option<Isometry3<f64>> {
        let guess = self.placed_pose?;
        let s = &self.settings;
        let matched: Vec<(StereoFactor, Point3<f64>)> = observations
            .iter()
            .filter_map(|o| {
                let anchor = self.anchors.get(&o.landmark_id)?;
                let factor = StereoFactor {
                    left_px: o.left_px,
                    right_px: o.right_px,
                };
                Some((factor, anchor.p_w))
            })
            .collect();
        let fit = stereo_pose(
            &s.rig,
            &s.t_b_c,
            &matched,
            &guess,
            s.pixel_sigma_px,
            MIN_PLACED_LANDMARKS,
        )?;
        let t_w_c = fit.t_w_b * s.t_b_c;
        let t_w_r = t_w_c * s.rig.t_l_r;
        for o in observations {
            let rays = s
                .rig
                .left
                .unproject(&o.left_px)
                .zip(s.rig.right.unproject(&o.right_px));
            let Some((left, right)) = rays else {
                continue;
            };
            let rays = [
                (t_w_c.translation.vector, t_w_c.rotation * left.normalize()),
                (t_w_r.translation.vector, t_w_r.rotation * right.normalize()),
            ];
            match self.anchors.get_mut(&o.landmark_id) {
                Some(anchor) => anchor.observe(&rays),
                None => {
                    if let Some(p_c) = triangulate_stereo(
                        &s.rig,
                        &o.left_px,
                        &o.right_px,
                        s.min_depth_m,
                        s.max_depth_m,
                    ) {
                        let mut anchor = Anchor::placed(t_w_c * p_c);
                        anchor.observe(&rays);
                        self.anchors.insert(o.landmark_id, anchor);
                    }
                }
            }
        }
        while self.anchors.len() > MAX_ANCHORS {
            self.anchors.pop_first();
        }
        self.placed_pose = Some(fit.t_w_b);
        Some(fit.t_w_b)
    }

    /// A frame at `t`: solved now, or handed to the worker.
    fn push_frame(
        &mut self,
        t: Timestamp,
        frame: FrameData<'_>,
        own: impl FnOnce() -> OwnedFrame,
    ) -> Result<(), PipelineError> {
        self.sync()?;
        let Some(mut source) = self.source.take() else {
            return Err(worker_stopped());
        };
        let Some(worker) = self.worker.as_ref() else {
            let (error, observations, features) = source.solve(t, frame);
            self.error = error;
            self.source = Some(source);
            let (observations, left) = match (&observations, frame) {
                (Some(o), FrameData::Images(left, _)) => (o.as_slice(), Some(left)),
                (Some(o), FrameData::Features(_)) => (o.as_slice(), None),
                (None, FrameData::Features(o)) => (o, None),
                (None, FrameData::Images(left, _)) => (&[][..], Some(left)),
            };
            self.after_frame(t, observations, &features, left);
            return Ok(());
        };
        // In-flight estimates propagate the newest solution with the samples since.
        self.status = source.estimator().status();
        self.newest = source.estimator().newest_state();
        if let Some(newest) = self.newest {
            let keep = self
                .recent_imu
                .partition_point(|s| s.timestamp <= newest.timestamp)
                .saturating_sub(1);
            self.recent_imu.drain(..keep);
        }
        let apply_after = match self.threading {
            VioThreading::Worker { latency_s } => Some(t + Timestamp::from_secs_f64(latency_s)),
            _ => None,
        };
        let job = Job {
            source,
            t,
            frame: own(),
        };
        let sent = worker.jobs.as_ref().map(|jobs| jobs.send(job));
        match sent {
            Some(Ok(())) => {
                self.in_flight = Some(InFlight {
                    t,
                    apply_after,
                    imu: Vec::new(),
                });
                Ok(())
            }
            Some(Err(mpsc::SendError(job))) => {
                self.source = Some(job.source);
                Err(worker_stopped())
            }
            None => Err(worker_stopped()),
        }
    }

    /// The newest solution propagated with the IMU to `t` (while a frame is on the worker).
    fn propagated(&self, t: Timestamp) -> Option<NavState> {
        vio_core::propagate(&self.newest?, &self.recent_imu, t, &self.settings)
    }
}

/// The gauge that puts the estimator's `state` at the take-off pose (position and yaw; the
/// estimator's gravity is already up).
fn take_off_gauge(take_off_w: &Isometry3<f64>, state: &NavState) -> Isometry3<f64> {
    let yaw = yaw_of(&take_off_w.rotation) - yaw_of(&state.t_w_b.rotation);
    let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    let t = take_off_w.translation.vector - r * state.t_w_b.translation.vector;
    Isometry3::from_parts(Translation3::from(t), r)
}

/// The gauge (yaw and translation) that puts the restarted estimator's `state` at the body
/// pose `t_w_b` its frame was placed at; `None` when the two disagree on gravity by more
/// than [`MAX_RELOCATION_TILT_RAD`].
fn relocated_gauge(t_w_b: &Isometry3<f64>, state: &NavState) -> Option<Isometry3<f64>> {
    let full = t_w_b * state.t_w_b.inverse();
    let yaw = yaw_of(&full.rotation);
    let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    let tilt = full.rotation.angle_to(&r);
    if tilt > MAX_RELOCATION_TILT_RAD {
        log::warn!("a restarted VIO's frame placed {tilt:.3} rad off gravity: not re-anchored");
        return None;
    }
    let t = t_w_b.translation.vector - r * state.t_w_b.translation.vector;
    log::info!("the restarted VIO's frame tied to the map's (tilt {tilt:.4} rad)");
    Some(Isometry3::from_parts(Translation3::from(t), r))
}

fn worker_stopped() -> PipelineError {
    PipelineError::Estimator("the VIO worker thread has stopped".into())
}

impl StateEstimator for VioEstimator {
    fn push_imu(&mut self, sample: &ImuSample) -> Result<(), PipelineError> {
        if let Some(closing) = self.loop_closing.as_mut() {
            closing.poll();
        }
        if let Some(in_flight) = &self.in_flight {
            match in_flight.apply_after {
                Some(after) if sample.timestamp > after => self.sync()?,
                Some(_) => {}
                None => {
                    if let Some(solved) =
                        self.worker.as_ref().and_then(|w| w.solved.try_recv().ok())
                    {
                        self.take_back(solved);
                    }
                }
            }
        }
        self.last_imu = Some(sample.timestamp);
        if self.worker.is_some()
            && self
                .recent_imu
                .last()
                .is_none_or(|last| sample.timestamp > last.timestamp)
        {
            if self.recent_imu.len() >= MAX_RECENT_IMU {
                self.recent_imu.drain(..MAX_RECENT_IMU / 2);
            }
            self.recent_imu.push(*sample);
        }
        if let Some(in_flight) = self.in_flight.as_mut() {
            in_flight.imu.push(*sample);
            self.last_specific_force = Some(sample.accel_m_s2);
            return Ok(());
        }
        let Some(source) = self.source.as_mut() else {
            return Err(worker_stopped());
        };
        // A rejected sample (gap, out of order) is the estimator's health, not a crash.
        match source.push_imu(*sample) {
            Ok(()) => self.last_specific_force = Some(sample.accel_m_s2),
            Err(e) => self.error = Some(e),
        }
        Ok(())
    }

    fn push_features(
        &mut self,
        t: Timestamp,
        observations: &[StereoObservation],
    ) -> Result<(), PipelineError> {
        if self.feature_rig.is_none() {
            return Ok(());
        }
        self.push_frame(t, FrameData::Features(observations), || {
            OwnedFrame::Features(observations.to_vec())
        })
    }

    fn push_stereo(
        &mut self,
        t: Timestamp,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<(), PipelineError> {
        if self.feature_rig.is_some() {
            return Ok(());
        }
        self.push_frame(t, FrameData::Images(left, right), || {
            OwnedFrame::Images(left.clone(), right.clone())
        })
    }

    fn estimate(&self, t_s: f64) -> Option<StateEstimate> {
        let gauge = self.gauge?;
        // Propagated with the IMU up to its newest sample, not beyond (a query a few
        // nanoseconds after it, by rounding, gets that sample's state).
        let mut t = Timestamp::from_secs_f64(t_s);
        if let Some(last) = self.last_imu
            && t > last
        {
            t = last;
        }
        let state = match &self.source {
            Some(source) => source.estimator().state_at(t)?,
            None => self.propagated(t)?,
        };
        let t_w_b = gauge * state.t_w_b;
        // The newest specific force, bias-corrected, in the world frame, plus gravity.
        let acceleration_w = self
            .last_specific_force
            .map(|f| t_w_b.rotation * (f - state.accel_bias) + mav_model::gravity_w());
        Some(StateEstimate {
            position_w: t_w_b.translation.vector,
            velocity_w: gauge.rotation * state.velocity_w,
            q_w_b: t_w_b.rotation,
            acceleration_w,
            based_on_s: self
                .last_imu
                .map_or(f64::NEG_INFINITY, Timestamp::as_secs_f64),
        })
    }

    fn global_map(&self) -> Option<&GlobalMap> {
        self.loop_closing.as_ref().map(LoopClosing::map)
    }

    fn health(&self) -> EstimatorHealth {
        if let Some(e) = &self.error {
            return EstimatorHealth::Untrusted(e.clone());
        }
        if self.gauge.is_none()
            && let Some(why) = &self.unanchored
        {
            return EstimatorHealth::Untrusted(why.clone());
        }
        // Inline (or between frames) the estimator's own status, which an IMU gap changes; while
        // a frame is on the worker, the one it had then.
        let status = self
            .source
            .as_ref()
            .map_or(self.status, |s| s.estimator().status());
        match (self.gauge, status.is_trusted()) {
            (Some(_), true) => EstimatorHealth::Trusted,
            _ => EstimatorHealth::Untrusted(format!("{status:?}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rays from `centres` to `p`, each turned by `noise_rad` about a direction of its own.
    fn rays_to(
        p: &Point3<f64>,
        centres: &[Vector3<f64>],
        noise_rad: f64,
    ) -> Vec<(Vector3<f64>, Vector3<f64>)> {
        centres
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let d = (p.coords - c).normalize();
                let axis = Vector3::new(1.0, (i as f64).sin(), (i as f64).cos()).normalize();
                let turn = UnitQuaternion::from_scaled_axis(axis * noise_rad);
                (*c, turn * d)
            })
            .collect()
    }

    #[test]
    fn a_placed_anchor_is_triangulated_again_from_the_rays_of_its_frames() {
        let truth = Point3::new(0.3, 6.0, 1.2);
        // Stereo alone put it half a metre off along the ray (a far point's depth error).
        let mut anchor = Anchor::placed(Point3::new(0.3, 6.5, 1.3));
        let centres: Vec<Vector3<f64>> = (0..20)
            .map(|k| Vector3::new(-0.5 + 0.05 * f64::from(k), 0.0, 1.0))
            .collect();
        for pair in rays_to(&truth, &centres, 1e-3).chunks(2) {
            anchor.observe(pair);
        }
        let error = (anchor.p_w - truth).norm();
        assert!(error < 0.1, "{error} m");
        // A window's landmark stays where the window put it.
        let mut fixed = Anchor::fixed(Point3::new(0.3, 6.5, 1.3));
        fixed.observe(&rays_to(&truth, &centres, 0.0));
        assert_eq!(fixed.p_w, Point3::new(0.3, 6.5, 1.3));
        // One ray fixes no depth: the position is kept.
        let mut one = Anchor::placed(Point3::new(0.3, 6.5, 1.3));
        one.observe(&rays_to(&truth, &centres[..1], 0.0));
        assert_eq!(one.p_w, Point3::new(0.3, 6.5, 1.3));
    }

    #[test]
    fn loop_closure_is_refused_for_the_feature_vio_and_taken_by_the_image_vio() {
        let take_off = Isometry3::translation(0.0, 0.0, 1.0);
        let features = VioEstimator::new(EstimatorSettings::default(), take_off);
        let refused = features.and_then(|v| v.with_loop_closure(SlamSettings::default()));
        assert!(matches!(refused, Err(PipelineError::Estimator(_))));
        let images = VioEstimator::from_images(VioSettings::default(), take_off)
            .and_then(|v| v.with_threading(VioThreading::WorkerWhenReady))
            .and_then(|v| v.with_loop_closure(SlamSettings::default()));
        let Ok(images) = images else {
            panic!("the image VIO takes loop closure");
        };
        // Nothing closed before any data: an empty map at no correction.
        assert_eq!(images.global_map(), Some(&GlobalMap::default()));
    }
}
