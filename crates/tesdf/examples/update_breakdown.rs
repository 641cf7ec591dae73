//! Where the work of an incremental update comes from, per frame, on three workloads: the
//! bench map (`benches/tesdf_query.rs`: 15 cm a frame, "last frame wins" ray marcher), the same
//! flight integrated by `occmap-octree`'s log-odds map, and the pipeline's motion (the same
//! path at 1 m/s with depth at 15 Hz, 40 m depth range, the log-odds map's default settings).
//!
//! Per frame: voxels whose free-ness changed, split into new observations (unknown before) and
//! flips of observed voxels (occupied <-> free; free -> unknown); the field's dependent blocks;
//! the voxels within the dependency radius of a change (what an exact update must at least
//! look at), split by whether a flip is within reach; and the voxels whose sample really
//! changed (what any exact update must write), split the same way.
//!
//! ```text
//! cargo run --release -p tesdf --example update_breakdown [-- <frames>]
//! ```
#![allow(clippy::print_stdout, clippy::print_stderr)] // a command-line tool prints

#[path = "../tests/support/mod.rs"]
mod support;

use occmap_octree::{BLOCK_EDGE, BLOCK_VOXELS, BlockIndex, Occupancy, OccupancySource};
use support::workload;
use tesdf::{Tesdf, TesdfSettings};

/// A dense byte grid over a box of voxels.
struct Grid {
    lo: [i32; 3],
    dims: [i32; 3],
    cells: Vec<u8>,
}

impl Grid {
    fn new(lo: [i32; 3], hi: [i32; 3]) -> Self {
        let dims = [0, 1, 2].map(|k| hi[k] - lo[k] + 1);
        Self {
            lo,
            dims,
            cells: vec![0; (dims[0] * dims[1] * dims[2]) as usize],
        }
    }

    fn index(&self, v: [i32; 3]) -> Option<usize> {
        let r = [0, 1, 2].map(|k| v[k] - self.lo[k]);
        if (0..3).any(|k| r[k] < 0 || r[k] >= self.dims[k]) {
            return None;
        }
        Some((r[0] + self.dims[0] * (r[1] + self.dims[1] * r[2])) as usize)
    }

    /// Sets `bit` on every voxel within squared distance `cap2` of `v`.
    fn stamp(&mut self, v: [i32; 3], cap2: i32, bit: u8) {
        let r = (f64::from(cap2).sqrt().floor()) as i32;
        for dz in -r..=r {
            for dy in -r..=r {
                let rest = cap2 - dz * dz - dy * dy;
                if rest < 0 {
                    continue;
                }
                let dx = f64::from(rest).sqrt().floor() as i32;
                let (Some(a), Some(b)) = (
                    self.index([v[0] - dx, v[1] + dy, v[2] + dz]),
                    self.index([v[0] + dx, v[1] + dy, v[2] + dz]),
                ) else {
                    continue;
                };
                for c in &mut self.cells[a..=b] {
                    *c |= bit;
                }
            }
        }
    }
}

#[derive(Default, Debug, Clone, Copy)]
struct Frame {
    new_free: usize,
    occupied_to_free: usize,
    free_to_occupied: usize,
    free_to_unknown: usize,
    recomputed_blocks: usize,
    region_voxels: usize,
    near_change: usize,
    near_flip: usize,
    changed: usize,
    changed_near_flip: usize,
}

