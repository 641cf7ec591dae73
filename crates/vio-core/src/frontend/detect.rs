//! FAST-9 corners scored by the Shi-Tomasi minimum eigenvalue, one per grid cell.

use sensor_types::GrayImage;

/// The 16 pixels of the Bresenham circle of radius 3, clockwise from the top.
const CIRCLE: [(i32, i32); 16] = [
    (0, -3),
    (1, -3),
    (2, -2),
    (3, -1),
    (3, 0),
    (3, 1),
    (2, 2),
    (1, 3),
    (0, 3),
    (-1, 3),
    (-2, 2),
    (-3, 1),
    (-3, 0),
    (-3, -1),
    (-2, -2),
    (-1, -3),
];

/// A detected corner.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Corner {
    /// Column.
    pub x: usize,
    /// Row.
    pub y: usize,
    /// Shi-Tomasi score (smaller eigenvalue of the mean structure tensor, gray levels^2).
    pub score: f32,
}

/// Index offsets of the circle pixels for rows of `width` pixels.
fn circle_offsets(width: usize) -> [isize; 16] {
    let mut o = [0isize; 16];
    for (k, &(dx, dy)) in CIRCLE.iter().enumerate() {
        o[k] = dy as isize * width as isize + dx as isize;
    }
    o
}

/// FAST-9 at buffer index `c` with precomputed circle offsets (the caller keeps the circle
/// inside the image).
fn fast_at(d: &[u8], c: usize, offsets: &[isize; 16], threshold: u8) -> bool {
    let at = |k: usize| i32::from(d[c.wrapping_add_signed(offsets[k])]);
    let p = i32::from(d[c]);
    let t = i32::from(threshold);
    let (hi, lo) = (p + t, p - t);
    // A 9-arc of the 16-circle contains pixel 0 or 8, and pixel 4 or 12.
    let (n, s) = (at(0), at(8));
    let bright_ns = n > hi || s > hi;
    let dark_ns = n < lo || s < lo;
    if !bright_ns && !dark_ns {
        return false;
    }
    let (e, w) = (at(4), at(12));
    let bright = bright_ns && (e > hi || w > hi);
    let dark = dark_ns && (e < lo || w < lo);
    if !bright && !dark {
        return false;
    }
    let mut ring = [0i32; 16];
    for (k, r) in ring.iter_mut().enumerate() {
        *r = at(k);
    }
    let arc = |test: &dyn Fn(i32) -> bool| {
        let mut run = 0;
        for k in 0..25 {
            if test(ring[k % 16]) {
                run += 1;
                if run >= 9 {
                    return true;
                }
            } else {
                run = 0;
            }
        }
        false
    };
    (bright && arc(&|v| v > hi)) || (dark && arc(&|v| v < lo))
}

/// `true` if `(x, y)` is a FAST-9 corner: 9 contiguous circle pixels all brighter than
/// `p + threshold` or all darker than `p - threshold`. `false` within 3 pixels of the border.
#[must_use]
pub fn is_fast_corner(img: &GrayImage, x: usize, y: usize, threshold: u8) -> bool {
    let (w, h) = (img.width(), img.height());
    if x < 3 || y < 3 || x + 3 >= w || y + 3 >= h {
        return false;
    }
    fast_at(img.as_slice(), y * w + x, &circle_offsets(w), threshold)
}

/// The smaller eigenvalue of the structure tensor of central-difference gradients over a
/// `(2 half + 1)^2` window (per pixel mean), or 0 when the window leaves the image.
#[must_use]
pub fn shi_tomasi(img: &GrayImage, x: usize, y: usize, half: usize) -> f32 {
    let (w, h) = (img.width(), img.height());
    if x < half + 1 || y < half + 1 || x + half + 1 >= w || y + half + 1 >= h {
        return 0.0;
    }
    let d = img.as_slice();
    let (mut sxx, mut sxy, mut syy) = (0.0f32, 0.0f32, 0.0f32);
    for v in y - half..=y + half {
        let row = v * w;
        for u in x - half..=x + half {
            let gx = 0.5 * (f32::from(d[row + u + 1]) - f32::from(d[row + u - 1]));
            let gy = 0.5 * (f32::from(d[row + w + u]) - f32::from(d[row - w + u]));
            sxx += gx * gx;
            sxy += gx * gy;
            syy += gy * gy;
        }
    }
    let n = ((2 * half + 1) * (2 * half + 1)) as f32;
    let (a, b, c) = (sxx / n, sxy / n, syy / n);
    0.5 * (a + c - ((a - c) * (a - c) + 4.0 * b * b).sqrt())
}

