//! Shared per-pixel machinery of the renderers: camera rays, row loops, seeded noise.

use glam::Vec3;
use std::sync::OnceLock;

use sensor_types::PinholeCamera;

/// Rays through every pixel centre in the camera frame, scaled to `z = 1` (so the ray
/// parameter of a hit is its depth). Pixels whose undistortion fails get `None`.
pub(crate) fn pixel_rays(camera: &PinholeCamera) -> Vec<Option<Vec3>> {
    let mut rays = Vec::with_capacity(camera.width * camera.height);
    for v in 0..camera.height {
        for u in 0..camera.width {
            let r = camera.unproject(&nalgebra::Point2::new(u as f64, v as f64));
            rays.push(r.map(|r| Vec3::new(r.x as f32, r.y as f32, 1.0)));
        }
    }
    rays
}

/// Runs `f(row_index, row)` over the rows of `out` (`width` wide), on the rayon pool if
/// `parallel`.
pub(crate) fn for_each_row<T: Send>(
    out: &mut [T],
    width: usize,
    parallel: bool,
    f: impl Fn(usize, &mut [T]) + Sync,
) {
    if width == 0 {
        return;
    }
    if parallel {
        use rayon::prelude::*;
        out.par_chunks_mut(width)
            .enumerate()
            .for_each(|(y, row)| f(y, row));
    } else {
        out.chunks_mut(width)
            .enumerate()
            .for_each(|(y, row)| f(y, row));
    }
}

/// SplitMix64 finaliser: a good 64-bit hash.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Equiprobable bins of the table-driven normal sampler.
const NORMAL_BINS: usize = 2048;

/// `quantiles()[k]` = `Φ⁻¹(k / NORMAL_BINS)` for `k` in `1..NORMAL_BINS` (the ends are the
/// tails, sampled exactly).
fn quantiles() -> &'static [f32; NORMAL_BINS + 1] {
    static TABLE: OnceLock<[f32; NORMAL_BINS + 1]> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut q = [0.0f32; NORMAL_BINS + 1];
        for (k, v) in q.iter_mut().enumerate().take(NORMAL_BINS).skip(1) {
            *v = normal_quantile(k as f64 / NORMAL_BINS as f64) as f32;
        }
        q[0] = f32::NEG_INFINITY;
        q[NORMAL_BINS] = f32::INFINITY;
        q
    })
}

/// `Φ⁻¹(p)` for `p` in `(0, 1)`: P. J. Acklam's rational approximations (relative error below
/// 1.2e-9).
pub(crate) fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    const P_LOW: f64 = 0.02425;
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < P_LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - P_LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// A counter-based random stream (SplitMix64: a Weyl sequence through [`mix64`]), started
/// from a hash of `(seed, stream, row)`, so that every image row has its own reproducible
/// sequence whatever order (or thread) the rows are rendered in.
#[derive(Clone, Debug)]
pub(crate) struct RowRng {
    state: u64,
    quantiles: &'static [f32; NORMAL_BINS + 1],
    /// The unused half of the last 64-bit draw, if any (two normal samples per draw).
    spare: Option<u32>,
}

impl RowRng {
    /// The stream of row `row` of noise stream `stream` under `seed`.
    pub(crate) fn new(seed: u64, stream: u64, row: u64) -> Self {
        Self {
            state: mix64(seed ^ mix64(stream ^ mix64(row))),
            quantiles: quantiles(),
            spare: None,
        }
    }

    /// The next 64 random bits (SplitMix64).
    #[inline]
    pub(crate) fn next_u64(&mut self) -> u64 {
        // `mix64` adds the golden-ratio increment itself: this is SplitMix64.
        let z = mix64(self.state);
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z
    }