fn breakdown<M: OccupancySource>(name: &str, maps: &[M]) {
    println!("== {name}");
    // Bounds: every block observed at the end, plus the truncation's reach.
    let mut observed = Vec::new();
    maps[maps.len() - 1].observed_blocks(&mut observed);
    let mut lo = [i32::MAX; 3];
    let mut hi = [i32::MIN; 3];
    for b in &observed {
        for k in 0..3 {
            lo[k] = lo[k].min(8 * b[k] - 12);
            hi[k] = hi[k].max(8 * b[k] + 8 + 12);
        }
    }
    let settings = TesdfSettings {
        parallel: false,
        ..TesdfSettings::default()
    };
    let s = maps[0].voxel_size_m();
    // The dependency radius of the field, squared, voxels (see `Geometry::cap2`).
    let reach = settings.truncation_m / s + 0.5;
    let cap2 = (reach * reach).ceil() as i32 + 1;
    let mut field = Tesdf::new(settings).unwrap_or_else(|e| panic!("{e}"));
    let _ = field.update(&maps[0]);
    let mut rows = Vec::new();
    let (mut old, mut new) = (
        [Occupancy::Unknown; BLOCK_VOXELS],
        [Occupancy::Unknown; BLOCK_VOXELS],
    );
    for k in 1..maps.len() {
        let (prev, map) = (&maps[k - 1], &maps[k]);
        let before = field.clone();
        let stats = field.update(map).unwrap_or_else(|e| panic!("{e}"));
        let mut f = Frame {
            recomputed_blocks: stats.recomputed_blocks,
            region_voxels: stats.region_voxels,
            ..Frame::default()
        };
        let mut grid = Grid::new(lo, hi);
        let mut changed: Vec<BlockIndex> = Vec::new();
        map.changed_blocks_since(prev.revision(), &mut changed);
        changed.sort_unstable();
        changed.dedup();
        for b in changed {
            if !prev.block_occupancy(b, &mut old) {
                old.fill(Occupancy::Unknown);
            }
            if !map.block_occupancy(b, &mut new) {
                new.fill(Occupancy::Unknown);
            }
            for (i, (o, n)) in old.iter().zip(&new).enumerate() {
                if (*o == Occupancy::Free) == (*n == Occupancy::Free) {
                    continue;
                }
                let e = BLOCK_EDGE as i32;
                let i = i as i32;
                let v = [
                    e * b[0] + i % e,
                    e * b[1] + (i / e) % e,
                    e * b[2] + i / (e * e),
                ];
                let flip = match (o, n) {
                    (Occupancy::Unknown, _) => {
                        f.new_free += 1;
                        false
                    }
                    (Occupancy::Occupied, _) => {
                        f.occupied_to_free += 1;
                        true
                    }
                    (_, Occupancy::Occupied) => {
                        f.free_to_occupied += 1;
                        true
                    }
                    _ => {
                        f.free_to_unknown += 1;
                        true
                    }
                };
                grid.stamp(v, cap2, if flip { 3 } else { 1 });
            }
        }
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    let v = [x, y, z];
                    let mark = grid.index(v).map_or(0, |i| grid.cells[i]);
                    let now = field.voxel_value(v);
                    let was = before.voxel_value(v);
                    let differs = now.to_bits() != was.to_bits();
                    assert!(
                        mark != 0 || !differs,
                        "{v:?} changed beyond the dependency radius"
                    );
                    f.near_change += usize::from(mark != 0);
                    f.near_flip += usize::from(mark & 2 != 0);
                    f.changed += usize::from(differs);
                    f.changed_near_flip += usize::from(differs && mark & 2 != 0);
                }
            }
        }
        println!(
            "frame {k}: free-ness changed {} (new observations {}, occupied->free {}, free->occupied {}, free->unknown {}); dependent blocks {} ({} samples), region voxels {}; voxels within reach of a change {} (of a flip {}); voxels whose sample changed {} (within reach of a flip {})",
            f.new_free + f.occupied_to_free + f.free_to_occupied + f.free_to_unknown,
            f.new_free,
            f.occupied_to_free,
            f.free_to_occupied,
            f.free_to_unknown,
            f.recomputed_blocks,
            f.recomputed_blocks * tesdf::APRON_SAMPLES,
            f.region_voxels,
            f.near_change,
            f.near_flip,
            f.changed,
            f.changed_near_flip
        );
        rows.push(f);
    }
    let median = |get: &dyn Fn(&Frame) -> usize| {
        let mut v: Vec<usize> = rows.iter().map(get).collect();
        v.sort_unstable();
        v.get(v.len() / 2).copied().unwrap_or(0)
    };
    println!(
        "median: free-ness changed {} (new {}, o->f {}, f->o {}, f->u {}), dependent blocks {}, region voxels {}, within reach {} (of a flip {}), changed {} (near a flip {})",
        median(&|f| f.new_free + f.occupied_to_free + f.free_to_occupied + f.free_to_unknown),
        median(&|f| f.new_free),
        median(&|f| f.occupied_to_free),
        median(&|f| f.free_to_occupied),
        median(&|f| f.free_to_unknown),
        median(&|f| f.recomputed_blocks),
        median(&|f| f.region_voxels),
        median(&|f| f.near_change),
        median(&|f| f.near_flip),
        median(&|f| f.changed),
        median(&|f| f.changed_near_flip),
    );
}

/// Break the distance field's incremental updates down by what changed, on the bench's
/// workloads.
#[derive(Debug, clap::Parser)]
#[command(version)]
struct Args {
    /// Depth frames of each flight.
    #[arg(default_value_t = 12)]
    frames: usize,
}

fn main() {
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let frames = <Args as clap::Parser>::parse().frames;
    breakdown(
        "bench map: 15 cm a frame, last frame wins",
        &workload::maps(frames),
    );
    breakdown(
        "log-odds map, 15 cm a frame (6 m depth)",
        &workload::log_odds_maps(frames),
    );
    breakdown(
        "pipeline: log-odds map, 1 m/s at 15 Hz (6.7 cm a frame), 40 m depth",
        &workload::pipeline_maps(frames),
    );
}
