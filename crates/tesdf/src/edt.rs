//! Exact, truncated, separable squared Euclidean distance transform over a box of voxels.
//!
//! For every voxel of a *target* sub-box we compute the squared distance, in voxel units, from
//! its centre to the nearest centre of a voxel of the *opposite* class (free vs. not free). Two
//! transforms run side by side: `a` (features: non-free voxels, read at free voxels) and `b`
//! (features: free voxels, read at non-free voxels).
//!
//! The squared distance is separable, `min over sites of dx^2 + dy^2 + dz^2 =
//! min_dz [dz^2 + min_dy [dy^2 + min_dx dx^2]]`, so three 1-D passes (along x, y, z) give it
//! exactly. Only values up to `cap2` matter (the truncation), so only offsets
//! `|d| <= r = floor(sqrt(cap2))` can contribute: each pass is the windowed minimum
//! `out[q] = min_{|d| <= r} in[q + d] + d^2`, in small saturating integers (`u8` when
//! `cap2 < 255`, which covers `h_b / s` up to 15, else `i16`), where a saturated value simply
//! means "beyond the truncation". This is the lower envelope of parabolas of Felzenszwalb &
//! Huttenlocher ("Distance Transforms of Sampled Functions", 2012) restricted to the window,
//! hence equal to it at every value that is not truncated, and it vectorises: passes 2 and 3
//! combine whole rows along x.
//!
//! Rows that are uniform (all one value: deep free space, deep unknown space) are flagged, and
//! the next pass skips a flagged row that is beyond the truncation and adds a constant for any
//! other flagged row, so the cost concentrates near the boundary of the free set.
//!
//! Each pass only computes what the next one reads: pass 1 the x of the target on every line,
//! pass 2 the x and y of the target on every z, pass 3 the target.

use std::ops::Range;

/// An integer lane of the transform: a squared distance, saturating at `FAR`.
pub(crate) trait Lane:
    Copy + Ord + Default + Send + Sync + std::fmt::Debug + 'static
{
    /// "Beyond the truncation" (and the saturation value).
    const FAR: Self;
    /// Zero.
    const ZERO: Self;
    /// `a + b`, saturating.
    fn sat_add(self, other: Self) -> Self;
    /// From a small non-negative integer (at most `cap2`, which fits).
    fn from_u32(v: u32) -> Self;
    /// As an index (non-negative).
    fn index(self) -> usize;
    /// From a squared distance of at most `NARROW_REACH^2` as a byte, 255 meaning `FAR`.
    #[inline(always)]
    fn from_d2_byte(v: u8) -> Self {
        if v == u8::MAX {
            Self::FAR
        } else {
            Self::from_u32(u32::from(v))
        }
    }
}

impl Lane for u8 {
    const FAR: Self = u8::MAX;
    const ZERO: Self = 0;
    #[inline(always)]
    fn sat_add(self, other: Self) -> Self {
        self.saturating_add(other)
    }
    #[inline(always)]
    fn from_u32(v: u32) -> Self {
        v.min(u32::from(u8::MAX)) as u8
    }
    #[inline(always)]
    fn index(self) -> usize {
        usize::from(self)
    }
    #[inline(always)]
    fn from_d2_byte(v: u8) -> Self {
        v
    }
}

impl Lane for i16 {
    const FAR: Self = i16::MAX;
    const ZERO: Self = 0;
    #[inline(always)]
    fn sat_add(self, other: Self) -> Self {
        self.saturating_add(other)
    }
    #[inline(always)]
    fn from_u32(v: u32) -> Self {
        v.min(i16::MAX as u32) as i16
    }
    #[inline(always)]
    fn index(self) -> usize {
        self.max(0) as usize
    }
}

/// Entries per explicit vector step of the row loops: one SSE2 register of `u8`. Rows whose
/// length is a multiple of it run without a scalar remainder.
pub(crate) const LANES: usize = 16;

/// Half-open index ranges of the target sub-box inside the region, per axis.
pub(crate) type Ranges = [Range<usize>; 3];