/// Settings of the detector.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct DetectorSettings {
    /// FAST intensity threshold, gray levels.
    pub fast_threshold: u8,
    /// Side of a bucketing cell, pixels: at most one new corner per cell.
    pub cell_px: usize,
    /// Corners with a smaller Shi-Tomasi score are ignored, gray levels^2.
    pub min_score: f32,
    /// Pixels left free at the image border.
    pub border_px: usize,
}

impl Default for DetectorSettings {
    fn default() -> Self {
        Self {
            fast_threshold: 12,
            cell_px: 32,
            min_score: 20.0,
            border_px: 12,
        }
    }
}

/// A bucketing grid over the image.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    cols: usize,
    rows: usize,
    cell: usize,
    occupied: Vec<bool>,
}

impl Grid {
    /// An empty grid of `cell`-pixel cells covering `width x height`.
    #[must_use]
    pub fn new(width: usize, height: usize, cell: usize) -> Self {
        let cell = cell.max(4);
        let cols = width.div_ceil(cell);
        let rows = height.div_ceil(cell);
        Self {
            cols,
            rows,
            cell,
            occupied: vec![false; cols * rows],
        }
    }

    fn index(&self, x: f64, y: f64) -> Option<usize> {
        if x.is_nan() || y.is_nan() || x < 0.0 || y < 0.0 {
            return None;
        }
        let (c, r) = ((x as usize) / self.cell, (y as usize) / self.cell);
        (c < self.cols && r < self.rows).then_some(r * self.cols + c)
    }

    /// Marks the cell of `(x, y)` as taken.
    pub fn occupy(&mut self, x: f64, y: f64) {
        if let Some(i) = self.index(x, y) {
            self.occupied[i] = true;
        }
    }

    /// Fraction of cells taken.
    #[must_use]
    pub fn coverage(&self) -> f64 {
        self.occupied.iter().filter(|&&o| o).count() as f64 / self.occupied.len().max(1) as f64
    }

    /// Number of cells.
    #[must_use]
    pub fn cells(&self) -> usize {
        self.occupied.len()
    }
}

/// Detects at most one corner (the best-scored FAST corner) in every free cell of `grid`,
/// best first, and marks those cells taken.
///
/// The same corners and scores as testing every pixel of a free cell with
/// [`is_fast_corner`] and scoring it with [`shi_tomasi`] (half size 3), computed faster: the
/// FAST test over each run of free cells in a grid row at once, as bit masks over a row's
/// pixels (one pass per circle pixel, and the arc test on the masks, which the compiler
/// vectorises); the structure tensors from integer gradient products summed over sliding
/// windows (exact: the per-pixel sums are exact in `f32` as well, so the scores are the
/// same numbers); and a corner whose smaller diagonal entry cannot beat the cell's best is
/// not scored.
#[must_use]
pub fn detect(img: &GrayImage, grid: &mut Grid, settings: &DetectorSettings) -> Vec<Corner> {
    let (w, h) = (img.width(), img.height());
    let b = settings.border_px.max(4);
    let mut out = Vec::new();
    if w <= 2 * b || h <= 2 * b {
        return out;
    }
    let mut scratch = CellScratch::default();
    for r in 0..grid.rows {
        let (y0, y1) = ((r * grid.cell).max(b), ((r + 1) * grid.cell).min(h - b));
        if y0 >= y1 {
            continue;
        }
        let mut c = 0;
        while c < grid.cols {
            if grid.occupied[r * grid.cols + c] {
                c += 1;
                continue;
            }
            // A run of free cells: the FAST test over its rows at once.
            let start = c;
            while c < grid.cols && !grid.occupied[r * grid.cols + c] {
                c += 1;
            }
            let span = Span {
                x0: (start * grid.cell).max(b),
                x1: (c * grid.cell).min(w - b),
                y0,
                y1,
            };
            if span.x0 >= span.x1 {
                continue;
            }
            fast_flags(img, &span, settings.fast_threshold, &mut scratch);
            for cc in start..c {
                let cell = Span {
                    x0: (cc * grid.cell).max(span.x0),
                    x1: ((cc + 1) * grid.cell).min(span.x1),
                    y0,
                    y1,
                };
                if cell.x0 >= cell.x1 {
                    continue;
                }
                if let Some(corner) = best_in_cell(img, &span, &cell, settings, &mut scratch) {
                    grid.occupied[r * grid.cols + cc] = true;
                    out.push(corner);
                }
            }
        }
    }
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    out
}

