//! The flight's figures as PNG: `h` and `|δu|` over time (paper Fig. 6) and the top-down
//! trajectory with teleop and filtered references over the map (Figs. 1 and 7). A small raster
//! canvas with a 3 x 5 pixel font for the axis labels: enough for a plot, no font files.

use std::path::Path;

use occmap_octree::{Occupancy, OccupancySource};

use crate::{SimError, TickRecord};

/// An RGB raster, row-major from the top-left.
#[derive(Clone, Debug)]
pub struct Canvas {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
}

/// Colours of the figures.
pub mod colours {
    /// Teleoperation references (red, as in the paper).
    pub const TELEOP: [u8; 3] = [215, 40, 40];
    /// Filtered references (blue).
    pub const FILTERED: [u8; 3] = [30, 90, 220];
    /// The true trajectory (black).
    pub const TRAJECTORY: [u8; 3] = [0, 0, 0];
    /// Collisions (magenta).
    pub const COLLISION: [u8; 3] = [230, 0, 230];
    /// Axes and labels.
    pub const AXIS: [u8; 3] = [60, 60, 60];
    /// Grid lines.
    pub const GRID: [u8; 3] = [225, 225, 225];
}

/// 3 x 5 glyphs, one row of 3 bits per entry (top row first, bit 2 = left).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '-' => [0, 0, 7, 0, 0],
        '.' => [0, 0, 0, 0, 2],
        '|' => [2, 2, 2, 2, 2],
        '[' => [6, 4, 4, 4, 6],
        ']' => [3, 1, 1, 1, 3],
        '(' => [2, 4, 4, 4, 2],
        ')' => [2, 1, 1, 1, 2],
        ':' => [0, 2, 0, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        '+' => [0, 2, 7, 2, 0],
        ' ' => [0, 0, 0, 0, 0],
        'a' => [0, 6, 3, 5, 7],
        'c' => [0, 7, 4, 4, 7],
        'd' => [1, 1, 7, 5, 7],
        'e' => [7, 5, 7, 4, 7],
        'f' => [3, 4, 7, 4, 4],
        'g' => [7, 5, 7, 1, 6],
        'h' => [4, 4, 7, 5, 5],
        'i' => [2, 0, 2, 2, 2],
        'l' => [6, 2, 2, 2, 7],
        'm' => [0, 7, 7, 5, 5],
        'n' => [0, 6, 5, 5, 5],
        'o' => [0, 7, 5, 5, 7],
        'p' => [0, 7, 5, 7, 4],
        'r' => [0, 7, 4, 4, 4],
        's' => [0, 7, 6, 1, 7],
        't' => [4, 7, 4, 4, 7],
        'u' => [0, 5, 5, 5, 7],
        'w' => [0, 5, 5, 7, 7],
        'x' => [0, 5, 2, 2, 5],
        'y' => [0, 5, 7, 1, 6],
        'z' => [0, 7, 2, 4, 7],
        _ => return None,
    })
}

impl Canvas {
    /// A white canvas.
    #[must_use]
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            rgb: vec![255; 3 * width * height],
        }
    }

    /// Width and height in pixels.
    #[must_use]
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// The colour at a pixel.
    #[must_use]
    pub fn pixel(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        (x < self.width && y < self.height).then(|| {
            let i = 3 * (y * self.width + x);
            [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
        })
    }

    /// Sets a pixel; outside the canvas nothing happens.
    pub fn set(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = 3 * (y as usize * self.width + x as usize);
            self.rgb[i..i + 3].copy_from_slice(&colour);
        }
    }

    /// A filled square of side `2 r + 1` centred on a pixel.
    pub fn dot(&mut self, x: i64, y: i64, r: i64, colour: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                self.set(x + dx, y + dy, colour);
            }
        }
    }

    /// A straight line (Bresenham), clipped to the canvas. Non-finite ends draw nothing.
    pub fn line(&mut self, a: (f64, f64), b: (f64, f64), colour: [u8; 3]) {
        let finite = [a.0, a.1, b.0, b.1]
            .iter()
            .all(|v| v.is_finite() && v.abs() < 1e7);
        if !finite {
            return;
        }
        let (mut x0, mut y0) = (a.0.round() as i64, a.1.round() as i64);
        let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let mut err = dx + dy;
        loop {
            self.set(x0, y0, colour);
            if x0 == x1 && y0 == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x0 += sx;
            }
            if e2 <= dx {
                err += dx;
                y0 += sy;
            }
        }
    }

    /// Text with the 3 x 5 font scaled by `scale`, top-left at `(x, y)`; unknown characters
    /// are left blank.
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: i64, colour: [u8; 3]) {
        let mut cx = x;
        for c in text.chars() {
            if let Some(rows) = glyph(c.to_ascii_lowercase()) {
                for (r, bits) in rows.iter().enumerate() {
                    for col in 0..3 {
                        if bits & (4 >> col) != 0 {
                            for sy in 0..scale {
                                for sx in 0..scale {
                                    self.set(
                                        cx + col * scale + sx,
                                        y + r as i64 * scale + sy,
                                        colour,
                                    );
                                }
                            }
                        }
                    }
                }
            }
            cx += 4 * scale;
        }
    }

    /// Writes the canvas as an 8-bit RGB PNG.
    ///
    /// # Errors
    /// [`SimError::Output`] if the file cannot be written.
    pub fn write_png(&self, path: impl AsRef<Path>) -> Result<(), SimError> {
        let path = path.as_ref();
        sensor_types::png_io::write_png_rgb8(path, self.width, self.height, &self.rgb).map_err(
            |e| SimError::Output {
                path: path.display().to_string(),
                reason: e.to_string(),
            },
        )
    }
}

