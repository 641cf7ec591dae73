//! Campaigns of seeded episodes: many short flights of the default pipeline in random worlds,
//! each one reproducible from its seed alone, spread over cores (rayon) and, by shards, over
//! machines.
//!
//! An episode's seed picks everything: a random clutter world (boxes, cylinders, spheres and
//! beams at all heights; posts down to 3 cm in a third of the episodes), the operator (a
//! random walk, a straight line through the obstacles at 1-3 m/s, or an aggressive 3 m/s
//! line that gives blocked legs up after 1.5 s), the state (the VIO in a third of the
//! episodes, independently of the operator, else the true state) and, in a campaign with
//! faults, one fault in eight of every nine episodes ([`EpisodeSpec::with_seeded_fault`]).
//!
//! A shard `i/n` flies the seeds whose offset from the first is `i` modulo `n`; the shards'
//! `campaign.csv` files merge into the whole campaign's ([`Campaign::merge`]), with every
//! seed checked to be there once.
//!
//! ```
//! use teleop_sim::FlightSettings;
//! use teleop_sim::campaign::{EpisodeSpec, fly_episode};
//!
//! let spec = EpisodeSpec::of_seed(3);
//! let episode = fly_episode(&spec, &FlightSettings::default(), &Default::default(), 1.0)?;
//! assert_eq!(episode.report.summary.collision_steps, 0);
//! let row = episode.row();
//! assert_eq!(row.csv_line().split(',').count(), teleop_sim::campaign::CSV_HEADER.split(',').count());
//! # Ok::<(), teleop_sim::SimError>(())
//! ```

use std::fmt::Write as _;
use std::time::Instant;

use nalgebra::{Isometry3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sim_sensors::{World, worlds};
use teleop_safety::{MappedPerception, PerceptionSettings};

use crate::faults::{Fault, outcome};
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

    /// The operator of `name` ([`name`](Self::name)).
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        [Self::Random, Self::Straight, Self::Aggressive]
            .into_iter()
            .find(|o| o.name() == name)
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
    /// The fault injected, if any.
    pub fault: Option<Fault>,
}

