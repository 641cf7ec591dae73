//! Campaigns of seeded episodes: many short flights of the default pipeline in random worlds,
//! each one reproducible from its seed alone.
//!
//! An episode's seed picks everything: a random clutter world (boxes, cylinders, spheres and
//! beams at all heights; posts down to 3 cm in a third of the episodes), the operator (a
//! random walk, a straight line through the obstacles at 1-3 m/s, or an aggressive 3 m/s
//! line that gives blocked legs up after 1.5 s), and the state (the VIO in a third of the
//! episodes, independently of the operator, else the true state).
//!
//! ```
//! use teleop_sim::FlightSettings;
//! use teleop_sim::campaign::{EpisodeSpec, fly_episode};
//!
//! let spec = EpisodeSpec::of_seed(3);
//! let episode = fly_episode(&spec, &FlightSettings::default(), &Default::default(), 1.0)?;
//! assert_eq!(episode.report.summary.collision_steps, 0);
//! assert_eq!(episode.csv_row().split(',').count(), teleop_sim::campaign::CSV_HEADER.split(',').count());
//! # Ok::<(), teleop_sim::SimError>(())
//! ```

use std::fmt::Write as _;
use std::time::Instant;

use nalgebra::{Isometry3, Translation3};
use rayon::prelude::*;
use sim_sensors::{World, worlds};
use teleop_safety::{MappedPerception, PerceptionSettings};

use crate::scenario::{ScriptSettings, through_obstacles};
use crate::{
    Flight, FlightReport, FlightSettings, Operator, RandomOperator, SimError, StateSource,
};

/// The operator of an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeOperator {
    /// A seeded random walk: a new reference up to 3 m away every second.
    Random,
    /// The paper's script (straight lines through the obstacles) at the episode's speed,
    /// leading the vehicle by as much (at least 1 m), with the script's default patience.
    Straight,
    /// The same at 3 m/s, 3 m ahead, giving a blocked leg up after 1.5 s.
    Aggressive,
}

impl EpisodeOperator {
    /// Its name in the campaign's CSV.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Random => "random",
            Self::Straight => "straight",
            Self::Aggressive => "aggressive",
        }
    }
}

/// What an episode's seed picks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeSpec {
    /// The seed.
    pub seed: u64,
    /// Posts down to 3 cm (else obstacles of at least 0.1 m).
    pub thin_posts: bool,
    /// The operator.
    pub operator: EpisodeOperator,
    /// The operator's speed, m/s (the random walk's 3 m jumps make the controller's 3 m/s
    /// limit its speed).
    pub speed_m_s: f64,
    /// Where the state comes from.
    pub state: StateSource,
}

impl EpisodeSpec {
    /// The episode of `seed`.
    #[must_use]
    pub fn of_seed(seed: u64) -> Self {
        let operator = match seed % 3 {
            0 => EpisodeOperator::Random,
            1 => EpisodeOperator::Straight,
            _ => EpisodeOperator::Aggressive,
        };
        // A uniform draw in [1, 3) m/s from the seed's golden-ratio hash.
        let straight_speed = 1.0
            + 2.0 * ((seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 11) as f64 / (1u64 << 53) as f64);
        Self {
            seed,
            thin_posts: seed % 3 == 1,
            operator,
            speed_m_s: if operator == EpisodeOperator::Straight {
                straight_speed
            } else {
                3.0
            },
            state: if (seed / 3).is_multiple_of(3) {
                StateSource::Vio
            } else {
                StateSource::GroundTruth
            },
        }
    }

    /// The episode's world: 90 random obstacles within 12 m of the origin, 1.5 m kept clear
    /// around the start.
    #[must_use]
    pub fn world(&self) -> World {
        worlds::random_clutter(&worlds::ClutterSettings {
            seed: self.seed,
            half_extent_m: [12.0, 12.0],
            count: 90,
            min_size_m: if self.thin_posts { 0.015 } else { 0.1 },
            max_size_m: 0.8,
            clear_radius_m: 1.5,
        })
    }

    fn operator_in(&self, world: &World) -> Box<dyn Operator> {
        let script = |settings: ScriptSettings| {
            through_obstacles(world, &worlds::START_POINT, self.seed, &settings).0
        };
        match self.operator {
            EpisodeOperator::Random => Box::new(RandomOperator::new(self.seed, 3.0, 1.0)),
            EpisodeOperator::Straight => Box::new(script(ScriptSettings {
                speed_m_s: self.speed_m_s,
                lead_m: Some(self.speed_m_s.max(1.0)),
                ..ScriptSettings::default()
            })),
            EpisodeOperator::Aggressive => Box::new(script(ScriptSettings {
                speed_m_s: 3.0,
                lead_m: Some(3.0),
                patience_s: Some(1.5),
                ..ScriptSettings::default()
            })),
        }
    }
}

