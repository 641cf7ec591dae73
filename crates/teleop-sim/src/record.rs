//! A flight's record on disk: a CSV of every filter tick, `summary.json`, the figures and the
//! map's mesh.

use std::io::Write;
use std::path::Path;

use cbf_filter::FilterStatus;

use teleop_safety::{FailSafe, MappedPerception};

use crate::{FlightReport, SimError, figures};

/// The CSV header of [`write_ticks_csv`].
pub const TICKS_CSV_HEADER: &str = "t_s,x,y,z,est_x,est_y,est_z,teleop_x,teleop_y,teleop_z,\
applied_x,applied_y,applied_z,h_m,teleop_h_m,applied_h_m,correction_m,status,fail_safe,clearance_m,\
collided,teleop_yaw_rad";

fn status_name(status: Option<FilterStatus>) -> &'static str {
    match status {
        None => "none",
        Some(FilterStatus::Unchanged) => "unchanged",
        Some(FilterStatus::Corrected) => "corrected",
        Some(FilterStatus::Infeasible { .. }) => "infeasible",
    }
}

fn fail_safe_name(reason: Option<FailSafe>) -> &'static str {
    match reason {
        None => "-",
        Some(FailSafe::Infeasible) => "infeasible",
        Some(FailSafe::EstimatorUntrusted) => "estimator_untrusted",
        Some(FailSafe::StateStale) => "state_stale",
        Some(FailSafe::MapStale) => "map_stale",
    }
}