impl EpisodeSpec {
    /// The episode of `seed`, without a fault.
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
            fault: None,
        }
    }

    /// The episode with the fault its seed picks for a flight of `duration_s`: none when
    /// `(seed / 9) % 9` is 0, else the kind of that number in [`Fault::NAMES`]' order
    /// (1: depth drop-out ... 8: bad references), starting 25-45 % into the flight: the depth
    /// camera or the stereo camera silent for 1-3 s, the IMU for 0.2-1 s, an accelerometer
    /// bias jump of 0.5-2 m/s² in a random direction, depth frames 1 s late for 1-3 s, 5 % bad
    /// pixels for 1-3 s, stamps jittered by up to 10 ms (twice the IMU's period: out of order)
    /// for 1-3 s, or NaN, infinite and 1 km references for 1-3 s. A fault that the estimator
    /// sees (stereo, IMU, accelerometer, stamps) comes with the VIO state.
    #[must_use]
    pub fn with_seeded_fault(mut self, duration_s: f64) -> Self {
        let kind = (self.seed / 9) % 9;
        if kind == 0 {
            return self;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x5EED_FA17);
        let start_s = duration_s * rng.random_range(0.25..0.45);
        let duration_s = rng.random_range(1.0..3.0);
        self.fault = Some(match kind {
            1 => Fault::DepthDropout {
                start_s,
                duration_s,
            },
            2 => Fault::StereoDropout {
                start_s,
                duration_s,
            },
            3 => Fault::ImuGap {
                start_s,
                duration_s: duration_s * 0.4 - 0.2,
            },
            4 => {
                let direction = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                let bias = direction.normalize() * rng.random_range(0.5..2.0);
                Fault::AccelBiasJump {
                    start_s,
                    bias_m_s2: [bias.x, bias.y, bias.z],
                }
            }
            5 => Fault::StaleMap {
                start_s,
                duration_s,
                latency_s: 1.0,
            },
            6 => Fault::BadPixels {
                start_s,
                duration_s,
                fraction: 0.05,
            },
            7 => Fault::TimestampJitter {
                start_s,
                duration_s,
                jitter_s: 0.01,
            },
            _ => Fault::BadReferences {
                start_s,
                duration_s,
            },
        });
        if matches!(kind, 2 | 3 | 4 | 7) {
            self.state = StateSource::Vio;
        }
        self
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

/// The header of [`EpisodeRow::csv_line`].
pub const CSV_HEADER: &str = "seed,thin_posts,operator,speed_m_s,state,distance_m,collision_steps,\
min_clearance_bound_m,unsafe_applied_references,h_min_m,fail_safe_ticks,free_space_ticks,\
free_space_untouched_ticks,mean_correction_m,real_time_factor,fault,fault_start_s,fault_end_s,\
fault_fail_safe_ticks,fault_first_hold_s,fault_resumed_s,fault_collided_ticks";

/// One episode as a row of `campaign.csv`: what its seed picked and what it measured.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRow {
    /// The seed.
    pub seed: u64,
    /// Posts down to 3 cm.
    pub thin_posts: bool,
    /// The operator.
    pub operator: EpisodeOperator,
    /// Its speed, m/s.
    pub speed_m_s: f64,
    /// The state's source.
    pub state: StateSource,
    /// Distance flown, m.
    pub distance_m: f64,
    /// Dynamics steps at which the body touched the world.
    pub collision_steps: usize,
    /// Smallest true clearance bound of the body, m.
    pub min_clearance_bound_m: f64,
    /// Filter ticks whose applied reference lay outside the map's safe set.
    pub unsafe_applied_references: usize,
    /// Smallest `h − d` at the vehicle, m.
    pub h_min_m: f64,
    /// Fail-safe ticks.
    pub fail_safe_ticks: usize,
    /// Ticks with the vehicle and the operator's reference 0.3 m inside the safe set ...
    pub free_space_ticks: usize,
    /// ... and of those, the ones passed bit for bit.
    pub free_space_untouched_ticks: usize,
    /// Mean correction, m.
    pub mean_correction_m: f64,
    /// Simulated seconds per wall-clock second (not deterministic).
    pub real_time_factor: f64,
    /// The fault's kind ([`Fault::name`]), if any.
    pub fault: Option<String>,
    /// Its window, s (`NaN` without a fault; the end `inf` for a bias jump).
    pub fault_start_s: f64,
    /// See `fault_start_s`.
    pub fault_end_s: f64,
    /// [`FaultOutcome`](crate::faults::FaultOutcome)'s counts (0 without a fault) ...
    pub fault_fail_safe_ticks: usize,
    /// ... and times, s (`NaN`: none).
    pub fault_first_hold_s: f64,
    /// See `fault_first_hold_s`.
    pub fault_resumed_s: f64,
    /// See `fault_fail_safe_ticks`.
    pub fault_collided_ticks: usize,
}

impl Episode {
    /// The episode's row.
    #[must_use]
    pub fn row(&self) -> EpisodeRow {
        let (e, s) = (&self.spec, &self.report.summary);
        let fault = e.fault.map(|f| outcome(&f, &self.report));
        let window = e.fault.map_or((f64::NAN, f64::NAN), |f| f.window());
        EpisodeRow {
            seed: e.seed,
            thin_posts: e.thin_posts,
            operator: e.operator,
            speed_m_s: e.speed_m_s,
            state: e.state,
            distance_m: s.distance_m,
            collision_steps: s.collision_steps,
            min_clearance_bound_m: s.min_clearance_bound_m,
            unsafe_applied_references: s.unsafe_applied_references,
            h_min_m: s.h_min_m,
            fail_safe_ticks: s.fail_safe_ticks,
            free_space_ticks: s.free_space_ticks,
            free_space_untouched_ticks: s.free_space_untouched_ticks,
            mean_correction_m: s.mean_correction_m,
            real_time_factor: self.report.real_time_factor(),
            fault: e.fault.map(|f| f.name().to_owned()),
            fault_start_s: window.0,
            fault_end_s: window.1,
            fault_fail_safe_ticks: fault.map_or(0, |o| o.fail_safe_ticks),
            fault_first_hold_s: fault.and_then(|o| o.first_hold_s).unwrap_or(f64::NAN),
            fault_resumed_s: fault.and_then(|o| o.resumed_s).unwrap_or(f64::NAN),
            fault_collided_ticks: fault.map_or(0, |o| o.collided_ticks),
        }
    }
}