/// A rectangle of the canvas showing `[x0, x1] x [y0, y1]` in data units.
struct Axes {
    left: f64,
    top: f64,
    width: f64,
    height: f64,
    x: (f64, f64),
    y: (f64, f64),
}

impl Axes {
    fn px(&self, x: f64, y: f64) -> (f64, f64) {
        (
            self.left + (x - self.x.0) / (self.x.1 - self.x.0) * self.width,
            self.top + (self.y.1 - y) / (self.y.1 - self.y.0) * self.height,
        )
    }

    /// Frame, grid and tick labels at "nice" steps, and the axis titles.
    fn draw(&self, canvas: &mut Canvas, x_title: &str, y_title: &str) {
        let (l, t, w, h) = (self.left, self.top, self.width, self.height);
        for (step, vertical) in [
            (nice_step(self.x.1 - self.x.0), true),
            (nice_step(self.y.1 - self.y.0), false),
        ] {
            let range = if vertical { self.x } else { self.y };
            let first = (range.0 / step).ceil() as i64;
            let last = (range.1 / step).floor() as i64;
            for k in first..=last {
                let v = k as f64 * step;
                let label = format_tick(v, step);
                if vertical {
                    let (px, _) = self.px(v, self.y.0);
                    canvas.line((px, t), (px, t + h), colours::GRID);
                    canvas.text(
                        px as i64 - 2 * label.len() as i64,
                        (t + h) as i64 + 5,
                        &label,
                        1,
                        colours::AXIS,
                    );
                } else {
                    let (_, py) = self.px(self.x.0, v);
                    canvas.line((l, py), (l + w, py), colours::GRID);
                    canvas.text(
                        l as i64 - 4 * label.len() as i64 - 4,
                        py as i64 - 2,
                        &label,
                        1,
                        colours::AXIS,
                    );
                }
            }
        }
        for (a, b) in [
            ((l, t), (l + w, t)),
            ((l + w, t), (l + w, t + h)),
            ((l + w, t + h), (l, t + h)),
            ((l, t + h), (l, t)),
        ] {
            canvas.line(a, b, colours::AXIS);
        }
        canvas.text(
            (l + w / 2.0) as i64 - 4 * x_title.len() as i64,
            (t + h) as i64 + 14,
            x_title,
            2,
            colours::AXIS,
        );
        canvas.text(l as i64, t as i64 - 14, y_title, 2, colours::AXIS);
    }
}

/// 1, 2 or 5 times a power of ten, giving 4 to 10 ticks over `range`.
fn nice_step(range: f64) -> f64 {
    if !(range.is_finite() && range > 0.0) {
        return 1.0;
    }
    let raw = range / 6.0;
    let p = 10f64.powf(raw.log10().floor());
    let m = raw / p;
    p * if m < 1.5 {
        1.0
    } else if m < 3.5 {
        2.0
    } else if m < 7.5 {
        5.0
    } else {
        10.0
    }
}