fn output_error(path: &Path, e: &dyn std::fmt::Display) -> SimError {
    SimError::Output {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// Writes one CSV line per filter tick (header [`TICKS_CSV_HEADER`]): time, true and
/// estimated position, teleop and applied reference, `h − d`, correction, the filter's
/// status, the fail-safe reason, the true clearance bound, whether the body collided, and the
/// operator's heading. [`ReplayOperator`](crate::ReplayOperator) flies the operator's
/// references of such a file again: they are written to the bit (the shortest decimal that
/// reads back as the same `f64`), the rest to 0.1 mm; a filter's choices (a search's
/// bisection, a slide taken or not) can turn on less than 0.1 mm.
///
/// # Errors
/// [`SimError::Output`] if the file cannot be written.
pub fn write_ticks_csv(report: &FlightReport, path: impl AsRef<Path>) -> Result<(), SimError> {
    let path = path.as_ref();
    let file = std::fs::File::create(path).map_err(|e| output_error(path, &e))?;
    let mut w = std::io::BufWriter::new(file);
    let mut write = || -> std::io::Result<()> {
        writeln!(w, "{TICKS_CSV_HEADER}")?;
        for t in &report.ticks {
            let e = t
                .estimated_w
                .unwrap_or_else(|| nalgebra::Vector3::repeat(f64::NAN));
            writeln!(
                w,
                "{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{},{},{:.4},{:.4},{:.4},{:.5},{:.5},{:.5},{:.5},{},{},{:.4},{},{}",
                t.t_s,
                t.position_w.x,
                t.position_w.y,
                t.position_w.z,
                e.x,
                e.y,
                e.z,
                t.teleop_w.x,
                t.teleop_w.y,
                t.teleop_w.z,
                t.applied_w.x,
                t.applied_w.y,
                t.applied_w.z,
                t.h_m,
                t.teleop_h_m,
                t.applied_h_m,
                t.correction_m,
                status_name(t.status),
                fail_safe_name(t.fail_safe),
                t.clearance_m,
                u8::from(t.collided),
                t.teleop_yaw_rad,
            )?;
        }
        w.flush()
    };
    write().map_err(|e| output_error(path, &e))
}

/// Writes `value` as pretty JSON.
///
/// # Errors
/// [`SimError::Output`] if the file cannot be written.
pub fn write_json(value: &serde_json::Value, path: impl AsRef<Path>) -> Result<(), SimError> {
    let path = path.as_ref();
    let text = serde_json::to_string_pretty(value).map_err(|e| output_error(path, &e))?;
    std::fs::write(path, text + "\n").map_err(|e| output_error(path, &e))
}

/// The summary of a flight as JSON: the paper's Table I metrics, the ground truth, the
/// fail-safe counts, the estimation error and the real-time factor.
#[must_use]
pub fn summary_json(report: &FlightReport) -> serde_json::Value {
    let s = &report.summary;
    // JSON has no infinities: a flight without ticks reports null.
    let finite = |v: f64| {
        if v.is_finite() {
            serde_json::json!(v)
        } else {
            serde_json::Value::Null
        }
    };
    serde_json::json!({
        "distance_m": s.distance_m,
        "unsafe_teleop_references": s.unsafe_teleop_references,
        "unsafe_applied_references": s.unsafe_applied_references,
        "unsafe_teleop_ticks": s.unsafe_teleop_ticks,
        "unsafe_applied_ticks": s.unsafe_applied_ticks,
        "h_min_m": finite(s.h_min_m),
        "mean_correction_m": s.mean_correction_m,
        "correction_floor_m": s.correction_floor_m,
        "safe_teleop_ticks": s.safe_teleop_ticks,
        "mean_correction_safe_teleop_m": s.mean_correction_safe_teleop_m,
        "free_space_ticks": s.free_space_ticks,
        "free_space_untouched_ticks": s.free_space_untouched_ticks,
        "transparency": finite(s.transparency()),
        "fail_safe_ticks": s.fail_safe_ticks,
        "fail_safe": {
            "infeasible": s.fail_safe.infeasible,
            "estimator_untrusted": s.fail_safe.estimator_untrusted,
            "state_stale": s.fail_safe.state_stale,
            "map_stale": s.fail_safe.map_stale,
        },
        "collision_steps": s.collision_steps,
        "min_clearance_bound_m": finite(s.min_clearance_bound_m),
        "position_error_rms_m": s.position_error_rms_m,
        "position_error_max_m": s.position_error_max_m,
        "filter_ticks": report.ticks.len(),
        "sim_time_s": report.sim_time_s,
        "wall_time_s": report.wall_time_s,
        "real_time_factor": report.real_time_factor(),
    })
}
/// Writes everything a mapped flight leaves behind into `dir` (created if missing):
/// `ticks.csv` ([`write_ticks_csv`]), `summary.json` ([`summary_json`], with `settings` under
/// the key `"settings"` when given: what the flight was flown with), the figures of
/// [`figures`] as PNG and SVG: `fig6_h_du` (h − d and ‖δu‖ over time), `fig7_top_down` (the
/// path over the map at height `z_m`), `fig3_tesdf_slice` (the field at that height, around
/// what was observed; none when nothing was) and `map.ply` (the map's surface mesh). The slice shows the field as it is:
/// call [`MappedPerception::complete_field`] first for the whole map.
///
/// # Errors
/// [`SimError::Output`] when a file cannot be written.
pub fn write_mapped_flight(
    dir: &Path,
    report: &FlightReport,
    perception: &MappedPerception,
    z_m: f64,
    settings: Option<&serde_json::Value>,
) -> Result<(), SimError> {
    std::fs::create_dir_all(dir).map_err(|e| output_error(dir, &e))?;
    write_ticks_csv(report, dir.join("ticks.csv"))?;
    let mut summary = summary_json(report);
    if let (Some(settings), Some(map)) = (settings, summary.as_object_mut()) {
        map.insert("settings".into(), settings.clone());
    }
    write_json(&summary, dir.join("summary.json"))?;
    let fig6 = figures::BarrierAndCorrection {
        ticks: &report.ticks,
    };
    let fig7 = figures::TopDown::new(&report.ticks, perception.map(), z_m);
    let fig3 = figures::FieldSlice::new(perception.field(), perception.map(), z_m);
    for extension in ["png", "svg"] {
        fig6.write(dir.join(format!("fig6_h_du.{extension}")))?;
        fig7.write(dir.join(format!("fig7_top_down.{extension}")))?;
        if let Some(fig3) = &fig3 {
            fig3.write(dir.join(format!("fig3_tesdf_slice.{extension}")))?;
        }
    }
    let path = dir.join("map.ply");
    perception
        .map()
        .extract_mesh()
        .write_ply_file(&path)
        .map_err(|e| output_error(&path, &e))
}

/// Writes a SLAM estimator's loop-corrected map into `dir`: `global_keyframes.tum` (the
/// keyframes' corrected body poses, TUM) and `loop_closures.csv`
/// ([`vio_core::slam::closures_csv`]: one row a closure).
///
/// # Errors
/// [`SimError::Output`] when a file cannot be written.
pub fn write_global_map(dir: &Path, map: &teleop_safety::GlobalMap) -> Result<(), SimError> {
    std::fs::create_dir_all(dir).map_err(|e| output_error(dir, &e))?;
    let poses: Vec<sensor_types::StampedPose> = map
        .keyframes
        .iter()
        .map(|(t, p)| sensor_types::StampedPose {
            timestamp: *t,
            t_w_b: *p,
        })
        .collect();
    let path = dir.join("global_keyframes.tum");
    std::fs::write(&path, sensor_types::tum::format_tum_trajectory(&poses))
        .map_err(|e| output_error(&path, &e))?;
    let csv = vio_core::slam::closures_csv(&map.closures);
    let path = dir.join("loop_closures.csv");
    std::fs::write(&path, csv).map_err(|e| output_error(&path, &e))
}
