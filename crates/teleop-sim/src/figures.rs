//! The flight's figures, drawn with [`plotters`] as PNG or SVG (chosen by the file's
//! extension), text in the DejaVu Sans font shipped with the crate (`assets/`: a subset with
//! Latin, Greek and the mathematical signs the labels use; its licence beside it), so every
//! machine draws the same picture without system fonts:
//!
//! - [`BarrierAndCorrection`], the paper's Fig. 6: `h − d` at the vehicle and at the
//!   operator's reference over time with the `h − d = 0` line, and the correction `‖δu‖`, the
//!   fail-safe ticks marked;
//! - [`TopDown`], Figs. 1 and 7: the map at the flight's height seen from above (free,
//!   occupied, unknown), the operator's references, the filtered ones, the true path and the
//!   collisions, on metric axes of equal scale;
//! - [`FieldSlice`], Fig. 3: the occupancy and the TESDF `h(x)` at one height, with a colour
//!   bar in metres;
//! - [`Table1Chart`]: the paper's Table I next to ours, trial by trial.
//!
//! Each figure [`render`](BarrierAndCorrection::render)s to an RGB [`Raster`] in memory or
//! [`write`](BarrierAndCorrection::write)s a file, and returns the [`Layout`] it drew: for each
//! panel its data ranges and where they landed in pixels, so a caller (or a test) can map data
//! to pixels.
//!
//! ```
//! use nalgebra::Vector3;
//! use teleop_sim::TickRecord;
//! use teleop_sim::figures::{BarrierAndCorrection, colours};
//!
//! let ticks: Vec<TickRecord> = (0..60)
//!     .map(|k| TickRecord {
//!         t_s: f64::from(k) / 6.0,
//!         h_m: 0.3 - 0.004 * f64::from(k),
//!         ..TickRecord::at(Vector3::new(0.1 * f64::from(k), 0.0, 1.0))
//!     })
//!     .collect();
//! let (raster, layout) = BarrierAndCorrection { ticks: &ticks }.render()?;
//! // The top panel spans the flight's time and shows the vehicle's h − d in blue.
//! let top = &layout.panels[0];
//! assert!(top.x_range.0 <= 0.0 && top.x_range.1 >= ticks[59].t_s);
//! let (x, y) = top.pixel_of(ticks[30].t_s, ticks[30].h_m);
//! assert!(raster.has_colour_near(x, y, 2, colours::FILTERED));
//! # Ok::<(), teleop_sim::SimError>(())
//! ```
//!
//! Why `plotters`: axes with readable ticks, legends, colour bars and real text, in PNG and
//! SVG, from a well-kept crate rather than our own raster code. Only its bitmap and SVG
//! backends, its line and point series and its `ab_glyph` text renderer are built: no system
//! font lookup and no image codecs (our own PNG writer encodes the raster).

use std::path::Path;
use std::sync::OnceLock;

use occmap_octree::{Occupancy, OccupancySource};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;
use tesdf::Tesdf;

use crate::table1::{PAPER, Trial};
use crate::{SimError, TickRecord};

/// The shipped font (DejaVu Sans, a subset; licence in `assets/`).
const FONT: &[u8] = include_bytes!("../assets/DejaVuSans-subset.ttf");
/// The family every text of the figures asks for.
const FAMILY: &str = "sans-serif";
/// Width kept right of a plotting area for its legend, pixels.
const KEY_WIDTH: u32 = 290;
/// Largest slice side drawn, cells (a larger slice is drawn with coarser cells).
const MAX_SLICE_CELLS: usize = 2048;

/// Colours of the figures, RGB.
pub mod colours {
    /// The operator's references (red, as in the paper).
    pub const TELEOP: [u8; 3] = [215, 40, 40];
    /// The filtered references and the filtered flight's values (blue).
    pub const FILTERED: [u8; 3] = [30, 90, 220];
    /// The true trajectory (black).
    pub const TRAJECTORY: [u8; 3] = [0, 0, 0];
    /// Collisions and fail-safe ticks (magenta).
    pub const ALERT: [u8; 3] = [230, 0, 230];
    /// Free space in the top-down map (light blue).
    pub const MAP_FREE: [u8; 3] = [222, 234, 252];
    /// Occupied space in the top-down map (grey).
    pub const MAP_OCCUPIED: [u8; 3] = [120, 120, 120];
    /// The paper's values in the Table I chart (grey).
    pub const PAPER: [u8; 3] = [150, 150, 150];
}

fn colour(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// One panel of a figure: its data ranges and the pixels of its plotting area's corners.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    /// What the panel shows.
    pub title: String,
    /// Data range of the horizontal axis, `(left, right)`.
    pub x_range: (f64, f64),
    /// Data range of the vertical axis, `(bottom, top)`.
    pub y_range: (f64, f64),
    /// Pixel of the data point `(x_range.0, y_range.0)` (bottom-left corner).
    pub bottom_left_px: (i32, i32),
    /// Pixel of the data point `(x_range.1, y_range.1)` (top-right corner).
    pub top_right_px: (i32, i32),
}

impl Panel {
    /// The pixel `(column, row)` a data point is drawn at (rows grow downwards).
    #[must_use]
    pub fn pixel_of(&self, x: f64, y: f64) -> (f64, f64) {
        let (l, b) = (
            f64::from(self.bottom_left_px.0),
            f64::from(self.bottom_left_px.1),
        );
        let (r, t) = (
            f64::from(self.top_right_px.0),
            f64::from(self.top_right_px.1),
        );
        let u = (x - self.x_range.0) / (self.x_range.1 - self.x_range.0);
        let v = (y - self.y_range.0) / (self.y_range.1 - self.y_range.0);
        (l + u * (r - l), b + v * (t - b))
    }

    /// Metres (data units) per pixel along `(x, y)`.
    #[must_use]
    pub fn units_per_pixel(&self) -> (f64, f64) {
        let dx = f64::from(self.top_right_px.0 - self.bottom_left_px.0);
        let dy = f64::from(self.bottom_left_px.1 - self.top_right_px.1);
        (
            (self.x_range.1 - self.x_range.0) / dx,
            (self.y_range.1 - self.y_range.0) / dy,
        )
    }
}

/// What a figure drew: its size and its panels.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// `(width, height)`, pixels.
    pub size_px: (u32, u32),
    /// The panels, in the order each figure's docs give.
    pub panels: Vec<Panel>,
}

/// An 8-bit RGB picture, rows from the top.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Raster {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `3 * width * height` bytes, `r g b` a pixel.
    pub rgb: Vec<u8>,
}