/// One flown episode.
#[derive(Clone, Debug)]
pub struct Episode {
    /// What its seed picked.
    pub spec: EpisodeSpec,
    /// The flight.
    pub report: FlightReport,
}

/// The header of [`Episode::csv_row`].
pub const CSV_HEADER: &str = "seed,thin_posts,operator,speed_m_s,state,distance_m,collision_steps,\
min_clearance_bound_m,unsafe_applied_references,h_min_m,fail_safe_ticks,free_space_ticks,\
free_space_untouched_ticks,mean_correction_m,real_time_factor";

impl Episode {
    /// The episode as a row of `campaign.csv` (no line end).
    #[must_use]
    pub fn csv_row(&self) -> String {
        let (e, s) = (&self.spec, &self.report.summary);
        format!(
            "{},{},{},{:.2},{},{:.3},{},{:.4},{},{:.4},{},{},{},{:.4},{:.3}",
            e.seed,
            e.thin_posts,
            e.operator.name(),
            e.speed_m_s,
            e.state.name(),
            s.distance_m,
            s.collision_steps,
            s.min_clearance_bound_m,
            s.unsafe_applied_references,
            s.h_min_m,
            s.fail_safe_ticks,
            s.free_space_ticks,
            s.free_space_untouched_ticks,
            s.mean_correction_m,
            self.report.real_time_factor()
        )
    }
}

/// Flies the episode of `spec` for `duration_s` with the flight settings of `base` and the
/// perception of `perception` (the seeds, the depth camera's too, become the episode's; the
/// start is the worlds' start point).
///
/// # Errors
/// The flight's errors.
pub fn fly_episode(
    spec: &EpisodeSpec,
    base: &FlightSettings,
    perception: &PerceptionSettings,
    duration_s: f64,
) -> Result<Episode, SimError> {
    let world = spec.world();
    let start = worlds::START_POINT;
    let mut operator = spec.operator_in(&world);
    let mut perception = MappedPerception::new(&start.coords, perception.clone())?;
    let mut depth_camera = base.depth_camera.clone();
    depth_camera.depth.seed = spec.seed;
    let settings = FlightSettings {
        seed: spec.seed,
        depth_camera,
        start_w: start.coords,
        ..base.clone()
    };
    let mut flight = Flight::new(&world, settings)?;
    let take_off = Isometry3::from_parts(Translation3::from(start.coords), Default::default());
    let mut estimator = spec.state.estimator(take_off)?;
    let report = flight.run_with(
        operator.as_mut(),
        &mut perception,
        estimator.as_mut(),
        duration_s,
    )?;
    Ok(Episode {
        spec: *spec,
        report,
    })
}

/// A campaign's episodes and what failed to run.
#[derive(Clone, Debug)]
pub struct Campaign {
    /// The first seed.
    pub first_seed: u64,
    /// The episodes flown, by seed.
    pub episodes: Vec<Episode>,
    /// The episodes that failed to run, with the seed in each message.
    pub failed: Vec<String>,
    /// Wall-clock time of the campaign, s.
    pub wall_time_s: f64,
}

impl Campaign {
    /// Flies the `count` episodes of seeds `first_seed ..` (wrapping after `u64::MAX`) on all
    /// cores (rayon), each for `duration_s` with the flight of `base` and the perception of
    /// `perception` (see [`fly_episode`]); `progress` is called with the number done after
    /// each episode (from the worker threads).
    #[must_use]
    pub fn run(
        first_seed: u64,
        count: usize,
        base: &FlightSettings,
        perception: &PerceptionSettings,
        duration_s: f64,
        progress: impl Fn(usize) + Sync,
    ) -> Self {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let wall = Instant::now();
        let done = AtomicUsize::new(0);
        let results: Vec<Result<Episode, String>> = (0..count as u64)
            .into_par_iter()
            .map(|k| {
                let seed = first_seed.wrapping_add(k);
                let e = fly_episode(&EpisodeSpec::of_seed(seed), base, perception, duration_s)
                    .map_err(|e| format!("seed {seed}: {e}"));
                progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                e
            })
            .collect();
        let (mut episodes, mut failed) = (Vec::new(), Vec::new());
        for r in results {
            match r {
                Ok(e) => episodes.push(e),
                Err(e) => failed.push(e),
            }
        }
        Self {
            first_seed,
            episodes,
            failed,
            wall_time_s: wall.elapsed().as_secs_f64(),
        }
    }

    /// The seeds of the episodes whose vehicle touched the true geometry.
    #[must_use]
    pub fn collided_seeds(&self) -> Vec<u64> {
        self.episodes
            .iter()
            .filter(|e| e.report.summary.collision_steps > 0)
            .map(|e| e.spec.seed)
            .collect()
    }

    /// `campaign.csv`: the header and one row an episode.
    #[must_use]
    pub fn csv(&self) -> String {
        let mut csv = format!("{CSV_HEADER}\n");
        for e in &self.episodes {
            csv.push_str(&e.csv_row());
            csv.push('\n');
        }
        csv
    }

