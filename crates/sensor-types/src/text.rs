//! Small helpers for line-oriented text formats (CSV, TUM).

use std::path::Path;

use crate::Timestamp;
use crate::error::DatasetError;

/// Data lines of a text file: 1-based line number and trimmed content, skipping blank lines
/// and `#` comments.
pub(crate) fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    // A UTF-8 byte-order mark (some Windows tools write one) is not part of the first line.
    text.strip_prefix('\u{feff}')
        .unwrap_or(text)
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Splits a CSV line into trimmed fields, checking the count (a trailing comma dropped).
pub(crate) fn csv_fields<'a>(
    path: &Path,
    line: usize,
    content: &'a str,
    expected: usize,
) -> Result<Vec<&'a str>, DatasetError> {
    csv_fields_of(path, line, content, &[expected])
}

/// Parses a nanosecond timestamp field: an integer, or exactly in scientific notation
/// ([`Timestamp::parse_decimal_nanos`]).
pub(crate) fn parse_ns(path: &Path, line: usize, field: &str) -> Result<Timestamp, DatasetError> {
    Timestamp::parse_decimal_nanos(field).ok_or_else(|| {
        DatasetError::parse(path, line, format!("`{field}` is not a timestamp in ns"))
    })
}

/// Parses a finite `f64` field.
pub(crate) fn parse_f64(path: &Path, line: usize, field: &str) -> Result<f64, DatasetError> {
    match field.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(DatasetError::parse(
            path,
            line,
            format!("`{field}` is not a finite number"),
        )),
    }
}

/// A pose from a position and a quaternion read from a file: the quaternion must be within a
/// factor 2 of unit norm (a typo, not a rounding) and is normalised.
pub(crate) fn pose_from(
    path: &Path,
    line: usize,
    position: [f64; 3],
    q: nalgebra::Quaternion<f64>,
) -> Result<nalgebra::Isometry3<f64>, DatasetError> {
    if !(q.norm() > 0.5 && q.norm() < 2.0) {
        return Err(DatasetError::parse(
            path,
            line,
            format!("quaternion norm {} is not close to 1", q.norm()),
        ));
    }
    Ok(nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(position[0], position[1], position[2]),
        nalgebra::UnitQuaternion::from_quaternion(q),
    ))
}

/// Parses `n` consecutive finite numbers.
pub(crate) fn parse_f64s<const N: usize>(
    path: &Path,
    line: usize,
    fields: &[&str],
) -> Result<[f64; N], DatasetError> {
    let mut out = [0.0; N];
    if fields.len() < N {
        return Err(DatasetError::parse(path, line, "too few fields"));
    }
    for (o, f) in out.iter_mut().zip(fields) {
        *o = parse_f64(path, line, f)?;
    }
    Ok(out)
}

/// How a reader treats a malformed row of a line-oriented file.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct ReadOptions {
    /// `false` (the default): a malformed row is skipped with a `log` warning naming the file
    /// and line, and counted ([`SkippedRow`]); `true`: it is an error. A long recording with
    /// one truncated line keeps everything else.
    pub strict: bool,
}

impl ReadOptions {
    /// Malformed rows are errors.
    pub const STRICT: Self = Self { strict: true };
}

/// A row a lenient reader skipped, and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SkippedRow {
    /// The file.
    pub path: std::path::PathBuf,
    /// Its 1-based line.
    pub line: usize,
    /// What was wrong with it.
    pub reason: String,
}

/// Warnings for at most this many skipped rows of one file; the rest are summed up.
const WARNINGS_PER_FILE: usize = 5;

/// Parses every data line of `text` with `row`. A row that fails is an error under
/// `options.strict`, and otherwise skipped: appended to `skipped`, with a warning.
pub(crate) fn parse_rows<T>(
    path: &Path,
    text: &str,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
    mut row: impl FnMut(usize, &str) -> Result<T, DatasetError>,
) -> Result<Vec<T>, DatasetError> {
    let mut out = Vec::new();
    let mut n_skipped = 0;
    for (line, content) in data_lines(text) {
        match row(line, content) {
            Ok(v) => out.push(v),
            Err(e) if !options.strict => {
                n_skipped += 1;
                if n_skipped <= WARNINGS_PER_FILE {
                    log::warn!("{e}; row skipped");
                }
                let reason = match e {
                    DatasetError::Parse { message, .. } => message,
                    other => other.to_string(),
                };
                skipped.push(SkippedRow {
                    path: path.to_path_buf(),
                    line,
                    reason,
                });
            }
            Err(e) => return Err(e),
        }
    }
    if n_skipped > WARNINGS_PER_FILE {
        log::warn!(
            "{}: {} malformed rows skipped in all ({} more than warned of)",
            path.display(),
            n_skipped,
            n_skipped - WARNINGS_PER_FILE
        );
    }
    Ok(out)
}

/// Splits a CSV line into trimmed fields (a trailing comma dropped) and checks that their
/// count is one of `allowed`.
pub(crate) fn csv_fields_of<'a>(
    path: &Path,
    line: usize,
    content: &'a str,
    allowed: &[usize],
) -> Result<Vec<&'a str>, DatasetError> {
    let mut fields: Vec<&str> = content.split(',').map(str::trim).collect();
    // Trailing commas (some exporters write one) are not fields.
    while !allowed.contains(&fields.len()) && fields.last() == Some(&"") {
        fields.pop();
    }
    if !allowed.contains(&fields.len()) {
        let expected: Vec<String> = allowed.iter().map(ToString::to_string).collect();
        return Err(DatasetError::parse(
            path,
            line,
            format!(
                "expected {} comma-separated fields, found {}",
                expected.join(" or "),
                fields.len()
            ),
        ));
    }
    Ok(fields)
}
