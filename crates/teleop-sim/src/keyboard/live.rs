//! Flying a keyboard operator live: short runs until the person quits.

use teleop_safety::FilterModel;

use super::{KeyboardError, KeyboardLink};
use crate::{
    Flight, FlightReport, FlightSettings, Operator, SimulatedEstimator, SimulatedPerception,
};

/// The length of the runs [`fly_live`] flies between looks at the quit request, s: a whole
/// number of filter periods (so the filter keeps its phase across runs) of at least 0.25 s.
#[must_use]
pub fn live_run_s(settings: &FlightSettings) -> f64 {
    let ticks_per_filter = match settings.pipeline.filter_model {
        FilterModel::Position => (settings.control_rate_hz / settings.filter_rate_hz).round(),
        FilterModel::Lookahead { .. } | FilterModel::Trajectory => 1.0,
    }
    .max(1.0);
    let wanted_ticks = (0.25 * settings.control_rate_hz).ceil();
    (wanted_ticks / ticks_per_filter).ceil().max(1.0) * ticks_per_filter / settings.control_rate_hz
}

/// Flies `flight` in runs of `run_s` (see [`live_run_s`]) until the operator behind `link`
/// quits or `max_duration_s` is flown; one report for the whole flight (the ticks of all
/// runs, the metrics over all of them). Before each run the link gets the last filter tick,
/// for the operator's status line.
///
/// # Errors
/// [`KeyboardError::Flight`] when a run fails, [`KeyboardError::Terminal`] when the key
/// source failed (the vehicle was held and the flight ended), and
/// [`KeyboardError::InvalidSetting`] for a non-positive `run_s`.
pub fn fly_live(
    flight: &mut Flight<'_>,
    operator: &mut dyn Operator,
    link: &KeyboardLink,
    perception: &mut dyn SimulatedPerception,
    estimator: &mut dyn SimulatedEstimator,
    max_duration_s: f64,
    run_s: f64,
) -> Result<FlightReport, KeyboardError> {
    if !run_s.is_finite() || run_s <= 0.0 {
        return Err(KeyboardError::InvalidSetting {
            name: "run_s",
            value: run_s,
            requirement: "finite and > 0",
        });
    }
    let mut total: Option<FlightReport> = None;
    let mut flown_s = 0.0;
    while flown_s < max_duration_s - 1e-9 && !link.quit_requested() {
        let run = run_s.min(max_duration_s - flown_s);
        let report = flight.run_with(operator, perception, estimator, run)?;
        if report.ticks.is_empty() && report.sim_time_s <= 0.0 {
            break;
        }
        flown_s += report.sim_time_s;
        link.set_last_tick(report.ticks.last().copied());
        total = Some(match total {
            None => report,
            Some(mut total) => {
                append(&mut total, report);
                total
            }
        });
    }
    if let Some(reason) = link.failure() {
        return Err(KeyboardError::Terminal(reason));
    }
    match total {
        Some(total) => Ok(total),
        // Nothing flown (quit before the start, or no time): an empty flight.
        None => Ok(flight.run_with(operator, perception, estimator, 0.0)?),
    }
}

