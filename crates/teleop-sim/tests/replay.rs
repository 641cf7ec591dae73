//! A recorded flight's `ticks.csv`, replayed as the operator, flies the same operator
//! references again (the file keeps them to the bit), and so the same flight.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use sim_sensors::worlds;
use teleop_sim::scenario::{ScriptSettings, through_obstacles};
use teleop_sim::{
    Flight, FlightReport, FlightSettings, GroundTruthBarrier, Operator, ReplayOperator, record,
};

fn fly(operator: &mut dyn Operator) -> FlightReport {
    let world = worlds::forest();
    let settings = FlightSettings {
        start_w: worlds::START_POINT.coords,
        ..FlightSettings::default()
    };
    let mut barrier = GroundTruthBarrier::new(&world, 0.5);
    let mut flight = Flight::new(&world, settings).unwrap();
    flight.run(operator, &mut barrier, 6.0).unwrap()
}

#[test]
fn a_recorded_flight_replayed_as_the_operator_gives_the_same_references() {
    let world = worlds::forest();
    let (mut script, _) =
        through_obstacles(&world, &worlds::START_POINT, 2, &ScriptSettings::default());
    let recorded = fly(&mut script);
    // The script heads along its first leg, not along x: a replay without the headings
    // would fly another flight.
    let yaw = recorded.ticks[0].teleop_yaw_rad;
    assert!(yaw.abs() > 0.5, "heading {yaw}");

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ticks.csv");
    record::write_ticks_csv(&recorded, &path).unwrap();
    let mut replay = ReplayOperator::from_file(&path).unwrap();
    let replayed = fly(&mut replay);

    assert_eq!(replayed.ticks.len(), recorded.ticks.len());
    for (a, b) in recorded.ticks.iter().zip(&replayed.ticks) {
        assert_eq!(a.t_s.to_bits(), b.t_s.to_bits());
        assert_eq!(a.teleop_w, b.teleop_w, "at {} s", a.t_s);
        assert_eq!(a.teleop_yaw_rad.to_bits(), b.teleop_yaw_rad.to_bits());
    }
    // So the vehicle flies the same flight, to the bit.
    let (ea, eb) = (
        recorded.ticks.last().unwrap().position_w,
        replayed.ticks.last().unwrap().position_w,
    );
    assert_eq!(ea, eb);
}

#[test]
fn a_damaged_ticks_csv_is_an_error_naming_the_line() {
    let header = record::TICKS_CSV_HEADER;
    let fields = header.split(',').count();
    let row = |t: &str| {
        let mut v = vec!["0.0"; fields];
        v[0] = t;
        v.join(",")
    };
    let good = format!("{header}\n{}\n{}\n", row("0.0"), row("0.1"));
    assert!(ReplayOperator::from_csv(&good).is_ok());
    let short = format!("{header}\n{}\n0.2,1,2\n", row("0.0"));
    let e = ReplayOperator::from_csv(&short).unwrap_err();
    assert!(e.contains("line 3"), "{e}");
    let backwards = format!("{header}\n{}\n{}\n", row("0.5"), row("0.1"));
    assert!(
        ReplayOperator::from_csv(&backwards)
            .unwrap_err()
            .contains("line 3")
    );
    let nan = format!("{header}\n{}\n", row("nan"));
    assert!(
        ReplayOperator::from_csv(&nan)
            .unwrap_err()
            .contains("line 2")
    );
    let empty = format!("{header}\n");
    assert!(ReplayOperator::from_csv(&empty).is_err());
    // A file written before the heading was recorded replays with heading 0.
    let old_header = header.trim_end_matches(",teleop_yaw_rad");
    assert!(old_header.len() < header.len());
    let old_row = |t: &str| {
        let mut v = vec!["1.5"; fields - 1];
        v[0] = t;
        v.join(",")
    };
    let old = format!("{old_header}\n{}\n", old_row("0.0"));
    let mut replay = ReplayOperator::from_csv(&old).unwrap();
    let r = replay.reference(0.0, &nalgebra::Vector3::zeros());
    assert_eq!((r.position_w.x, r.yaw_rad), (1.5, 0.0));
}