impl EpisodeRow {
    /// The row as a line of `campaign.csv` (no line end).
    #[must_use]
    pub fn csv_line(&self) -> String {
        format!(
            "{},{},{},{:.2},{},{:.3},{},{:.4},{},{:.4},{},{},{},{:.4},{:.3},{},{:.3},{:.3},{},{:.3},{:.3},{}",
            self.seed,
            self.thin_posts,
            self.operator.name(),
            self.speed_m_s,
            self.state.name(),
            self.distance_m,
            self.collision_steps,
            self.min_clearance_bound_m,
            self.unsafe_applied_references,
            self.h_min_m,
            self.fail_safe_ticks,
            self.free_space_ticks,
            self.free_space_untouched_ticks,
            self.mean_correction_m,
            self.real_time_factor,
            self.fault.as_deref().unwrap_or("none"),
            self.fault_start_s,
            self.fault_end_s,
            self.fault_fail_safe_ticks,
            self.fault_first_hold_s,
            self.fault_resumed_s,
            self.fault_collided_ticks,
        )
    }

    /// Reads a line of `campaign.csv` back (as [`csv_line`](Self::csv_line) writes it, its
    /// numbers rounded as there).
    ///
    /// # Errors
    /// What is wrong with it, naming the column.
    pub fn parse(line: &str) -> Result<Self, String> {
        let fields: Vec<&str> = line.trim_end_matches('\r').split(',').collect();
        let names: Vec<&str> = CSV_HEADER.split(',').collect();
        if fields.len() != names.len() {
            return Err(format!(
                "{} columns, the header has {}",
                fields.len(),
                names.len()
            ));
        }
        let at = |k: usize| fields[k].trim();
        let bad = |k: usize| format!("column {} ({}): {:?}", k + 1, names[k], fields[k]);
        let float = |k: usize| at(k).parse::<f64>().map_err(|_| bad(k));
        let count = |k: usize| at(k).parse::<usize>().map_err(|_| bad(k));
        let fault = match at(15) {
            "none" => None,
            name if Fault::NAMES.contains(&name) => Some(name.to_owned()),
            _ => return Err(bad(15)),
        };
        Ok(Self {
            seed: at(0).parse().map_err(|_| bad(0))?,
            thin_posts: at(1).parse().map_err(|_| bad(1))?,
            operator: EpisodeOperator::from_name(at(2)).ok_or_else(|| bad(2))?,
            speed_m_s: float(3)?,
            state: StateSource::from_name(at(4)).ok_or_else(|| bad(4))?,
            distance_m: float(5)?,
            collision_steps: count(6)?,
            min_clearance_bound_m: float(7)?,
            unsafe_applied_references: count(8)?,
            h_min_m: float(9)?,
            fail_safe_ticks: count(10)?,
            free_space_ticks: count(11)?,
            free_space_untouched_ticks: count(12)?,
            mean_correction_m: float(13)?,
            real_time_factor: float(14)?,
            fault,
            fault_start_s: float(16)?,
            fault_end_s: float(17)?,
            fault_fail_safe_ticks: count(18)?,
            fault_first_hold_s: float(19)?,
            fault_resumed_s: float(20)?,
            fault_collided_ticks: count(21)?,
        })
    }
}

/// Flies the episode of `spec` for `duration_s` with the flight settings of `base` and the
/// perception of `perception` (the seeds, the depth camera's too, become the episode's; the
/// start is the worlds' start point; the episode's fault is added to `base`'s).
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
    let mut faults = base.faults.clone();
    faults.extend(spec.fault);
    let settings = FlightSettings {
        seed: spec.seed,
        depth_camera,
        start_w: start.coords,
        faults,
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

/// One of `count` parts of a campaign: the seeds whose offset from the first is `index`
/// modulo `count` (`0/1`: all of them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// Which part, from 0.
    pub index: u64,
    /// Of how many.
    pub count: u64,
}

impl Default for Shard {
    fn default() -> Self {
        Self { index: 0, count: 1 }
    }
}

impl std::str::FromStr for Shard {
    type Err = String;

    /// `i/n` with `0 <= i < n`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("{s:?}: a shard is i/n, e.g. 0/4"))?;
        let index: u64 = i
            .trim()
            .parse()
            .map_err(|_| format!("{s:?}: i is not a number"))?;
        let count: u64 = n
            .trim()
            .parse()
            .map_err(|_| format!("{s:?}: n is not a number"))?;
        if count == 0 || index >= count {
            return Err(format!("{s:?}: need 0 <= i < n"));
        }
        Ok(Self { index, count })
    }
}

