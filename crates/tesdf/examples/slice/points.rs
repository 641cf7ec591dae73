//! The `slice` example's command-line input: a saved map file and query points (`x,y,z`, one
//! a line), and the table of `h` and `grad h` at those points. Every bad input is an error,
//! never a panic. (The library takes and returns typed values; parsing text is the tool's.)

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::Point3;
use occmap_octree::OccupancyMap;
use tesdf::Tesdf;

/// What can be wrong with the tool's input.
#[derive(Debug, thiserror::Error)]
pub(crate) enum InputError {
    /// A map file could not be read (missing, not a map, corrupt).
    #[error("reading map {path}: {message}")]
    MapFile { path: PathBuf, message: String },
    /// A query point that is not three finite numbers `x,y,z`.
    #[error("{what}: {text:?} is not a point x,y,z: {reason}")]
    InvalidPoint {
        what: String,
        text: String,
        reason: String,
    },
    /// A points file could not be read.
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
}

/// Reads a map saved by [`OccupancyMap::save_file`].
pub(crate) fn load_map_file(path: impl AsRef<Path>) -> Result<OccupancyMap, InputError> {
    let path = path.as_ref();
    OccupancyMap::load_file(path).map_err(|e| InputError::MapFile {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// One point `x,y,z` (metres; spaces around the numbers allowed). `what` names the point's
/// origin in the error (e.g. `"--point"` or `"points.csv line 3"`).
pub(crate) fn parse_point(text: &str, what: &str) -> Result<Point3<f64>, InputError> {
    let bad = |reason: String| InputError::InvalidPoint {
        what: what.to_owned(),
        text: text.to_owned(),
        reason,
    };
    let mut v = [0.0f64; 3];
    let mut n = 0;
    for field in text.split(',') {
        let field = field.trim();
        let x: f64 = field.parse().map_err(|e| bad(format!("{field:?}: {e}")))?;
        if !x.is_finite() {
            return Err(bad(format!("{field:?} is not finite")));
        }
        if n == 3 {
            return Err(bad("more than three numbers".into()));
        }
        v[n] = x;
        n += 1;
    }
    if n != 3 {
        return Err(bad(format!("{n} numbers, expected three")));
    }
    Ok(Point3::new(v[0], v[1], v[2]))
}

/// Points from CSV text, one `x,y,z` a line. Blank lines, lines starting with `#`, and a first
/// line `x,y,z` (a header) are skipped. `name` names the source in errors.
pub(crate) fn parse_points_csv(text: &str, name: &str) -> Result<Vec<Point3<f64>>, InputError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if i == 0 && line.replace(' ', "").eq_ignore_ascii_case("x,y,z") {
            continue;
        }
        out.push(parse_point(line, &format!("{name} line {}", i + 1))?);
    }
    Ok(out)
}

/// Reads a CSV file of points (see [`parse_points_csv`]).
pub(crate) fn read_points_csv(path: impl AsRef<Path>) -> Result<Vec<Point3<f64>>, InputError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| InputError::Io {
        path: path.to_path_buf(),
        message: format!("reading: {e}"),
    })?;
    parse_points_csv(&text, &path.display().to_string())
}

/// The header of [`sample_table`].
pub(crate) const SAMPLE_TABLE_HEADER: &str = "x,y,z,h_m,grad_x,grad_y,grad_z,status";

/// `h` and `grad h` at each point, as CSV lines under [`SAMPLE_TABLE_HEADER`] (6 decimals;
/// status `Mapped`, `Unmapped` or `NotFinite`).
pub(crate) fn sample_table(field: &Tesdf, points: &[Point3<f64>]) -> String {
    let mut out = String::from(SAMPLE_TABLE_HEADER);
    out.push('\n');
    for (p, s) in points.iter().zip(field.samples(points)) {
        // Writing to a String cannot fail.
        let _ = writeln!(
            out,
            "{},{},{},{:.6},{:.6},{:.6},{:.6},{:?}",
            p.x, p.y, p.z, s.h_m, s.gradient.x, s.gradient.y, s.gradient.z, s.status
        );
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)] // tests: a failed unwrap is a failed test
mod tests {
    //! The tool's path: a map saved by `occmap-octree`, read back, its field, its slice
    //! picture and the table of samples at points from a CSV file; and the errors of bad input.
    use super::*;
    use nalgebra::Vector3;
    use occmap_octree::MapSettings;
    use tesdf::{SliceSpec, TesdfSettings, write_slice_png};

    /// A 2 m free room (0.05 m voxels) with an occupied wall at x = 1.0 .. 1.05 m, unknown beyond.
    fn room() -> OccupancyMap {
        let mut map = OccupancyMap::new(MapSettings {
            parallel: false,
            ..MapSettings::default()
        })
        .unwrap();
        for z in 0..20 {
            for y in 0..40 {
                for x in 0..40 {
                    let log_odds = if x == 20 { 2.0 } else { -1.5 };
                    map.set_voxel_log_odds([x, y, z], log_odds);
                }
            }
        }
        map
    }

