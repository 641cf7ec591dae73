//! Loop closure beside the on-board odometry: `vio-core`'s [`LoopCloser`] fed the VIO's
//! keyframes, inline or on its own thread, publishing the loop-corrected map
//! ([`GlobalMap`]) beside the odometry. The control path never reads it: the state the filter
//! sees, the occupancy map and the barrier stay in the odometry frame, which never jumps.

use std::sync::mpsc;
use std::thread::JoinHandle;

use nalgebra::Isometry3;
use sensor_types::{GrayImage, Timestamp};
use vio_core::frontend::Feature;
use vio_core::slam::{LoopCloser, LoopClosure, SlamSettings};

use crate::PipelineError;

/// The loop-corrected map a SLAM estimator publishes beside its odometry
/// ([`StateEstimator::global_map`](crate::StateEstimator::global_map)): for the operator's
/// display and the logs, never for the filter.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GlobalMap {
    /// The odometry frame in the loop-corrected world: a body pose `T_odom_b` of the estimate
    /// is `t_world_odom · T_odom_b` there. Identity until the first closure.
    pub t_world_odom: Isometry3<f64>,
    /// The keyframes' loop-corrected body poses, in time order.
    pub keyframes: Vec<(Timestamp, Isometry3<f64>)>,
    /// The accepted closures, in order.
    pub closures: Vec<LoopClosure>,
}

impl GlobalMap {
    fn of(closer: &LoopCloser) -> Self {
        Self {
            t_world_odom: closer.t_world_odom(),
            keyframes: closer.global_keyframes(),
            closures: closer.closures().to_vec(),
        }
    }
}

/// One keyframe for the loop closer.
struct Keyframe {
    t: Timestamp,
    t_odom_b: Isometry3<f64>,
    left: GrayImage,
    features: Vec<Feature>,
}

/// Adds a keyframe and, when it closes a loop, optimises the graph.
fn close(
    closer: &mut LoopCloser,
    t: Timestamp,
    t_odom_b: Isometry3<f64>,
    left: &GrayImage,
    features: &[Feature],
) {
    let Some(outcome) = closer.add_keyframe(t, t_odom_b, left, features) else {
        return;
    };
    if let Some(c) = outcome.closure {
        log::info!(
            "loop closed: keyframe {} ({:.2} s) with {} ({:.2} s), {} inliers",
            c.query,
            c.query_time.as_secs_f64(),
            c.matched,
            c.matched_time.as_secs_f64(),
            c.inliers
        );
        closer.optimize();
    }
}

enum Runner {
    Inline(Box<LoopCloser>),
    Thread {
        keyframes: Option<mpsc::Sender<Keyframe>>,
        maps: mpsc::Receiver<GlobalMap>,
        thread: Option<JoinHandle<()>>,
        /// Keyframes sent whose map has not come back.
        pending: usize,
    },
}

/// The loop closer as the VIO estimator runs it (see the module docs).
pub(crate) struct LoopClosing {
    runner: Runner,
    settings: SlamSettings,
    /// Wait for the previous keyframe's map before sending the next (deterministic), or take
    /// maps as they come.
    wait: bool,
    last_keyframe: Option<Isometry3<f64>>,
    map: GlobalMap,
}

impl LoopClosing {
    /// `threaded`: on its own thread; `wait`: each keyframe's map taken when the next keyframe
    /// is handed over (the same flight gives the same maps at the same ticks), else as soon as
    /// it is ready.
    pub(crate) fn new(
        closer: LoopCloser,
        threaded: bool,
        wait: bool,
    ) -> Result<Self, PipelineError> {
        let settings = *closer.settings();
        let runner = if threaded {
            let (keyframes, rx) = mpsc::channel::<Keyframe>();
            let (tx, maps) = mpsc::channel();
            let mut closer = closer;
            let thread = std::thread::Builder::new()
                .name("loop-closer".into())
                .spawn(move || {
                    for k in rx {
                        close(&mut closer, k.t, k.t_odom_b, &k.left, &k.features);
                        if tx.send(GlobalMap::of(&closer)).is_err() {
                            break;
                        }
                    }
                })
                .map_err(|e| {
                    PipelineError::Estimator(format!("cannot start the loop closer: {e}"))
                })?;
            Runner::Thread {
                keyframes: Some(keyframes),
                maps,
                thread: Some(thread),
                pending: 0,
            }
        } else {
            Runner::Inline(Box::new(closer))
        };
        Ok(Self {
            runner,
            settings,
            wait,
            last_keyframe: None,
            map: GlobalMap::default(),
        })
    }

    /// The odometry's trusted body pose `t_odom_b` at frame `t` with the frame's features and
    /// left image: a keyframe when it has moved or turned far enough since the last.
    pub(crate) fn offer(
        &mut self,
        t: Timestamp,
        t_odom_b: Isometry3<f64>,
        features: &[Feature],
        left: &GrayImage,
    ) {
        if !self
            .settings
            .keyframe_due(self.last_keyframe.as_ref(), &t_odom_b)
        {
            return;
        }
        self.last_keyframe = Some(t_odom_b);
        if let Runner::Inline(closer) = &mut self.runner {
            close(closer, t, t_odom_b, left, features);
            self.map = GlobalMap::of(closer);
            return;
        }
        if self.wait {
            self.sync();
        }
        if let Runner::Thread {
            keyframes, pending, ..
        } = &mut self.runner
        {
            // The thread owns what it works on: the image and features are copied here.
            let keyframe = Keyframe {
                t,
                t_odom_b,
                left: left.clone(),
                features: features.to_vec(),
            };
            if keyframes.as_ref().is_some_and(|k| k.send(keyframe).is_ok()) {
                *pending += 1;
            }
        }
    }