    /// The next standard normal sample, by inversion: 32 random bits (half a 64-bit draw)
    /// pick one of [`NORMAL_BINS`] equiprobable bins (11 bits) and a point in it (21 bits),
    /// and the quantile function is interpolated linearly within the bin (a density error of
    /// order `1 / NORMAL_BINS²`); the two tail bins (`|x| > 3.3`, probability 1 / 1024) are
    /// sampled exactly (Marsaglia's method), so the tails are those of the normal.
    #[inline]
    pub(crate) fn normal(&mut self) -> f32 {
        let u = match self.spare.take() {
            Some(u) => u,
            None => {
                let v = self.next_u64();
                self.spare = Some(v as u32);
                (v >> 32) as u32
            }
        };
        let bin = (u >> 21) as usize;
        let frac = (u & 0x1F_FFFF) as f32 * (1.0 / 2_097_152.0);
        match (self.quantiles.get(bin), self.quantiles.get(bin + 1)) {
            (Some(&lo), Some(&hi)) if bin > 0 && bin + 1 < NORMAL_BINS => lo + (hi - lo) * frac,
            _ => self.tail(bin == 0),
        }
    }

    /// A sample of the normal beyond the outer bin edge `a = Φ⁻¹(1 - 1 / NORMAL_BINS)`,
    /// negated if `lower`: Marsaglia's exact tail method (accept `a + x`, `x = -ln(u1) / a`,
    /// when `-2 ln(u2) > x²`).
    #[cold]
    fn tail(&mut self, lower: bool) -> f32 {
        let a = normal_quantile(1.0 - 1.0 / NORMAL_BINS as f64);
        let unit = |v: u64| ((v >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64);
        loop {
            let x = -unit(self.next_u64()).ln() / a;
            let y = -unit(self.next_u64()).ln();
            if 2.0 * y > x * x {
                let v = (a + x) as f32;
                return if lower { -v } else { v };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The standard normal CDF, `0.5 erfc(-x / sqrt 2)`, with `erfc` from Numerical Recipes'
    /// Chebyshev fit (relative error < 1.2e-7 everywhere).
    fn normal_cdf(x: f64) -> f64 {
        let z = x.abs() / std::f64::consts::SQRT_2;
        let t = 1.0 / (1.0 + 0.5 * z);
        let poly = -z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77))))))));
        let erfc = t * poly.exp();
        if x >= 0.0 {
            1.0 - 0.5 * erfc
        } else {
            0.5 * erfc
        }
    }

    fn samples(seed: u64, stream: u64, rows: u64, per_row: usize) -> Vec<f64> {
        let mut xs = Vec::new();
        for row in 0..rows {
            let mut rng = RowRng::new(seed, stream, row);
            xs.extend((0..per_row).map(|_| f64::from(rng.normal())));
        }
        xs
    }

    #[test]
    fn quantile_table_inverts_the_normal_cdf() {
        let q = quantiles();
        for k in 1..NORMAL_BINS {
            let p = k as f64 / NORMAL_BINS as f64;
            let x = f64::from(q[k]);
            // f32 rounding of x (6e-8 relative) and the reference's 1.2e-7.
            assert!(
                (normal_cdf(x) - p).abs() < 4e-7 * p.min(1.0 - p).max(1e-3),
                "{k}"
            );
            assert!(q[k] > q[k - 1]);
        }
        assert!((normal_quantile(0.975) - 1.959_963_984_540_054).abs() < 1e-8);
        assert!((normal_quantile(1e-4) + 3.719_016_485_455_68).abs() < 1e-8);
    }

    #[test]
    fn normal_cdf_matches_known_values() {
        for (x, p) in [
            (0.0, 0.5),
            (1.0, 0.841_344_746_068_543),
            (-1.96, 0.024_997_895_148_220_4),
            (3.0, 0.998_650_101_968_370),
            (-4.0, 3.167_124_183_311_99e-5),
        ] {
            assert!((normal_cdf(x) - p).abs() < 2e-7 * p.max(1e-3), "{x}");
        }
    }

    #[test]
    fn row_noise_has_unit_moments() {
        // 400 rows of 640: rows are independent streams, samples within a row too.
        let xs = samples(42, 7, 400, 640);
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let kurt = xs.iter().map(|x| (x - mean).powi(4)).sum::<f64>() / n / (var * var);
        let skew = xs.iter().map(|x| (x - mean).powi(3)).sum::<f64>() / n / var.powf(1.5);
        // Standard errors at n = 256 000: mean 0.002, var 0.003, skew 0.005, kurtosis 0.01.
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.012, "{var}");
        assert!(skew.abs() < 0.025, "{skew}");
        assert!((kurt - 3.0).abs() < 0.05, "{kurt}");
        // Neighbouring samples in a row and in a column are uncorrelated.
        let corr = |pairs: &mut dyn Iterator<Item = (f64, f64)>| {
            let (mut s, mut k) = (0.0, 0.0);
            for (a, b) in pairs {
                s += (a - mean) * (b - mean);
                k += 1.0;
            }
            s / k / var
        };
        let along = corr(&mut xs.windows(2).map(|w| (w[0], w[1])));
        let across = corr(&mut xs.iter().zip(&xs[640..]).map(|(a, b)| (*a, *b)));
        assert!(
            along.abs() < 0.01 && across.abs() < 0.01,
            "{along} {across}"
        );
    }

    #[test]
    fn row_noise_is_normal_by_kolmogorov_smirnov_and_tail_counts() {
        let mut xs = samples(3, 1, 200, 1000);
        xs.sort_by(f64::total_cmp);
        let n = xs.len() as f64;
        let d = xs
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let f = normal_cdf(x);
                (f - i as f64 / n).abs().max(((i + 1) as f64 / n - f).abs())
            })
            .fold(0.0f64, f64::max);
        // Critical value at the 0.1 % level: 1.95 / sqrt(n).
        assert!(d < 1.95 / n.sqrt(), "KS distance {d}");
        // Tails beyond 2, 3 and 3.5 sigma (the ziggurat's slow paths) at their expected rate,
        // within 5 standard deviations of a binomial count.
        for k in [2.0, 3.0, 3.5] {
            let want = 2.0 * normal_cdf(-k) * n;
            let got = xs.iter().filter(|x| x.abs() > k).count() as f64;
            assert!(
                (got - want).abs() < 5.0 * want.sqrt(),
                "|x| > {k}: {got} vs {want}"
            );
        }
        assert!(xs.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn row_noise_tails_are_normal() {
        // 2 M samples: the tail bins (|x| > 3.29) are sampled exactly; their counts beyond
        // 3.29, 3.5, 4 and 4.5 sigma match the normal's within 4 binomial deviations.
        let xs = samples(17, 2, 2000, 1000);
        let n = xs.len() as f64;
        for k in [3.29, 3.5, 4.0, 4.5] {
            let want = 2.0 * normal_cdf(-k) * n;
            let got = xs.iter().filter(|x| x.abs() > k).count() as f64;
            assert!(
                (got - want).abs() < 4.0 * want.sqrt() + 1.0,
                "|x| > {k}: {got} vs {want}"
            );
        }
        let beyond = xs.iter().filter(|&&x| x > 3.29).count() as f64;
        let below = xs.iter().filter(|&&x| x < -3.29).count() as f64;
        assert!(
            (beyond - below).abs() < 4.0 * (beyond + below).sqrt(),
            "{beyond} {below}"
        );
    }

    #[test]
    fn row_noise_is_reproducible_and_distinct_per_seed_stream_row() {
        let a = samples(9, 4, 3, 50);
        assert_eq!(a, samples(9, 4, 3, 50));
        let b = samples(10, 4, 3, 50);
        let c = samples(9, 5, 3, 50);
        let first_row_of_second = samples(9, 4, 2, 50)[50..].to_vec();
        assert_eq!(first_row_of_second, a[50..100].to_vec());
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() != y.to_bits()));
        assert!(a.iter().zip(&c).all(|(x, y)| x.to_bits() != y.to_bits()));
        assert!(
            a[..50]
                .iter()
                .zip(&a[50..100])
                .all(|(x, y)| x.to_bits() != y.to_bits())
        );
    }
}