/// Appends the run `next` to the flight `total` (its metrics over both).
fn append(total: &mut FlightReport, next: FlightReport) {
    let estimated = |r: &FlightReport| r.ticks.iter().filter(|t| t.estimated_w.is_some()).count();
    let (n_a, n_b) = (total.ticks.len() as f64, next.ticks.len() as f64);
    let (e_a, e_b) = (estimated(total) as f64, estimated(&next) as f64);
    let a = &mut total.summary;
    // Every field named, so that a new metric cannot be forgotten here.
    let crate::FlightSummary {
        distance_m,
        unsafe_teleop_references,
        unsafe_applied_references,
        unsafe_teleop_ticks,
        unsafe_applied_ticks,
        h_min_m,
        mean_correction_m,
        correction_floor_m,
        safe_teleop_ticks,
        mean_correction_safe_teleop_m,
        free_space_ticks,
        free_space_untouched_ticks,
        fail_safe_ticks,
        fail_safe,
        collision_steps,
        min_clearance_bound_m,
        position_error_rms_m,
        position_error_max_m,
    } = next.summary;
    a.distance_m += distance_m;
    a.unsafe_teleop_references += unsafe_teleop_references;
    a.unsafe_applied_references += unsafe_applied_references;
    a.unsafe_teleop_ticks += unsafe_teleop_ticks;
    a.unsafe_applied_ticks += unsafe_applied_ticks;
    a.h_min_m = a.h_min_m.min(h_min_m);
    if n_a + n_b > 0.0 {
        a.mean_correction_m = (a.mean_correction_m * n_a + mean_correction_m * n_b) / (n_a + n_b);
        a.correction_floor_m =
            (a.correction_floor_m * n_a + correction_floor_m * n_b) / (n_a + n_b);
    }
    let (s_a, s_b) = (a.safe_teleop_ticks as f64, safe_teleop_ticks as f64);
    if s_a + s_b > 0.0 {
        a.mean_correction_safe_teleop_m = (a.mean_correction_safe_teleop_m * s_a
            + mean_correction_safe_teleop_m * s_b)
            / (s_a + s_b);
    }
    a.safe_teleop_ticks += safe_teleop_ticks;
    a.free_space_ticks += free_space_ticks;
    a.free_space_untouched_ticks += free_space_untouched_ticks;
    a.fail_safe_ticks += fail_safe_ticks;
    a.fail_safe.infeasible += fail_safe.infeasible;
    a.fail_safe.estimator_untrusted += fail_safe.estimator_untrusted;
    a.fail_safe.state_stale += fail_safe.state_stale;
    a.fail_safe.map_stale += fail_safe.map_stale;
    a.collision_steps += collision_steps;
    a.min_clearance_bound_m = a.min_clearance_bound_m.min(min_clearance_bound_m);
    if e_a + e_b > 0.0 {
        a.position_error_rms_m = ((a.position_error_rms_m.powi(2) * e_a
            + position_error_rms_m.powi(2) * e_b)
            / (e_a + e_b))
            .sqrt();
    }
    a.position_error_max_m = a.position_error_max_m.max(position_error_max_m);
    total.ticks.extend(next.ticks);
    total.sim_time_s += next.sim_time_s;
    total.wall_time_s += next.wall_time_s;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TickRecord;
    use nalgebra::Vector3;

    fn tick(t_s: f64, error_m: f64, correction_m: f64) -> TickRecord {
        let position_w = Vector3::new(t_s, 0.0, 1.0);
        TickRecord {
            t_s,
            position_w,
            estimated_w: Some(position_w + Vector3::new(0.0, error_m, 0.0)),
            teleop_w: position_w,
            teleop_yaw_rad: 0.0,
            applied_w: position_w,
            h_m: 0.3 - t_s / 100.0,
            teleop_h_m: 0.25 - t_s / 20.0,
            applied_h_m: 0.3,
            correction_m,
            status: None,
            fail_safe: None,
            clearance_m: 1.0 - t_s / 10.0,
            collided: false,
        }
    }

    /// A report over `ticks` with its metrics computed from them (as `Flight` does).
    fn report(ticks: Vec<TickRecord>, collisions: usize) -> FlightReport {
        let n = ticks.len() as f64;
        let errors: Vec<f64> = ticks
            .iter()
            .map(|t| (t.estimated_w.unwrap() - t.position_w).norm())
            .collect();
        let safe: Vec<&TickRecord> = ticks.iter().filter(|t| t.teleop_h_m >= 0.0).collect();
        let summary = crate::FlightSummary {
            distance_m: n * 0.5,
            unsafe_teleop_references: ticks.len(),
            unsafe_applied_references: 0,
            unsafe_teleop_ticks: 2 * ticks.len(),
            unsafe_applied_ticks: 1,
            h_min_m: ticks.iter().map(|t| t.h_m).fold(f64::INFINITY, f64::min),
            mean_correction_m: ticks.iter().map(|t| t.correction_m).sum::<f64>() / n,
            correction_floor_m: ticks.iter().map(|t| (-t.teleop_h_m).max(0.0)).sum::<f64>() / n,
            safe_teleop_ticks: safe.len(),
            mean_correction_safe_teleop_m: safe.iter().map(|t| t.correction_m).sum::<f64>()
                / safe.len().max(1) as f64,
            free_space_ticks: ticks.len(),
            free_space_untouched_ticks: 1,
            fail_safe_ticks: 1,
            fail_safe: crate::FailSafeCounts {
                infeasible: 1,
                ..Default::default()
            },
            collision_steps: collisions,
            min_clearance_bound_m: ticks
                .iter()
                .map(|t| t.clearance_m)
                .fold(f64::INFINITY, f64::min),
            position_error_rms_m: (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
            position_error_max_m: errors.iter().copied().fold(0.0, f64::max),
        };
        FlightReport {
            ticks,
            summary,
            sim_time_s: n * 0.1,
            wall_time_s: n * 0.05,
        }
    }

    #[test]
    fn appending_runs_gives_the_metrics_of_the_whole_flight() {
        let all: Vec<TickRecord> = (0..7)
            .map(|k| {
                let k = f64::from(k);
                tick(k, 0.01 * (k + 1.0), 0.1 * k * k)
            })
            .collect();
        let whole = report(all.clone(), 5);
        let mut merged = report(all[..3].to_vec(), 2);
        append(&mut merged, report(all[3..].to_vec(), 3));
        assert_eq!(merged.ticks, whole.ticks);
        let (a, b) = (&merged.summary, &whole.summary);
        assert!((a.distance_m - b.distance_m).abs() < 1e-12);
        assert!((a.mean_correction_m - b.mean_correction_m).abs() < 1e-12);
        assert!(b.correction_floor_m > 0.0);
        assert!((a.correction_floor_m - b.correction_floor_m).abs() < 1e-12);
        // Six of the seven operator references are in the safe set, three in each run.
        assert_eq!((a.safe_teleop_ticks, b.safe_teleop_ticks), (6, 6));
        assert!((a.mean_correction_safe_teleop_m - b.mean_correction_safe_teleop_m).abs() < 1e-12);
        assert!((a.position_error_rms_m - b.position_error_rms_m).abs() < 1e-12);
        assert!((a.position_error_max_m - b.position_error_max_m).abs() < 1e-12);
        assert!((a.h_min_m - b.h_min_m).abs() < 1e-12);
        assert!((a.min_clearance_bound_m - b.min_clearance_bound_m).abs() < 1e-12);
        assert_eq!(a.unsafe_teleop_references, b.unsafe_teleop_references);
        assert_eq!(a.unsafe_teleop_ticks, b.unsafe_teleop_ticks);
        assert_eq!(a.collision_steps, b.collision_steps);
        // Counted once a run.
        assert_eq!(a.unsafe_applied_ticks, 2);
        assert_eq!(a.fail_safe_ticks, 2);
        assert_eq!(a.fail_safe.infeasible, 2);
        assert_eq!(a.free_space_ticks, b.free_space_ticks);
        assert_eq!(a.free_space_untouched_ticks, 2);
        assert!((merged.sim_time_s - whole.sim_time_s).abs() < 1e-12);
        assert!((merged.wall_time_s - whole.wall_time_s).abs() < 1e-12);
    }

    #[test]
    fn run_lengths_are_whole_filter_periods() {
        let mut s = FlightSettings::default();
        s.pipeline.filter_model = FilterModel::Position;
        // 6 Hz at 60 Hz: 10 ticks a period, 15 wanted -> 2 periods, 1/3 s.
        assert!((live_run_s(&s) - 1.0 / 3.0).abs() < 1e-12);
        s.filter_rate_hz = 7.5;
        assert!((live_run_s(&s) - 16.0 / 60.0).abs() < 1e-12);
        s.filter_rate_hz = 1.0;
        assert!((live_run_s(&s) - 1.0).abs() < 1e-12);
        s.pipeline.filter_model = FilterModel::LOOKAHEAD;
        assert!((live_run_s(&s) - 0.25).abs() < 1e-12);
    }
}
