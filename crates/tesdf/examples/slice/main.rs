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
//! table of samples goes to standard output (CSV), the rest to standard error. Bad input (a
//! missing or corrupt file, a malformed point, an empty map) is reported, with exit code 1.
#![allow(clippy::print_stdout, clippy::print_stderr)] // a command-line tool prints

use std::path::PathBuf;
use std::process::ExitCode;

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

const USAGE: &str = "usage: slice <map file> | --world depot|forest|bridge  [--z m] [--out png] [--point x,y,z]... [--csv file] [--truncation m] [--save map file (with --world)]";

struct Args {
    map: Option<PathBuf>,
    world: Option<String>,
    z_m: f64,
    out: PathBuf,
    truncation_m: f64,
    points: Vec<Point3<f64>>,
    save: Option<PathBuf>,
}

fn number(option: &str, text: &str) -> Result<f64, String> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|e| format!("{option} {text:?}: {e}"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{option} {text:?}: not a finite number"))
    }
}

fn parse_args() -> Result<Args, String> {
    let mut args = Args {
        map: None,
        world: None,
        z_m: 1.0,
        out: "slice.png".into(),
        truncation_m: TesdfSettings::default().truncation_m,
        points: Vec::new(),
        save: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || it.next().ok_or(format!("{a} needs a value\n{USAGE}"));
        match a.as_str() {
            "--z" => args.z_m = number("--z", &value()?)?,
            "--truncation" => args.truncation_m = number("--truncation", &value()?)?,
            "--out" => args.out = value()?.into(),
            "--save" => args.save = Some(value()?.into()),
            "--world" => args.world = Some(value()?),
            "--point" => args
                .points
                .push(points::parse_point(&value()?, "--point").map_err(|e| e.to_string())?),
            "--csv" => args
                .points
                .extend(points::read_points_csv(value()?).map_err(|e| e.to_string())?),
            "-h" | "--help" => return Err(USAGE.into()),
            _ if !a.starts_with("--") && args.map.is_none() => args.map = Some(a.into()),
            _ => return Err(format!("unknown argument {a}\n{USAGE}")),
        }
    }
    if args.map.is_some() == args.world.is_some() {
        return Err(format!(
            "give a map file or --world, not both nor neither\n{USAGE}"
        ));
    }
    Ok(args)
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
    let args = parse_args()?;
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
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("slice: {e}");
            ExitCode::FAILURE
        }
    }
}
