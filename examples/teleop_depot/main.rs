//! The main job: fly a simulated world with the perceptive safety filter and write what
//! happened.
//!
//! ```text
//! cargo run --release --example teleop_depot                      # the depot, scripted operator
//! cargo run --release --example teleop_depot -- --world forest --seed 2 --out out/forest
//! cargo run --release --example teleop_depot -- --no-filter       # the raw teleop input
//! cargo run --release --example teleop_depot -- --table1          # the paper's Table I protocol
//! cargo run --release --example teleop_depot -- --operator keyboard  # fly it yourself
//! ```
//!
//! `--help` describes every option, with its units and default.
//!
//! Writes to the out folder: `ticks.csv` (every filter tick), `summary.json` (with the
//! settings flown), the figures as PNG and SVG: `fig6_h_du` (h − d and ‖δu‖ over time),
//! `fig7_top_down` (the trajectory, teleop references in red, filtered ones in blue, over the
//! map at flight height), `fig3_tesdf_slice` (occupancy and TESDF slice, with a colour bar in
//! metres), and `map.ply` (the map's surface mesh); with `--state slam` also
//! `global_keyframes.tum` and `loop_closures.csv` (the loop-corrected keyframes and the
//! accepted closures). `--table1` writes one sub-folder per
//! trial, `table1.md` and `table1.png` / `table1.svg` (ours next to the paper's).

// A command-line program: it prints its results.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use clap::{ArgAction, Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use nalgebra::{Isometry3, Translation3};
use sim_sensors::{World, worlds};
use teleop_safety::{FilterModel, MappedPerception, PerceptionSettings, PipelineSettings};
use teleop_sim::campaign::{Campaign, CampaignSettings, Shard};
use teleop_sim::scenario::{ScriptSettings, through_obstacles};
use teleop_sim::{
    Flight, FlightReport, FlightSettings, KeyboardLink, Operator, RandomOperator, ReplayOperator,
    StateSource, VioSourceSettings, record, table1,
};

mod terminal;

