//! The paper's Table I: three worlds, three trials each, the filter off and on; one row a
//! trial with the paper's metrics (`d`, `N_c`, `h_min`, mean `|δu|`) and what only the
//! simulator knows (collisions, true clearance).

use std::fmt::Write as _;

use crate::FlightReport;

/// The worlds of the paper's protocol, in its order.
pub const WORLDS: [&str; 3] = ["depot", "forest", "bridge"];

/// The trials of each world: the seeds of the scripted operator.
pub const SEEDS: [u64; 3] = [1, 2, 3];

/// One row of the paper's Table I (Zhou et al., Gazebo simulation with OKVIS2 and
/// supereight2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PaperTrial {
    /// The paper's environment, 1-3 (its Fig. 4; ours: `depot`, `forest`, `bridge`).
    pub environment: u8,
    /// Distance flown, m.
    pub d_m: f64,
    /// Time steps with unsafe raw teleoperation references.
    pub teleop_unsafe: u32,
    /// Smallest `h` of the raw flight, m.
    pub teleop_h_min_m: f64,
    /// Time steps with unsafe filtered references.
    pub filtered_unsafe: u32,
    /// Smallest `h` of the filtered flight, m.
    pub filtered_h_min_m: f64,
    /// Mean correction `‖δu‖`, m.
    pub mean_correction_m: f64,
}

const fn paper(
    environment: u8,
    d_m: f64,
    teleop_unsafe: u32,
    teleop_h_min_m: f64,
    filtered_h_min_m: f64,
    mean_correction_m: f64,
) -> PaperTrial {
    PaperTrial {
        environment,
        d_m,
        teleop_unsafe,
        teleop_h_min_m,
        filtered_unsafe: 0,
        filtered_h_min_m,
        mean_correction_m,
    }
}

/// The paper's Table I, row by row (Zhou et al., Table I: three trials in each of its three
/// environments).
pub const PAPER: [PaperTrial; 9] = [
    paper(1, 28.0, 83, -0.22, 0.05, 0.03),
    paper(1, 25.0, 88, -0.49, 0.05, 0.23),
    paper(1, 22.0, 63, -0.50, 0.05, 1.00),
    paper(2, 10.0, 43, -0.15, 0.05, 0.11),
    paper(2, 13.0, 34, -0.15, 0.05, 0.07),
    paper(2, 24.0, 11, -0.15, 0.05, 0.10),
    paper(3, 27.0, 52, -0.15, 0.05, 0.04),
    paper(3, 17.0, 18, -0.15, 0.09, 0.04),
    paper(3, 18.0, 19, -0.19, 0.05, 0.04),
];

/// One trial: the same script flown without and with the filter.
#[derive(Clone, Debug)]
pub struct Trial {
    /// The world's name.
    pub world: String,
    /// The operator's seed.
    pub seed: u64,
    /// The flight without the filter (the raw teleop input; the filter counts in the shadow).
    pub raw: FlightReport,
    /// The flight with it.
    pub filtered: FlightReport,
    /// The filtered flight's farthest barrier evaluation from the camera, m.
    pub farthest_read_m: f64,
    /// The filtered flight's barrier evaluations on out-of-date blocks of the field.
    pub pending_reads: u64,
}

/// `table1.md`: one row a trial.
#[must_use]
pub fn markdown(trials: &[Trial]) -> String {
    let mut md = String::new();
    md.push_str("| world | trial | d [m] | raw N_c | raw h_min [m] | filtered N_c | filtered h_min [m] | mean \\|du\\| [m] | floor of mean \\|du\\| [m] | mean \\|du\\| where the operator's reference was safe [m] (share of ticks) | untouched in free space | CBF violations raw / filtered | fail-safe ticks | collisions raw / filtered | true clearance filtered [m] | RTF | field reads: farthest from the camera [m] / on pending blocks |\n");
    md.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for t in trials {
        let (raw, fil) = (&t.raw.summary, &t.filtered.summary);
        let _ = writeln!(
            md,
            "| {} | {} | {:.2} | {} | {:.3} | {} | {:.3} | {:.3} | {:.3} | {:.3} ({:.0} %) | {:.1} % of {} | {} / {} | {} | {} / {} | {:.3} | {:.2} | {:.2} / {} |",
            t.world,
            t.seed,
            fil.distance_m,
            raw.unsafe_teleop_references,
            raw.h_min_m,
            fil.unsafe_applied_references,
            fil.h_min_m,
            fil.mean_correction_m,
            fil.correction_floor_m,
            fil.mean_correction_safe_teleop_m,
            100.0 * t.filtered.safe_teleop_share(),
            100.0 * fil.transparency(),
            fil.free_space_ticks,
            raw.unsafe_teleop_ticks,
            fil.unsafe_applied_ticks,
            fil.fail_safe_ticks,
            raw.collision_steps,
            fil.collision_steps,
            fil.min_clearance_bound_m,
            t.filtered.real_time_factor(),
            t.farthest_read_m,
            t.pending_reads,
        );
    }
    md
}
