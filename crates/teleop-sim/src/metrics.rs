//! What a flight measured: one record per filter tick and the paper's Table I metrics, plus
//! the ground truth's.

use cbf_filter::FilterStatus;
use mav_model::QuadrotorState;
use nalgebra::Vector3;
use teleop_safety::{Decision, FailSafe, StateEstimate};

use crate::Reference;

/// How often each fail-safe reason occurred, in filter ticks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FailSafeCounts {
    /// [`FailSafe::Infeasible`].
    pub infeasible: usize,
    /// [`FailSafe::EstimatorUntrusted`].
    pub estimator_untrusted: usize,
    /// [`FailSafe::StateStale`].
    pub state_stale: usize,
    /// [`FailSafe::MapStale`].
    pub map_stale: usize,
}

impl FailSafeCounts {
    fn count(&mut self, reason: FailSafe) {
        match reason {
            FailSafe::Infeasible => self.infeasible += 1,
            FailSafe::EstimatorUntrusted => self.estimator_untrusted += 1,
            FailSafe::StateStale => self.state_stale += 1,
            FailSafe::MapStale => self.map_stale += 1,
        }
    }

    /// All fail-safe ticks.
    #[must_use]
    pub fn total(&self) -> usize {
        self.infeasible + self.estimator_untrusted + self.state_stale + self.map_stale
    }
}

/// One filter tick of a flight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickRecord {
    /// Time since the start, s.
    pub t_s: f64,
    /// True position at the tick, m.
    pub position_w: Vector3<f64>,
    /// The estimated position the filter used (`None` without an estimate), m.
    pub estimated_w: Option<Vector3<f64>>,
    /// The operator's reference.
    pub teleop_w: Vector3<f64>,
    /// The operator's heading, rad.
    pub teleop_yaw_rad: f64,
    /// The reference sent to the controller.
    pub applied_w: Vector3<f64>,
    /// The barrier at the vehicle's envelope, `min h − d`, m (NaN without an estimate).
    pub h_m: f64,
    /// `min h − d` of the envelope placed at the operator's reference, m: negative when the
    /// reference itself is unsafe (NaN without an estimate).
    pub teleop_h_m: f64,
    /// The same at the applied reference, m.
    pub applied_h_m: f64,
    /// `‖applied − teleop‖`, m.
    pub correction_m: f64,
    /// The filter's verdict on the operator's reference (`None` when it could not run).
    pub status: Option<FilterStatus>,
    /// Why the vehicle was held, if it was.
    pub fail_safe: Option<FailSafe>,
    /// Smallest true clearance bound of the body (centre distance − circumscribed radius)
    /// until the next filter tick, m.
    pub clearance_m: f64,
    /// Whether the body box touched the world before the next filter tick.
    pub collided: bool,
}

impl TickRecord {
    /// A tick at time 0 with the vehicle at `position_w`, the operator's and the applied
    /// reference there too, nothing corrected, no barrier value (NaN), no verdict and no
    /// collision: a base to fill in with `..TickRecord::at(p)`.
    #[must_use]
    pub fn at(position_w: Vector3<f64>) -> Self {
        Self {
            t_s: 0.0,
            position_w,
            estimated_w: Some(position_w),
            teleop_w: position_w,
            teleop_yaw_rad: 0.0,
            applied_w: position_w,
            h_m: f64::NAN,
            teleop_h_m: f64::NAN,
            applied_h_m: f64::NAN,
            correction_m: 0.0,
            status: None,
            fail_safe: None,
            clearance_m: f64::INFINITY,
            collided: false,
        }
    }
}