/// Half size of the Shi-Tomasi window of [`detect`].
const SCORE_HALF: usize = 3;

/// A range of pixels, `x0..x1` by `y0..y1`, at least 4 pixels from every border: a cell, or
/// a run of free cells in a row of the grid.
struct Span {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
}

/// Buffers reused from cell to cell.
#[derive(Default)]
struct CellScratch {
    fast: FastRow,
    /// The FAST corners of a run of cells: one byte per pixel (1: a corner), row-major.
    flags: Vec<u8>,
    /// Gradient products `kx^2`, `kx ky`, `ky^2` (`k` the undivided central differences)
    /// over the cell grown by the score window, row-major.
    products: [Vec<i32>; 3],
    /// The products summed over the score window's rows, for the current row of the cell.
    columns: [Vec<i32>; 3],
}

/// One row of the FAST test: per pixel, which circle pixels are brighter or darker.
#[derive(Default)]
struct FastRow {
    bright: Vec<u16>,
    dark: Vec<u16>,
}

/// `true` where a 16-bit circular mask has 9 contiguous set bits (runs of 2, 4, 8 and 9 by
/// and-ing rotated copies: branch-free, so a row of masks is tested in vector lanes).
fn has_arc9(m: u16) -> bool {
    let r2 = m & m.rotate_right(1);
    let r4 = r2 & r2.rotate_right(2);
    let r8 = r4 & r4.rotate_right(4);
    r8 & m.rotate_right(8) != 0
}