impl Raster {
    /// The colour of pixel `(x, y)`, `None` outside.
    #[must_use]
    pub fn pixel(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = 3 * (x + self.width * y);
        Some([self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]])
    }

    /// Whether a pixel within `radius` pixels of `(x, y)` has colour `c`.
    #[must_use]
    pub fn has_colour_near(&self, x: f64, y: f64, radius: i64, c: [u8; 3]) -> bool {
        if !(x.is_finite() && y.is_finite()) {
            return false;
        }
        let (cx, cy) = (x.round() as i64, y.round() as i64);
        (-radius..=radius).any(|dy| {
            (-radius..=radius).any(|dx| {
                let (px, py) = (cx + dx, cy + dy);
                px >= 0 && py >= 0 && self.pixel(px as usize, py as usize) == Some(c)
            })
        })
    }

    /// How many pixels have colour `c`.
    #[must_use]
    pub fn count(&self, c: [u8; 3]) -> usize {
        self.rgb.chunks_exact(3).filter(|p| *p == c).count()
    }

    /// Writes the picture as a PNG file.
    ///
    /// # Errors
    /// [`SimError::Output`] when the file cannot be written.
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

/// A figure: its size and how to draw it on any backend.
trait Plot {
    fn size_px(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn<DB>;
}

type Drawn<DB> = Result<Vec<Panel>, DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

fn font_loaded() -> Result<(), SimError> {
    static LOADED: OnceLock<bool> = OnceLock::new();
    let ok = *LOADED
        .get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err(SimError::Figure("the shipped font does not load".into()))
    }
}

fn drawing_error<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> SimError {
    SimError::Figure(e.to_string())
}

fn render_plot(plot: &impl Plot) -> Result<(Raster, Layout), SimError> {
    font_loaded()?;
    let (w, h) = plot.size_px();
    let (width, height) = (w as usize, h as usize);
    let mut rgb = vec![255u8; 3 * width * height];
    let panels = {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        let panels = plot.draw(&root).map_err(drawing_error)?;
        root.present().map_err(drawing_error)?;
        panels
    };
    Ok((
        Raster { width, height, rgb },
        Layout {
            size_px: (w, h),
            panels,
        },
    ))
}

fn write_plot(plot: &impl Plot, path: &Path) -> Result<Layout, SimError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match extension.as_deref() {
        Some("png") => {
            let (raster, layout) = render_plot(plot)?;
            raster.write_png(path)?;
            Ok(layout)
        }
        Some("svg") => {
            font_loaded()?;
            let size = plot.size_px();
            let mut svg = String::new();
            let panels = {
                let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
                let panels = plot.draw(&root).map_err(drawing_error)?;
                root.present().map_err(drawing_error)?;
                panels
            };
            std::fs::write(path, svg).map_err(|e| SimError::Output {
                path: path.display().to_string(),
                reason: e.to_string(),
            })?;
            Ok(Layout {
                size_px: size,
                panels,
            })
        }
        _ => Err(SimError::Output {
            path: path.display().to_string(),
            reason: "a figure is written as .png or .svg".into(),
        }),
    }
}

macro_rules! figure_output {
    () => {
        /// Draws the figure into an RGB raster.
        ///
        /// # Errors
        /// [`SimError::Figure`] when the drawing fails.
        pub fn render(&self) -> Result<(Raster, Layout), SimError> {
            render_plot(self)
        }

        /// Writes the figure to `path`: PNG or SVG by its extension.
        ///
        /// # Errors
        /// [`SimError::Output`] for another extension or a file that cannot be written,
        /// [`SimError::Figure`] when the drawing fails.
        pub fn write(&self, path: impl AsRef<Path>) -> Result<Layout, SimError> {
            write_plot(self, path.as_ref())
        }
    };
}

/// The smallest and largest finite values, padded by 5 % (half a unit around a single value;
/// `(0, 1)` when there is none).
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

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn panel_of<DB: DrawingBackend>(
    chart: &Chart<'_, DB>,
    title: &str,
    x: (f64, f64),
    y: (f64, f64),
) -> Panel {
    Panel {
        title: title.to_owned(),
        x_range: x,
        y_range: y,
        bottom_left_px: chart.backend_coord(&(x.0, y.0)),
        top_right_px: chart.backend_coord(&(x.1, y.1)),
    }
}

fn text(size: u32) -> TextStyle<'static> {
    (FAMILY, size).into_font().color(&BLACK)
}

/// A polyline through the finite points, broken where a point is not finite (a tick without
/// an estimate has no barrier value). The figures draw their data lines 1 pixel wide: the
/// bitmap backend joins wider lines with mitres that overshoot at the sharp turns data has.
fn lines(
    points: impl Iterator<Item = (f64, f64)>,
    style: ShapeStyle,
) -> Vec<PathElement<(f64, f64)>> {
    let mut paths = Vec::new();
    let mut run: Vec<(f64, f64)> = Vec::new();
    for (x, y) in points {
        if x.is_finite() && y.is_finite() {
            run.push((x, y));
        } else if !run.is_empty() {
            paths.push(PathElement::new(std::mem::take(&mut run), style));
        }
    }
    if !run.is_empty() {
        paths.push(PathElement::new(run, style));
    }
    paths
}

/// Events at `(t, value)`: a dot at the value where it is finite, and for every event a short
/// bar just above the time axis (so an event without a value is still shown).
fn marks<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    events: &[(f64, f64)],
    y_range: (f64, f64),
    c: RGBColor,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let bar = 0.04 * (y_range.1 - y_range.0);
    chart.draw_series(
        events
            .iter()
            .filter(|(t, v)| t.is_finite() && v.is_finite())
            .map(|&(t, v)| Circle::new((t, v), 3, c.filled())),
    )?;
    chart.draw_series(events.iter().filter(|(t, _)| t.is_finite()).map(|&(t, _)| {
        PathElement::new(
            vec![(t, y_range.0), (t, y_range.0 + bar)],
            c.stroke_width(2),
        )
    }))?;
    Ok(())
}

/// How a legend entry shows its series.
#[derive(Clone, Copy)]
enum Mark {
    Line(RGBColor, u32),
    Square(RGBColor),
    Dot(RGBColor, i32),
}

/// A legend right of a chart's plotting area (in the margin the figure keeps there), drawn on
/// the figure's `root`: one entry a line from the top of the plotting area.
fn key<'a, DB: DrawingBackend + 'a>(
    root: &DrawingArea<DB, Shift>,
    chart: &Chart<'a, DB>,
    entries: &[(&str, Mark)],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let area = chart.plotting_area();
    let (w, _) = area.dim_in_pixel();
    let (left, top) = area.get_base_pixel();
    let (root_left, root_top) = root.get_base_pixel();
    key_at(
        root,
        (left - root_left + w as i32 + 16, top - root_top + 10),
        entries,
    )
}

