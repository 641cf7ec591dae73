//! The figures of the default flight (the depot, the scripted operator of seed 1, the mapped
//! TESDF, the filter's default certification; here with a quarter-resolution camera, the true
//! state and 12 s, so the test stays fast in a debug build): each is drawn, is not blank, and
//! its panels span the flight's data and put it where the data says.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use sensor_types::PinholeCamera;
use sim_sensors::worlds;
use teleop_safety::{MappedPerception, PerceptionSettings};
use teleop_sim::figures::{BarrierAndCorrection, FieldSlice, Panel, Raster, TopDown, colours};
use teleop_sim::scenario::{ScriptSettings, through_obstacles};
use teleop_sim::{DepthCameraSettings, Flight, FlightReport, FlightSettings, record};

fn default_flight() -> (FlightReport, MappedPerception) {
    let world = worlds::depot();
    let start = worlds::START_POINT;
    let settings = FlightSettings {
        start_w: start.coords,
        depth_camera: DepthCameraSettings {
            camera: PinholeCamera::d455_like().scaled(0.25),
            ..DepthCameraSettings::default()
        },
        ..FlightSettings::default()
    };
    let (mut operator, _) = through_obstacles(&world, &start, 1, &ScriptSettings::default());
    let mut perception =
        MappedPerception::new(&start.coords, PerceptionSettings::default()).unwrap();
    let mut flight = Flight::new(&world, settings).unwrap();
    let report = flight.run(&mut operator, &mut perception, 12.0).unwrap();
    perception.complete_field().unwrap();
    (report, perception)
}

/// The smallest and largest finite value.
fn extent(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        })
}

/// The range holds the data, with at most `pad` of the data's extent (plus `extra`) around it.
fn spans(range: (f64, f64), data: (f64, f64), pad: f64, extra: f64) -> bool {
    let slack = pad * (data.1 - data.0) + extra + 1e-9;
    range.0 <= data.0 && range.1 >= data.1 && data.0 - range.0 <= slack && range.1 - data.1 <= slack
}

/// The share of the panel's pixels that are not white.
fn ink(raster: &Raster, panel: &Panel) -> f64 {
    let (l, b) = panel.bottom_left_px;
    let (r, t) = panel.top_right_px;
    let mut inked = 0usize;
    let mut all = 0usize;
    for y in t..b {
        for x in l..r {
            all += 1;
            if raster.pixel(x as usize, y as usize) != Some([255, 255, 255]) {
                inked += 1;
            }
        }
    }
    inked as f64 / all.max(1) as f64
}