/// What a campaign flies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CampaignSettings {
    /// The first seed.
    pub first_seed: u64,
    /// Episodes in the whole campaign (all shards).
    pub count: u64,
    /// The part of them flown here.
    pub shard: Shard,
    /// Whether the episodes carry their seeds' faults ([`EpisodeSpec::with_seeded_fault`]).
    pub faults: bool,
    /// Simulated seconds an episode, s.
    pub duration_s: f64,
    /// `false`: the operator's references are flown raw (the base flight's filter is
    /// removed; the filter still counts in the shadow), to show what the scenarios would do
    /// without it.
    pub filter: bool,
}

impl CampaignSettings {
    /// The seeds of this shard, in order.
    #[must_use]
    pub fn seeds(&self) -> Vec<u64> {
        (0..self.count)
            .filter(|k| k % self.shard.count.max(1) == self.shard.index)
            .map(|k| self.first_seed.wrapping_add(k))
            .collect()
    }

    /// The episode of `seed` in this campaign.
    #[must_use]
    pub fn spec(&self, seed: u64) -> EpisodeSpec {
        let spec = EpisodeSpec::of_seed(seed);
        if self.faults {
            spec.with_seeded_fault(self.duration_s)
        } else {
            spec
        }
    }
}

/// A campaign's episodes (one shard's, or all merged) and what failed to run.
#[derive(Clone, Debug)]
pub struct Campaign {
    /// What was flown (for a merge: the first seed, the count and whether faults were on are
    /// read from the rows; the shard is `0/1`).
    pub settings: CampaignSettings,
    /// The episodes flown, by seed.
    pub rows: Vec<EpisodeRow>,
    /// The episodes that failed to run, with the seed in each message.
    pub failed: Vec<String>,
    /// Seeds of the campaign found in no part (a merge of incomplete shards).
    pub missing: Vec<u64>,
    /// Wall-clock time of the campaign, s (the sum of the shards' for a merge).
    pub wall_time_s: f64,
}

impl Campaign {
    /// Flies this shard's episodes of `settings` on all cores (rayon), each with the flight
    /// of `base` and the perception of `perception` (see [`fly_episode`]); `progress` is
    /// called with the number done after each episode (from the worker threads).
    #[must_use]
    pub fn run(
        settings: &CampaignSettings,
        base: &FlightSettings,
        perception: &PerceptionSettings,
        progress: impl Fn(usize) + Sync,
    ) -> Self {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let wall = Instant::now();
        let done = AtomicUsize::new(0);
        let mut base = base.clone();
        if !settings.filter {
            base.pipeline.filter = None;
        }
        let results: Vec<Result<EpisodeRow, String>> = settings
            .seeds()
            .into_par_iter()
            .map(|seed| {
                let e = fly_episode(&settings.spec(seed), &base, perception, settings.duration_s)
                    .map(|e| e.row())
                    .map_err(|e| format!("seed {seed}: {e}"));
                progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                e
            })
            .collect();
        let (mut rows, mut failed) = (Vec::new(), Vec::new());
        for r in results {
            match r {
                Ok(e) => rows.push(e),
                Err(e) => failed.push(e),
            }
        }
        Self {
            settings: *settings,
            rows,
            failed,
            missing: Vec::new(),
            wall_time_s: wall.elapsed().as_secs_f64(),
        }
    }

    /// The seeds of the episodes whose vehicle touched the true geometry.
    #[must_use]
    pub fn collided_seeds(&self) -> Vec<u64> {
        self.rows
            .iter()
            .filter(|e| e.collision_steps > 0)
            .map(|e| e.seed)
            .collect()
    }

    /// `campaign.csv`: a comment line with the campaign's settings, the header, one row an
    /// episode, and a comment line for each episode that failed to run.
    #[must_use]
    pub fn csv(&self) -> String {
        let s = &self.settings;
        let mut csv = format!(
            "# campaign first_seed={} count={} shard={}/{} faults={} duration_s={} filter={} wall_time_s={:.1}\n{CSV_HEADER}\n",
            s.first_seed,
            s.count,
            s.shard.index,
            s.shard.count,
            s.faults,
            s.duration_s,
            s.filter,
            self.wall_time_s
        );
        for e in &self.rows {
            csv.push_str(&e.csv_line());
            csv.push('\n');
        }
        for f in &self.failed {
            let _ = writeln!(csv, "# failed: {}", f.replace('\n', " "));
        }
        csv
    }

