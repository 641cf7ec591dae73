//! Reading what a user hands the field on the command line: a saved map file and query points
//! (`x,y,z`, one a line), and the table of `h` and `grad h` at those points. Used by the `slice`
//! example; every bad input is an error, never a panic.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Point3;
use occmap_octree::OccupancyMap;

use crate::error::TesdfError;
use crate::field::Tesdf;

/// Reads a map saved by [`OccupancyMap::save_file`].
pub fn load_map_file(path: impl AsRef<Path>) -> Result<OccupancyMap, TesdfError> {
    let path = path.as_ref();
    OccupancyMap::load_file(path).map_err(|e| TesdfError::MapFile {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// One point `x,y,z` (metres; spaces around the numbers allowed). `what` names the point's
/// origin in the error (e.g. `"--point"` or `"points.csv line 3"`).
pub fn parse_point(text: &str, what: &str) -> Result<Point3<f64>, TesdfError> {
    let bad = |reason: String| TesdfError::InvalidPoint {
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
pub fn parse_points_csv(text: &str, name: &str) -> Result<Vec<Point3<f64>>, TesdfError> {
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
pub fn read_points_csv(path: impl AsRef<Path>) -> Result<Vec<Point3<f64>>, TesdfError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| TesdfError::Io {
        path: path.to_path_buf(),
        message: format!("reading: {e}"),
    })?;
    parse_points_csv(&text, &path.display().to_string())
}

/// The header of [`sample_table`].
pub const SAMPLE_TABLE_HEADER: &str = "x,y,z,h_m,grad_x,grad_y,grad_z,status";

/// `h` and `grad h` at each point, as CSV lines under [`SAMPLE_TABLE_HEADER`] (6 decimals;
/// status `Mapped`, `Unmapped` or `NotFinite`).
pub fn sample_table(field: &Tesdf, points: &[Point3<f64>]) -> String {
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