/// Fly a simulated world with the perceptive safety filter and write what happened.
///
/// The vehicle (an RMF-Owl under a PX4-style controller) flies the operator's references
/// through the on-board safety pipeline: the VIO state, the depth camera's occupancy map and
/// its TESDF, and the certification of every reference. The summary (the paper's Table I
/// metrics and the ground truth's) goes to stdout; the records and figures to `--out`.
/// Set RUST_LOG (e.g. RUST_LOG=info) for more of the libraries' messages; warnings are shown.
#[derive(Clone, Debug, Parser)]
#[command(version)]
struct Options {
    /// The world: depot, forest, bridge, or a scene file (JSON).
    #[arg(long, default_value = "depot", value_name = "NAME|FILE")]
    world: String,
    /// Seed of the operator's script, the sensors' noise and the feature tracker; the same
    /// seed gives the same flight [default: 1, or the configuration's].
    #[arg(long)]
    seed: Option<u64>,
    /// Where the state comes from: vio-images (the VIO of vio-core on rendered stereo images
    /// through its image frontend, on its own thread, its answer one stereo frame late: the
    /// paper's chain), slam (vio-images with loop closure beside it: the filter flies on the
    /// odometry, the loop-corrected keyframes and closures are written as
    /// global_keyframes.tum and loop_closures.csv), vio (the same estimator on simulated
    /// stereo feature tracks, inline; cheaper) or ground-truth (the true state) [default:
    /// vio-images; vio under --table1 and --long-flight, whose documented figures are flown
    /// with it].
    #[arg(long, value_parser = parse_state, value_name = "vio-images|slam|vio|ground-truth")]
    state: Option<StateSource>,
    /// How references are certified: trajectory (each by the flight it causes, at every
    /// controller tick; the default), lookahead (the 6-state look-ahead CBF QP at every tick)
    /// or paper (the paper's 3-state CBF QP at 6 Hz; the default under --table1).
    #[arg(long, value_enum)]
    model: Option<Model>,
    /// The paper's position model at this rate, Hz (60 divided by a whole number).
    #[arg(long, value_parser = parse_positive, value_name = "HZ")]
    filter_rate: Option<f64>,
    /// Simulated seconds to fly [default: as long as the script needs, at most 60 s; 20 s an
    /// episode under --campaign; 10 minutes for the keyboard].
    #[arg(long = "duration", value_parser = parse_positive, value_name = "S")]
    duration_s: Option<f64>,
    /// Fly the operator's references unfiltered (the filter still counts in the shadow);
    /// under --campaign, in every episode (the raw operator's campaign).
    #[arg(long = "no-filter", action = ArgAction::SetFalse)]
    filter: bool,
    /// The paper's Table I protocol: three worlds, three trials, the filter off and on; one
    /// sub-folder a trial and table1.md.
    #[arg(long, conflicts_with = "campaign")]
    table1: bool,
    /// N seeded episodes in random clutter worlds (seeds --seed onwards) on all cores:
    /// campaign.csv and campaign.md; exits non-zero if any episode touched the geometry.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..), value_name = "N")]
    campaign: Option<u64>,
    /// Under --campaign: fly only part I of N of the episodes (the seeds whose offset from
    /// --seed is I modulo N), for a batch system to spread a campaign over machines (a Slurm
    /// array job: --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT); join the parts with
    /// --merge [default: 0/1, all].
    #[arg(long, requires = "campaign", value_name = "I/N")]
    shard: Option<Shard>,
    /// Under --campaign: each episode with the fault its seed picks (in eight of nine: depth
    /// or stereo drop-out, IMU gap, accelerometer bias jump, stale map, bad depth pixels,
    /// timestamp jitter, bad operator references; see docs/reliability.md).
    #[arg(long, requires = "campaign")]
    faults: bool,
    /// Join the campaign.csv of each DIR (the shards of one campaign) into --out's
    /// campaign.csv and campaign.md; exits non-zero if a seed is missing or collided.
    #[arg(long, num_args = 1.., value_name = "DIR", conflicts_with_all = ["campaign", "table1"])]
    merge: Option<Vec<PathBuf>>,
    /// A long flight of M minutes with a seeded random operator (a new reference up to 3 m
    /// away every 2 s), in 10 s parts: long_flight.csv gives, after each part, the process's
    /// resident size, the map's observed volume and memory, the field's blocks and the wall
    /// time per controller tick, to show that memory follows the map and the tick's time does
    /// not grow; exits non-zero on a collision.
    #[arg(long, value_parser = parse_positive, value_name = "M", conflicts_with_all = ["campaign", "table1", "merge"])]
    long_flight: Option<f64>,
    /// Where the references come from: scripted (the paper's script through the obstacles),
    /// random (a seeded random walk), keyboard (you, from this terminal; the keys are in the
    /// README), a CSV file of `t_s,x,y,z[,yaw]` lines, or a recorded flight's ticks.csv
    /// (its operator's references flown again).
    #[arg(
        long,
        default_value = "scripted",
        value_name = "scripted|random|keyboard|FILE"
    )]
    operator: String,
    /// Scale of the depth images, in (0, 1] (1 = 640 x 480) [default: the configuration's].
    #[arg(long, value_parser = parse_camera_scale, value_name = "F")]
    camera_scale: Option<f64>,
    /// Read the settings from this TOML file: tables [flight] (vehicle, rates, sensors, the
    /// on-board pipeline), [perception] (map, field) and [vio] (the estimator of --state vio
    /// under [vio.features], that of vio-images and its image frontend under [vio.images]).
    /// Any key may be left out: it keeps its default; an unknown key or a bad value is an
    /// error naming it. The options above apply on top.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Print the effective configuration (TOML: the defaults, --config and the options
    /// applied) and exit. The flight sets some keys from its own: the vehicle, controller,
    /// body box and identification lag of the pipeline's prediction, the sensors' seeds and
    /// the start.
    #[arg(long)]
    print_config: bool,
    /// The settings read from --config (or the defaults).
    #[arg(skip)]
    base: Config,
    /// The folder for the outputs (created if missing).
    #[arg(long, default_value = "teleop_out", value_name = "DIR")]
    out: PathBuf,
}

/// The settings a flight is made of, as data (`--config`, `--print-config`, and the
/// `settings` of `summary.json`): the simulated flight (vehicle, rates, sensors, the on-board
/// pipeline), the on-board perception (map and field) and the on-board VIO (its estimator,
/// and its image frontend for `--state vio-images`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Config {
    flight: FlightSettings,
    perception: PerceptionSettings,
    vio: VioSourceSettings,
}