/// Scratch buffers of one region, kept between regions so that updates do not allocate in
/// steady state.
#[derive(Clone, Debug, Default)]
pub(crate) struct Edt<L: Lane> {
    /// Region classes, 1 = free, 0 = not; index `x + nx (y + ny z)`.
    pub(crate) free: Vec<u8>,
    /// Pass-1 output (x of the target, every y and z), index `x' + w (y + ny z)`.
    p1: [Vec<L>; 2],
    /// Pass-2 output (x and y of the target, every z), index `x' + w (y' + ty z)`.
    p2: [Vec<L>; 2],
    /// Pass-3 output (the target), index `x' + w (y' + ty z')`.
    p3: [Vec<L>; 2],
    /// Per row of `p1` / `p2`: `Some(v)` when every entry of the row is `v`.
    u1: [Vec<Option<L>>; 2],
    u2: [Vec<Option<L>>; 2],
    /// Feature rows of pass 1.
    feat: [Vec<L>; 2],
    /// A line's classes as bytes (0xff free), their complement, and the squared distances to
    /// the other class (pass 1 for `r <= NARROW_REACH`).
    cls: Vec<u8>,
    inv: Vec<u8>,
    d8: Vec<u8>,
    /// `sq8[d] = d^2` as bytes, for `r <= NARROW_REACH`.
    sq8: Vec<u8>,
    /// `sq[d] = d^2` for `d` in `0 ..= r`.
    sq: Vec<L>,
    dims: [usize; 3],
    target: [Range<usize>; 3],
}

impl<L: Lane> Edt<L> {
    /// Prepares a region of `dims` voxels with the target sub-box `target`: the class buffer
    /// is reset to "not free" (unobserved), the rest sized.
    pub(crate) fn prepare(&mut self, dims: [usize; 3], target: &Ranges) {
        let [nx, ny, nz] = dims;
        let n = nx * ny * nz;
        self.free.clear();
        self.free.resize(n, 0);
        let w = target[0].len();
        let ty = target[1].len();
        let tz = target[2].len();
        for t in 0..2 {
            self.p1[t].resize(w * ny * nz, L::FAR);
            self.p2[t].resize(w * ty * nz, L::FAR);
            self.p3[t].resize(w * ty * tz, L::FAR);
            self.u1[t].resize(ny * nz, None);
            self.u2[t].resize(ty * nz, None);
            self.feat[t].resize(nx, L::FAR);
        }
        let span = w + 2 * target[0].start.min(nx - target[0].end);
        self.cls.resize(span, 0);
        self.inv.resize(span, 0);
        self.d8.resize(w, 0);
        self.dims = dims;
        self.target = target.clone();
    }

    /// Runs the three passes; afterwards [`Edt::d2`] gives, at every target voxel, the exact
    /// squared distance (voxel units) to the nearest voxel of the other class when it is at
    /// most `cap2`, and a value above `cap2` otherwise. The margin of the region around the
    /// target must be at least `r = floor(sqrt(cap2))` voxels on every side.
    pub(crate) fn transform(&mut self, cap2: u32) {
        let r = (f64::from(cap2).sqrt().floor() as usize).max(1);
        self.sq.clear();
        self.sq.extend((0..=r).map(|d| L::from_u32((d * d) as u32)));
        self.sq8.clear();
        self.sq8
            .extend((0..=r.min(NARROW_REACH)).map(|d| (d * d) as u8));
        let cap = L::from_u32(cap2);
        self.pass_x(r);
        self.pass_y(r, cap);
        self.pass_z(r);
    }

    /// The squared distance at target voxel `(x, y, z)` (target-relative) for a free
    /// (`to_unsafe`) or non-free voxel, and that voxel's class.
    #[cfg(test)]
    fn d2(&self, x: usize, y: usize, z: usize) -> (bool, L) {
        let (free, a, b) = self.target_row(y, z);
        let f = free[x] != 0;
        (f, if f { a[x] } else { b[x] })
    }

