//! The fuzz targets' bodies: every parser and loader of the workspace's files, fed arbitrary
//! bytes. Shared, by `#[path]`, by the cargo-fuzz binaries (`fuzz_targets/`, nightly) and by
//! the test that replays the committed corpus on stable (`tests/fuzz_corpus.rs`). A target
//! passes when it returns: errors are expected, panics are the bugs.

use std::path::Path;

/// The targets, by the name of their corpus folder (`fuzz/corpus/<name>`).
pub(crate) const TARGETS: &[&str] = &[
    "euroc_csv",
    "euroc_yaml",
    "tum",
    "seven_scenes",
    "timestamp",
    "scene_json",
    "obj",
    "map_file",
    "operator_csv",
    "flight_settings_toml",
    "mavlink",
];

/// Runs target `name` on `data`; an unknown name panics (a test's mistake, not an input's).
pub(crate) fn run(name: &str, data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let p = Path::new("fuzz.txt");
    match name {
        "euroc_csv" => {
            use sensor_types::ReadOptions;
            use sensor_types::euroc::*;
            for options in [ReadOptions::default(), ReadOptions::STRICT] {
                let mut skipped = Vec::new();
                let _ = parse_imu_csv_with(p, &text, options, &mut skipped);
                let _ = parse_image_csv_with(p, &text, options, &mut skipped);
                let _ = parse_ground_truth_csv_with(p, &text, options, &mut skipped);
                let _ = parse_leica_csv_with(p, &text, options, &mut skipped);
            }
        }
        "euroc_yaml" => {
            let _ = sensor_types::euroc::parse_camera_yaml(p, &text);
            let _ = sensor_types::euroc::parse_imu_yaml(p, &text);
        }
        "tum" => {
            use sensor_types::tum::*;
            let mut skipped = Vec::new();
            let _ = parse_tum_trajectory_with(
                p,
                &text,
                sensor_types::ReadOptions::default(),
                &mut skipped,
            );
            let _ = parse_tum_file_list_with(
                p,
                &text,
                sensor_types::ReadOptions::default(),
                &mut skipped,
            );
            let _ = parse_tum_trajectory(p, &text);
        }
        "seven_scenes" => {
            let _ = sensor_types::seven_scenes::parse_pose_matrix(p, &text);
            let _ = sensor_types::seven_scenes::parse_intrinsics(p, &text);
        }
        "timestamp" => {
            for line in text.lines() {
                let _ = sensor_types::Timestamp::parse_decimal_secs(line);
                let _ = sensor_types::Timestamp::parse_decimal_nanos(line);
            }
        }
        "scene_json" => {
            // A base folder that does not exist: meshes it names fail to load, as errors.
            let _ = sim_sensors::World::from_scene_json(&text, Path::new("/nonexistent-fuzz-base"));
        }
        "obj" => {
            let _ = sim_sensors::parse_obj(&text);
        }
        "map_file" => {
            let _ = occmap_octree::OccupancyMap::from_bytes(data);
        }
        "operator_csv" => {
            let _ = teleop_sim::ReplayOperator::from_csv(&text);
        }
        "flight_settings_toml" => {
            let _ = toml::from_str::<teleop_sim::FlightSettings>(&text);
        }
        "mavlink" => {
            use teleop_mavlink::{Counters, FrameDecoder, encode};
            // As one UDP datagram: every frame found is counted as one.
            let mut counters = Counters::default();
            let frames = FrameDecoder::new().decode_datagram(data, &mut counters);
            assert_eq!(frames.len() as u64, counters.frames);
            // As a serial stream cut where the first byte says: the same frames (a datagram
            // drops only what a stream would still wait for).
            let cut = data
                .first()
                .map_or(0, |&b| usize::from(b) % (data.len() + 1));
            let mut stream = FrameDecoder::new();
            let mut c = Counters::default();
            let mut streamed = stream.decode_stream(&data[..cut], &mut c);
            streamed.extend(stream.decode_stream(&data[cut..], &mut c));
            assert_eq!(streamed.len(), frames.len());
            // Every frame decoded encodes to bytes that decode to a frame encoding to the
            // same bytes (compared as bytes: a NaN field is not equal to itself).
            for f in &frames {
                let bytes = encode(f.header, &f.message);
                let back = FrameDecoder::new().decode_datagram(&bytes, &mut Counters::default());
                assert_eq!(back.len(), 1);
                assert_eq!(encode(back[0].header, &back[0].message), bytes);
            }
        }
        other => panic!("no fuzz target `{other}`"),
    }
}