    /// The campaign of the shards' `campaign.csv` files (`(name, text)`, the name for
    /// errors): their rows by seed, their failures, the seeds none of them has.
    ///
    /// # Errors
    /// [`SimError::CampaignFile`] for a file without the settings line or header, a bad row,
    /// shards of different campaigns, or a seed found twice.
    pub fn merge(parts: &[(String, String)]) -> Result<Self, SimError> {
        let error = |path: &str, reason: String| SimError::CampaignFile {
            path: path.to_owned(),
            reason,
        };
        let mut settings: Option<CampaignSettings> = None;
        let (mut rows, mut failed, mut wall) = (Vec::new(), Vec::new(), 0.0);
        for (name, text) in parts {
            let mut lines = text.lines().enumerate();
            let Some((_, first)) = lines.next() else {
                return Err(error(name, "empty".into()));
            };
            let these =
                parse_settings_line(first).map_err(|e| error(name, format!("line 1: {e}")))?;
            wall += these.1;
            let these = these.0;
            match &settings {
                None => settings = Some(these),
                Some(s)
                    if (s.first_seed, s.count, s.faults, s.filter, s.shard.count)
                        != (
                            these.first_seed,
                            these.count,
                            these.faults,
                            these.filter,
                            these.shard.count,
                        )
                        || s.duration_s.to_bits() != these.duration_s.to_bits() =>
                {
                    return Err(error(
                        name,
                        format!("line 1: another campaign's shard ({these:?}, not {s:?})"),
                    ));
                }
                Some(_) => {}
            }
            match lines.next() {
                Some((_, h)) if h.trim_end_matches('\r') == CSV_HEADER => {}
                _ => return Err(error(name, "line 2: not the campaign's header".into())),
            }
            for (k, line) in lines {
                if let Some(f) = line.strip_prefix("# failed: ") {
                    failed.push(f.to_owned());
                } else if !line.trim().is_empty() && !line.starts_with('#') {
                    rows.push(
                        EpisodeRow::parse(line)
                            .map_err(|e| error(name, format!("line {}: {e}", k + 1)))?,
                    );
                }
            }
        }
        let Some(mut settings) = settings else {
            return Err(error("(none)", "no campaign files to merge".into()));
        };
        rows.sort_by_key(|r| r.seed);
        if let Some(w) = rows.windows(2).find(|w| w[0].seed == w[1].seed) {
            return Err(error(
                "(merge)",
                format!("seed {} is in two shards", w[0].seed),
            ));
        }
        settings.shard = Shard::default();
        let failed_seeds: Vec<u64> = failed
            .iter()
            .filter_map(|f: &String| f.strip_prefix("seed ")?.split(':').next()?.parse().ok())
            .collect();
        let missing = settings
            .seeds()
            .into_iter()
            .filter(|s| {
                rows.binary_search_by_key(s, |r| r.seed).is_err() && !failed_seeds.contains(s)
            })
            .collect();
        Ok(Self {
            settings,
            rows,
            failed,
            missing,
            wall_time_s: wall,
        })
    }

