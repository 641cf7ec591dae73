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
//! Options: `--world depot|forest|bridge|<scene.json>`, `--seed N`,
//! `--state vio|vio-images|ground-truth` (the VIO of `vio-core` on simulated stereo features,
//! the default; the same VIO on rendered stereo images through its image frontend, slower;
//! or the true state),
//! `--model trajectory|lookahead|paper` (`trajectory`, the default: every reference certified
//! at every controller tick by the flight it causes, passed untouched when that flight keeps
//! the vehicle in known free space; `lookahead`: the 6-state look-ahead CBF QP at every tick;
//! `paper`: the paper's 3-state CBF QP at 6 Hz, the default under `--table1`),
//! `--filter-rate <Hz>` (the paper's position model at that rate, any rate dividing 60 Hz),
//! `--duration S`, `--no-filter`, `--table1`,
//! `--operator scripted|random|keyboard|<references.csv>` (`keyboard`: a person flies it
//! from the terminal, paced to the wall clock, until Esc or for at most `--duration`, default
//! 10 minutes; the keys are in the README), `--camera-scale F` (depth image scale,
//! 1 = 640 x 480), `--out DIR` (default `teleop_out`).
//!
//! Writes to the out folder: `ticks.csv` (every filter tick), `summary.json`, `fig6_h_du.png`
//! (h − d and |δu| over time), `fig7_top_down.png` (the trajectory, teleop references in red,
//! filtered ones in blue, over the map at flight height), `fig3_tesdf_slice.png` (occupancy
//! and TESDF slice) and `map.ply` (the map's surface mesh). `--table1` writes one sub-folder
//! per trial and `table1.md`.

// A command-line program: it prints its results.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use nalgebra::{Isometry3, Translation3};
use sim_sensors::{World, worlds};
use teleop_safety::{FilterModel, MappedPerception, PerceptionSettings, PipelineSettings};
use teleop_sim::campaign::Campaign;
use teleop_sim::scenario::{ScriptSettings, through_obstacles};
use teleop_sim::{
    Flight, FlightReport, FlightSettings, KeyboardLink, Operator, RandomOperator, ReplayOperator,
    StateSource, record, table1,
};

mod terminal;

#[derive(Clone, Debug)]
struct Options {
    world: String,
    seed: u64,
    state: StateSource,
    /// `None`: every controller tick, or the paper's 6 Hz under `--table1`; `Some(None)`:
    /// every tick (`tick`); `Some(Some(hz))`: the paper's position model at `hz`.
    filter_rate: Option<Option<f64>>,
    /// `--model`: `trajectory`, `lookahead` or `paper`; `None`: trajectory, or the paper's
    /// under `--table1`.
    model: Option<String>,
    duration_s: Option<f64>,
    filter: bool,
    table1: bool,
    /// `--campaign N`: N seeded episodes in random worlds, in parallel.
    campaign: Option<usize>,
    operator: String,
    camera_scale: f64,
    out: PathBuf,
}

const USAGE: &str = "usage: teleop_depot [--world depot|forest|bridge|<scene.json>] [--seed N] \
[--state vio|vio-images|ground-truth] [--model trajectory|lookahead|paper] [--filter-rate tick|<Hz>] [--duration S] [--no-filter] [--table1] [--campaign N] \
[--operator scripted|random|keyboard|<references.csv>] [--camera-scale F] [--out DIR]";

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

