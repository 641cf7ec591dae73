#![allow(missing_docs, clippy::unwrap_used, clippy::print_stdout)]
use cbf_filter::Barrier;
use sim_sensors::worlds;
use teleop_safety::*;
fn main() {
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let mut ps = PerceptionSettings::default();
    ps.camera = ps.camera.scaled(0.25);
    ps.depth_rate_hz = 10.0;
    let mut perception = MappedPerception::new(&world, &start, ps).unwrap();
    let (mut operator, _) = teleop_safety::scenario::through_obstacles(
        &world,
        &worlds::START_POINT,
        1,
        &Default::default(),
    );
    let settings = FlightSettings {
        start_w: start,
        ..FlightSettings::default()
    };
    let mut flight = Flight::new(&world, settings).unwrap();
    let report = flight.run(&mut operator, &mut perception, 8.0).unwrap();
    println!("{:?}", report.summary);
    let (pts, d) =
        VehicleExtent::default().points(&(nalgebra::Vector3::new(0.38, 0.38, 0.24) / 2.0));
    let x = flight.state().position_w;
    let q = flight.state().q_w_b;
    println!("d {d} at {:?} yaw {}", x, flight.state().yaw_rad());
    let mut best = (
        f64::INFINITY,
        nalgebra::Vector3::zeros(),
        nalgebra::Vector3::zeros(),
    );
    for p in pts {
        let w = x + q * p;
        let (h, g) = perception.value_and_gradient(&w);
        if h < best.0 {
            best = (h, w, g);
        }
    }
    println!("min h {:.3} at {:?} grad {:?}", best.0, best.1, best.2);
    // walk along -grad until unknown
    let mut p = best.1;
    for _ in 0..20 {
        p -= best.2.normalize() * 0.05;
        let (h, _) = perception.value_and_gradient(&p);
        println!(
            "  {:?} h {:.3} occ {:?}",
            p,
            h,
            perception.map().occupancy_at(&nalgebra::Point3::from(p))
        );
    }
    let last = report.ticks.last().unwrap();
    println!("teleop {:?} applied {:?}", last.teleop_w, last.applied_w);
}