fn format_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil() as usize
    };
    let s = format!("{v:.decimals$}");
    if s == "-0" || s.starts_with("-0.") && s.trim_start_matches("-0.").chars().all(|c| c == '0') {
        s.trim_start_matches('-').to_string()
    } else {
        s
    }
}

fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        (0.0, 1.0)
    } else if hi - lo < 1e-9 {
        (lo - 0.5, hi + 0.5)
    } else {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    }
}

/// Paper Fig. 6: the barrier at the vehicle `h − d` (top, with the zero line) and the
/// correction `‖δu‖` (bottom) over time, one point per filter tick; fail-safe ticks in magenta.
#[must_use]
pub fn barrier_and_correction(ticks: &[TickRecord]) -> Canvas {
    let (w, h) = (900usize, 560usize);
    let mut canvas = Canvas::new(w, h);
    let t_range = span(ticks.iter().map(|t| t.t_s));
    let h_range = span(ticks.iter().map(|t| t.h_m).chain([0.0]));
    let c_range = span(ticks.iter().map(|t| t.correction_m).chain([0.0]));
    let top = Axes {
        left: 70.0,
        top: 30.0,
        width: 800.0,
        height: 200.0,
        x: t_range,
        y: h_range,
    };
    let bottom = Axes {
        left: 70.0,
        top: 300.0,
        width: 800.0,
        height: 200.0,
        x: t_range,
        y: c_range,
    };
    top.draw(&mut canvas, "t [s]", "h - d [m]");
    bottom.draw(&mut canvas, "t [s]", "|du| [m]");
    canvas.line(
        top.px(t_range.0, 0.0),
        top.px(t_range.1, 0.0),
        colours::TELEOP,
    );
    for pair in ticks.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        canvas.line(
            top.px(a.t_s, a.h_m),
            top.px(b.t_s, b.h_m),
            colours::FILTERED,
        );
        canvas.line(
            bottom.px(a.t_s, a.correction_m),
            bottom.px(b.t_s, b.correction_m),
            colours::FILTERED,
        );
    }
    for t in ticks.iter().filter(|t| t.fail_safe.is_some()) {
        let (x, y) = bottom.px(t.t_s, t.correction_m);
        canvas.dot(x as i64, y as i64, 1, colours::COLLISION);
    }
    canvas
}