    /// Takes the maps the thread has finished (when not waiting for them).
    pub(crate) fn poll(&mut self) {
        if self.wait {
            return;
        }
        if let Runner::Thread { maps, pending, .. } = &mut self.runner {
            while let Ok(map) = maps.try_recv() {
                self.map = map;
                *pending = pending.saturating_sub(1);
            }
        }
    }

    /// Waits for every keyframe handed over (before the next in the repeatable mode, and at
    /// the end of a flight, before the map is read).
    pub(crate) fn sync(&mut self) {
        if let Runner::Thread { maps, pending, .. } = &mut self.runner {
            while *pending > 0 {
                let Ok(map) = maps.recv() else {
                    log::warn!("the loop closer has stopped: no more closures");
                    *pending = 0;
                    break;
                };
                self.map = map;
                *pending -= 1;
            }
        }
    }

    pub(crate) fn map(&self) -> &GlobalMap {
        &self.map
    }
}

impl Drop for LoopClosing {
    fn drop(&mut self) {
        if let Runner::Thread {
            keyframes, thread, ..
        } = &mut self.runner
        {
            // Closing the queue ends the thread after its keyframe.
            *keyframes = None;
            if let Some(thread) = thread.take() {
                let _ = thread.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use nalgebra::{Point2, Point3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use sensor_types::{PinholeCamera, StereoRig};

    use super::*;

    /// A textured view (per-pixel noise) and 150 features with stereo points consistent
    /// with `rig` (camera = body).
    fn place(rig: &StereoRig, seed: u64) -> (GrayImage, Vec<Feature>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (w, h) = (rig.left.width, rig.left.height);
        let pixels = (0..w * h).map(|_| rng.random::<u8>()).collect();
        let image = GrayImage::from_vec(w, h, pixels).unwrap();
        let mut features = Vec::new();
        while features.len() < 150 {
            let p_c = Point3::new(
                rng.random_range(-2.0..2.0),
                rng.random_range(-1.5..1.5),
                rng.random_range(1.0..6.0),
            );
            let p_r = rig.t_l_r.inverse() * p_c;
            let (Some(l), Some(r)) = (rig.left.project(&p_c), rig.right.project(&p_r)) else {
                continue;
            };
            let inside = |p: &Point2<f64>| {
                p.x > 25.0 && p.y > 25.0 && p.x < w as f64 - 25.0 && p.y < h as f64 - 25.0
            };
            if inside(&l) && inside(&r) {
                features.push(Feature {
                    id: features.len() as u64,
                    left_px: l,
                    right_px: Some(r),
                    point_c: Some(p_c),
                    age: 1,
                });
            }
        }
        (image, features)
    }

    /// Three places 1 m apart, then the first again 20 s later where the odometry, drifted,
    /// puts it 0.1 m off: inline, on the thread waiting for each result, and on the thread
    /// taking results when ready, the closer closes the same loop and publishes the same map.
    #[test]
    fn inline_and_threaded_loop_closing_publish_the_same_map() {
        let rig = StereoRig::rectified(PinholeCamera::d455_like(), 0.095);
        let places: Vec<_> = (0..3).map(|k| place(&rig, k)).collect();
        let frames = [
            (0.0, 0.0, 0),
            (1.0, 1.0, 1),
            (2.0, 2.0, 2),
            (20.0, 0.1, 0),
            (21.0, 1.2, 1),
        ];
        let fly = |threaded: bool, wait: bool| {
            let closer = LoopCloser::new(rig, Isometry3::identity(), SlamSettings::default());
            let mut closing = LoopClosing::new(closer, threaded, wait).unwrap();
            for &(t, x, k) in &frames {
                let (image, features) = &places[k];
                let pose = Isometry3::translation(x, 0.0, 0.0);
                closing.offer(Timestamp::from_secs_f64(t), pose, features, image);
                closing.poll();
            }
            closing.sync();
            closing.map().clone()
        };
        let inline = fly(false, false);
        assert_eq!(inline.keyframes.len(), 5);
        assert_eq!(inline.closures.len(), 2, "{:?}", inline.closures);
        assert_eq!(
            (inline.closures[0].query, inline.closures[0].matched),
            (3, 0)
        );
        // The correction takes most of the 0.2 m of drift out at the end (the pose graph
        // weighs the loop edges against the odometry's 1.9 m step back, which says 0.1 m
        // less).
        let shift = inline.t_world_odom.translation.vector;
        assert!(
            shift.x < -0.1 && shift.x > -0.2 && shift.yz().norm() < 1e-6,
            "{shift}"
        );
        assert_eq!(fly(true, true), inline);
        assert_eq!(fly(true, false), inline);
    }
}