    /// `campaign.md`: the totals, the faults by kind, and the ten closest approaches, by seed.
    #[must_use]
    pub fn markdown(&self) -> String {
        let ok = &self.rows;
        let s = &self.settings;
        let collisions = self.collided_seeds();
        let (free, untouched) = ok.iter().fold((0, 0), |(f, u), e| {
            (f + e.free_space_ticks, u + e.free_space_untouched_ticks)
        });
        let vio = ok.iter().filter(|e| e.state == StateSource::Vio).count();
        let thin = ok.iter().filter(|e| e.thin_posts).count();
        let shard = if s.shard.count > 1 {
            format!(", shard {}/{}", s.shard.index, s.shard.count)
        } else {
            String::new()
        };
        let mut md = format!(
            "# Campaign: {} episodes (seeds {} to {}{shard}{})\n\n\
             - episodes flown: {}, failed to run: {}, missing (in no shard): {}\n\
             - with true collisions: {} {:?}\n\
             - with the VIO state: {vio}; with posts down to 3 cm: {thin}\n\
             - distance flown: {:.0} m in total\n\
             - untouched in free space: {untouched} of {free} ticks ({:.1} %)\n\
             - wall time: {:.0} s\n",
            s.seeds().len(),
            s.first_seed,
            s.first_seed.wrapping_add(s.count.saturating_sub(1)),
            match (s.faults, s.filter) {
                (true, true) => ", with faults",
                (false, true) => "",
                (true, false) => ", with faults, **the raw operator: no filter**",
                (false, false) => ", **the raw operator: no filter**",
            },
            ok.len(),
            self.failed.len(),
            self.missing.len(),
            collisions.len(),
            collisions,
            ok.iter().map(|e| e.distance_m).sum::<f64>(),
            100.0 * untouched as f64 / free.max(1) as f64,
            self.wall_time_s,
        );
        if s.faults {
            md.push_str(
                "\n## Faults\n\n\
                 | fault | episodes | collided | held (first hold after its start: median, max [s]) | fail-safe ticks, median | resumed after it ended (median, max [s]) | not resumed by the end |\n\
                 |---|---|---|---|---|---|---|\n",
            );
            for name in std::iter::once("none").chain(Fault::NAMES) {
                let of: Vec<&EpisodeRow> = ok
                    .iter()
                    .filter(|e| e.fault.as_deref().unwrap_or("none") == name)
                    .collect();
                if of.is_empty() {
                    continue;
                }
                let collided = of.iter().filter(|e| e.collision_steps > 0).count();
                let holds: Vec<f64> = of
                    .iter()
                    .map(|e| e.fault_first_hold_s)
                    .filter(|t| t.is_finite())
                    .collect();
                let resumed: Vec<f64> = of
                    .iter()
                    .map(|e| e.fault_resumed_s)
                    .filter(|t| t.is_finite())
                    .collect();
                let ticks: Vec<f64> = of.iter().map(|e| e.fault_fail_safe_ticks as f64).collect();
                let stuck = of
                    .iter()
                    .filter(|e| e.fault_end_s.is_finite() && !e.fault_resumed_s.is_finite())
                    .count();
                let _ = writeln!(
                    md,
                    "| {name} | {} | {collided} | {} ({}, {}) | {} | {} ({}, {}) | {stuck} |",
                    of.len(),
                    holds.len(),
                    fmt_s(median(&holds)),
                    fmt_s(holds.iter().copied().fold(f64::NAN, f64::max)),
                    fmt_s(median(&ticks)),
                    resumed.len(),
                    fmt_s(median(&resumed)),
                    fmt_s(resumed.iter().copied().fold(f64::NAN, f64::max)),
                );
            }
        }
        md.push_str(
            "\n## The 10 closest approaches (replay one with `--campaign 1 --seed S`, and `--faults` if the campaign had them)\n\n\
             | seed | operator | speed [m/s] | state | thin posts | fault | min true clearance bound [m] | d [m] | fail-safe ticks |\n\
             |---|---|---|---|---|---|---|---|---|\n",
        );
        let mut by_clearance: Vec<&EpisodeRow> = ok.iter().collect();
        by_clearance.sort_by(|a, b| a.min_clearance_bound_m.total_cmp(&b.min_clearance_bound_m));
        for e in by_clearance.iter().take(10) {
            let _ = writeln!(
                md,
                "| {} | {} | {:.2} | {} | {} | {} | {:.3} | {:.1} | {} |",
                e.seed,
                e.operator.name(),
                e.speed_m_s,
                e.state.name(),
                e.thin_posts,
                e.fault.as_deref().unwrap_or("none"),
                e.min_clearance_bound_m,
                e.distance_m,
                e.fail_safe_ticks
            );
        }
        for f in &self.failed {
            let _ = write!(md, "\nfailed: {f}\n");
        }
        if !self.missing.is_empty() {
            let _ = write!(md, "\nmissing seeds: {:?}\n", self.missing);
        }
        md
    }
}

/// The median of `values` (NaN for none).
fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// A time for the markdown: `-` for none.
fn fmt_s(t: f64) -> String {
    if t.is_finite() {
        format!("{t:.2}")
    } else {
        "-".into()
    }
}

