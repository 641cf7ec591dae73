//! The paper's Table I: three worlds, three trials each, the filter off and on; one row a
//! trial with the paper's metrics (`d`, `N_c`, `h_min`, mean `|δu|`) and what only the
//! simulator knows (collisions, true clearance).

use std::fmt::Write as _;

use crate::FlightReport;

/// The worlds of the paper's protocol, in its order.
pub const WORLDS: [&str; 3] = ["depot", "forest", "bridge"];

/// The trials of each world: the seeds of the scripted operator.
pub const SEEDS: [u64; 3] = [1, 2, 3];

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
    md.push_str("| world | trial | d [m] | raw N_c | raw h_min [m] | filtered N_c | filtered h_min [m] | mean \\|du\\| [m] | mean \\|du\\| where the operator's reference was safe [m] (share of ticks) | untouched in free space | CBF violations raw / filtered | fail-safe ticks | collisions raw / filtered | true clearance filtered [m] | RTF | field reads: farthest from the camera [m] / on pending blocks |\n");
    md.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for t in trials {
        let (raw, fil) = (&t.raw.summary, &t.filtered.summary);
        let _ = writeln!(
            md,
            "| {} | {} | {:.2} | {} | {:.3} | {} | {:.3} | {:.3} | {:.3} ({:.0} %) | {:.1} % of {} | {} / {} | {} | {} / {} | {:.3} | {:.2} | {:.2} / {} |",
            t.world,
            t.seed,
            fil.distance_m,
            raw.unsafe_teleop_references,
            raw.h_min_m,
            fil.unsafe_applied_references,
            fil.h_min_m,
            fil.mean_correction_m,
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