/// A legend drawn on `area` from the pixel `(x, y)` of its top-left entry, one entry a line.
fn key_at<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    (x, y0): (i32, i32),
    entries: &[(&str, Mark)],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let root = area;
    for (k, (label, mark)) in entries.iter().enumerate() {
        let y = y0 + 24 * k as i32;
        match *mark {
            Mark::Line(c, width) => root.draw(&PathElement::new(
                vec![(x, y), (x + 24, y)],
                c.stroke_width(width),
            ))?,
            Mark::Square(c) => {
                let corners = [(x + 5, y - 7), (x + 19, y + 7)];
                root.draw(&Rectangle::new(corners, c.filled()))?;
                root.draw(&Rectangle::new(corners, BLACK.stroke_width(1)))?;
            }
            Mark::Dot(c, r) => root.draw(&Circle::new((x + 12, y), r, c.filled()))?,
        }
        root.draw(&Text::new((*label).to_owned(), (x + 32, y - 8), text(15)))?;
    }
    Ok(())
}

/// A panel over time `t` (s) of values in `y`, its legend's room kept on the right.
fn time_chart<'a, DB: DrawingBackend + 'a>(
    area: &'a DrawingArea<DB, Shift>,
    title: &str,
    t: (f64, f64),
    y: (f64, f64),
    y_desc: &str,
) -> Result<Chart<'a, DB>, DrawingAreaErrorKind<DB::ErrorType>> {
    let mut chart = ChartBuilder::on(area)
        .caption(title, text(20))
        .margin(12)
        .margin_right(KEY_WIDTH)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(t.0..t.1, y.0..y.1)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(y_desc)
        .label_style(text(14))
        .axis_desc_style(text(16))
        .light_line_style(WHITE)
        .draw()?;
    Ok(chart)
}

/// The paper's Fig. 6, in two panels sharing the time axis.
///
/// Panel 0: `h − d` at the vehicle (blue) and at the operator's reference (red) by the map's
/// TESDF, the `h − d = 0` line (the edge of the safe set), fail-safe ticks (magenta). Panel 1:
/// the correction `‖δu‖` (blue), fail-safe ticks (magenta).
#[derive(Clone, Copy, Debug)]
pub struct BarrierAndCorrection<'a> {
    /// The flight's filter ticks.
    pub ticks: &'a [TickRecord],
}

impl BarrierAndCorrection<'_> {
    figure_output!();
}

impl Plot for BarrierAndCorrection<'_> {
    fn size_px(&self) -> (u32, u32) {
        (1000 + KEY_WIDTH, 700)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn<DB> {
        let ticks = self.ticks;
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(350);
        let t = span(ticks.iter().map(|k| k.t_s));
        let h = span(
            ticks
                .iter()
                .flat_map(|k| [k.h_m, k.teleop_h_m])
                .chain([0.0]),
        );
        let du = span(ticks.iter().map(|k| k.correction_m).chain([0.0]));
        let fail_safe = |k: &&TickRecord| k.fail_safe.is_some();
        let blue = colour(colours::FILTERED);
        let red = colour(colours::TELEOP);
        let alert = colour(colours::ALERT);

        let title = "Barrier at the vehicle and at the operator's reference";
        let mut chart = time_chart(&top, title, t, h, "h − d [m]")?;
        chart.draw_series(lines(
            ticks.iter().map(|k| (k.t_s, k.teleop_h_m)),
            red.stroke_width(1),
        ))?;
        chart.draw_series(lines(
            ticks.iter().map(|k| (k.t_s, k.h_m)),
            blue.stroke_width(1),
        ))?;
        chart.draw_series(LineSeries::new(
            [(t.0, 0.0), (t.1, 0.0)],
            BLACK.stroke_width(1),
        ))?;
        let held: Vec<_> = ticks
            .iter()
            .filter(fail_safe)
            .map(|k| (k.t_s, k.h_m))
            .collect();
        marks(&mut chart, &held, h, alert)?;
        key(
            root,
            &chart,
            &[
                ("operator's reference", Mark::Line(red, 1)),
                ("vehicle (filtered flight)", Mark::Line(blue, 1)),
                ("h − d = 0: the edge of the safe set", Mark::Line(BLACK, 1)),
                ("fail-safe hold: dot, axis bar", Mark::Dot(alert, 3)),
            ],
        )?;
        let p0 = panel_of(&chart, title, t, h);

        let title = "Correction of the operator's reference";
        let mut chart = time_chart(&bottom, title, t, du, "‖δu‖ [m]")?;
        chart.draw_series(lines(
            ticks.iter().map(|k| (k.t_s, k.correction_m)),
            blue.stroke_width(1),
        ))?;
        let held: Vec<_> = ticks
            .iter()
            .filter(fail_safe)
            .map(|k| (k.t_s, k.correction_m))
            .collect();
        marks(&mut chart, &held, du, alert)?;
        key(
            root,
            &chart,
            &[
                ("‖δu‖ = ‖filtered − operator's‖", Mark::Line(blue, 1)),
                ("fail-safe hold: dot, axis bar", Mark::Dot(alert, 3)),
            ],
        )?;
        Ok(vec![p0, panel_of(&chart, title, t, du)])
    }
}

/// A horizontal slice of the occupancy (and, for [`FieldSlice`], of the field) on a regular
/// grid of cells, row 0 at the smallest `y`.
#[derive(Clone, Debug, PartialEq)]
pub struct SliceGrid {
    /// Height, metres.
    pub z_m: f64,
    /// Corner `(x, y)` of cell `(0, 0)`, metres.
    pub min_xy_m: [f64; 2],
    /// Cell edge, metres.
    pub cell_m: f64,
    /// Cells along x.
    pub cols: usize,
    /// Cells along y.
    pub rows: usize,
    /// The occupancy at each cell's centre, row by row.
    pub occupancy: Vec<Occupancy>,
}