/// The best-scored FAST corner of a cell whose score reaches `min_score`, from the FAST
/// flags of the run of cells it is in.
fn best_in_cell(
    img: &GrayImage,
    run: &Span,
    cell: &Span,
    settings: &DetectorSettings,
    scratch: &mut CellScratch,
) -> Option<Corner> {
    let run_width = run.x1 - run.x0;
    let flags_of = |y: usize| {
        let row = (y - run.y0) * run_width;
        row + cell.x0 - run.x0..row + cell.x1 - run.x0
    };
    let any =
        (cell.y0..cell.y1).any(|y| scratch.flags[flags_of(y)].iter().fold(0, |a, &f| a | f) != 0);
    if !any {
        return None;
    }
    fill_products(img, cell, &mut scratch.products);
    let tw = grown_width(cell);
    let side = 2 * SCORE_HALF + 1;
    let n = (side * side) as f32;
    let to_mean = 0.25 / n;
    let mut best: Option<Corner> = None;
    for y in cell.y0..cell.y1 {
        // Window rows `y - 3 ..= y + 3` are grown rows `y - y0 ..= y - y0 + 6`: the sums
        // over them start at the first row and slide down by one row after.
        let r0 = y - cell.y0;
        for (col, prod) in scratch.columns.iter_mut().zip(&scratch.products) {
            if r0 == 0 {
                col.clear();
                col.resize(tw, 0);
                for r in 0..side {
                    for (c, &p) in col.iter_mut().zip(&prod[r * tw..(r + 1) * tw]) {
                        *c += p;
                    }
                }
            } else {
                let (leaving, entering) = (
                    &prod[(r0 - 1) * tw..r0 * tw],
                    &prod[(r0 + side - 1) * tw..(r0 + side) * tw],
                );
                for ((c, &l), &e) in col.iter_mut().zip(leaving).zip(entering) {
                    *c += e - l;
                }
            }
        }
        let [xx, xy, yy] = &scratch.columns;
        for (j, &corner) in scratch.flags[flags_of(y)].iter().enumerate() {
            if corner == 0 {
                continue;
            }
            // Window columns `x - 3 ..= x + 3` are grown columns `j ..= j + 6`.
            let sum = |col: &[i32]| col[j..j + side].iter().sum::<i32>();
            let (sxx, syy) = (sum(xx), sum(yy));
            // The smaller eigenvalue is at most the smaller diagonal entry; the margin is
            // far above the rounding of the score's formula (a few f32 epsilons of
            // `a + c`), so a corner skipped here could neither reach `min_score` nor beat
            // the best.
            let bound = sxx.min(syy) as f32 * to_mean + 1e-5 * (sxx + syy) as f32 * to_mean;
            if bound < settings.min_score || best.is_some_and(|bc| bound < bc.score) {
                continue;
            }
            // `kx^2 / 4` summed is exact in f32 (below 2^24), as in `shi_tomasi`.
            let (a, b, c) = (
                0.25 * sxx as f32 / n,
                0.25 * sum(xy) as f32 / n,
                0.25 * syy as f32 / n,
            );
            let score = 0.5 * (a + c - ((a - c) * (a - c) + 4.0 * b * b).sqrt());
            if score >= settings.min_score && best.is_none_or(|bc| score > bc.score) {
                best = Some(Corner {
                    x: cell.x0 + j,
                    y,
                    score,
                });
            }
        }
    }
    best
}

/// The FAST test at every pixel of `span` into `scratch.flags`: each row's circle tests as
/// bit masks over its pixels, one pass per circle pixel, and the arc test on the masks, all
/// in vector lanes.
fn fast_flags(img: &GrayImage, span: &Span, threshold: u8, scratch: &mut CellScratch) {
    let w = img.width();
    let d = img.as_slice();
    let offsets = circle_offsets(w);
    let t = i16::from(threshold);
    let n = span.x1 - span.x0;
    let FastRow { bright, dark } = &mut scratch.fast;
    scratch.flags.clear();
    for y in span.y0..span.y1 {
        let c0 = y * w + span.x0;
        let centre = &d[c0..c0 + n];
        bright.clear();
        bright.resize(n, 0);
        dark.clear();
        dark.resize(n, 0);
        for (k, &o) in offsets.iter().enumerate() {
            let start = c0.wrapping_add_signed(o);
            let ring = &d[start..start + n];
            for (((&p, &v), bm), dm) in centre
                .iter()
                .zip(ring)
                .zip(bright.iter_mut())
                .zip(dark.iter_mut())
            {
                let (p, v) = (i16::from(p), i16::from(v));
                *bm |= u16::from(v > p + t) << k;
                *dm |= u16::from(v < p - t) << k;
            }
        }
        scratch.flags.extend(
            bright
                .iter()
                .zip(dark.iter())
                .map(|(&bm, &dm)| u8::from(has_arc9(bm) | has_arc9(dm))),
        );
    }
}

/// Width of the cell grown by the score window on both sides.
fn grown_width(cell: &Span) -> usize {
    cell.x1 - cell.x0 + 2 * SCORE_HALF
}