    /// Row `(y, z)` of the target (target-relative), over the x of the target: the classes,
    /// the squared distances to the nearest non-free voxel and to the nearest free voxel.
    #[inline]
    pub(crate) fn target_row(&self, y: usize, z: usize) -> (&[u8], &[L], &[L]) {
        let [nx, ny, _] = self.dims;
        let w = self.target[0].len();
        let ty = self.target[1].len();
        let gy = self.target[1].start + y;
        let gz = self.target[2].start + z;
        let f = self.target[0].start + nx * (gy + ny * gz);
        let i = w * (y + ty * z);
        (
            &self.free[f..f + w],
            &self.p3[0][i..i + w],
            &self.p3[1][i..i + w],
        )
    }

    /// Pass 1, along x: distance to the nearest feature of the line, squared.
    fn pass_x(&mut self, r: usize) {
        let [nx, ny, nz] = self.dims;
        let tx = self.target[0].clone();
        let w = tx.len();
        let span = tx.start - r..tx.end + r;
        for z in 0..nz {
            for y in 0..ny {
                let line = y + ny * z;
                let row = &self.free[nx * line..nx * line + nx];
                let out = w * line..w * line + w;
                let first = row[span.start] != 0;
                if !row[span.clone()].contains(&u8::from(!first)) {
                    // Nothing of the other class within reach.
                    let (a, b) = if first {
                        (L::FAR, L::ZERO)
                    } else {
                        (L::ZERO, L::FAR)
                    };
                    self.p1[0][out.clone()].fill(a);
                    self.p1[1][out].fill(b);
                    self.u1[0][line] = Some(a);
                    self.u1[1][line] = Some(b);
                    continue;
                }
                if r <= NARROW_REACH {
                    // One window for both transforms: the squared distance to the nearest voxel
                    // of the other class, in bytes (255: none within reach).
                    let (cls, inv, d) = (&mut self.cls, &mut self.inv, &mut self.d8);
                    for ((c, i), &f) in cls.iter_mut().zip(inv.iter_mut()).zip(&row[span.clone()]) {
                        *c = 0u8.wrapping_sub(f);
                        *i = !*c;
                    }
                    other_class_d2(cls, inv, d, &self.sq8, r);
                    let centre = &cls[r..r + w];
                    let [pa, pb] = &mut self.p1;
                    for (((a, b), &d), &c) in pa[out.clone()]
                        .iter_mut()
                        .zip(pb[out.clone()].iter_mut())
                        .zip(d.iter())
                        .zip(centre)
                    {
                        // Free voxels (c = 0xff) read `a`, the others `b`; the unread one is 0.
                        *a = L::from_d2_byte(d & c);
                        *b = L::from_d2_byte(d & !c);
                    }
                    for t in 0..2 {
                        self.u1[t][line] = uniform(&self.p1[t][out.clone()]);
                    }
                    continue;
                }
                let [fa, fb] = &mut self.feat;
                for ((a, b), &f) in fa[span.clone()]
                    .iter_mut()
                    .zip(fb[span.clone()].iter_mut())
                    .zip(&row[span.clone()])
                {
                    (*a, *b) = if f != 0 {
                        (L::FAR, L::ZERO)
                    } else {
                        (L::ZERO, L::FAR)
                    };
                }
                for t in 0..2 {
                    let src = &self.feat[t][span.clone()];
                    let dst = &mut self.p1[t][out.clone()];
                    window_min(src, dst, &self.sq, r);
                    self.u1[t][line] = uniform(dst);
                }
            }
        }
    }

    /// Pass 2, along y, for the x and y of the target.
    fn pass_y(&mut self, r: usize, cap: L) {
        let [_, ny, nz] = self.dims;
        let w = self.target[0].len();
        let ty_range = self.target[1].clone();
        let ty = ty_range.len();
        for t in 0..2 {
            let (src, flags) = (&self.p1[t], &self.u1[t]);
            let (dst_all, out_flags) = (&mut self.p2[t], &mut self.u2[t]);
            for z in 0..nz {
                for (yo, y) in ty_range.clone().enumerate() {
                    let line = yo + ty * z;
                    let dst = &mut dst_all[w * line..w * line + w];
                    let at = |d: isize| (y as isize + d) as usize + ny * z;
                    out_flags[line] = combine(src, flags, w, at, r, dst, &self.sq, Some(cap));
                }
            }
        }
    }

