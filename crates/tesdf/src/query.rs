//! Queries: `h(x)` and `grad h(x)` by trilinear interpolation of the voxel-centre samples.

use nalgebra::{Point3, Vector3};

use crate::field::{APRON_EDGE, APRON_SAMPLES, Tesdf};

/// Where a queried point lies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SampleStatus {
    /// Inside a stored block: `h` and its gradient come from the interpolated samples.
    Mapped,
    /// Outside every stored block (nothing observed within `h_b`, or the field was never
    /// updated): unknown space, `h = -h_b`, zero gradient.
    Unmapped,
    /// Inside a block that is out of date (left pending by
    /// [`Tesdf::update_around`](crate::Tesdf::update_around)): treated as unknown until an
    /// update or [`Tesdf::refresh_around`](crate::Tesdf::refresh_around) reaches it,
    /// `h = -h_b`, zero gradient.
    Pending,
    /// A coordinate was NaN or infinite, or too far out for the block index: treated as
    /// unknown, `h = -h_b`, zero gradient.
    NotFinite,
}

/// The field at one point.
#[derive(Clone, Copy, Debug, PartialEq)]
#[must_use]
pub struct Sample {
    /// `h(x)`, metres: positive in free space, negative in occupied and unknown space, in
    /// `[-h_b, h_b]`.
    pub h_m: f64,
    /// `grad h(x)`, dimensionless (metres per metre): the analytic gradient of the trilinear
    /// interpolant (one-sided, from the cell the point lies in, on cell faces).
    pub gradient: Vector3<f64>,
    /// Whether the point was in the mapped field.
    pub status: SampleStatus,
}

impl Sample {
    fn unknown(field: &Tesdf, status: SampleStatus) -> Self {
        Self {
            h_m: -field.truncation_m(),
            gradient: Vector3::zeros(),
            status,
        }
    }
}

/// Blocks as the cursor sees them.
type BlockRef<'a> = Option<&'a [f32; APRON_SAMPLES]>;

/// A query cursor over a [`Tesdf`] that remembers the last block it read, so that nearby
/// queries (along a flight, over a collision envelope) skip the hash look-up.
///
/// It borrows the field; it allocates nothing.
#[derive(Clone, Debug)]
pub struct Cursor<'a> {
    field: &'a Tesdf,
    /// The cached block's index; [`NO_KEY`] (no block index can be) before the first query.
    key: [i32; 3],
    block: BlockRef<'a>,
    /// Why `block` is `None`: unmapped or pending.
    missing: SampleStatus,
}

/// A key no query produces (queried cells are within `2^30` voxels, keys within `2^27`).
const NO_KEY: [i32; 3] = [i32::MIN; 3];

impl<'a> Cursor<'a> {
    /// A cursor with an empty cache.
    pub fn new(field: &'a Tesdf) -> Self {
        Self {
            field,
            key: NO_KEY,
            block: None,
            missing: SampleStatus::Unmapped,
        }
    }

    /// Looks up the block `key`.
    #[inline]
    fn load(&mut self, key: [i32; 3]) {
        self.key = key;
        self.block = self.field.blocks.get(&key).map(|b| &**b);
        if self.block.is_none() {
            self.missing = if self.field.pending.contains(key) {
                SampleStatus::Pending
            } else {
                SampleStatus::Unmapped
            };
        }
    }

    /// `h` and `grad h` at `p` (world frame, metres); never panics.
    #[inline(always)]
    pub fn sample(&mut self, p: &Point3<f64>) -> Sample {
        let field = self.field;
        let inv = field.inv_voxel;
        // Continuous voxel-centre coordinates: centre of voxel v is at v + 0.5.
        let u = [p.x * inv - 0.5, p.y * inv - 0.5, p.z * inv - 0.5];
        // Block indices are i32 and a cell needs one more: stay well inside.
        const LIMIT: f64 = (1u64 << 30) as f64;
        if !(u[0].abs() < LIMIT && u[1].abs() < LIMIT && u[2].abs() < LIMIT) {
            return Sample::unknown(field, SampleStatus::NotFinite);
        }
        // Floor without a libm call (SSE2 has no rounding instruction): truncate, then step
        // down for negative fractions; exact for |u| < 2^30.
        let floor = |v: f64| -> i32 {
            let t = v as i32;
            t - i32::from(f64::from(t) > v)
        };
        let cell = [floor(u[0]), floor(u[1]), floor(u[2])];
        let key = [cell[0] >> 3, cell[1] >> 3, cell[2] >> 3];
        if key != self.key {
            self.load(key);
        }
        let Some(samples) = self.block else {
            return Sample::unknown(field, self.missing);
        };
        let t = [
            u[0] - f64::from(cell[0]),
            u[1] - f64::from(cell[1]),
            u[2] - f64::from(cell[2]),
        ];
        let local = [
            (cell[0] & 7) as usize,
            (cell[1] & 7) as usize,
            (cell[2] & 7) as usize,
        ];
        let i = local[0] + APRON_EDGE * (local[1] + APRON_EDGE * local[2]);
        let (h, g) = trilinear(samples, i, t);
        Sample {
            h_m: h,
            gradient: Vector3::new(g[0] * inv, g[1] * inv, g[2] * inv),
            status: SampleStatus::Mapped,
        }
    }
}