impl Config {
    /// The settings of a TOML file.
    fn read(path: &std::path::Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// `--model`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Model {
    /// Each reference certified by the flight it causes.
    Trajectory,
    /// The 6-state look-ahead CBF QP at every tick.
    Lookahead,
    /// The paper's 3-state CBF QP at 6 Hz.
    Paper,
}

fn parse_state(v: &str) -> Result<StateSource, String> {
    StateSource::from_name(v).ok_or_else(|| "expected vio, vio-images, slam or ground-truth".into())
}

fn parse_positive(v: &str) -> Result<f64, String> {
    v.parse::<f64>()
        .ok()
        .filter(|x| x.is_finite() && *x > 0.0)
        .ok_or_else(|| "expected a positive number".into())
}

fn parse_camera_scale(v: &str) -> Result<f64, String> {
    parse_positive(v)
        .ok()
        .filter(|f| *f <= 1.0)
        .ok_or_else(|| "expected a number in (0, 1]".into())
}

/// The longest keyboard flight without `--duration`, s (the person ends it with Esc).
const KEYBOARD_MAX_S: f64 = 600.0;

/// The live keyboard operator on this terminal, and the key table.
fn keyboard_operator(
    start: &nalgebra::Point3<f64>,
) -> Result<teleop_sim::KeyboardOperator<terminal::TerminalKeys>, teleop_sim::KeyboardError> {
    let keys = terminal::TerminalKeys::open()?;
    // Raw mode from here: lines end in "\r\n".
    eprint!(
        "keyboard: arrows or W/A/S/D move, R/F or PgUp/PgDn climb and sink, Q/E turn, \
         space holds, +/- change the speed, Esc (or Ctrl-C, X) ends the flight\r\n"
    );
    if !keys.reports_releases() {
        eprint!(
            "keyboard: this terminal reports no key releases: a key moves until shortly after \
             its last auto-repeat\r\n"
        );
    }
    let start = teleop_sim::Reference {
        position_w: start.coords,
        yaw_rad: 0.0,
    };
    teleop_sim::KeyboardOperator::new(teleop_sim::KeyboardSettings::default(), start, keys)
}

fn load_world(name: &str) -> Result<World, String> {
    match name {
        "depot" => Ok(worlds::depot()),
        "forest" => Ok(worlds::forest()),
        "bridge" => Ok(worlds::bridge()),
        path => World::load_scene(path).map_err(|e| format!("--world {path}: {e}")),
    }
}

/// The flight settings for the options: every reference certified by its flight at every
/// controller tick (the default), the 6-state look-ahead QP at every tick, or the paper's
/// position model at 6 Hz (the default under `--table1`) or at the `--filter-rate` given.
fn flight_settings(o: &Options) -> FlightSettings {
    let base = o.base.flight.clone();
    // The options say the model when they are given; else the configuration does.
    let (filter_model, filter_rate_hz) = match (o.filter_rate, o.model, o.table1) {
        (Some(hz), _, _) => (FilterModel::Position, hz),
        (_, Some(Model::Paper), _) | (_, None, true) => (FilterModel::Position, 6.0),
        (_, Some(Model::Lookahead), _) => (FilterModel::LOOKAHEAD, base.filter_rate_hz),
        (_, Some(Model::Trajectory), _) => (FilterModel::Trajectory, base.filter_rate_hz),
        (_, None, false) => (base.pipeline.filter_model, base.filter_rate_hz),
    };
    let seed = o.seed();
    let mut depth_camera = base.depth_camera.clone();
    if let Some(scale) = o.camera_scale {
        depth_camera.camera = depth_camera.camera.scaled(scale);
    }
    depth_camera.depth.seed = seed;
    FlightSettings {
        filter_rate_hz,
        depth_camera,
        pipeline: PipelineSettings {
            filter_model,
            filter: if o.filter { base.pipeline.filter } else { None },
            ..base.pipeline.clone()
        },
        start_w: worlds::START_POINT.coords,
        seed,
        ..base
    }
}

impl Options {
    /// The state source: the option's, else the image VIO (the feature VIO under --table1 and
    /// --long-flight).
    fn state(&self) -> StateSource {
        self.state
            .unwrap_or(if self.table1 || self.long_flight.is_some() {
                StateSource::Vio
            } else {
                StateSource::VioImages
            })
    }

    /// The seed: the option's, else the configuration's.
    fn seed(&self) -> u64 {
        self.seed.unwrap_or(self.base.flight.seed)
    }