/// The paper's Table I metrics of one flight, plus ground truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightSummary {
    /// Distance travelled by the vehicle, m (`d`), summed over the dynamics steps.
    pub distance_m: f64,
    /// Filter ticks whose operator reference lies outside the safe set of the filter's
    /// barrier (`min h − d < 0` over the envelope at the reference): the paper's `N_c` of the
    /// teleop input, "time steps with unsafe actions" (a vehicle at that reference collides
    /// with the map's occupied or unknown space).
    pub unsafe_teleop_references: usize,
    /// The same for the applied reference: the paper's `N_c` of the filtered input.
    pub unsafe_applied_references: usize,
    /// Filter ticks whose operator reference violated the (stricter) CBF condition, robust
    /// margin included (a reference only clipped by the step bound does not count).
    pub unsafe_teleop_ticks: usize,
    /// Filter ticks whose *applied* reference violated it (the ticks the filter could not
    /// certify, the teleop count without the filter).
    pub unsafe_applied_ticks: usize,
    /// Smallest `h − d` of the filter's barrier at the filter ticks, m (`h_min`; the
    /// mapped TESDF when mapping, not the truth: see `min_clearance_bound_m` for that).
    pub h_min_m: f64,
    /// Mean correction `‖δu‖` over the ticks, m.
    pub mean_correction_m: f64,
    /// The least mean correction a filter that passes only references with `h − d ≥ 0` could
    /// make with this operator, m: the mean over the ticks of `max(0, −(h − d))` at the
    /// operator's reference (as `mean_correction_m`, over every tick). `h` is a distance, so a
    /// reference must move at least as far as its barrier has to rise. An estimate from below
    /// where the operator's reference is deeper than the field's truncation (0.5 m) in occupied
    /// or unknown space, and under a stricter clearance at rest; exact only for a 1-Lipschitz
    /// field (the TESDF's trilinear interpolation is within `√3` of it).
    pub correction_floor_m: f64,
    /// Filter ticks at which the operator's reference was in the safe set (`min h − d ≥ 0`
    /// over the envelope placed there).
    pub safe_teleop_ticks: usize,
    /// Mean correction over those ticks, m: what the filter changed of references it could
    /// have flown as they were, apart from where their flights led (`mean_correction_m` also
    /// counts the ticks at which the operator pushed into an obstacle or unknown space).
    pub mean_correction_safe_teleop_m: f64,
    /// Filter ticks at which the vehicle and the operator's reference were both at least
    /// [`FREE_SPACE_CLEARANCE_M`] inside the safe set (`min h − d` over the envelope): the
    /// ticks at which a transparent filter leaves the reference alone.
    pub free_space_ticks: usize,
    /// Those of them at which the applied reference was the operator's, bit for bit.
    pub free_space_untouched_ticks: usize,
    /// Filter ticks at which the fail-safe held the vehicle.
    pub fail_safe_ticks: usize,
    /// The same, by reason.
    pub fail_safe: FailSafeCounts,
    /// Dynamics steps at which the body box intersected the true geometry.
    pub collision_steps: usize,
    /// Smallest true distance from the vehicle's centre to the geometry, minus the body's
    /// circumscribed radius, over the dynamics steps: a lower bound on the true clearance of
    /// the body, m.
    pub min_clearance_bound_m: f64,
    /// Root mean square of the estimated position's error at the filter ticks, m.
    pub position_error_rms_m: f64,
    /// Largest error of the estimated position at the filter ticks, m.
    pub position_error_max_m: f64,
}

/// How far inside the safe set (`min h − d`, m) the vehicle and the operator's reference must
/// both be for a tick to count in [`FlightSummary::free_space_ticks`].
pub const FREE_SPACE_CLEARANCE_M: f64 = 0.3;

impl Default for FlightSummary {
    /// The summary of a flight with no tick yet: every count 0, `h_min` and the clearance
    /// `+∞`.
    fn default() -> Self {
        Self {
            distance_m: 0.0,
            unsafe_teleop_references: 0,
            unsafe_applied_references: 0,
            unsafe_teleop_ticks: 0,
            unsafe_applied_ticks: 0,
            h_min_m: f64::INFINITY,
            mean_correction_m: 0.0,
            correction_floor_m: 0.0,
            safe_teleop_ticks: 0,
            mean_correction_safe_teleop_m: 0.0,
            free_space_ticks: 0,
            free_space_untouched_ticks: 0,
            fail_safe_ticks: 0,
            fail_safe: FailSafeCounts::default(),
            collision_steps: 0,
            min_clearance_bound_m: f64::INFINITY,
            position_error_rms_m: 0.0,
            position_error_max_m: 0.0,
        }
    }
}

impl FlightSummary {
    /// The fraction of the free-space ticks at which the reference passed untouched (NaN
    /// without any).
    #[must_use]
    pub fn transparency(&self) -> f64 {
        self.free_space_untouched_ticks as f64 / self.free_space_ticks as f64
    }
}

/// A flight and its record.
#[derive(Clone, Debug)]
pub struct FlightReport {
    /// One record per filter tick.
    pub ticks: Vec<TickRecord>,
    /// The metrics.
    pub summary: FlightSummary,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Wall-clock time of the run, s (not part of the deterministic results).
    pub wall_time_s: f64,
}

impl FlightReport {
    /// Simulated seconds per wall-clock second (≥ 1: faster than real time).
    #[must_use]
    pub fn real_time_factor(&self) -> f64 {
        self.sim_time_s / self.wall_time_s.max(1e-9)
    }

    /// The fraction of the filter ticks at which the operator's reference was in the safe set
    /// ([`FlightSummary::safe_teleop_ticks`]; 0 without ticks).
    #[must_use]
    pub fn safe_teleop_share(&self) -> f64 {
        self.summary.safe_teleop_ticks as f64 / self.ticks.len().max(1) as f64
    }
}