    /// Pass 3, along z, for the target.
    fn pass_z(&mut self, r: usize) {
        let [nx, ny, _] = self.dims;
        let w = self.target[0].len();
        let ty = self.target[1].len();
        let tz_range = self.target[2].clone();
        for t in 0..2 {
            let (src, flags) = (&self.p2[t], &self.u2[t]);
            let dst_all = &mut self.p3[t];
            for (zo, z) in tz_range.clone().enumerate() {
                for yo in 0..ty {
                    // Transform 0 is read at free voxels only, 1 at the others.
                    let f = self.target[0].start + nx * (self.target[1].start + yo + ny * z);
                    let classes = &self.free[f..f + w];
                    if !classes.contains(&u8::from(t == 0)) {
                        continue;
                    }
                    let line = yo + ty * zo;
                    let dst = &mut dst_all[w * line..w * line + w];
                    let at = |d: isize| yo + ty * (z as isize + d) as usize;
                    combine(src, flags, w, at, r, dst, &self.sq, None);
                }
            }
        }
    }
}

/// The largest reach whose squared distances fit a byte below 255 (`15^2 = 225`).
const NARROW_REACH: usize = 15;

/// `o = f(o)` over a row, [`LANES`] entries a step (one vector operation each: the compiler's
/// own loop needs 64 entries a step and leaves rows of 16-63 to a 4-entry remainder).
#[inline(always)]
fn lanes1<L: Copy>(dst: &mut [L], f: impl Fn(L) -> L) {
    let mut d = dst.chunks_exact_mut(LANES);
    for o in &mut d {
        if let Ok(o) = <&mut [L; LANES]>::try_from(o) {
            for v in o.iter_mut() {
                *v = f(*v);
            }
        }
    }
    for v in d.into_remainder() {
        *v = f(*v);
    }
}

/// `o = f(o, a)` over a row (`a` at least as long), as [`lanes1`].
#[inline(always)]
fn lanes2<L: Copy>(dst: &mut [L], a: &[L], f: impl Fn(L, L) -> L) {
    let a = &a[..dst.len()];
    let mut d = dst.chunks_exact_mut(LANES);
    let mut x = a.chunks_exact(LANES);
    for (o, a) in (&mut d).zip(&mut x) {
        if let (Ok(o), Ok(a)) = (<&mut [L; LANES]>::try_from(o), <&[L; LANES]>::try_from(a)) {
            for j in 0..LANES {
                o[j] = f(o[j], a[j]);
            }
        }
    }
    for (o, &a) in d.into_remainder().iter_mut().zip(x.remainder()) {
        *o = f(*o, a);
    }
}

/// `o = f(o, a, b)` over a row, as [`lanes1`].
#[inline(always)]
fn lanes3<L: Copy>(dst: &mut [L], a: &[L], b: &[L], f: impl Fn(L, L, L) -> L) {
    let (a, b) = (&a[..dst.len()], &b[..dst.len()]);
    let mut d = dst.chunks_exact_mut(LANES);
    let mut x = a.chunks_exact(LANES);
    let mut y = b.chunks_exact(LANES);
    for ((o, a), b) in (&mut d).zip(&mut x).zip(&mut y) {
        if let (Ok(o), Ok(a), Ok(b)) = (
            <&mut [L; LANES]>::try_from(o),
            <&[L; LANES]>::try_from(a),
            <&[L; LANES]>::try_from(b),
        ) {
            for j in 0..LANES {
                o[j] = f(o[j], a[j], b[j]);
            }
        }
    }
    for ((o, &a), &b) in d
        .into_remainder()
        .iter_mut()
        .zip(x.remainder())
        .zip(y.remainder())
    {
        *o = f(*o, a, b);
    }
}