    /// The effective configuration: the settings flown, and the perception's.
    fn config(&self) -> Config {
        Config {
            flight: flight_settings(self),
            perception: self.base.perception.clone(),
            vio: self.base.vio,
        }
    }
}

struct Trial {
    report: FlightReport,
    frames: usize,
    /// Barrier evaluations on a pending (out-of-date, read as unknown) block of the field.
    pending_reads: u64,
    /// The farthest barrier evaluation from the camera of the last field update, m.
    farthest_read_m: f64,
}

fn fly(o: &Options, world: &World, label: &str) -> Result<Trial, Box<dyn std::error::Error>> {
    let start = worlds::START_POINT;
    // With the keyboard operator: its link to the flight (quit, status line).
    let mut link: Option<KeyboardLink> = None;
    let (mut operator, script_s): (Box<dyn Operator>, f64) = match o.operator.as_str() {
        "scripted" => {
            let (op, t) = through_obstacles(world, &start, o.seed(), &ScriptSettings::default());
            // The reference waits for the vehicle (it leads by 1 m): allow for half speed.
            (Box::new(op), (2.0 * t + 5.0).min(60.0))
        }
        "random" => (Box::new(RandomOperator::new(o.seed(), 3.0, 2.0)), 30.0),
        "keyboard" => {
            let op = keyboard_operator(&start)?;
            link = Some(op.link());
            (Box::new(op), KEYBOARD_MAX_S)
        }
        path => {
            let op = ReplayOperator::from_file(path)?;
            let t = op.duration_s() + 3.0;
            (Box::new(op), t)
        }
    };
    let duration = o.duration_s.unwrap_or(script_s);
    let mut perception = MappedPerception::new(&start.coords, o.base.perception.clone())?;
    // A person flying sees the operator's status line instead of the progress bar; the bar
    // is hidden too when stderr is not a terminal.
    let bar = if link.is_some() {
        ProgressBar::hidden()
    } else {
        progress_bar(
            100,
            &format!("{label} {{bar:30}} {{percent:>3}} % of {duration:.0} s, {{elapsed}}"),
        )
    };
    let flight_bar = bar.clone();
    let mut flight = Flight::new(world, flight_settings(o))?.with_progress(move |f| {
        flight_bar.set_position((f * 100.0).round() as u64);
    });
    let take_off = Isometry3::from_parts(Translation3::from(start.coords), Default::default());
    let mut estimator = o.state().estimator_with(take_off, &o.base.vio)?;
    let report = match &link {
        Some(link) => teleop_sim::fly_live(
            &mut flight,
            operator.as_mut(),
            link,
            &mut perception,
            estimator.as_mut(),
            duration,
            teleop_sim::live_run_s(&flight_settings(o)),
        )?,
        None => flight.run_with(
            operator.as_mut(),
            &mut perception,
            estimator.as_mut(),
            duration,
        )?,
    };
    // The terminal back to normal (a keyboard operator leaves raw mode) before printing.
    drop(operator);
    bar.finish_and_clear();
    let (pending_reads, farthest_read_m) =
        (perception.pending_reads(), perception.farthest_read_m());
    // The pictures show the whole map: the field brought up to date everywhere.
    perception.complete_field()?;
    let settings = serde_json::json!({
        "command_line": std::env::args().collect::<Vec<_>>(),
        "state": o.state().name(),
        "config": o.config(),
    });
    record::write_mapped_flight(&o.out, &report, &perception, start.z, Some(&settings))?;
    write_global_map(o, estimator.as_ref())?;
    Ok(Trial {
        report,
        frames: perception.frames(),
        pending_reads,
        farthest_read_m,
    })
}

fn print_summary(name: &str, trial: &Trial) {
    let s = &trial.report.summary;
    println!("{name}");
    println!("  distance flown d          {:8.2} m", s.distance_m);
    println!(
        "  unsafe teleop refs N_c    {:8}",
        s.unsafe_teleop_references
    );
    println!(
        "  unsafe applied refs N_c   {:8}",
        s.unsafe_applied_references
    );
    println!(
        "  CBF violations teleop / applied {} / {}",
        s.unsafe_teleop_ticks, s.unsafe_applied_ticks
    );
    println!("  h_min (mapped TESDF)      {:8.3} m", s.h_min_m);
    println!("  mean |du|                 {:8.3} m", s.mean_correction_m);
    println!(
        "  floor of mean |du|        {:8.3} m (what the operator's references asked of any filter)",
        s.correction_floor_m
    );
    println!(
        "  mean |du|, reference safe {:8.3} m ({:.0} % of the ticks)",
        s.mean_correction_safe_teleop_m,
        100.0 * trial.report.safe_teleop_share()
    );
    println!(
        "  untouched in free space   {:8} of {} ticks ({:.1} %)",
        s.free_space_untouched_ticks,
        s.free_space_ticks,
        100.0 * s.transparency()
    );
    println!("  fail-safe ticks           {:8}", s.fail_safe_ticks);
    println!(
        "  true clearance (min)      {:8.3} m",
        s.min_clearance_bound_m
    );
    println!("  collisions (steps)        {:8}", s.collision_steps);
    println!(
        "  state error rms / max     {:8.3} / {:.3} m",
        s.position_error_rms_m, s.position_error_max_m
    );
    println!(
        "  real-time factor          {:8.2} ({} depth frames, {:.1} s simulated in {:.1} s)",
        trial.report.real_time_factor(),
        trial.frames,
        trial.report.sim_time_s,
        trial.report.wall_time_s
    );
    println!(
        "  field reads: farthest     {:8.2} m from the camera, {} on pending blocks",
        trial.farthest_read_m, trial.pending_reads
    );
}

/// The paper's protocol: three worlds, three trials each (seeds 1-3), filter on and off.
fn table1(o: &Options) -> Result<(), Box<dyn std::error::Error>> {
    let mut trials = Vec::new();
    for world_name in table1::WORLDS {
        let world = load_world(world_name)?;
        for seed in table1::SEEDS {
            let mut results = Vec::new();
            for filter in [false, true] {
                let kind = if filter { "filtered" } else { "raw" };
                let trial_o = Options {
                    seed: Some(seed),
                    filter,
                    out: o.out.join(format!("{world_name}_{seed}_{kind}")),
                    ..o.clone()
                };
                results.push(fly(
                    &trial_o,
                    &world,
                    &format!("{world_name} #{seed} {kind}"),
                )?);
            }
            let (filtered, raw) = (results.remove(1), results.remove(0));
            trials.push(table1::Trial {
                world: world_name.to_string(),
                seed,
                raw: raw.report,
                filtered: filtered.report,
                farthest_read_m: filtered.farthest_read_m,
                pending_reads: filtered.pending_reads,
            });
        }
    }
    let md = table1::markdown(&trials);
    std::fs::create_dir_all(&o.out)?;
    std::fs::write(o.out.join("table1.md"), &md)?;
    let chart = teleop_sim::figures::Table1Chart { trials: &trials };
    chart.write(o.out.join("table1.png"))?;
    chart.write(o.out.join("table1.svg"))?;
    println!("{md}");
    Ok(())
}

/// `--campaign N`: N seeded episodes (seeds `--seed` .. `--seed + N`, those of `--shard`) on
/// all cores, one CSV row each (`campaign.csv`) and a summary with the worst cases by seed
/// (`campaign.md`); an episode is flown again alone by its seed with `--campaign 1 --seed S`.
fn campaign(o: &Options, n: u64) -> Result<(), Box<dyn std::error::Error>> {
    std::fs::create_dir_all(&o.out)?;
    if o.seed().checked_add(n - 1).is_none() {
        return Err(format!(
            "--seed {} --campaign {n}: the seeds run past {}",
            o.seed(),
            u64::MAX
        )
        .into());
    }
    let settings = CampaignSettings {
        first_seed: o.seed(),
        count: n,
        shard: o.shard.unwrap_or_default(),
        faults: o.faults,
        duration_s: o.duration_s.unwrap_or(20.0),
        filter: o.filter,
    };
    let bar = progress_bar(
        settings.seeds().len() as u64,
        "campaign {bar:30} {pos}/{len} episodes, {elapsed}, about {eta} left",
    );
    let campaign = Campaign::run(&settings, &flight_settings(o), &o.base.perception, |_| {
        bar.inc(1)
    });
    bar.finish_and_clear();
    write_campaign(o, &campaign)
}

/// `--merge DIR...`: the shards' `campaign.csv` joined.
fn merge(o: &Options, dirs: &[PathBuf]) -> Result<(), Box<dyn std::error::Error>> {
    let mut parts = Vec::new();
    for d in dirs {
        let path = d.join("campaign.csv");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        parts.push((path.display().to_string(), text));
    }
    let campaign = Campaign::merge(&parts)?;
    std::fs::create_dir_all(&o.out)?;
    write_campaign(o, &campaign)
}

/// `campaign.csv` and `campaign.md` in `--out`, the summary printed; an error when an
/// episode collided, failed to run, or is missing.
fn write_campaign(o: &Options, campaign: &Campaign) -> Result<(), Box<dyn std::error::Error>> {
    std::fs::write(o.out.join("campaign.csv"), campaign.csv())?;
    let md = campaign.markdown();
    std::fs::write(o.out.join("campaign.md"), &md)?;
    println!("{md}");
    let collisions = campaign.collided_seeds();
    if collisions.is_empty() && campaign.failed.is_empty() && campaign.missing.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "{} episodes collided, {} failed to run, {} missing",
            collisions.len(),
            campaign.failed.len(),
            campaign.missing.len()
        )
        .into())
    }
}