impl SliceGrid {
    /// The map at height `z_m` over `[min_xy, max_xy]`, one cell a voxel (coarser cells for
    /// a side of over 2048 voxels, or when the map's voxel size is not a positive number).
    pub fn of_map(
        map: &impl OccupancySource,
        z_m: f64,
        min_xy_m: [f64; 2],
        max_xy_m: [f64; 2],
    ) -> Self {
        let s = map.voxel_size_m();
        let extent = (max_xy_m[0] - min_xy_m[0]).max(max_xy_m[1] - min_xy_m[1]);
        let extent = if extent.is_finite() {
            extent.max(0.0)
        } else {
            0.0
        };
        let cell_m = if s.is_finite() && s > 0.0 {
            s.max(extent / MAX_SLICE_CELLS as f64)
        } else {
            (extent / 512.0).max(0.05)
        };
        let cells = |k: usize| {
            let n = (max_xy_m[k] - min_xy_m[k]) / cell_m;
            if n.is_finite() {
                (n.ceil().max(0.0) as usize).min(MAX_SLICE_CELLS)
            } else {
                0
            }
        };
        let (cols, rows) = (cells(0), cells(1));
        let mut occupancy = Vec::with_capacity(cols * rows);
        let voxel = |v: f64| (v / s).floor() as i32;
        for r in 0..rows {
            let y = min_xy_m[1] + (r as f64 + 0.5) * cell_m;
            for c in 0..cols {
                let x = min_xy_m[0] + (c as f64 + 0.5) * cell_m;
                occupancy.push(if s.is_finite() && s > 0.0 {
                    map.voxel_occupancy([voxel(x), voxel(y), voxel(z_m)])
                } else {
                    Occupancy::Unknown
                });
            }
        }
        Self {
            z_m,
            min_xy_m,
            cell_m,
            cols,
            rows,
            occupancy,
        }
    }

    /// The centre `(x, y)` of cell `(col, row)`, metres.
    #[must_use]
    pub fn centre(&self, col: usize, row: usize) -> (f64, f64) {
        (
            self.min_xy_m[0] + (col as f64 + 0.5) * self.cell_m,
            self.min_xy_m[1] + (row as f64 + 0.5) * self.cell_m,
        )
    }

    /// The largest `(x, y)` the grid covers, metres.
    #[must_use]
    pub fn max_xy_m(&self) -> [f64; 2] {
        [
            self.min_xy_m[0] + self.cols as f64 * self.cell_m,
            self.min_xy_m[1] + self.rows as f64 * self.cell_m,
        ]
    }
}

/// Draws cells of a grid as filled rectangles, runs of one colour along a row merged (one
/// rectangle a run keeps the SVG small); `None` cells are left as the background.
fn draw_cells<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    grid: &SliceGrid,
    colour_of: impl Fn(usize) -> Option<RGBColor>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let s = grid.cell_m;
    let mut runs = Vec::new();
    for r in 0..grid.rows {
        let y0 = grid.min_xy_m[1] + r as f64 * s;
        let mut c = 0;
        while c < grid.cols {
            let here = colour_of(r * grid.cols + c);
            let mut end = c + 1;
            while end < grid.cols && colour_of(r * grid.cols + end) == here {
                end += 1;
            }
            if let Some(fill) = here {
                let x0 = grid.min_xy_m[0] + c as f64 * s;
                let x1 = grid.min_xy_m[0] + end as f64 * s;
                runs.push(Rectangle::new([(x0, y0), (x1, y0 + s)], fill.filled()));
            }
            c = end;
        }
    }
    chart.draw_series(runs)?;
    Ok(())
}

/// Figs. 1 and 7: the flight seen from above, on metric axes of equal scale (one panel).
///
/// The map at the flight's height (free light blue, occupied grey, unknown white), the
/// operator's references (red dots), the filtered references (blue dots), the true path (black)
/// and the ticks at which the vehicle touched the true geometry (magenta).
#[derive(Clone, Debug)]
pub struct TopDown<'a> {
    ticks: &'a [TickRecord],
    grid: SliceGrid,
    x_range: (f64, f64),
    y_range: (f64, f64),
    plot_px: (u32, u32),
}

/// Margins of the top-down figure around its plotting area, pixels.
const TOP_DOWN_MARGIN: u32 = 15;
const TOP_DOWN_TITLE: u32 = 40;
const TOP_DOWN_X_LABELS: u32 = 50;
const TOP_DOWN_Y_LABELS: u32 = 60;

impl<'a> TopDown<'a> {
    /// The flight's `ticks` over `map` at height `z_m`; the view spans every position and
    /// reference with 1.5 m around them.
    pub fn new(ticks: &'a [TickRecord], map: &impl OccupancySource, z_m: f64) -> Self {
        let xs = ticks
            .iter()
            .flat_map(|t| [t.position_w.x, t.teleop_w.x, t.applied_w.x]);
        let ys = ticks
            .iter()
            .flat_map(|t| [t.position_w.y, t.teleop_w.y, t.applied_w.y]);
        let (x, y) = (span(xs), span(ys));
        let (x_range, y_range) = ((x.0 - 1.5, x.1 + 1.5), (y.0 - 1.5, y.1 + 1.5));
        // Equal scales: the plotting area has the view's aspect, at most 900 x 900 pixels.
        let (w_m, h_m) = (x_range.1 - x_range.0, y_range.1 - y_range.0);
        let scale = (900.0 / w_m).min(900.0 / h_m);
        let plot_px = (
            (w_m * scale).round().max(1.0) as u32,
            (h_m * scale).round().max(1.0) as u32,
        );
        let grid = SliceGrid::of_map(map, z_m, [x_range.0, y_range.0], [x_range.1, y_range.1]);
        Self {
            ticks,
            grid,
            x_range,
            y_range,
            plot_px,
        }
    }

    figure_output!();
}