    /// `campaign.md`: the totals and the ten closest approaches, by seed.
    #[must_use]
    pub fn markdown(&self) -> String {
        let ok = &self.episodes;
        let n = ok.len() + self.failed.len();
        let collisions = self.collided_seeds();
        let (free, untouched) = ok.iter().fold((0, 0), |(f, u), e| {
            (
                f + e.report.summary.free_space_ticks,
                u + e.report.summary.free_space_untouched_ticks,
            )
        });
        let vio = ok
            .iter()
            .filter(|e| e.spec.state == StateSource::Vio)
            .count();
        let thin = ok.iter().filter(|e| e.spec.thin_posts).count();
        let mut by_clearance: Vec<&Episode> = ok.iter().collect();
        by_clearance.sort_by(|a, b| {
            a.report
                .summary
                .min_clearance_bound_m
                .total_cmp(&b.report.summary.min_clearance_bound_m)
        });
        let mut md = format!(
            "# Campaign: {} episodes (seeds {} to {})\n\n\
             - episodes flown: {}, failed to run: {}\n\
             - with true collisions: {} {:?}\n\
             - with the VIO state: {vio}; with posts down to 3 cm: {thin}\n\
             - distance flown: {:.0} m in total\n\
             - untouched in free space: {untouched} of {free} ticks ({:.1} %)\n\
             - wall time: {:.0} s\n\n\
             ## The 10 closest approaches (replay one with `--campaign 1 --seed S`)\n\n\
             | seed | operator | speed [m/s] | state | thin posts | min true clearance bound [m] | d [m] | fail-safe ticks |\n\
             |---|---|---|---|---|---|---|---|\n",
            n,
            self.first_seed,
            self.first_seed.wrapping_add((n as u64).saturating_sub(1)),
            ok.len(),
            self.failed.len(),
            collisions.len(),
            collisions,
            ok.iter().map(|e| e.report.summary.distance_m).sum::<f64>(),
            100.0 * untouched as f64 / free.max(1) as f64,
            self.wall_time_s,
        );
        for e in by_clearance.iter().take(10) {
            let s = &e.report.summary;
            let _ = writeln!(
                md,
                "| {} | {} | {:.2} | {} | {} | {:.3} | {:.1} | {} |",
                e.spec.seed,
                e.spec.operator.name(),
                e.spec.speed_m_s,
                e.spec.state.name(),
                e.spec.thin_posts,
                s.min_clearance_bound_m,
                s.distance_m,
                s.fail_safe_ticks
            );
        }
        for f in &self.failed {
            let _ = write!(md, "\nfailed: {f}\n");
        }
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_picks_the_same_episode_and_the_picks_cover_every_kind() {
        assert_eq!(EpisodeSpec::of_seed(7), EpisodeSpec::of_seed(7));
        let specs: Vec<EpisodeSpec> = (0..27).map(EpisodeSpec::of_seed).collect();
        for op in [
            EpisodeOperator::Random,
            EpisodeOperator::Straight,
            EpisodeOperator::Aggressive,
        ] {
            assert_eq!(specs.iter().filter(|s| s.operator == op).count(), 9);
        }
        assert_eq!(
            specs.iter().filter(|s| s.state == StateSource::Vio).count(),
            9
        );
        assert_eq!(specs.iter().filter(|s| s.thin_posts).count(), 9);
        for s in &specs {
            assert!((1.0..=3.0).contains(&s.speed_m_s), "{s:?}");
        }
        // The VIO does not follow the operator: every operator meets it.
        for op in [
            EpisodeOperator::Random,
            EpisodeOperator::Straight,
            EpisodeOperator::Aggressive,
        ] {
            assert!(
                specs
                    .iter()
                    .any(|s| s.operator == op && s.state == StateSource::Vio)
            );
        }
    }

    #[test]
    fn the_summary_counts_collisions_and_failures_by_seed() {
        let spec = EpisodeSpec::of_seed(4);
        let report = fly_episode(
            &spec,
            &FlightSettings::default(),
            &PerceptionSettings::default(),
            0.5,
        )
        .unwrap_or_else(|e| {
            panic!("{e}");
        });
        let mut collided = report.report.clone();
        collided.summary.collision_steps = 3;
        let campaign = Campaign {
            first_seed: 4,
            episodes: vec![
                report,
                Episode {
                    spec: EpisodeSpec::of_seed(5),
                    report: collided,
                },
            ],
            failed: vec!["seed 6: broken".into()],
            wall_time_s: 1.0,
        };
        assert_eq!(campaign.collided_seeds(), vec![5]);
        let md = campaign.markdown();
        assert!(md.contains("3 episodes (seeds 4 to 6)"), "{md}");
        assert!(md.contains("with true collisions: 1 [5]"), "{md}");
        assert!(md.contains("failed: seed 6: broken"), "{md}");
        assert_eq!(campaign.csv().lines().count(), 3);
    }
}