/// Pass 1 of both transforms at once, for `r <= NARROW_REACH`: `d[i]` is the smallest `k^2`,
/// `1 <= |k| <= r`, with voxel `i + r + k` of the other class than voxel `i + r`, or 255. `cls`
/// is the line's classes as bytes (0xff free, 0 not), `inv` their complement; both are `d`
/// plus `r` on each side.
#[inline]
fn other_class_d2(cls: &[u8], inv: &[u8], d: &mut [u8], sq: &[u8], r: usize) {
    let n = d.len();
    d.fill(u8::MAX);
    let me = &inv[r..r + n];
    for (k, &sq) in sq.iter().enumerate().take(r + 1).skip(1) {
        let lo = &cls[r - k..r - k + n];
        let hi = &cls[r + k..r + k + n];
        // `inv[i] ^ cls[j]` is 0 when the classes differ, 0xff when they agree; `| k^2` then
        // gives `k^2` or 255. Both sides at once: `(m ^ a) & (m ^ b)` is 0 when either differs.
        let mut o = d.chunks_exact_mut(LANES);
        let mut m = me.chunks_exact(LANES);
        let mut x = lo.chunks_exact(LANES);
        let mut y = hi.chunks_exact(LANES);
        for (((o, m), a), b) in (&mut o).zip(&mut m).zip(&mut x).zip(&mut y) {
            if let (Ok(o), Ok(m), Ok(a), Ok(b)) = (
                <&mut [u8; LANES]>::try_from(o),
                <&[u8; LANES]>::try_from(m),
                <&[u8; LANES]>::try_from(a),
                <&[u8; LANES]>::try_from(b),
            ) {
                for j in 0..LANES {
                    o[j] = o[j].min(((m[j] ^ a[j]) & (m[j] ^ b[j])) | sq);
                }
            }
        }
        for (((o, &m), &a), &b) in o
            .into_remainder()
            .iter_mut()
            .zip(m.remainder())
            .zip(x.remainder())
            .zip(y.remainder())
        {
            *o = (*o).min(((m ^ a) & (m ^ b)) | sq);
        }
    }
}

/// `dst[i] = min_{|d| <= r} src[i + r + d] + d^2` (`src` is `dst` plus `r` on each side).
#[inline]
fn window_min<L: Lane>(src: &[L], dst: &mut [L], sq: &[L], r: usize) {
    let n = dst.len();
    dst.copy_from_slice(&src[r..r + n]);
    for d in 1..=r {
        let k = sq[d];
        let lo = &src[r - d..r - d + n];
        let hi = &src[r + d..r + d + n];
        lanes3(dst, lo, hi, |o, a, b| o.min(a.min(b).sat_add(k)));
    }
}

/// `dst = min_{|d| <= r} row(d) + d^2`, where row `d` is line `line(d)` of `src` (rows of
/// `w`), skipping rows flagged beyond the truncation and adding constants for the other
/// flagged rows; then values above `cap` (if given) are set to `FAR`. Returns the uniform
/// flag of `dst`.
#[inline]
#[allow(clippy::too_many_arguments)] // one inner loop, its operands spelled out
fn combine<L: Lane>(
    src: &[L],
    flags: &[Option<L>],
    w: usize,
    line: impl Fn(isize) -> usize,
    r: usize,
    dst: &mut [L],
    sq: &[L],
    cap: Option<L>,
) -> Option<L> {
    let row = |l: usize| &src[w * l..w * l + w];
    // The smallest constant from the flagged rows; `started` once `dst` holds a row.
    let mut constant = L::FAR;
    let mut started = false;
    let l0 = line(0);
    match flags[l0] {
        Some(v) => constant = v,
        None => {
            dst.copy_from_slice(row(l0));
            started = true;
        }
    }
    for (d, &k) in sq.iter().enumerate().take(r + 1).skip(1) {
        let (lm, lp) = (line(-(d as isize)), line(d as isize));
        match (flags[lm], flags[lp]) {
            (Some(u), Some(v)) => constant = constant.min(u.min(v).sat_add(k)),
            (Some(u), None) | (None, Some(u)) => {
                constant = constant.min(u.sat_add(k));
                let other = row(if flags[lm].is_none() { lm } else { lp });
                if started {
                    lanes2(dst, other, |o, a| o.min(a.sat_add(k)));
                } else {
                    lanes2(dst, other, |_, a| a.sat_add(k));
                    started = true;
                }
            }
            (None, None) => {
                let (a, b) = (row(lm), row(lp));
                if started {
                    lanes3(dst, a, b, |o, a, b| o.min(a.min(b).sat_add(k)));
                } else {
                    lanes3(dst, a, b, |_, a, b| a.min(b).sat_add(k));
                    started = true;
                }
            }
        }
    }
    let constant = match cap {
        Some(c) if constant > c => L::FAR,
        _ => constant,
    };
    if !started {
        dst.fill(constant);
        return Some(constant);
    }
    match cap {
        Some(c) => lanes1(dst, |o| {
            let v = o.min(constant);
            if v > c { L::FAR } else { v }
        }),
        None => lanes1(dst, |o| o.min(constant)),
    }
    uniform(dst)
}