impl Plot for TopDown<'_> {
    fn size_px(&self) -> (u32, u32) {
        (
            self.plot_px.0 + 2 * TOP_DOWN_MARGIN + TOP_DOWN_Y_LABELS + KEY_WIDTH,
            self.plot_px.1 + TOP_DOWN_MARGIN + TOP_DOWN_TITLE + TOP_DOWN_X_LABELS,
        )
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn<DB> {
        root.fill(&WHITE)?;
        let title = format!("The flight from above, map at z = {:.2} m", self.grid.z_m);
        root.draw(&Text::new(
            title.clone(),
            (
                (TOP_DOWN_MARGIN + TOP_DOWN_Y_LABELS) as i32,
                (TOP_DOWN_MARGIN / 2) as i32,
            ),
            text(20),
        ))?;
        let (x, y) = (self.x_range, self.y_range);
        let mut chart = ChartBuilder::on(root)
            .margin_top(TOP_DOWN_TITLE)
            .margin_left(TOP_DOWN_MARGIN)
            .margin_right(TOP_DOWN_MARGIN + KEY_WIDTH)
            .margin_bottom(TOP_DOWN_MARGIN)
            .x_label_area_size(TOP_DOWN_X_LABELS)
            .y_label_area_size(TOP_DOWN_Y_LABELS)
            .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
        let (free, occupied) = (colour(colours::MAP_FREE), colour(colours::MAP_OCCUPIED));
        let grid = &self.grid;
        draw_cells(&mut chart, grid, |i| match grid.occupancy[i] {
            Occupancy::Free => Some(free),
            Occupancy::Occupied => Some(occupied),
            Occupancy::Unknown => None,
        })?;
        chart
            .configure_mesh()
            .x_desc("x [m]")
            .y_desc("y [m]")
            .label_style(text(14))
            .axis_desc_style(text(16))
            .disable_mesh()
            .draw()?;
        let (red, blue) = (colour(colours::TELEOP), colour(colours::FILTERED));
        chart.draw_series(
            self.ticks
                .iter()
                .map(|t| Circle::new((t.teleop_w.x, t.teleop_w.y), 2, red.filled())),
        )?;
        chart.draw_series(
            self.ticks
                .iter()
                .map(|t| Circle::new((t.applied_w.x, t.applied_w.y), 2, blue.filled())),
        )?;
        chart.draw_series(lines(
            self.ticks.iter().map(|t| (t.position_w.x, t.position_w.y)),
            BLACK.stroke_width(1),
        ))?;
        let alert = colour(colours::ALERT);
        let collisions = self.ticks.iter().filter(|t| t.collided).count();
        chart.draw_series(
            self.ticks
                .iter()
                .filter(|t| t.collided)
                .map(|t| Circle::new((t.position_w.x, t.position_w.y), 5, alert.filled())),
        )?;
        let collisions = format!("collisions ({collisions} ticks)");
        key(
            root,
            &chart,
            &[
                ("map: free", Mark::Square(free)),
                ("map: occupied", Mark::Square(occupied)),
                ("map: unknown (white)", Mark::Square(WHITE)),
                ("operator's references", Mark::Dot(red, 3)),
                ("filtered references", Mark::Dot(blue, 3)),
                ("true path", Mark::Line(BLACK, 1)),
                (&collisions, Mark::Dot(alert, 5)),
            ],
        )?;
        Ok(vec![panel_of(&chart, &title, x, y)])
    }
}

/// The paper's Fig. 3: the occupancy (panel 0: free blue, occupied red, unknown white) and the
/// TESDF `h(x)` (panel 1: blue where positive, red where negative, white at zero) at one
/// height, and the colour bar of the field in metres (panel 2). The field is drawn in steps of
/// a tenth of its truncation.
#[derive(Clone, Debug)]
pub struct FieldSlice {
    grid: SliceGrid,
    h_m: Vec<f64>,
    truncation_m: f64,
    plot_px: (u32, u32),
}

const SLICE_MARGIN: u32 = 12;
const SLICE_TITLE: u32 = 36;
const SLICE_X_LABELS: u32 = 45;
const SLICE_Y_LABELS: u32 = 60;
const SLICE_BAR: u32 = 200;
/// Field steps on either side of zero in the field panel and its colour bar.
const FIELD_STEPS: i32 = 10;

impl FieldSlice {
    /// The field and the map it was updated from at height `z_m`, over every block the map has
    /// observed (`None` when it has observed nothing). Call
    /// `MappedPerception::complete_field` first to draw the whole map's field.
    pub fn new(field: &Tesdf, map: &impl OccupancySource, z_m: f64) -> Option<Self> {
        let spec = tesdf::SliceSpec::around_observed(map, z_m)?;
        let grid = SliceGrid::of_map(map, z_m, spec.min_xy_m, spec.max_xy_m);
        let mut cursor = field.cursor();
        let mut h_m = Vec::with_capacity(grid.cols * grid.rows);
        for r in 0..grid.rows {
            for c in 0..grid.cols {
                let (x, y) = grid.centre(c, r);
                h_m.push(cursor.sample(&nalgebra::Point3::new(x, y, z_m)).h_m);
            }
        }
        let [x1, y1] = grid.max_xy_m();
        let (w_m, h_extent) = (x1 - grid.min_xy_m[0], y1 - grid.min_xy_m[1]);
        let scale = (600.0 / w_m).min(700.0 / h_extent);
        let plot_px = (
            (w_m * scale).round().max(1.0) as u32,
            (h_extent * scale).round().max(1.0) as u32,
        );
        Some(Self {
            grid,
            h_m,
            truncation_m: field.truncation_m(),
            plot_px,
        })
    }

    /// The field's value drawn for `h`: the centre of its step (a tenth of the truncation),
    /// clamped to `±truncation`.
    fn stepped(&self, h: f64) -> f64 {
        let step = self.truncation_m / f64::from(FIELD_STEPS);
        let k = (h / step)
            .floor()
            .clamp(-f64::from(FIELD_STEPS), f64::from(FIELD_STEPS - 1));
        (k + 0.5) * step
    }

    fn field_colour(&self, h: f64) -> RGBColor {
        let h = if h.is_nan() { -self.truncation_m } else { h };
        colour(tesdf::field_colour(self.stepped(h), self.truncation_m))
    }

    figure_output!();
}