/// The gradient products over the cell grown by [`SCORE_HALF`] (the cell keeps 4 pixels
/// from the border, so every difference is inside the image).
fn fill_products(img: &GrayImage, cell: &Span, products: &mut [Vec<i32>; 3]) {
    let (w, d) = (img.width(), img.as_slice());
    let tw = grown_width(cell);
    let th = cell.y1 - cell.y0 + 2 * SCORE_HALF;
    let (gx0, gy0) = (cell.x0 - SCORE_HALF, cell.y0 - SCORE_HALF);
    let [pxx, pxy, pyy] = products;
    // Every entry is written below: only a longer cell needs the buffers to grow.
    for p in [&mut *pxx, &mut *pxy, &mut *pyy] {
        p.resize(tw * th, 0);
    }
    for r in 0..th {
        let i0 = (gy0 + r) * w + gx0;
        let (left, right) = (&d[i0 - 1..i0 - 1 + tw], &d[i0 + 1..i0 + 1 + tw]);
        let (up, down) = (&d[i0 - w..i0 - w + tw], &d[i0 + w..i0 + w + tw]);
        let out = r * tw..(r + 1) * tw;
        for (((((l, rr), u), dn), (xx, xy)), yy) in left
            .iter()
            .zip(right)
            .zip(up)
            .zip(down)
            .zip(pxx[out.clone()].iter_mut().zip(pxy[out.clone()].iter_mut()))
            .zip(pyy[out].iter_mut())
        {
            let kx = i32::from(*rr) - i32::from(*l);
            let ky = i32::from(*dn) - i32::from(*u);
            *xx = kx * kx;
            *xy = kx * ky;
            *yy = ky * ky;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A dark image with bright axis-aligned squares; returns it and the squares' corners.
    fn squares() -> (GrayImage, Vec<(usize, usize)>) {
        let (w, h) = (160, 120);
        let mut img = GrayImage::new(w, h, 40);
        let rects = [(20usize, 20usize, 30usize, 25usize), (90, 60, 40, 35)];
        let mut corners = Vec::new();
        for &(x0, y0, sw, sh) in &rects {
            for y in y0..y0 + sh {
                for x in x0..x0 + sw {
                    *img.get_mut(x, y).unwrap() = 200;
                }
            }
            corners.extend([
                (x0, y0),
                (x0 + sw - 1, y0),
                (x0, y0 + sh - 1),
                (x0 + sw - 1, y0 + sh - 1),
            ]);
        }
        (img, corners)
    }

    #[test]
    fn fast_fires_at_square_corners_not_on_edges_or_flat() {
        let (img, corners) = squares();
        for &(x, y) in &corners {
            assert!(is_fast_corner(&img, x, y, 20), "corner {x} {y}");
        }
        // Middle of an edge, inside, outside.
        assert!(!is_fast_corner(&img, 35, 20, 20));
        assert!(!is_fast_corner(&img, 35, 30, 20));
        assert!(!is_fast_corner(&img, 70, 10, 20));
    }

    #[test]
    fn shi_tomasi_orders_corner_edge_flat() {
        let (img, _) = squares();
        let corner = shi_tomasi(&img, 20, 20, 3);
        let edge = shi_tomasi(&img, 35, 20, 3);
        let flat = shi_tomasi(&img, 35, 32, 3);
        assert!(corner > 100.0, "{corner}");
        // A straight edge has one zero eigenvalue.
        assert!(edge.abs() < 1e-3 && flat.abs() < 1e-3, "{edge} {flat}");
    }

    #[test]
    fn detection_finds_each_known_corner_once_per_cell() {
        let (img, corners) = squares();
        let mut grid = Grid::new(img.width(), img.height(), 16);
        let found = detect(&img, &mut grid, &DetectorSettings::default());
        // Every known corner has a detection within 2 px, and every detection is within 2 px
        // of a known corner (FAST also fires next to a corner; bucketing keeps one per cell).
        for &(x, y) in &corners {
            assert!(
                found
                    .iter()
                    .any(|c| c.x.abs_diff(x) <= 2 && c.y.abs_diff(y) <= 2),
                "corner {x} {y} missed: {found:?}"
            );
        }
        for c in &found {
            assert!(
                corners
                    .iter()
                    .any(|&(x, y)| c.x.abs_diff(x) <= 2 && c.y.abs_diff(y) <= 2),
                "spurious {c:?}"
            );
        }
        // A second pass finds nothing new in the cells now taken.
        let again = detect(&img, &mut grid, &DetectorSettings::default());
        assert!(again.is_empty(), "{again:?}");
    }

    /// [`detect`] by its definition: every pixel of a free cell tested with
    /// [`is_fast_corner`] and scored with [`shi_tomasi`].
    fn detect_by_definition(
        img: &GrayImage,
        grid: &mut Grid,
        settings: &DetectorSettings,
    ) -> Vec<Corner> {
        let (w, h) = (img.width(), img.height());
        let b = settings.border_px.max(4);
        let mut out = Vec::new();
        for r in 0..grid.rows {
            for c in 0..grid.cols {
                let i = r * grid.cols + c;
                if grid.occupied[i] {
                    continue;
                }
                let mut best: Option<Corner> = None;
                for y in (r * grid.cell).max(b)..((r + 1) * grid.cell).min(h - b) {
                    for x in (c * grid.cell).max(b)..((c + 1) * grid.cell).min(w - b) {
                        if !is_fast_corner(img, x, y, settings.fast_threshold) {
                            continue;
                        }
                        let score = shi_tomasi(img, x, y, 3);
                        if score >= settings.min_score && best.is_none_or(|bc| score > bc.score) {
                            best = Some(Corner { x, y, score });
                        }
                    }
                }
                if let Some(corner) = best {
                    grid.occupied[i] = true;
                    out.push(corner);
                }
            }
        }
        out.sort_by(|a, b| b.score.total_cmp(&a.score));
        out
    }

    /// Blocky random texture with noise: corners of every contrast, FAST firing densely.
    fn random_texture(w: usize, h: usize, seed: u64) -> GrayImage {
        let mut rng = crate::frontend::geometry::SplitMix64::new(seed);
        let blocks: Vec<u8> = (0..(w / 5 + 1) * (h / 5 + 1))
            .map(|_| (rng.next_u64() >> 56) as u8)
            .collect();
        let mut img = GrayImage::new(w, h, 0);
        for y in 0..h {
            for x in 0..w {
                let base = i32::from(blocks[(y / 5) * (w / 5 + 1) + x / 5]);
                let noise = (rng.next_u64() >> 60) as i32 - 8;
                *img.get_mut(x, y).unwrap() = (base + noise).clamp(0, 255) as u8;
            }
        }
        img
    }

    #[test]
    fn detection_equals_the_per_pixel_definition() {
        let (squares, _) = squares();
        let images = [
            squares,
            random_texture(160, 120, 1),
            random_texture(203, 117, 2),
            random_texture(640, 480, 3),
        ];
        for (k, img) in images.iter().enumerate() {
            for (threshold, cell) in [(12u8, 32usize), (5, 16), (40, 13)] {
                let settings = DetectorSettings {
                    fast_threshold: threshold,
                    cell_px: cell,
                    ..DetectorSettings::default()
                };
                let mut fast_grid = Grid::new(img.width(), img.height(), cell);
                // Some cells already taken by tracks.
                for i in (0..fast_grid.occupied.len()).step_by(3) {
                    fast_grid.occupied[i] = true;
                }
                let mut slow_grid = fast_grid.clone();
                let fast = detect(img, &mut fast_grid, &settings);
                let slow = detect_by_definition(img, &mut slow_grid, &settings);
                assert_eq!(fast, slow, "image {k}, threshold {threshold}, cell {cell}");
                assert_eq!(fast_grid, slow_grid);
                if k > 0 {
                    assert!(fast.len() > 10, "image {k}: {} corners", fast.len());
                }
            }
        }
    }

    #[test]
    fn textureless_image_gives_no_corners() {
        let img = GrayImage::new(100, 80, 128);
        let mut grid = Grid::new(100, 80, 16);
        assert!(detect(&img, &mut grid, &DetectorSettings::default()).is_empty());
        let tiny = GrayImage::new(5, 5, 0);
        let mut g = Grid::new(5, 5, 16);
        assert!(detect(&tiny, &mut g, &DetectorSettings::default()).is_empty());
    }
}