/// The settings and the wall time of a `campaign.csv`'s first line.
fn parse_settings_line(line: &str) -> Result<(CampaignSettings, f64), String> {
    let rest = line
        .strip_prefix("# campaign ")
        .ok_or("not a campaign file (no `# campaign` settings line)")?;
    let mut s = CampaignSettings {
        first_seed: 0,
        count: 0,
        shard: Shard::default(),
        faults: false,
        duration_s: f64::NAN,
        // (Files written before the key existed were all filtered campaigns.)
        filter: true,
    };
    let mut wall = 0.0;
    let mut seen = 0;
    for pair in rest.split_whitespace() {
        let (key, value) = pair
            .split_once('=')
            .ok_or_else(|| format!("{pair:?} is not key=value"))?;
        let bad = || format!("{key}={value:?}");
        match key {
            "first_seed" => s.first_seed = value.parse().map_err(|_| bad())?,
            "count" => s.count = value.parse().map_err(|_| bad())?,
            "shard" => s.shard = value.parse()?,
            "faults" => s.faults = value.parse().map_err(|_| bad())?,
            "duration_s" => s.duration_s = value.parse().map_err(|_| bad())?,
            "wall_time_s" => wall = value.parse().map_err(|_| bad())?,
            "filter" => {
                s.filter = value.parse().map_err(|_| bad())?;
                continue;
            }
            _ => return Err(format!("unknown key {key:?}")),
        }
        seen += 1;
    }
    if seen != 6 {
        return Err(
            "want first_seed, count, shard, faults, duration_s, wall_time_s (and filter)".into(),
        );
    }
    Ok((s, wall))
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
    fn a_seed_picks_its_fault_and_the_faults_cover_every_kind() {
        let specs: Vec<EpisodeSpec> = (0..81)
            .map(|s| EpisodeSpec::of_seed(s).with_seeded_fault(10.0))
            .collect();
        assert_eq!(specs.iter().filter(|s| s.fault.is_none()).count(), 9);
        for name in Fault::NAMES {
            let of: Vec<_> = specs
                .iter()
                .filter(|s| s.fault.is_some_and(|f| f.name() == name))
                .collect();
            assert_eq!(of.len(), 9, "{name}");
            for s in of {
                let f = s.fault.unwrap();
                assert!(f.validate().is_ok(), "{f:?}");
                let (start, end) = f.window();
                assert!((2.5..4.5).contains(&start), "{f:?}");
                assert!(end > start, "{f:?}");
            }
        }
        // The estimator's faults come with the estimator; the others keep the seed's state.
        for s in &specs {
            if let Some(f) = s.fault
                && [
                    "stereo_dropout",
                    "imu_gap",
                    "accel_bias_jump",
                    "timestamp_jitter",
                ]
                .contains(&f.name())
            {
                assert_eq!(s.state, StateSource::Vio);
            }
        }
        assert_eq!(
            EpisodeSpec::of_seed(30).with_seeded_fault(10.0),
            EpisodeSpec::of_seed(30).with_seeded_fault(10.0)
        );
    }

    #[test]
    fn shards_split_the_seeds_and_bad_shards_are_refused() {
        let settings = |shard| CampaignSettings {
            first_seed: 5,
            count: 10,
            shard,
            faults: false,
            duration_s: 1.0,
            filter: true,
        };
        let mut all: Vec<u64> = (0..3)
            .flat_map(|i| settings(Shard { index: i, count: 3 }).seeds())
            .collect();
        assert_eq!(
            settings(Shard { index: 1, count: 3 }).seeds(),
            vec![6, 9, 12]
        );
        all.sort_unstable();
        assert_eq!(all, (5..15).collect::<Vec<_>>());
        assert_eq!("2/4".parse::<Shard>(), Ok(Shard { index: 2, count: 4 }));
        for bad in ["4/4", "1/0", "x/2", "3", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn shards_merge_into_the_campaign_and_the_summary_names_seeds() {
        let settings = |index| CampaignSettings {
            first_seed: 4,
            count: 3,
            shard: Shard { index, count: 2 },
            faults: true,
            duration_s: 0.5,
            filter: true,
        };
        // Shard 0 flies seeds 4 and 6, shard 1 seed 5.
        let shard0 = Campaign::run(
            &settings(0),
            &FlightSettings::default(),
            &PerceptionSettings::default(),
            |_| {},
        );
        let shard1 = Campaign::run(
            &settings(1),
            &FlightSettings::default(),
            &PerceptionSettings::default(),
            |_| {},
        );
        assert_eq!(shard0.rows.len(), 2);
        assert_eq!(shard1.rows.len(), 1);
        let parts = [
            ("a".to_owned(), shard0.csv()),
            ("b".to_owned(), shard1.csv()),
        ];
        let merged = Campaign::merge(&parts).unwrap();
        assert_eq!(
            merged.rows.iter().map(|r| r.seed).collect::<Vec<_>>(),
            vec![4, 5, 6]
        );
        assert!(merged.missing.is_empty() && merged.failed.is_empty());
        // Every row read back as it was written (the CSV's rounding aside).
        for row in &merged.rows {
            let flown = shard0
                .rows
                .iter()
                .chain(&shard1.rows)
                .find(|r| r.seed == row.seed);
            assert_eq!(flown.map(EpisodeRow::csv_line), Some(row.csv_line()));
        }
        let md = merged.markdown();
        assert!(
            md.contains("3 episodes (seeds 4 to 6, with faults)"),
            "{md}"
        );
        // One shard alone: the other's seed is missing; one twice: refused.
        let half = Campaign::merge(&parts[..1]).unwrap();
        assert_eq!(half.missing, vec![5]);
        assert!(half.markdown().contains("missing seeds: [5]"));
        let twice = [parts[0].clone(), parts[0].clone()];
        assert!(
            Campaign::merge(&twice)
                .unwrap_err()
                .to_string()
                .contains("seed 4 is in two")
        );
        // Another campaign's shard, a cut row, a bad number: errors naming file and line.
        let other = shard1.csv().replace("count=3", "count=4");
        let err = Campaign::merge(&[parts[0].clone(), ("c".into(), other)]).unwrap_err();
        assert!(err.to_string().contains("campaign file c: line 1"), "{err}");
        // A raw operator's shard is another campaign; a file from before the `filter` key
        // is a filtered one.
        let raw = shard1.csv().replace("filter=true", "filter=false");
        let err = Campaign::merge(&[parts[0].clone(), ("r".into(), raw.clone())]).unwrap_err();
        assert!(err.to_string().contains("campaign file r: line 1"), "{err}");
        let raw_md = Campaign::merge(&[("r".into(), raw)]).unwrap().markdown();
        assert!(raw_md.contains("the raw operator: no filter"), "{raw_md}");
        let old = shard1.csv().replace(" filter=true", "");
        assert!(Campaign::merge(&[parts[0].clone(), ("o".into(), old)]).is_ok());
        let cut = format!("{}4,true\n", parts[1].1);
        let err = Campaign::merge(&[("d".into(), cut)]).unwrap_err();
        assert!(
            err.to_string()
                .contains("campaign file d: line 4: 2 columns"),
            "{err}"
        );
        let bad = parts[1]
            .1
            .replacen(",random,", ",nobody,", 1)
            .replacen(",straight,", ",nobody,", 1)
            .replacen(",aggressive,", ",nobody,", 1);
        let err = Campaign::merge(&[("e".into(), bad)]).unwrap_err();
        assert!(err.to_string().contains("column 3 (operator)"), "{err}");
        assert!(Campaign::merge(&[("f".into(), String::new())]).is_err());
        assert!(Campaign::merge(&[]).is_err());
    }

    #[test]
    fn the_summary_counts_collisions_and_failures_by_seed() {
        let spec = EpisodeSpec::of_seed(4);
        let episode = fly_episode(
            &spec,
            &FlightSettings::default(),
            &PerceptionSettings::default(),
            0.5,
        )
        .unwrap_or_else(|e| {
            panic!("{e}");
        });
        let row = episode.row();
        let collided = EpisodeRow {
            seed: 5,
            collision_steps: 3,
            ..row.clone()
        };
        let campaign = Campaign {
            settings: CampaignSettings {
                first_seed: 4,
                count: 3,
                shard: Shard::default(),
                faults: false,
                duration_s: 0.5,
                filter: true,
            },
            rows: vec![row, collided],
            failed: vec!["seed 6: broken".into()],
            missing: Vec::new(),
            wall_time_s: 1.0,
        };
        assert_eq!(campaign.collided_seeds(), vec![5]);
        let md = campaign.markdown();
        assert!(md.contains("3 episodes (seeds 4 to 6)"), "{md}");
        assert!(md.contains("with true collisions: 1 [5]"), "{md}");
        assert!(md.contains("failed: seed 6: broken"), "{md}");
        // The settings line, the header, two rows, the failure.
        let csv = campaign.csv();
        assert_eq!(csv.lines().count(), 5);
        // The failure is read back, and its seed is not missing.
        let merged = Campaign::merge(&[("x".into(), csv)]).unwrap();
        assert_eq!(merged.failed, vec!["seed 6: broken".to_owned()]);
        assert!(merged.missing.is_empty());
    }
}
