//! Draws the occupancy slice and the TESDF slice side by side (paper, Fig. 3) of a saved map,
//! and prints `h` and `grad h` at given points.
//!
//! ```text
//! cargo run --release -p tesdf --example slice -- <map file> [--z <height m>] [--out slice.png]
//!     [--point x,y,z]... [--csv points.csv] [--truncation <h_b m>]
//! cargo run --release -p tesdf --example slice -- --world depot|forest|bridge [--save <map file>] [...]
//! ```
//!
//! The map file is one written by `occmap_octree::OccupancyMap::save_file`. With `--world`
//! instead, the map is integrated from a few simulated depth frames in a sim-sensors world
//! (and `--save` writes it, so that it can be read back). The
//! table of samples goes to standard output (CSV), the rest to standard error. A bad command
//! line (a malformed point, an unknown option) exits 2 naming what is wrong; bad input (a
//! missing or corrupt file, an empty map) is reported with exit code 1. `--help` lists it all.
#![allow(clippy::print_stdout, clippy::print_stderr)] // a command-line tool prints

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

use nalgebra::{Point3, Vector3};
use occmap_octree::{MapSettings, OccupancyMap, OccupancySource};
use sim_sensors::{DepthCamera, DepthSettings, World, look_at, worlds};
use tesdf::{SliceSpec, Tesdf, TesdfSettings, write_slice_png};

mod points;

/// A map from simulated depth frames: the camera at the start point turning around once.
/// A log-odds map (`occmap-octree`'s integrator) from simulated depth frames: the camera at
/// the start point turning around once.
fn simulated_map(world: &World) -> Result<OccupancyMap, String> {
    let mut cam = DepthCamera::new(
        sensor_types::PinholeCamera::d455_like(),
        DepthSettings::noise_free(),
    )
    .map_err(|e| e.to_string())?;
    let mut map = OccupancyMap::new(MapSettings::default()).map_err(|e| e.to_string())?;
    let eye = Point3::new(0.0, 0.0, 1.0);
    for k in 0..8 {
        let yaw = f64::from(k) * std::f64::consts::TAU / 8.0;
        let t_w_c = look_at(&eye, &(eye + Vector3::new(yaw.cos(), yaw.sin(), -0.15)));
        let depth = cam.render(world, &t_w_c);
        map.integrate(&depth, cam.camera(), &t_w_c)
            .map_err(|e| e.to_string())?;
    }
    Ok(map)
}

/// Draw the occupancy and TESDF slices of a map side by side (the paper's Fig. 3) and print
/// h and grad h at given points.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// A map file written by `OccupancyMap::save_file`.
    #[arg(
        required_unless_present = "world",
        conflicts_with = "world",
        value_name = "MAP FILE"
    )]
    map: Option<PathBuf>,
    /// Integrate a few simulated depth frames of a built-in world instead of reading a map.
    #[arg(long, value_parser = ["depot", "forest", "bridge"])]
    world: Option<String>,
    /// Height of the slice, m.
    #[arg(long = "z", default_value_t = 1.0, value_parser = finite, value_name = "M")]
    z_m: f64,
    /// The picture to write (PNG).
    #[arg(long, default_value = "slice.png", value_name = "FILE")]
    out: PathBuf,
    /// The field's truncation h_b, m.
    #[arg(long = "truncation", default_value_t = TesdfSettings::default().truncation_m, value_parser = finite, value_name = "M")]
    truncation_m: f64,
    /// A point `x,y,z` (m) whose h and grad h to print; may be given many times.
    #[arg(long = "point", value_parser = point, value_name = "X,Y,Z")]
    points: Vec<Point3<f64>>,
    /// A CSV file of `x,y,z` points (m) to print h and grad h at.
    #[arg(long, value_name = "FILE")]
    csv: Option<PathBuf>,
    /// With --world: save the integrated map to this file, so that it can be read back.
    #[arg(long, requires = "world", value_name = "MAP FILE")]
    save: Option<PathBuf>,
}

fn finite(text: &str) -> Result<f64, String> {
    text.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| "expected a finite number".into())
}

fn point(text: &str) -> Result<Point3<f64>, String> {
    points::parse_point(text, "--point").map_err(|e| e.to_string())
}

/// Field, slice picture and sample table of any map.
fn report(map: &impl OccupancySource, args: &Args) -> Result<(), String> {
    let mut field = Tesdf::new(TesdfSettings {
        truncation_m: args.truncation_m,
        ..TesdfSettings::default()
    })
    .map_err(|e| e.to_string())?;
    let stats = field.update(map).map_err(|e| e.to_string())?;
    eprintln!(
        "field: {} observed blocks changed, {} field blocks stored",
        stats.reported_blocks,
        field.stored_blocks()
    );
    let spec = SliceSpec::around_observed(map, args.z_m).ok_or("the map is empty")?;
    write_slice_png(&field, map, &spec, &args.out).map_err(|e| e.to_string())?;
    eprintln!("wrote {}", args.out.display());
    if !args.points.is_empty() {
        print!("{}", points::sample_table(&field, &args.points));
    }
    Ok(())
}

fn run() -> Result<(), String> {
    let mut args = Args::parse();
    if let Some(csv) = &args.csv {
        let more = points::read_points_csv(csv).map_err(|e| e.to_string())?;
        args.points.extend(more);
    }
    if let Some(path) = &args.map {
        let map = points::load_map_file(path).map_err(|e| e.to_string())?;
        return report(&map, &args);
    }
    let world = match args.world.as_deref() {
        Some("depot") => worlds::depot(),
        Some("forest") => worlds::forest(),
        Some("bridge") => worlds::bridge(),
        other => return Err(format!("unknown world {other:?}")),
    };
    let map = simulated_map(&world)?;
    if let Some(path) = &args.save {
        map.save_file(path)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        eprintln!("saved the map to {}", path.display());
    }
    report(&map, &args)
}

fn main() -> ExitCode {
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    // `--help` and `--version` exit 0; a bad command line exits 2 naming what is wrong.
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("slice: {e}");
            ExitCode::FAILURE
        }
    }
}