/// `--long-flight M`: M minutes in 10 s parts, one row of `long_flight.csv` a part.
fn long_flight(o: &Options, world: &World, minutes: f64) -> Result<(), Box<dyn std::error::Error>> {
    const PART_S: f64 = 10.0;
    std::fs::create_dir_all(&o.out)?;
    let start = worlds::START_POINT;
    let mut operator = RandomOperator::new(o.seed(), 3.0, 2.0);
    let mut perception = MappedPerception::new(&start.coords, o.base.perception.clone())?;
    let settings = flight_settings(o);
    let ticks_per_part = (PART_S * settings.control_rate_hz).round();
    let mut flight = Flight::new(world, settings)?;
    let take_off = Isometry3::from_parts(Translation3::from(start.coords), Default::default());
    let mut estimator = o.state().estimator_with(take_off, &o.base.vio)?;
    let parts = (minutes * 60.0 / PART_S).ceil().max(1.0) as u64;
    let bar = progress_bar(
        parts,
        "long flight {bar:30} {pos}/{len} parts of 10 s, {elapsed}, about {eta} left",
    );
    let mut csv = String::from(
        "t_s,wall_s,ms_per_tick,rss_mib,map_observed_m3,map_mib,field_blocks,distance_m,collision_steps,fail_safe_ticks\n",
    );
    let (mut distance, mut collisions, mut wall) = (0.0, 0, 0.0);
    for k in 1..=parts {
        let report = flight.run_with(&mut operator, &mut perception, estimator.as_mut(), PART_S)?;
        let s = &report.summary;
        distance += s.distance_m;
        collisions += s.collision_steps;
        wall += report.wall_time_s;
        let map = perception.map();
        let voxel = map.settings().resolution_m;
        let _ = writeln!(
            csv,
            "{:.0},{:.2},{:.3},{:.1},{:.1},{:.2},{},{:.2},{},{}",
            k as f64 * PART_S,
            wall,
            1e3 * report.wall_time_s / ticks_per_part,
            resident_mib(),
            map.observed_voxel_count() as f64 * voxel.powi(3),
            map.memory_bytes() as f64 / (1024.0 * 1024.0),
            perception.field().stored_blocks(),
            s.distance_m,
            s.collision_steps,
            s.fail_safe_ticks,
        );
        bar.inc(1);
    }
    bar.finish_and_clear();
    std::fs::write(o.out.join("long_flight.csv"), &csv)?;
    print!("{csv}");
    write_global_map(o, estimator.as_ref())?;
    println!(
        "{:.0} s flown, {distance:.0} m, {collisions} collision steps, {wall:.0} s wall time; \
         long_flight.csv in {}",
        parts as f64 * PART_S,
        o.out.display()
    );
    if collisions > 0 {
        return Err(format!("{collisions} collision steps").into());
    }
    Ok(())
}