/// Paper Figs. 1 and 7: top-down view at height `z_m` of the map (free / occupied / unknown as
/// in the TESDF slice), the true trajectory (black), the teleop references (red) and the
/// filtered ones (blue), and collisions (magenta).
#[must_use]
pub fn top_down(ticks: &[TickRecord], map: &impl OccupancySource, z_m: f64) -> Canvas {
    let xs = ticks
        .iter()
        .flat_map(|t| [t.position_w.x, t.teleop_w.x, t.applied_w.x]);
    let ys = ticks
        .iter()
        .flat_map(|t| [t.position_w.y, t.teleop_w.y, t.applied_w.y]);
    let (mut x_range, mut y_range) = (span(xs), span(ys));
    // Some map around the path, and equal scales on both axes.
    x_range = (x_range.0 - 1.5, x_range.1 + 1.5);
    y_range = (y_range.0 - 1.5, y_range.1 + 1.5);
    let plot = 760.0;
    let scale = plot / (x_range.1 - x_range.0).max(y_range.1 - y_range.0);
    let (pw, ph) = (
        (x_range.1 - x_range.0) * scale,
        (y_range.1 - y_range.0) * scale,
    );
    let mut canvas = Canvas::new(pw as usize + 110, ph as usize + 80);
    let axes = Axes {
        left: 70.0,
        top: 30.0,
        width: pw,
        height: ph,
        x: x_range,
        y: y_range,
    };
    let s = map.voxel_size_m();
    if s.is_finite() && s > 0.0 {
        let vz = (z_m / s).floor() as i32;
        for row in 0..ph as usize {
            for col in 0..pw as usize {
                let x = x_range.0 + (col as f64 + 0.5) / scale;
                let y = y_range.1 - (row as f64 + 0.5) / scale;
                let voxel = [(x / s).floor() as i32, (y / s).floor() as i32, vz];
                let colour = match map.voxel_occupancy(voxel) {
                    Occupancy::Free => [232, 240, 255],
                    Occupancy::Occupied => [110, 110, 110],
                    Occupancy::Unknown => [255, 255, 255],
                };
                canvas.set(70 + col as i64, 30 + row as i64, colour);
            }
        }
    }
    axes.draw(&mut canvas, "x [m]", "y [m]");
    for t in ticks {
        let (x, y) = axes.px(t.teleop_w.x, t.teleop_w.y);
        canvas.dot(x as i64, y as i64, 1, colours::TELEOP);
    }
    for t in ticks {
        let (x, y) = axes.px(t.applied_w.x, t.applied_w.y);
        canvas.dot(x as i64, y as i64, 1, colours::FILTERED);
    }
    for pair in ticks.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        canvas.line(
            axes.px(a.position_w.x, a.position_w.y),
            axes.px(b.position_w.x, b.position_w.y),
            colours::TRAJECTORY,
        );
    }
    for t in ticks.iter().filter(|t| t.collided) {
        let (x, y) = axes.px(t.position_w.x, t.position_w.y);
        canvas.dot(x as i64, y as i64, 3, colours::COLLISION);
    }
    canvas
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn tick(t_s: f64, x: f64, h_m: f64) -> TickRecord {
        TickRecord {
            t_s,
            position_w: Vector3::new(x, 0.0, 1.0),
            estimated_w: Some(Vector3::new(x, 0.0, 1.0)),
            teleop_w: Vector3::new(x + 0.5, 0.0, 1.0),
            teleop_yaw_rad: 0.0,
            applied_w: Vector3::new(x + 0.1, 0.0, 1.0),
            h_m,
            teleop_h_m: h_m,
            applied_h_m: h_m,
            correction_m: 0.4,
            status: None,
            fail_safe: None,
            clearance_m: 1.0,
            collided: false,
        }
    }

    #[test]
    fn lines_and_text_land_where_asked() {
        let mut c = Canvas::new(40, 20);
        c.line((0.0, 0.0), (39.0, 19.0), [1, 2, 3]);
        assert_eq!(c.pixel(0, 0), Some([1, 2, 3]));
        assert_eq!(c.pixel(39, 19), Some([1, 2, 3]));
        assert_eq!(c.pixel(39, 0), Some([255, 255, 255]));
        // Off-canvas and non-finite lines are clipped, not panics.
        c.line((-100.0, 5.0), (100.0, 5.0), [9, 9, 9]);
        c.line((f64::NAN, 0.0), (1.0, 1.0), [9, 9, 9]);
        assert_eq!(c.pixel(20, 5), Some([9, 9, 9]));
        let mut t = Canvas::new(20, 10);
        t.text(0, 0, "1", 1, [0, 0, 0]);
        // "1" = [2, 6, 2, 2, 7]: the middle column is set on every row.
        assert!((0..5).all(|r| t.pixel(1, r) == Some([0, 0, 0])));
        assert_eq!(t.pixel(0, 0), Some([255, 255, 255]));
    }

    #[test]
    fn tick_steps_are_nice() {
        assert!((nice_step(10.0) - 2.0).abs() < 1e-12);
        assert!((nice_step(0.7) - 0.1).abs() < 1e-12);
        assert!((nice_step(30.0) - 5.0).abs() < 1e-12);
        assert_eq!(format_tick(-0.0, 0.1), "0.0");
        assert_eq!(format_tick(2.0, 0.5), "2.0");
    }

    #[test]
    fn figures_show_the_data() {
        let ticks: Vec<TickRecord> = (0..50)
            .map(|k| {
                tick(
                    f64::from(k) * 0.1,
                    f64::from(k) * 0.05,
                    0.2 - f64::from(k) * 0.005,
                )
            })
            .collect();
        let fig = barrier_and_correction(&ticks);
        let blue = (0..fig.width)
            .flat_map(|x| (0..fig.height).map(move |y| (x, y)))
            .filter(|&(x, y)| fig.pixel(x, y) == Some(colours::FILTERED))
            .count();
        assert!(blue > 500, "{blue}");
        let map = occmap_octree::BlockMapSource::new(0.05);
        let top = top_down(&ticks, &map, 1.0);
        let count = |c: [u8; 3]| {
            (0..top.width)
                .flat_map(|x| (0..top.height).map(move |y| (x, y)))
                .filter(|&(x, y)| top.pixel(x, y) == Some(c))
                .count()
        };
        assert!(count(colours::TRAJECTORY) > 100);
        assert!(count(colours::TELEOP) > 20);
        // Empty records draw axes only, without panicking.
        let _ = barrier_and_correction(&[]);
        let _ = top_down(&[], &map, 1.0);
    }
}