#[test]
fn the_default_flights_figures_show_its_data_where_it_is() {
    let (report, perception) = default_flight();
    let ticks = &report.ticks;
    assert!(ticks.len() > 600, "{} ticks", ticks.len());
    let t = extent(ticks.iter().map(|k| k.t_s));
    let z = worlds::START_POINT.z;

    // Fig. 6: both panels span the flight's time and values; the lines are where the data is.
    let (raster, layout) = BarrierAndCorrection { ticks }.render().unwrap();
    let [top, bottom] = &layout.panels[..] else {
        panic!("{layout:?}")
    };
    let h = extent(
        ticks
            .iter()
            .flat_map(|k| [k.h_m, k.teleop_h_m])
            .chain([0.0]),
    );
    let du = extent(ticks.iter().map(|k| k.correction_m).chain([0.0]));
    assert!(spans(top.x_range, t, 0.051, 0.0), "{:?} {t:?}", top.x_range);
    assert!(spans(top.y_range, h, 0.051, 0.0), "{:?} {h:?}", top.y_range);
    assert!(
        spans(bottom.y_range, du, 0.051, 0.0),
        "{:?} {du:?}",
        bottom.y_range
    );
    assert_eq!(top.x_range, bottom.x_range);
    let mut hits = 0;
    let drawn: Vec<_> = ticks
        .iter()
        .filter(|k| k.h_m.is_finite() && k.fail_safe.is_none())
        .collect();
    for k in drawn.iter().step_by(10) {
        let (x, y) = top.pixel_of(k.t_s, k.h_m);
        hits += usize::from(raster.has_colour_near(x, y, 2, colours::FILTERED));
    }
    let sampled = drawn.iter().step_by(10).count();
    assert!(hits * 10 >= sampled * 9, "{hits} of {sampled}");
    assert!(ink(&raster, top) > 0.01 && ink(&raster, bottom) > 0.01);

    // Fig. 7: metric axes of equal scale around the whole flight, the true path in black over
    // the map.
    let fig7 = TopDown::new(ticks, perception.map(), z);
    let (raster, layout) = fig7.render().unwrap();
    let panel = &layout.panels[0];
    let xs = extent(
        ticks
            .iter()
            .flat_map(|k| [k.position_w.x, k.teleop_w.x, k.applied_w.x]),
    );
    let ys = extent(
        ticks
            .iter()
            .flat_map(|k| [k.position_w.y, k.teleop_w.y, k.applied_w.y]),
    );
    assert!(
        spans(panel.x_range, xs, 0.051, 1.5),
        "{:?} {xs:?}",
        panel.x_range
    );
    assert!(
        spans(panel.y_range, ys, 0.051, 1.5),
        "{:?} {ys:?}",
        panel.y_range
    );
    let (sx, sy) = panel.units_per_pixel();
    assert!((sx - sy).abs() < 0.02 * sx, "{sx} vs {sy} m a pixel");
    let on_path = ticks
        .iter()
        .step_by(20)
        .filter(|k| {
            let (x, y) = panel.pixel_of(k.position_w.x, k.position_w.y);
            raster.has_colour_near(x, y, 2, colours::TRAJECTORY)
        })
        .count();
    assert!(
        on_path * 10 >= ticks.iter().step_by(20).count() * 9,
        "{on_path}"
    );
    assert!(raster.count(colours::MAP_FREE) > 10_000);
    assert!(raster.count(colours::MAP_OCCUPIED) > 100);
    assert!(raster.count(colours::TELEOP) > 100 && raster.count(colours::FILTERED) > 100);

    // Fig. 3: the slice spans what the map observed; the field panel shows the field's own
    // value (in its step) at the start, where the vehicle took off in free space.
    let fig3 = FieldSlice::new(perception.field(), perception.map(), z).unwrap();
    let (raster, layout) = fig3.render().unwrap();
    let [occupancy, field, bar] = &layout.panels[..] else {
        panic!("{layout:?}")
    };
    let spec = tesdf::SliceSpec::around_observed(perception.map(), z).unwrap();
    assert!((occupancy.x_range.0 - spec.min_xy_m[0]).abs() < 1e-9);
    assert!((occupancy.y_range.1 - spec.max_xy_m[1]).abs() < 0.05);
    assert_eq!(occupancy.x_range, field.x_range);
    let truncation = perception.field().truncation_m();
    assert_eq!(bar.y_range, (-truncation, truncation));
    let start = worlds::START_POINT;
    let at_start = perception.field().sample(&start).h_m;
    assert!(at_start > 0.0, "{at_start}");
    let (x, y) = field.pixel_of(start.x, start.y);
    let drawn = raster.pixel(x as usize, y as usize).unwrap();
    let (bx, by) = bar.pixel_of(0.5, at_start.min(truncation - 1e-3));
    assert_eq!(Some(drawn), raster.pixel(bx as usize, by as usize));
    assert!(ink(&raster, occupancy) > 0.2 && ink(&raster, field) > 0.5);

    // Written as PNG and SVG beside the flight's other outputs.
    let dir = tempfile::tempdir().unwrap();
    record::write_mapped_flight(dir.path(), &report, &perception, z, None).unwrap();
    for name in ["fig6_h_du", "fig7_top_down", "fig3_tesdf_slice"] {
        let png = std::fs::read(dir.path().join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[1..4], b"PNG", "{name}");
        let svg = std::fs::read_to_string(dir.path().join(format!("{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("</svg>"), "{name}");
    }
}