/// With `--state slam`: the loop-corrected keyframes and the closures into the out folder.
fn write_global_map(
    o: &Options,
    estimator: &dyn teleop_safety::StateEstimator,
) -> Result<(), Box<dyn std::error::Error>> {
    if let Some(map) = estimator.global_map() {
        record::write_global_map(&o.out, map)?;
        println!(
            "{} loop closures over {} keyframes: global_keyframes.tum, loop_closures.csv",
            map.closures.len(),
            map.keyframes.len()
        );
    }
    Ok(())
}

/// The process's resident set size, MiB (`VmRSS` of `/proc/self/status`; NaN where there is
/// none, off Linux).
fn resident_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|status| {
            status
                .lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

/// A progress bar on stderr with `template` (indicatif's), drawn only when stderr is a
/// terminal.
fn progress_bar(len: u64, template: &str) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
    if let Ok(style) = ProgressStyle::with_template(template) {
        bar.set_style(style);
    }
    bar
}

fn main() -> ExitCode {
    // --help and --version exit 0; a bad option exits 2 with a message that names it.
    let mut o = Options::parse();
    // The libraries log through `log` (skipped dataset rows, estimator restarts): warnings
    // and worse by default, RUST_LOG for more; only errors while a person flies (the
    // terminal is in raw mode and shows the status line).
    let quiet = if o.operator == "keyboard" {
        "error"
    } else {
        "warn"
    };
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or(quiet)).init();
    if let Some(path) = &o.config {
        match Config::read(path) {
            Ok(config) => o.base = config,
            Err(e) => {
                eprintln!("error: --config {e}");
                return ExitCode::from(2);
            }
        }
    }
    if o.print_config {
        return match toml::to_string(&o.config()) {
            Ok(text) => {
                print!("{text}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let result = if let Some(n) = o.campaign {
        campaign(&o, n)
    } else if let Some(dirs) = &o.merge {
        merge(&o, dirs)
    } else if let Some(minutes) = o.long_flight {
        load_world(&o.world)
            .map_err(Into::into)
            .and_then(|world| long_flight(&o, &world, minutes))
    } else if o.table1 {
        table1(&o)
    } else {
        load_world(&o.world)
            .map_err(Into::into)
            .and_then(|world| fly(&o, &world, &o.world))
            .map(|trial| {
                print_summary(
                    &format!(
                        "{} (seed {}, filter {}), outputs in {}",
                        o.world,
                        o.seed(),
                        if o.filter { "on" } else { "off" },
                        o.out.display()
                    ),
                    &trial,
                );
            })
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;
    use clap::error::ErrorKind;

    fn parse(args: &[&str]) -> Result<Options, clap::Error> {
        Options::try_parse_from(std::iter::once("teleop_depot").chain(args.iter().copied()))
    }

    #[test]
    fn help_exits_zero_and_documents_every_option() {
        Options::command().debug_assert();
        let Err(help) = parse(&["--help"]) else {
            panic!("--help parsed as options");
        };
        assert_eq!(help.kind(), ErrorKind::DisplayHelp);
        assert_eq!(help.exit_code(), 0);
        let text = help.render().to_string();
        for option in Options::command().get_arguments() {
            let Some(long) = option.get_long() else {
                continue;
            };
            assert!(
                text.contains(&format!("--{long}")),
                "--{long} missing:\n{text}"
            );
            assert!(
                option.get_help().is_some_and(|h| !h.to_string().is_empty()),
                "--{long} has no help"
            );
        }
        // Units and defaults are shown.
        for shown in [
            "[default: depot]",
            "[default: 1,",
            "[default: teleop_out]",
            "Hz",
        ] {
            assert!(text.contains(shown), "`{shown}` missing:\n{text}");
        }
        let version = parse(&["--version"]).map(|_| ()).unwrap_err();
        assert_eq!(
            (version.kind(), version.exit_code()),
            (ErrorKind::DisplayVersion, 0)
        );
    }

    #[test]
    fn a_bad_value_exits_two_naming_the_option() {
        for (args, named) in [
            (&["--seed", "x"][..], "--seed"),
            (&["--state", "magic"][..], "--state"),
            (&["--duration=-3"][..], "--duration"),
            (&["--duration", "0"][..], "--duration"),
            (&["--camera-scale", "2"][..], "--camera-scale"),
            (&["--filter-rate", "0"][..], "--filter-rate"),
            (&["--filter-rate", "tick"][..], "--filter-rate"),
            (&["--campaign", "0"][..], "--campaign"),
            (&["--model", "fast"][..], "--model"),
            (&["--table1", "--campaign", "3"][..], "--campaign"),
            (&["--campaign", "3", "--shard", "3/3"][..], "--shard"),
            (&["--campaign", "3", "--shard", "x"][..], "--shard"),
            (&["--shard", "0/2"][..], "--campaign"),
            (&["--faults"][..], "--campaign"),
            (&["--merge", "a", "--campaign", "2"][..], "--merge"),
            (&["--frobnicate"][..], "--frobnicate"),
        ] {
            let e = parse(args).map(|_| ()).unwrap_err();
            assert_eq!(e.exit_code(), 2, "{args:?}");
            let message = e.render().to_string();
            assert!(message.contains(named), "{args:?}: {message}");
        }
    }

    #[test]
    fn the_defaults_are_the_main_job() {
        let o = parse(&[]).unwrap();
        assert_eq!(o.world, "depot");
        assert_eq!(o.state(), StateSource::VioImages);
        assert_eq!(parse(&["--table1"]).unwrap().state(), StateSource::Vio);
        assert_eq!(
            parse(&["--long-flight", "1"]).unwrap().state(),
            StateSource::Vio
        );
        assert!(o.filter && !o.table1 && o.campaign.is_none());
        assert_eq!(o.operator, "scripted");
        let s = flight_settings(&o);
        assert_eq!(s.pipeline.filter_model, FilterModel::Trajectory);
        assert!(s.pipeline.filter.is_some());
        let paper = flight_settings(&parse(&["--table1"]).unwrap());
        assert_eq!(paper.pipeline.filter_model, FilterModel::Position);
        assert!((paper.filter_rate_hz - 6.0).abs() < 1e-12);
        let raw = flight_settings(&parse(&["--no-filter", "--filter-rate", "12"]).unwrap());
        assert!(raw.pipeline.filter.is_none());
        assert!((raw.filter_rate_hz - 12.0).abs() < 1e-12);
        let o = parse(&["--state", "ground-truth", "--camera-scale", "0.5"]).unwrap();
        assert_eq!(o.state(), StateSource::GroundTruth);
        assert_eq!(flight_settings(&o).depth_camera.camera.width, 320);
    }

    #[test]
    fn the_printed_configuration_reads_back_as_the_one_flown() {
        for args in [
            &[][..],
            &["--table1", "--seed", "7", "--camera-scale", "0.5"][..],
            &["--no-filter", "--model", "lookahead"][..],
        ] {
            let o = parse(args).unwrap();
            let text = toml::to_string(&o.config()).unwrap();
            let back: Config = toml::from_str(&text).unwrap();
            assert_eq!(back, o.config(), "{text}");
            // And flown from the file, with no options, it is the same flight's settings.
            let mut again = parse(&[]).unwrap();
            again.base = back;
            again.table1 = o.table1;
            assert_eq!(flight_settings(&again), flight_settings(&o));
        }
        // The keys that may be `None` read back as written ("off").
        let mut off = parse(&[]).unwrap();
        off.base.flight.pipeline.settle_margin_m = None;
        off.filter = false;
        let text = toml::to_string(&off.config()).unwrap();
        assert!(text.contains("settle_margin_m = \"off\""), "{text}");
        assert_eq!(toml::from_str::<Config>(&text).unwrap(), off.config());
        // A partial vehicle keeps the rest of the RMF-Owl.
        let c: Config = toml::from_str("[flight.vehicle]\nmass_kg = 2.0\n").unwrap();
        assert!((c.flight.vehicle.mass_kg - 2.0).abs() < 1e-15);
        assert_eq!(
            c.flight.vehicle.body_box_m,
            FlightSettings::default().vehicle.body_box_m
        );
        // The defaults of the file are the defaults of the code.
        let defaults: Config = toml::from_str("").unwrap();
        assert_eq!(defaults, Config::default());
        assert_eq!(defaults.flight, FlightSettings::default());
    }

    #[test]
    fn a_configuration_overrides_only_what_it_says_and_names_what_is_wrong() {
        let c: Config = toml::from_str(
            "[flight]\nseed = 5\n[flight.pipeline]\nmax_map_age_s = 0.25\n[perception]\nstart_free_radius_m = 1.0\n",
        )
        .unwrap();
        assert_eq!(c.flight.seed, 5);
        assert!((c.flight.pipeline.max_map_age_s - 0.25).abs() < 1e-15);
        assert!((c.perception.start_free_radius_m - 1.0).abs() < 1e-15);
        let defaults = FlightSettings::default();
        assert_eq!(c.flight.pipeline.filter, defaults.pipeline.filter);
        assert_eq!(c.flight.vehicle, defaults.vehicle);
        // The seed of the file is flown unless --seed says otherwise.
        let mut o = parse(&[]).unwrap();
        o.base = c.clone();
        assert_eq!(flight_settings(&o).seed, 5);
        o.seed = Some(9);
        assert_eq!(flight_settings(&o).seed, 9);
        // An unknown key is an error that names it.
        let e = toml::from_str::<Config>("[flight.pipeline]\nmax_map_age = 0.25\n").unwrap_err();
        assert!(e.to_string().contains("max_map_age"), "{e}");
        // A value out of range is an error that names it, before anything flies.
        let mut bad = parse(&[]).unwrap();
        bad.base = toml::from_str("[flight.depth_camera]\nrate_hz = -15.0\n").unwrap();
        let e = Flight::new(&worlds::depot(), flight_settings(&bad))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("depth_camera.rate_hz"), "{e}");
        // The VIO's settings too: read from the file, flown, and checked when it is made.
        let c: Config = toml::from_str("[vio.features]\nmax_keyframes = 7\n").unwrap();
        assert_eq!(c.vio.features.max_keyframes, 7);
        assert_eq!(c.vio.images, VioSourceSettings::default().images);
        let c: Config = toml::from_str("[vio.features]\npixel_sigma_px = -1.0\n").unwrap();
        let take_off = Isometry3::identity();
        let e = StateSource::Vio
            .estimator_with(take_off, &c.vio)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("pixel_sigma_px"), "{e}");
        let e = toml::from_str::<Config>("[vio.images.frontend]\nmax_feature = 10\n").unwrap_err();
        assert!(e.to_string().contains("max_feature"), "{e}");
    }
}