impl Plot for FieldSlice {
    fn size_px(&self) -> (u32, u32) {
        let panel = self.plot_px.0 + 2 * SLICE_MARGIN + SLICE_Y_LABELS;
        (
            2 * panel + SLICE_BAR,
            self.plot_px.1 + SLICE_MARGIN + SLICE_TITLE + SLICE_X_LABELS,
        )
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn<DB> {
        root.fill(&WHITE)?;
        let panel_w = self.plot_px.0 + 2 * SLICE_MARGIN + SLICE_Y_LABELS;
        let (left, rest) = root.split_horizontally(panel_w);
        let (right, bar) = rest.split_horizontally(panel_w);
        let grid = &self.grid;
        let [x1, y1] = grid.max_xy_m();
        let (x, y) = ((grid.min_xy_m[0], x1), (grid.min_xy_m[1], y1));
        let build = |area: &DrawingArea<DB, Shift>, title: &str| {
            ChartBuilder::on(area)
                .caption(title, text(18))
                .margin(SLICE_MARGIN)
                .x_label_area_size(SLICE_X_LABELS)
                .y_label_area_size(SLICE_Y_LABELS)
                .build_cartesian_2d(x.0..x.1, y.0..y.1)
        };
        let mut panels = Vec::new();

        let title = format!("Occupancy at z = {:.2} m", grid.z_m);
        let mut chart = build(&left, &title)?;
        draw_cells(&mut chart, grid, |i| match grid.occupancy[i] {
            Occupancy::Unknown => None,
            state => Some(colour(tesdf::occupancy_colour(state))),
        })?;
        chart
            .configure_mesh()
            .x_desc("x [m]")
            .y_desc("y [m]")
            .label_style(text(13))
            .axis_desc_style(text(15))
            .disable_mesh()
            .draw()?;
        panels.push(panel_of(&chart, &title, x, y));

        let title = format!("TESDF h(x) at z = {:.2} m", grid.z_m);
        let mut chart = build(&right, &title)?;
        draw_cells(&mut chart, grid, |i| Some(self.field_colour(self.h_m[i])))?;
        chart
            .configure_mesh()
            .x_desc("x [m]")
            .y_desc("y [m]")
            .label_style(text(13))
            .axis_desc_style(text(15))
            .disable_mesh()
            .draw()?;
        panels.push(panel_of(&chart, &title, x, y));

        let hb = self.truncation_m;
        let range = (-hb, hb);
        // The colour bar in the upper part of the last column, the occupancy's key below.
        let (_, bar_h) = bar.dim_in_pixel();
        let (bar_top, bar_bottom) = bar.split_vertically((f64::from(bar_h) * 0.6) as u32);
        let mut chart = ChartBuilder::on(&bar_top)
            .margin_top(SLICE_MARGIN + SLICE_TITLE)
            .margin_bottom(10)
            .margin_left(8)
            .margin_right(SLICE_BAR - 8 - 60 - 40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..1.0, range.0..range.1)?;
        let step = hb / f64::from(FIELD_STEPS);
        chart.draw_series((-FIELD_STEPS..FIELD_STEPS).map(|k| {
            let lo = f64::from(k) * step;
            Rectangle::new(
                [(0.0, lo), (1.0, lo + step)],
                self.field_colour(lo + 0.5 * step).filled(),
            )
        }))?;
        chart
            .configure_mesh()
            .disable_x_axis()
            .disable_mesh()
            .y_desc("h [m]")
            .y_labels(11)
            .label_style(text(13))
            .axis_desc_style(text(15))
            .draw()?;
        panels.push(panel_of(&chart, "h [m]", (0.0, 1.0), range));
        let occupancy = |state| Mark::Square(colour(tesdf::occupancy_colour(state)));
        key_at(
            &bar_bottom,
            (8, 20),
            &[
                ("free", occupancy(Occupancy::Free)),
                ("occupied", occupancy(Occupancy::Occupied)),
                ("unknown", occupancy(Occupancy::Unknown)),
            ],
        )?;
        Ok(panels)
    }
}

/// The paper's Table I next to ours, trial by trial, in three panels: the distance flown
/// `d`, the filtered flight's `h_min` and the mean correction `‖δu‖`; the paper's bars grey,
/// ours blue. Trials in the order of [`crate::table1::WORLDS`] and
/// [`crate::table1::SEEDS`] (the paper's environments 1-3 are modelled by our `depot`,
/// `forest` and `bridge`); a trial missing on either side is drawn without its bar.
#[derive(Clone, Copy, Debug)]
pub struct Table1Chart<'a> {
    /// Our trials.
    pub trials: &'a [Trial],
}

/// The Table I chart's horizontal axis.
const TRIALS: &str =
    "trial (the paper's environments 1, 2, 3 are modelled by our depot, forest, bridge)";

impl Table1Chart<'_> {
    figure_output!();

    /// The bars of each panel, `(paper, ours)` a trial.
    fn values(&self) -> [Vec<(Option<f64>, Option<f64>)>; 3] {
        let n = PAPER.len().max(self.trials.len());
        let pick = |f: &dyn Fn(usize) -> (Option<f64>, Option<f64>)| (0..n).map(f).collect();
        let ours = |k: usize| self.trials.get(k).map(|t| &t.filtered.summary);
        [
            pick(&|k| (PAPER.get(k).map(|p| p.d_m), ours(k).map(|s| s.distance_m))),
            pick(&|k| {
                (
                    PAPER.get(k).map(|p| p.filtered_h_min_m),
                    ours(k).map(|s| s.h_min_m),
                )
            }),
            pick(&|k| {
                (
                    PAPER.get(k).map(|p| p.mean_correction_m),
                    ours(k).map(|s| s.mean_correction_m),
                )
            }),
        ]
    }

    fn label(&self, k: usize) -> String {
        match (self.trials.get(k), PAPER.get(k)) {
            (Some(t), _) => format!("{} {}", t.world, t.seed),
            (None, Some(p)) => format!("env. {}", p.environment),
            (None, None) => String::new(),
        }
    }
}