fn parse(args: &[String]) -> Result<Options, String> {
    let mut o = Options {
        world: "depot".into(),
        seed: 1,
        state: StateSource::Vio,
        filter_rate: None,
        model: None,
        duration_s: None,
        filter: true,
        table1: false,
        campaign: None,
        operator: "scripted".into(),
        camera_scale: 1.0,
        out: PathBuf::from("teleop_out"),
    };
    let mut it = args.iter();
    while let Some(flag) = it.next() {
        let mut value = |name: &str| {
            it.next()
                .cloned()
                .ok_or_else(|| format!("{name} needs a value"))
        };
        let number = |name: &str, v: String| {
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x > 0.0)
                .ok_or_else(|| format!("{name}: expected a positive number, got `{v}`"))
        };
        match flag.as_str() {
            "--world" => o.world = value("--world")?,
            "--seed" => {
                let v = value("--seed")?;
                o.seed = v
                    .parse()
                    .map_err(|_| format!("--seed: expected a whole number, got `{v}`"))?;
            }
            "--state" => {
                let v = value("--state")?;
                o.state = StateSource::from_name(&v).ok_or_else(|| {
                    format!("--state: expected vio, vio-images or ground-truth, got `{v}`")
                })?;
            }
            "--filter-rate" => {
                let v = value("--filter-rate")?;
                o.filter_rate = Some(if v == "tick" {
                    None
                } else {
                    Some(number("--filter-rate", v)?)
                });
            }
            "--model" => {
                let v = value("--model")?;
                if !["trajectory", "lookahead", "paper"].contains(&v.as_str()) {
                    return Err(format!(
                        "--model: expected trajectory, lookahead or paper, got `{v}`"
                    ));
                }
                o.model = Some(v);
            }
            "--duration" => o.duration_s = Some(number("--duration", value("--duration")?)?),
            "--camera-scale" => {
                o.camera_scale = number("--camera-scale", value("--camera-scale")?)?;
                if o.camera_scale > 1.0 {
                    return Err("--camera-scale: at most 1".into());
                }
            }
            "--no-filter" => o.filter = false,
            "--table1" => o.table1 = true,
            "--campaign" => {
                let v = value("--campaign")?;
                o.campaign =
                    Some(v.parse::<usize>().ok().filter(|n| *n > 0).ok_or_else(|| {
                        format!("--campaign: expected a positive count, got `{v}`")
                    })?);
            }
            "--operator" => o.operator = value("--operator")?,
            "--out" => o.out = PathBuf::from(value("--out")?),
            "--help" | "-h" => return Err(USAGE.into()),
            other => return Err(format!("unknown option `{other}`\n{USAGE}")),
        }
    }
    Ok(o)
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
    let base = FlightSettings::default();
    let default_model = if o.table1 { "paper" } else { "trajectory" };
    let model = o.model.as_deref().unwrap_or(default_model);
    let (filter_model, filter_rate_hz) = match (o.filter_rate, model) {
        (Some(Some(hz)), _) => (FilterModel::Position, hz),
        (_, "paper") => (FilterModel::Position, 6.0),
        (_, "lookahead") => (FilterModel::LOOKAHEAD, base.filter_rate_hz),
        _ => (FilterModel::Trajectory, base.filter_rate_hz),
    };
    let mut depth_camera = base.depth_camera.clone();
    depth_camera.camera = depth_camera.camera.scaled(o.camera_scale);
    depth_camera.depth.seed = o.seed;
    FlightSettings {
        filter_rate_hz,
        depth_camera,
        pipeline: PipelineSettings {
            filter_model,
            filter: if o.filter { base.pipeline.filter } else { None },
            ..base.pipeline.clone()
        },
        start_w: worlds::START_POINT.coords,
        seed: o.seed,
        ..base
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
            let (op, t) = through_obstacles(world, &start, o.seed, &ScriptSettings::default());
            // The reference waits for the vehicle (it leads by 1 m): allow for half speed.
            (Box::new(op), (2.0 * t + 5.0).min(60.0))
        }
        "random" => (Box::new(RandomOperator::new(o.seed, 3.0, 2.0)), 30.0),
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
    let mut perception = MappedPerception::new(&start.coords, PerceptionSettings::default())?;
    let mut last_percent = None;
    let label = label.to_string();
    // A person flying sees the operator's status line instead of the progress bar.
    let live = link.is_some();
    let mut flight = Flight::new(world, flight_settings(o))?.with_progress(move |f| {
        let percent = (f * 100.0).round() as usize;
        if last_percent != Some(percent) && !live {
            last_percent = Some(percent);
            let bar = "#".repeat(percent / 5) + &".".repeat(20 - percent / 5);
            eprint!("\r{label} [{bar}] {percent:3}%");
            let _ = std::io::stderr().flush();
        }
    });
    let take_off = Isometry3::from_parts(Translation3::from(start.coords), Default::default());
    let mut estimator = o.state.estimator(take_off)?;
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
    eprintln!("\r{:<60}", "");
    let (pending_reads, farthest_read_m) =
        (perception.pending_reads(), perception.farthest_read_m());
    // The pictures show the whole map: the field brought up to date everywhere.
    perception.complete_field()?;
    record::write_mapped_flight(&o.out, &report, &perception, start.z)?;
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
                    seed,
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
    println!("{md}");
    Ok(())
}

/// `--campaign N`: N seeded episodes (seeds `--seed` .. `--seed + N`) on all cores, one CSV
/// row each (`campaign.csv`) and a summary with the worst cases by seed (`campaign.md`); an
/// episode is flown again alone by its seed with `--campaign 1 --seed S`.
fn campaign(o: &Options, n: usize) -> Result<(), Box<dyn std::error::Error>> {
    std::fs::create_dir_all(&o.out)?;
    let wall = std::time::Instant::now();
    let campaign = Campaign::run(
        o.seed,
        n,
        &flight_settings(o),
        o.duration_s.unwrap_or(20.0),
        |d| {
            eprint!(
                "\rcampaign: {d} of {n} episodes ({:.0} s)",
                wall.elapsed().as_secs_f64()
            );
            let _ = std::io::stderr().flush();
        },
    );
    eprintln!();
    std::fs::write(o.out.join("campaign.csv"), campaign.csv())?;
    let md = campaign.markdown();
    std::fs::write(o.out.join("campaign.md"), &md)?;
    println!("{md}");
    let collisions = campaign.collided_seeds();
    if collisions.is_empty() && campaign.failed.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "{} episodes collided, {} failed to run",
            collisions.len(),
            campaign.failed.len()
        )
        .into())
    }
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let o = match parse(&args) {
        Ok(o) => o,
        Err(message) => {
            eprintln!("{message}");
            return ExitCode::from(2);
        }
    };
    let result = if let Some(n) = o.campaign {
        campaign(&o, n)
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
                        o.seed,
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