    fn field_of(map: &OccupancyMap) -> Tesdf {
        let mut field = Tesdf::new(TesdfSettings::default()).unwrap();
        field.update(map).unwrap();
        field
    }

    #[test]
    fn a_saved_map_gives_the_same_field_slice_and_samples() {
        let dir = tempfile::tempdir().unwrap();
        let map = room();
        let path = dir.path().join("room.map");
        map.save_file(&path).unwrap();

        let loaded = load_map_file(&path).unwrap();
        let (a, b) = (field_of(&map), field_of(&loaded));
        assert_eq!(a.stored_blocks(), b.stored_blocks());
        for (block, samples) in a.blocks() {
            let other = b.block_samples(block).unwrap();
            assert!(
                samples
                    .iter()
                    .zip(other)
                    .all(|(x, y)| x.to_bits() == y.to_bits())
            );
        }

        // The picture, as the example writes it.
        let png = dir.path().join("slice.png");
        let spec = SliceSpec::around_observed(&loaded, 0.5).unwrap();
        write_slice_png(&b, &loaded, &spec, &png).unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 100);

        // Points from a CSV file: 0.3 m in front of the wall's face at x = 1.0 m, on the face, in
        // the wall, and far out in unknown space.
        let csv = dir.path().join("points.csv");
        std::fs::write(
            &csv,
            "x,y,z\n# a comment\n0.7, 1.0, 0.5\n\n1.0,1.0,0.5\n1.025,1.0,0.5\n40,0,0\n",
        )
        .unwrap();
        let points = read_points_csv(&csv).unwrap();
        assert_eq!(points.len(), 4);
        let table = sample_table(&b, &points);
        let mut lines = table.lines();
        assert_eq!(lines.next(), Some(SAMPLE_TABLE_HEADER));
        let rows: Vec<Vec<String>> = lines
            .map(|l| l.split(',').map(str::to_owned).collect())
            .collect();
        assert_eq!(rows.len(), 4);
        let num = |r: usize, c: usize| rows[r][c].parse::<f64>().unwrap();
        // Analytic: h = distance to the face, gradient -x.
        assert!((num(0, 3) - 0.3).abs() < 1e-6, "{table}");
        assert!(
            (Vector3::new(num(0, 4), num(0, 5), num(0, 6)) - Vector3::new(-1.0, 0.0, 0.0)).norm()
                < 1e-6
        );
        assert!(num(1, 3).abs() < 1e-6, "{table}");
        assert!(num(2, 3) < 0.0, "{table}");
        assert_eq!(rows[3][3], "-0.500000");
        assert_eq!(rows[3][7], "Unmapped");
        assert_eq!(rows[0][7], "Mapped");
        // The table reports exactly what the field answers.
        for (p, row) in points.iter().zip(&rows) {
            let s = b.sample(p);
            assert_eq!(row[3], format!("{:.6}", s.h_m));
        }
    }

    #[test]
    fn bad_files_and_bad_points_are_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        // Missing, empty, garbage, truncated.
        let missing = dir.path().join("nope.map");
        assert!(matches!(
            load_map_file(&missing),
            Err(InputError::MapFile { .. })
        ));
        let mut saved = Vec::new();
        room().save(&mut saved).unwrap();
        for (name, bytes) in [
            ("empty", Vec::new()),
            ("garbage", b"this is not a map".to_vec()),
            ("truncated", saved[..saved.len() / 2].to_vec()),
        ] {
            let path = dir.path().join(name);
            std::fs::write(&path, &bytes).unwrap();
            let err = load_map_file(&path).unwrap_err();
            assert!(matches!(err, InputError::MapFile { .. }), "{name}: {err}");
            assert!(err.to_string().contains(name), "{err}");
        }
        // Points.
        for bad in ["1,2", "1,2,3,4", "a,b,c", "1,,3", "nan,0,0", "1,2,inf", ""] {
            assert!(
                matches!(
                    parse_point(bad, "--point"),
                    Err(InputError::InvalidPoint { .. })
                ),
                "{bad:?}"
            );
        }
        assert_eq!(
            parse_point(" 1, -2.5 ,3e-1", "--point").unwrap(),
            Point3::new(1.0, -2.5, 0.3)
        );
        let err = parse_points_csv("1,2,3\n4,5\n", "pts.csv").unwrap_err();
        assert!(err.to_string().contains("pts.csv line 2"), "{err}");
        assert!(matches!(
            read_points_csv(dir.path().join("none.csv")),
            Err(InputError::Io { .. })
        ));
    }
}