/// The running sums of a flight's metrics.
pub(crate) struct Metrics {
    pub(crate) records: Vec<TickRecord>,
    pub(crate) summary: FlightSummary,
    error_sq_sum: f64,
    estimated_ticks: usize,
}

impl Metrics {
    pub(crate) fn new(capacity: usize) -> Self {
        Self {
            records: Vec::with_capacity(capacity),
            summary: FlightSummary::default(),
            error_sq_sum: 0.0,
            estimated_ticks: 0,
        }
    }

    /// One certification: its record and its share of the metrics. `filtering`: whether the
    /// filter's decision was flown (else the operator's reference was, the filter running in
    /// the shadow).
    pub(crate) fn filter_tick(
        &mut self,
        t_s: f64,
        truth: &QuadrotorState,
        estimate: Option<&StateEstimate>,
        reference: &Reference,
        decision: &Decision,
        filtering: bool,
    ) {
        let summary = &mut self.summary;
        if let Some(reason) = decision.fail_safe {
            summary.fail_safe.count(reason);
            summary.fail_safe_ticks += 1;
        }
        if decision.teleop_violates_cbf {
            summary.unsafe_teleop_ticks += 1;
        }
        let applied_violates = if filtering {
            !decision.certified
        } else {
            decision.teleop_violates_cbf
        };
        summary.unsafe_applied_ticks += usize::from(applied_violates);
        summary.unsafe_teleop_references += usize::from(decision.teleop_h_m < 0.0);
        summary.unsafe_applied_references += usize::from(decision.applied_h_m < 0.0);
        if decision.h_m.is_finite() {
            summary.h_min_m = summary.h_min_m.min(decision.h_m);
        }
        let correction_m = (decision.applied_w - reference.position_w).norm();
        if decision.h_m >= FREE_SPACE_CLEARANCE_M && decision.teleop_h_m >= FREE_SPACE_CLEARANCE_M {
            summary.free_space_ticks += 1;
            let same = decision
                .applied_w
                .iter()
                .zip(reference.position_w.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits());
            summary.free_space_untouched_ticks += usize::from(same);
        }
        // (An operator's reference that is not a point has no distance to correct: a NaN would
        // spoil the mean. A reference 1 km away counts its 1 km.)
        if correction_m.is_finite() {
            summary.mean_correction_m += correction_m;
        }
        if decision.teleop_h_m < 0.0 {
            summary.correction_floor_m -= decision.teleop_h_m;
        }
        if decision.teleop_h_m >= 0.0 {
            summary.safe_teleop_ticks += 1;
            summary.mean_correction_safe_teleop_m += correction_m;
        }
        let record = TickRecord {
            t_s,
            position_w: truth.position_w,
            estimated_w: estimate.map(|e| e.position_w),
            teleop_w: reference.position_w,
            teleop_yaw_rad: reference.yaw_rad,
            applied_w: decision.applied_w,
            h_m: decision.h_m,
            teleop_h_m: decision.teleop_h_m,
            applied_h_m: decision.applied_h_m,
            correction_m,
            status: decision.status,
            fail_safe: decision.fail_safe,
            clearance_m: f64::INFINITY,
            collided: false,
        };
        if let Some(e) = &record.estimated_w {
            let err = (e - truth.position_w).norm();
            self.error_sq_sum += err * err;
            self.estimated_ticks += 1;
            self.summary.position_error_max_m = self.summary.position_error_max_m.max(err);
        }
        self.records.push(record);
    }

    /// The collision and clearance of the dynamics steps of one controller tick.
    pub(crate) fn after_tick(&mut self, collided: bool, clearance_m: f64) {
        self.summary.min_clearance_bound_m = self.summary.min_clearance_bound_m.min(clearance_m);
        if let Some(last) = self.records.last_mut() {
            last.collided |= collided;
            last.clearance_m = last.clearance_m.min(clearance_m);
        }
    }

    /// The summary: the sums turned into means.
    pub(crate) fn finish(&self) -> FlightSummary {
        let mut summary = self.summary;
        if !self.records.is_empty() {
            summary.mean_correction_m /= self.records.len() as f64;
            summary.correction_floor_m /= self.records.len() as f64;
        }
        if summary.safe_teleop_ticks > 0 {
            summary.mean_correction_safe_teleop_m /= summary.safe_teleop_ticks as f64;
        }
        if self.estimated_ticks > 0 {
            summary.position_error_rms_m = (self.error_sq_sum / self.estimated_ticks as f64).sqrt();
        }
        summary
    }
}
