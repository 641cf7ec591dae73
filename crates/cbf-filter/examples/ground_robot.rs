//! A 2-D ground robot among circular obstacles, protected by `cbf-filter` alone.
//!
//! The operator drags the robot's reference along a straight line from the start to the goal at
//! 1 m/s, straight through three posts. The robot's position loop closes half of the distance to
//! its reference every 0.1 s tick (`x⁺ = 0.5 x + 0.5 u + w`, `‖w‖ ≤ 2 cm` of seeded noise). The
//! safety filter sees the analytic signed distance to the posts and keeps the robot's 0.25 m
//! radius clear of them.
//!
//! ```sh
//! cargo run --release -p cbf-filter --example ground_robot
//! ```
//!
//! This is how another robot adopts the crate: a barrier (here a closure), a linear model of
//! its closed loop, a filter, and one `filter` call per tick.

use cbf_filter::{FilterError, FilterSettings, FilterStatus, LinearModel, SafetyFilter};
use nalgebra::{Matrix2, Vector2};

/// A circular obstacle.
#[derive(Clone, Copy, Debug)]
pub struct Post {
    /// Centre, in metres.
    pub center: Vector2<f64>,
    /// Radius, in metres.
    pub radius_m: f64,
}

/// What one run measured.
#[derive(Clone, Copy, Debug)]
pub struct Summary {
    /// Ticks simulated.
    pub ticks: usize,
    /// Smallest true clearance between the robot's disc and any post, in metres.
    pub closest_approach_m: f64,
    /// Ticks whose reference would have been unsafe and was corrected.
    pub corrected: usize,
    /// Ticks the filter could not certify.
    pub infeasible: usize,
    /// Ticks at which the robot's disc overlapped a post.
    pub collisions: usize,
    /// Ticks at which the operator's own reference lay inside a post (grown by the radius).
    pub unsafe_references: usize,
    /// Distance from the robot to the goal at the end, in metres.
    pub final_distance_to_goal_m: f64,
}

/// The robot's radius.
pub const ROBOT_RADIUS_M: f64 = 0.25;

/// Signed distance from `p` to the nearest post, with the gradient of that distance.
pub fn distance_to_posts(posts: &[Post], p: &Vector2<f64>) -> (f64, Vector2<f64>) {
    posts
        .iter()
        .map(|post| {
            let offset = p - post.center;
            let r = offset.norm();
            let gradient = if r > 1e-12 { offset / r } else { Vector2::x() };
            (r - post.radius_m, gradient)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .unwrap_or((f64::INFINITY, Vector2::zeros()))
}

/// Runs the scripted operator for `duration_s` seconds with the given noise seed. With
/// `filtered = false` the operator's reference goes to the robot unchanged.
pub fn simulate(duration_s: f64, seed: u64, filtered: bool) -> Result<Summary, FilterError> {
    let posts = [
        Post {
            center: Vector2::new(3.0, 0.1),
            radius_m: 0.5,
        },
        Post {
            center: Vector2::new(6.0, -0.2),
            radius_m: 0.7,
        },
        Post {
            center: Vector2::new(9.0, 0.3),
            radius_m: 0.4,
        },
    ];
    let start = Vector2::new(0.0, 0.0);
    let goal = Vector2::new(12.0, 0.0);
    let dt_s = 0.1;
    let speed_m_s = 1.0;
    let eps = 0.02;

    let model = LinearModel::new(Matrix2::identity() * 0.5, Matrix2::identity() * 0.5, eps)?;
    let settings = FilterSettings {
        margin_m: ROBOT_RADIUS_M,
        max_refinements: 3,
        ..FilterSettings::default()
    };
    let mut filter = SafetyFilter::new(settings)?;
    let barrier = |p: &Vector2<f64>| distance_to_posts(&posts, p);

    let mut noise = SplitMix64(seed);
    let mut x = start;
    let ticks = (duration_s / dt_s).round() as usize;
    let mut summary = Summary {
        ticks,
        closest_approach_m: f64::INFINITY,
        corrected: 0,
        infeasible: 0,
        collisions: 0,
        unsafe_references: 0,
        final_distance_to_goal_m: 0.0,
    };
    for tick in 0..ticks {
        let t = tick as f64 * dt_s;
        let along = (speed_m_s * t).min((goal - start).norm());
        let reference = start + (goal - start).normalize() * along;
        if distance_to_posts(&posts, &reference).0 < ROBOT_RADIUS_M {
            summary.unsafe_references += 1;
        }
        let u = if filtered {
            let out = filter.filter(&x, &reference, &barrier, &model)?;
            match out.status {
                FilterStatus::Unchanged => {}
                FilterStatus::Corrected => summary.corrected += 1,
                FilterStatus::Infeasible { .. } => summary.infeasible += 1,
            }
            out.input
        } else {
            reference
        };
        // Bounded noise: uniform in the disc of radius eps.
        let angle = noise.uniform() * std::f64::consts::TAU;
        let w = Vector2::new(angle.cos(), angle.sin()) * eps * noise.uniform().sqrt();
        x = model.predict(&x, &u) + w;
        let clearance = distance_to_posts(&posts, &x).0 - ROBOT_RADIUS_M;
        summary.closest_approach_m = summary.closest_approach_m.min(clearance);
        if clearance < 0.0 {
            summary.collisions += 1;
        }
    }
    summary.final_distance_to_goal_m = (goal - x).norm();
    Ok(summary)
}

/// A tiny seeded generator (SplitMix64), so the example needs nothing but `cbf-filter`.
struct SplitMix64(u64);

impl SplitMix64 {
    /// Uniform in `[0, 1)`.
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A 2-D ground robot driven through three posts, without and with `cbf-filter` (20 s at
/// 10 Hz, seed 7; no options).
#[derive(clap::Parser)]
#[command(version)]
struct Args {}

#[allow(clippy::print_stdout, dead_code)]
fn main() -> Result<(), FilterError> {
    let Args {} = <Args as clap::Parser>::parse();
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let duration_s = 20.0;
    for (label, filtered) in [("operator alone", false), ("with cbf-filter", true)] {
        let s = simulate(duration_s, 7, filtered)?;
        println!("{label}:");
        println!("  ticks                    {}", s.ticks);
        println!("  unsafe references        {}", s.unsafe_references);
        println!("  unsafe inputs corrected  {}", s.corrected);
        println!("  infeasible ticks         {}", s.infeasible);
        println!("  closest approach         {:+.3} m", s.closest_approach_m);
        println!("  collisions (ticks)       {}", s.collisions);
        println!(
            "  final distance to goal   {:.2} m",
            s.final_distance_to_goal_m
        );
    }
    Ok(())
}
