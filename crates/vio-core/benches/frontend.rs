//! Benches: one stereo frame through the whole odometry (frontend + estimator update) and
//! through the frontend alone, at 752 x 480 on the real EuRoC V1_01 excerpt (skipped when
//! `../shared/data` is missing) and at 640 x 480 on images rendered in the depot. Each
//! iteration processes one frame from a snapshot of the odometry just before it, cycling
//! over 30 frames of a run that is already tracking. Two stages are timed alone on a depot
//! frame: building the pyramids and detecting corners with every grid cell free.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    missing_docs,
    clippy::print_stdout
)] // bench set-up code

#[path = "../tests/common/mod.rs"]
mod common;

use std::cell::Cell;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use sensor_types::{EurocDataset, GrayImage, PinholeCamera, Timestamp};
use sim_sensors::{
    ImuSettings, ImuSimulator, StereoCamera, StereoSettings, Trajectory, World,
    forward_camera_t_b_c,
};
use vio_core::frontend::detect::{Grid, detect};
use vio_core::frontend::pyramid::Pyramid;
use vio_core::frontend::{Frontend, MotionPrior};
use vio_core::{VioSettings, VisualInertialOdometry};

/// Odometry snapshots just before a frame, and that frame's images.
type Snapshot = (
    VisualInertialOdometry,
    Frontend,
    Timestamp,
    GrayImage,
    GrayImage,
);
type Snapshots = Vec<Snapshot>;

fn frontend_of(settings: &VioSettings) -> Frontend {
    Frontend::new(settings.estimator.rig, settings.frontend)
}

fn euroc() -> Option<Snapshots> {
    let root =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/euroc_v1_01_micro");
    if !root.is_dir() {
        println!("skipping the EuRoC bench: no data at {}", root.display());
        return None;
    }
    let ds = EurocDataset::read(&root).unwrap();
    let mut settings = VioSettings::from_euroc(&ds).unwrap();
    // One core: the figures are the calling thread's on-CPU time.
    settings.frontend.parallel = false;
    let mut vio = VisualInertialOdometry::new(settings).unwrap();
    let mut fe = frontend_of(&settings);
    let (cam0, cam1) = (ds.cam0.as_ref().unwrap(), ds.cam1.as_ref().unwrap());
    let mut imu = ds.imu.iter().peekable();
    let mut out = Vec::new();
    for (k, &(t, i0, i1)) in ds.stereo_pairs().iter().take(60).enumerate() {
        while let Some(s) = imu.next_if(|s| s.timestamp <= t) {
            vio.push_imu(*s).unwrap();
        }
        let (l, r) = (
            cam0.load(i0).unwrap().unwrap(),
            cam1.load(i1).unwrap().unwrap(),
        );
        if k >= 30 {
            out.push((vio.clone(), fe.clone(), t, l.clone(), r.clone()));
        }
        let _ = vio.push_stereo_images(t, &l, &r);
        let _ = fe.process(&l, &r, &MotionPrior::identity());
    }
    assert!(vio.status().is_trusted());
    Some(out)
}

fn depot() -> Snapshots {
    let traj = vio_core::sim::RestThenFly::gentle();
    let t_b_c = forward_camera_t_b_c(0.1);
    let mut stereo =
        StereoCamera::new(PinholeCamera::d455_like(), StereoSettings::default()).unwrap();
    let mut imu = ImuSimulator::new(ImuSettings::default()).unwrap();
    let mut settings = VioSettings::default();
    settings.estimator.rig = *stereo.rig();
    settings.estimator.t_b_c = t_b_c;
    settings.frontend.parallel = false;
    let mut vio = VisualInertialOdometry::new(settings).unwrap();
    let mut fe = frontend_of(&settings);
    let world = World::depot();
    let mut out = Vec::new();
    for k in 0..=600 {
        let t_s = k as f64 / 200.0;
        let t = Timestamp::from_secs_f64(t_s);
        let x = traj.state_at(t_s);
        vio.push_imu(imu.sample(&x, t)).unwrap();
        if k % 10 != 0 {
            continue;
        }
        let f = stereo.render(&world, &(x.t_w_b * t_b_c));
        if k >= 300 {
            out.push((vio.clone(), fe.clone(), t, f.left.clone(), f.right.clone()));
        }
        let _ = vio.push_stereo_images(t, &f.left, &f.right);
        let _ = fe.process(&f.left, &f.right, &MotionPrior::identity());
    }
    assert!(vio.status().is_trusted());
    out
}