/// Value and gradient (per unit of `t`) of the trilinear interpolant of the cell whose lower
/// corner is sample `i`, at fractional position `t` in `[0, 1)^3`.
#[inline(always)]
fn trilinear(s: &[f32; APRON_SAMPLES], i: usize, t: [f64; 3]) -> (f64, [f64; 3]) {
    const DY: usize = APRON_EDGE;
    const DZ: usize = APRON_EDGE * APRON_EDGE;
    const SPAN: usize = 1 + DY + DZ + 1;
    // The cell's corners lie in `i ..= i + 1 + DY + DZ`, always inside the block for a lower
    // corner of the block's own 8^3 voxels (one bounds check, for all eight).
    let c: &[f32; SPAN] = match s.get(i..i + SPAN).and_then(|c| c.try_into().ok()) {
        Some(c) => c,
        None => return (0.0, [0.0; 3]),
    };
    let c000 = f64::from(c[0]);
    let c100 = f64::from(c[1]);
    let c010 = f64::from(c[DY]);
    let c110 = f64::from(c[1 + DY]);
    let c001 = f64::from(c[DZ]);
    let c101 = f64::from(c[1 + DZ]);
    let c011 = f64::from(c[DY + DZ]);
    let c111 = f64::from(c[1 + DY + DZ]);
    let [tx, ty, tz] = t;
    // Along x.
    let c00 = c000 + tx * (c100 - c000);
    let c10 = c010 + tx * (c110 - c010);
    let c01 = c001 + tx * (c101 - c001);
    let c11 = c011 + tx * (c111 - c011);
    // Along y.
    let c0 = c00 + ty * (c10 - c00);
    let c1 = c01 + ty * (c11 - c01);
    let h = c0 + tz * (c1 - c0);
    // Derivatives.
    let dz = c1 - c0;
    let dy = (c10 - c00) + tz * ((c11 - c01) - (c10 - c00));
    let dx0 = (c100 - c000) + ty * ((c110 - c010) - (c100 - c000));
    let dx1 = (c101 - c001) + ty * ((c111 - c011) - (c101 - c001));
    let dx = dx0 + tz * (dx1 - dx0);
    (h, [dx, dy, dz])
}

impl Tesdf {
    /// `h(x)` and `grad h(x)` at a point (world frame, metres), by trilinear interpolation of
    /// the voxel-centre samples and the analytic gradient of that interpolant.
    ///
    /// A point outside every stored block (unknown space), or with a NaN / infinite
    /// coordinate, gets `h = -h_b` and a zero gradient; see [`Sample::status`]. Never panics.
    ///
    /// For many nearby points a [`Cursor`] (or [`Tesdf::samples`]) is faster: it caches the
    /// last block.
    #[inline]
    pub fn sample(&self, p: &Point3<f64>) -> Sample {
        Cursor::new(self).sample(p)
    }

    /// `h(x)` alone, metres (see [`Tesdf::sample`]).
    #[inline]
    pub fn h(&self, p: &Point3<f64>) -> f64 {
        self.sample(p).h_m
    }

    /// `(h(x), grad h(x))` with the shape of `cbf_filter::Barrier<3>::value_and_gradient`, so
    /// the field can be handed to the safety filter as its barrier (e.g. by the closure
    /// `|x| field.value_and_gradient(x)`).
    #[inline]
    pub fn value_and_gradient(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let s = self.sample(&Point3::from(*p));
        (s.h_m, s.gradient)
    }

    /// A caching query cursor.
    pub fn cursor(&self) -> Cursor<'_> {
        Cursor::new(self)
    }

    /// The samples at many points, lazily, through one cursor: allocation-free (collect or
    /// fold it as you need).
    pub fn samples<'a, I>(&'a self, points: I) -> impl Iterator<Item = Sample> + 'a
    where
        I: IntoIterator<Item = &'a Point3<f64>>,
        I::IntoIter: 'a,
    {
        let mut cursor = self.cursor();
        points.into_iter().map(move |p| cursor.sample(p))
    }

    /// The samples at many points, in order (allocates the result; see
    /// [`Tesdf::samples`] for the allocation-free form).
    pub fn sample_batch(&self, points: &[Point3<f64>]) -> Vec<Sample> {
        self.samples(points).collect()
    }

    /// The sample with the smallest `h` over a set of points (e.g. a collision envelope around
    /// the vehicle) and its index; `None` for no points. Allocation-free.
    pub fn min_sample(&self, points: &[Point3<f64>]) -> Option<(usize, Sample)> {
        let mut best: Option<(usize, Sample)> = None;
        for (i, s) in self.samples(points).enumerate() {
            if best.is_none_or(|(_, b)| s.h_m < b.h_m) {
                best = Some((i, s));
            }
        }
        best
    }
}
