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
fn close(closer: &mut LoopCloser, k: &Keyframe) {
    let Some(outcome) = closer.add_keyframe(k.t, k.t_odom_b, &k.left, &k.features) else {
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
                        close(&mut closer, &k);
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
        let keyframe = Keyframe {
            t,
            t_odom_b,
            left: left.clone(),
            features: features.to_vec(),
        };
        match &mut self.runner {
            Runner::Inline(closer) => {
                close(closer, &keyframe);
                self.map = GlobalMap::of(closer);
            }
            Runner::Thread {
                keyframes,
                maps,
                pending,
                ..
            } => {
                if self.wait {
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
                if keyframes.as_ref().is_some_and(|k| k.send(keyframe).is_ok()) {
                    *pending += 1;
                }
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

    /// Waits for every keyframe handed over (the end of a flight, before the map is read).
    pub(crate) fn sync(&mut self) {
        if let Runner::Thread { maps, pending, .. } = &mut self.runner {
            while *pending > 0 {
                let Ok(map) = maps.recv() else {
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