/// On-CPU time of the calling thread, ns (Linux `/proc/thread-self/schedstat`).
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

/// Runs `f` on a fresh snapshot per iteration; returns the on-CPU time of the frames alone
/// (the machine is shared: wall time would count other processes), or the wall time where
/// the CPU clock is unavailable.
fn measure(
    snaps: &Snapshots,
    next: &Cell<usize>,
    iters: u64,
    f: &dyn Fn(&mut Snapshot),
) -> Duration {
    let mut total = Duration::ZERO;
    for _ in 0..iters {
        let i = next.get();
        next.set((i + 1) % snaps.len());
        let mut snap = snaps[i].clone();
        let (c0, w0) = (thread_cpu_ns(), Instant::now());
        f(&mut snap);
        let wall = w0.elapsed();
        total += match (c0, thread_cpu_ns()) {
            (Some(a), Some(b)) => Duration::from_nanos(b.saturating_sub(a)),
            _ => wall,
        };
        drop(snap);
    }
    total
}

fn bench_set(c: &mut Criterion, name: &str, snaps: &Snapshots) {
    let next = Cell::new(0usize);
    c.bench_function(&format!("vio stereo frame {name} (on-CPU)"), |b| {
        b.iter_custom(|iters| {
            measure(snaps, &next, iters, &|(vio, _, t, l, r)| {
                std::hint::black_box(vio.push_stereo_images(*t, l, r));
            })
        });
    });
    c.bench_function(&format!("frontend stereo frame {name} (on-CPU)"), |b| {
        b.iter_custom(|iters| {
            measure(snaps, &next, iters, &|(_, fe, _, l, r)| {
                std::hint::black_box(fe.process(l, r, &MotionPrior::identity()).is_ok());
            })
        });
    });
    // The same frames with the features tracked on the rayon pool: wall time (the work is
    // on every core, so the calling thread's CPU time would not count it).
    c.bench_function(
        &format!("frontend stereo frame {name} (parallel, wall)"),
        |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    let i = next.get();
                    next.set((i + 1) % snaps.len());
                    let (_, fe, _, l, r) = &snaps[i];
                    let mut fe = fe.clone();
                    fe.set_parallel(true);
                    let t0 = Instant::now();
                    std::hint::black_box(fe.process(l, r, &MotionPrior::identity()).is_ok());
                    total += t0.elapsed();
                }
                total
            });
        },
    );
}

/// The stages of the frontend alone on one depot frame: the two pyramids, and corner
/// detection over a grid with every cell free (the most a frame can ask of it).
fn stages(c: &mut Criterion, snaps: &Snapshots) {
    let (_, fe, _, l, _) = &snaps[0];
    let s = *fe.settings();
    c.bench_function("stage pyramid 640x480 depot", |b| {
        b.iter(|| std::hint::black_box(Pyramid::new(l, s.pyramid_levels)));
    });
    c.bench_function("stage detect 640x480 depot (every cell free)", |b| {
        b.iter(|| {
            let mut grid = Grid::new(l.width(), l.height(), s.detector.cell_px);
            std::hint::black_box(detect(l, &mut grid, &s.detector))
        });
    });
}

fn frames(c: &mut Criterion) {
    if let Some(s) = euroc() {
        bench_set(c, "752x480 EuRoC V1_01", &s);
    }
    let depot = depot();
    bench_set(c, "640x480 depot", &depot);
    stages(c, &depot);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = frames
}
criterion_main!(benches);