impl Plot for Table1Chart<'_> {
    fn size_px(&self) -> (u32, u32) {
        (1000 + KEY_WIDTH, 900)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn<DB> {
        root.fill(&WHITE)?;
        let areas = root.split_evenly((3, 1));
        let titles = [
            ("Distance flown", "d [m]"),
            (
                "Filtered flight: smallest h − d at the vehicle",
                "h_min [m]",
            ),
            ("Mean correction of the reference", "mean ‖δu‖ [m]"),
        ];
        let values = self.values();
        let n = values[0].len();
        let x = (-0.5, n as f64 - 0.5);
        let (grey, blue) = (colour(colours::PAPER), colour(colours::FILTERED));
        let mut panels = Vec::new();
        for ((area, (title, unit)), bars) in areas.iter().zip(titles).zip(&values) {
            let y = span(
                bars.iter()
                    .flat_map(|(p, o)| [*p, *o])
                    .flatten()
                    .chain([0.0]),
            );
            let y = (y.0.min(0.0), y.1);
            let mut chart = ChartBuilder::on(area)
                .caption(title, text(18))
                .margin(10)
                .margin_right(KEY_WIDTH)
                .x_label_area_size(50)
                .y_label_area_size(70)
                .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
            chart
                .configure_mesh()
                .y_desc(unit)
                .x_desc(TRIALS)
                .x_labels(n)
                .x_label_formatter(&|v| {
                    let k = v.round();
                    if (v - k).abs() < 1e-6 && k >= 0.0 {
                        self.label(k as usize)
                    } else {
                        String::new()
                    }
                })
                .disable_x_mesh()
                .light_line_style(WHITE)
                .label_style(text(13))
                .axis_desc_style(text(15))
                .draw()?;
            let bar = |k: usize, v: Option<f64>, offset: f64, c: RGBColor| {
                v.filter(|v| v.is_finite()).map(move |v| {
                    let x0 = k as f64 + offset;
                    Rectangle::new([(x0, 0.0), (x0 + 0.35, v)], c.filled())
                })
            };
            chart.draw_series(
                bars.iter()
                    .enumerate()
                    .filter_map(|(k, (p, _))| bar(k, *p, -0.38, grey)),
            )?;
            chart.draw_series(
                bars.iter()
                    .enumerate()
                    .filter_map(|(k, (_, o))| bar(k, *o, 0.03, blue)),
            )?;
            key(
                root,
                &chart,
                &[
                    ("the paper (Zhou et al., Table I)", Mark::Square(grey)),
                    ("ours, filtered", Mark::Square(blue)),
                ],
            )?;
            panels.push(panel_of(&chart, title, x, y));
        }
        Ok(panels)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use occmap_octree::BlockMapSource;

    /// Marks every voxel whose centre lies in the box `[lo, hi]`.
    fn mark(map: &mut BlockMapSource, lo: [f64; 3], hi: [f64; 3], state: Occupancy) {
        let s = map.voxel_size_m();
        let range = |k: usize| ((lo[k] / s).round() as i32)..((hi[k] / s).round() as i32);
        for x in range(0) {
            for y in range(1) {
                for z in range(2) {
                    map.set_voxel([x, y, z], state);
                }
            }
        }
    }

    fn ticks() -> Vec<TickRecord> {
        (0..120)
            .map(|k| {
                let k = f64::from(k);
                TickRecord {
                    t_s: k / 6.0,
                    h_m: 0.3 - 0.002 * k,
                    teleop_h_m: 0.1 - 0.004 * k,
                    correction_m: 0.01 * k,
                    collided: k > 100.0,
                    fail_safe: (k > 110.0).then_some(teleop_safety::FailSafe::StateStale),
                    ..TickRecord::at(Vector3::new(2.0 + 0.05 * k, -1.0 + 0.02 * k, 1.0))
                }
            })
            .collect()
    }

    /// Every pixel of colour `c` left of the legends lies in one of the panels.
    fn inside_panels(raster: &Raster, layout: &Layout, c: [u8; 3]) -> bool {
        let right = layout
            .panels
            .iter()
            .map(|p| p.top_right_px.0)
            .max()
            .unwrap_or(0);
        (0..raster.height).all(|y| {
            (0..right.max(0) as usize).all(|x| {
                raster.pixel(x, y) != Some(c)
                    || layout.panels.iter().any(|p| {
                        let (x, y) = (x as i32, y as i32);
                        (p.bottom_left_px.0 - 2..=p.top_right_px.0 + 2).contains(&x)
                            && (p.top_right_px.1 - 2..=p.bottom_left_px.1 + 2).contains(&y)
                    })
            })
        })
    }

    #[test]
    fn fig6_panels_span_the_data_and_show_each_series() {
        let mut ticks = ticks();
        // The first ticks without an estimate: no barrier value, no correction, held.
        for k in &mut ticks[..3] {
            (k.h_m, k.teleop_h_m, k.correction_m) = (f64::NAN, f64::NAN, f64::NAN);
            k.fail_safe = Some(teleop_safety::FailSafe::EstimatorUntrusted);
        }
        let (raster, layout) = BarrierAndCorrection { ticks: &ticks }.render().unwrap();
        if let Ok(dir) = std::env::var("FIGURE_DEBUG_DIR") {
            raster
                .write_png(Path::new(&dir).join("fig6_test.png"))
                .unwrap();
        }
        assert_eq!(layout.panels.len(), 2);
        let (top, bottom) = (&layout.panels[0], &layout.panels[1]);
        let last = ticks.last().unwrap();
        assert!(top.x_range.0 <= 0.0 && top.x_range.1 >= last.t_s);
        assert!(top.y_range.0 <= last.teleop_h_m && top.y_range.1 >= ticks[3].h_m);
        // Every fifth tick: the vehicle's h − d, the reference's and the correction are drawn
        // where the layout says.
        for k in ticks.iter().skip(5).step_by(5) {
            // (The fail-safe marks cover the lines at their ticks.)
            let (x, y) = top.pixel_of(k.t_s, k.h_m);
            let v = raster.has_colour_near(x, y, 2, colours::FILTERED);
            assert!(v || k.fail_safe.is_some(), "{}", k.t_s);
            // (Where the reference's line crosses the zero line, the zero line is on top.)
            let (x, y) = top.pixel_of(k.t_s, k.teleop_h_m);
            let c = raster.has_colour_near(x, y, 2, colours::TELEOP);
            assert!(c || k.teleop_h_m.abs() < 0.01, "{}", k.t_s);
            let (x, y) = bottom.pixel_of(k.t_s, k.correction_m);
            let b = raster.has_colour_near(x, y, 2, colours::FILTERED);
            assert!(b || k.fail_safe.is_some(), "{}", k.t_s);
        }
        // The fail-safe ticks are marked.
        let k = ticks.last().unwrap();
        let (x, y) = bottom.pixel_of(k.t_s, k.correction_m);
        assert!(raster.has_colour_near(x, y, 2, colours::ALERT));
        // Values that are not numbers break the lines, nothing is drawn outside the panels,
        // and the held ticks without a value are marked above the time axis.
        assert!(inside_panels(&raster, &layout, colours::FILTERED));
        assert!(inside_panels(&raster, &layout, colours::TELEOP));
        let (x, y) = bottom.pixel_of(ticks[1].t_s, bottom.y_range.0);
        assert!(raster.has_colour_near(x, y - 4.0, 2, colours::ALERT));
        assert!(!raster.has_colour_near(x, y - 30.0, 2, colours::ALERT));
        // The h − d = 0 line is black across the panel.
        let (x0, y0) = top.pixel_of(1.0, 0.0);
        assert!(raster.has_colour_near(x0, y0, 1, [0, 0, 0]));
    }

    #[test]
    fn top_down_has_equal_scales_and_draws_the_path_and_the_map() {
        let ticks = ticks();
        let mut map = BlockMapSource::new(0.05);
        // A free box the path runs through and an occupied wall beside it.
        mark(&mut map, [1.0, -2.0, 0.5], [9.0, 2.0, 1.5], Occupancy::Free);
        mark(
            &mut map,
            [4.0, 2.0, 0.0],
            [6.0, 2.5, 2.0],
            Occupancy::Occupied,
        );
        let fig = TopDown::new(&ticks, &map, 1.0);
        let (raster, layout) = fig.render().unwrap();
        let panel = &layout.panels[0];
        let (sx, sy) = panel.units_per_pixel();
        assert!((sx - sy).abs() < 0.02 * sx, "{sx} {sy}");
        for t in ticks.iter().step_by(7) {
            let (x, y) = panel.pixel_of(t.position_w.x, t.position_w.y);
            let path = raster.has_colour_near(x, y, 2, colours::TRAJECTORY);
            assert!(path || t.collided, "{t:?}");
        }
        let c = ticks.iter().rfind(|t| t.collided).unwrap();
        let (x, y) = panel.pixel_of(c.position_w.x, c.position_w.y);
        assert!(raster.has_colour_near(x, y, 4, colours::ALERT));
        let (x, y) = panel.pixel_of(5.0, 2.25);
        assert!(raster.has_colour_near(x, y, 1, colours::MAP_OCCUPIED));
        let (x, y) = panel.pixel_of(1.2, -1.8);
        assert!(raster.has_colour_near(x, y, 1, colours::MAP_FREE));
    }

    #[test]
    fn field_slice_draws_the_field_in_its_steps_beside_the_occupancy() {
        let mut map = BlockMapSource::new(0.05);
        // Free space with a wall at x in [2, 2.4): h rises from the wall's face (x = 2) into
        // the free side.
        mark(&mut map, [0.0, 0.0, 0.0], [2.0, 2.0, 2.0], Occupancy::Free);
        mark(
            &mut map,
            [2.0, 0.0, 0.0],
            [2.4, 2.0, 2.0],
            Occupancy::Occupied,
        );
        let mut field = Tesdf::new(tesdf::TesdfSettings::default()).unwrap();
        field.update(&map).unwrap();
        let fig = FieldSlice::new(&field, &map, 1.0).unwrap();
        let (raster, layout) = fig.render().unwrap();
        if let Ok(dir) = std::env::var("FIGURE_DEBUG_DIR") {
            raster
                .write_png(Path::new(&dir).join("fig3_test.png"))
                .unwrap();
        }
        let [occupancy, tesdf, bar] = &layout.panels[..] else {
            panic!("{layout:?}")
        };
        let hb = field.truncation_m();
        // Points 0.125 m, 0.275 m and 0.425 m before the wall's face (mid-step: a step is
        // 0.05 m), and inside the wall: the exact distance's step colour is drawn where the
        // layout puts the point; the occupancy panel shows the class.
        for (x, h) in [
            (1.875, 0.125),
            (1.725, 0.275),
            (1.575, 0.425),
            (2.175, -0.175),
        ] {
            let want = fig.field_colour(h);
            let (px, py) = tesdf.pixel_of(x, 1.0);
            let got = raster.pixel(px as usize, py as usize).unwrap();
            assert_eq!(got, [want.0, want.1, want.2], "x {x}");
            let class = if h > 0.0 {
                Occupancy::Free
            } else {
                Occupancy::Occupied
            };
            let (px, py) = occupancy.pixel_of(x, 1.0);
            let got = raster.pixel(px as usize, py as usize).unwrap();
            assert_eq!(got, tesdf::occupancy_colour(class), "x {x}");
        }
        // The colour bar spans ±h_b and shows the same steps.
        assert_eq!(bar.y_range, (-hb, hb));
        for h in [-0.425, -0.075, 0.125, 0.475] {
            let want = fig.field_colour(h);
            let (px, py) = bar.pixel_of(0.5, h);
            let got = raster.pixel(px as usize, py as usize).unwrap();
            assert_eq!(got, [want.0, want.1, want.2], "h {h}");
        }
    }

    #[test]
    fn table1_chart_sets_ours_beside_the_papers() {
        let trial = |world: &str, seed: u64, d_m: f64, du: f64| {
            let report = |d: f64| crate::FlightReport {
                ticks: Vec::new(),
                summary: crate::FlightSummary {
                    distance_m: d,
                    h_min_m: 0.08,
                    mean_correction_m: du,
                    ..crate::FlightSummary::default()
                },
                sim_time_s: 40.0,
                wall_time_s: 20.0,
            };
            Trial {
                world: world.into(),
                seed,
                raw: report(d_m + 1.0),
                filtered: report(d_m),
                farthest_read_m: 1.0,
                pending_reads: 0,
            }
        };
        let trials = vec![
            trial("depot", 1, 12.0, 0.1),
            trial("depot", 2, 30.0, 0.2),
            trial("depot", 3, 8.0, 0.3),
        ];
        let (raster, layout) = Table1Chart { trials: &trials }.render().unwrap();
        if let Ok(dir) = std::env::var("FIGURE_DEBUG_DIR") {
            raster
                .write_png(Path::new(&dir).join("table1_test.png"))
                .unwrap();
        }
        let [d, _, du] = &layout.panels[..] else {
            panic!("{layout:?}")
        };
        // All nine of the paper's trials, ours where we have them; each panel's range holds
        // both sides' largest value (the paper's 28 m, our 30 m).
        assert_eq!(d.x_range, (-0.5, 8.5));
        assert!(d.y_range.0 <= 0.0 && d.y_range.1 >= 30.0 && d.y_range.1 < 33.0);
        let blue = colours::FILTERED;
        let grey = colours::PAPER;
        // Bar tops: the paper's left of each trial, ours right; our bars only where we flew.
        for (k, p) in PAPER.iter().enumerate() {
            let (x, y) = d.pixel_of(k as f64 - 0.2, 0.5 * p.d_m);
            assert!(raster.has_colour_near(x, y, 0, grey), "paper {k}");
            let (x, y) = d.pixel_of(k as f64 + 0.2, 0.5 * p.d_m.min(8.0));
            assert_eq!(raster.has_colour_near(x, y, 0, blue), k < 3, "ours {k}");
            let (x, y) = du.pixel_of(k as f64 - 0.2, 0.5 * p.mean_correction_m);
            assert!(raster.has_colour_near(x, y, 1, grey), "paper {k}");
        }
        // Our second trial's bar ends at 30 m.
        let (x, y) = d.pixel_of(1.2, 29.5);
        assert!(raster.has_colour_near(x, y, 0, blue));
        let (x, y) = d.pixel_of(1.2, 30.5);
        assert!(!raster.has_colour_near(x, y, 0, blue));
    }

    #[test]
    fn empty_flights_draw_axes_only_and_bad_extensions_are_errors() {
        let map = occmap_octree::BlockMapSource::new(0.05);
        let (raster, _) = BarrierAndCorrection { ticks: &[] }.render().unwrap();
        assert!(raster.count([255, 255, 255]) < raster.width * raster.height);
        let _ = TopDown::new(&[], &map, 1.0).render().unwrap();
        assert!(
            FieldSlice::new(
                &Tesdf::new(tesdf::TesdfSettings::default()).unwrap(),
                &map,
                1.0
            )
            .is_none()
        );
        let dir = tempfile::tempdir().unwrap();
        let e = BarrierAndCorrection { ticks: &[] }
            .write(dir.path().join("fig.jpg"))
            .unwrap_err();
        assert!(e.to_string().contains(".png or .svg"), "{e}");
    }

    #[test]
    fn svg_and_png_files_are_written() {
        let ticks = ticks();
        let dir = tempfile::tempdir().unwrap();
        let fig = BarrierAndCorrection { ticks: &ticks };
        let png = fig.write(dir.path().join("f.png")).unwrap();
        let svg = fig.write(dir.path().join("f.svg")).unwrap();
        assert_eq!(png, svg);
        let text = std::fs::read_to_string(dir.path().join("f.svg")).unwrap();
        assert!(text.starts_with("<svg") && text.contains("fail-safe hold"));
        let bytes = std::fs::read(dir.path().join("f.png")).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
}