/// `Some(v)` when every entry is `v`.
#[inline]
fn uniform<L: Lane>(row: &[L]) -> Option<L> {
    let first = *row.first()?;
    let mut differ = [false; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        if let Ok(c) = <&[L; LANES]>::try_from(c) {
            for j in 0..LANES {
                differ[j] |= c[j] != first;
            }
        }
    }
    let rest = chunks.remainder().iter().any(|&v| v != first);
    (!rest && !differ.contains(&true)).then_some(first)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force over a small region: nearest opposite-class voxel, squared.
    fn brute(free: &[u8], dims: [usize; 3], p: [usize; 3]) -> u32 {
        let [nx, ny, nz] = dims;
        let me = free[p[0] + nx * (p[1] + ny * p[2])];
        let mut best = u32::MAX;
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    if free[x + nx * (y + ny * z)] != me {
                        let d2 = [x.abs_diff(p[0]), y.abs_diff(p[1]), z.abs_diff(p[2])]
                            .iter()
                            .map(|d| (d * d) as u32)
                            .sum();
                        best = best.min(d2);
                    }
                }
            }
        }
        best
    }

    fn check<L: Lane>(cap2: u32, margin: usize, seed: u64) {
        let dims = [margin * 2 + 7, margin * 2 + 5, margin * 2 + 6];
        let target: Ranges = [0, 1, 2].map(|k| margin..dims[k] - margin);
        let mut edt = Edt::<L>::default();
        edt.prepare(dims, &target);
        // A deterministic pattern: a few boxes of free space and scattered voxels.
        let mut state = seed;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as usize
        };
        let [nx, ny, nz] = dims;
        for _ in 0..4 {
            let lo = [next() % nx, next() % ny, next() % nz];
            let size = [next() % 9, next() % 9, next() % 9];
            for z in lo[2]..(lo[2] + size[2]).min(nz) {
                for y in lo[1]..(lo[1] + size[1]).min(ny) {
                    for x in lo[0]..(lo[0] + size[0]).min(nx) {
                        edt.free[x + nx * (y + ny * z)] = 1;
                    }
                }
            }
        }
        for _ in 0..20 {
            let i = next() % edt.free.len();
            edt.free[i] ^= 1;
        }
        let free = edt.free.clone();
        edt.transform(cap2);
        for z in 0..target[2].len() {
            for y in 0..target[1].len() {
                for x in 0..target[0].len() {
                    let p = [x + margin, y + margin, z + margin];
                    let want = brute(&free, dims, p);
                    let (is_free, got) = edt.d2(x, y, z);
                    assert_eq!(is_free, free[p[0] + nx * (p[1] + ny * p[2])] != 0);
                    if want <= cap2 {
                        assert_eq!(got.index() as u32, want, "{p:?} seed {seed}");
                    } else {
                        assert!((got.index() as u32) > cap2, "{p:?} seed {seed}: {got:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn matches_brute_force_in_both_lane_widths() {
        for seed in 0..6 {
            check::<u8>(12, 4, seed);
            check::<i16>(12, 4, seed);
            check::<u8>(30, 6, seed);
            check::<i16>(300, 18, seed);
        }
    }

    #[test]
    fn uniform_detects_constant_rows() {
        assert_eq!(uniform(&[3u8, 3, 3]), Some(3));
        assert_eq!(uniform(&[3u8, 4, 3]), None);
        assert_eq!(uniform::<u8>(&[]), None);
    }
}
