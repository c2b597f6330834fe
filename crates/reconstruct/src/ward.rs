//! The roughness-to-displacements paper (`surface-roughness-to-displacements.md`): an
//! isotropic Ward lobe fitted to a whole nominally flat sample (§3.1, Eqs. 5–6), the
//! highlight-eliminated texture (§3.2), and the separation of texture from local
//! displacements (§3.3): pixels whose texture estimates vary across lights by more than
//! the sensor noise explains are displacement candidates, and for those only a simulated
//! annealing search over the normal finds the one whose estimates agree best.
//!
//! Units. The stack's responses are the paintings paper's p = π L / E⊥ (radiance over the
//! irradiance a surface facing the light would get; the white board, §3.1's reference
//! material of known reflectance, calibrates E⊥ where it was captured). Under a light at
//! cos θi to the normal, p = cos θi (ρd + π f_s), so one light's texture estimate is
//! ρd = p / cos θi − π f_s (Eq. 3 rearranged), and a Lambertian sample gives ρd = albedo.
//!
//! Everything here is plain scalar code, one pixel at a time; the method module
//! (`methods::ward_bump`) runs it over the bands.

use glam::DVec3;

use crate::observation::{MAX_LIGHTS, Observation, SurfaceFrame};

/// Lights nearer grazing than this (cos θi or cos θr) say little and are left out.
pub const MIN_COS: f64 = 0.1;

/// The fitted lobe's bounds: a near-mirror to a near-matte surface.
pub const ALPHA_RANGE: (f64, f64) = (0.02, 0.8);
pub const RHO_S_RANGE: (f64, f64) = (0.0, 1.0);

/// The isotropic Ward lobe of Eqs. 5–6, white (the same in every channel).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WardLobe {
    /// Specular reflectance ρs.
    pub rho_s: f64,
    /// Standard deviation of the surface slope α.
    pub alpha: f64,
}

impl WardLobe {
    /// No lobe: the texture estimate is the photometric-stereo albedo.
    pub const NONE: WardLobe = WardLobe {
        rho_s: 0.0,
        alpha: 0.1,
    };

    /// The specular part of Eq. 5, ρs K / √(cos θi cos θr), with K of Eq. 6 and δ the
    /// angle between the normal and the half vector (sr⁻¹). Zero where either cosine is
    /// not positive.
    pub fn specular(&self, n: DVec3, l: DVec3, v: DVec3) -> f64 {
        let (cos_i, cos_r) = (n.dot(l), n.dot(v));
        if cos_i <= 0.0 || cos_r <= 0.0 || self.rho_s == 0.0 {
            return 0.0;
        }
        let h = (l + v).normalize();
        let c = n.dot(h).max(1e-9);
        let tan2 = (1.0 - c * c).max(0.0) / (c * c);
        let a2 = self.alpha * self.alpha;
        let k = (-tan2 / a2).exp() / (4.0 * std::f64::consts::PI * a2);
        self.rho_s * k / (cos_i * cos_r).sqrt()
    }
}

/// One pixel's texture estimates under a normal: ρd per light and channel, and how far
/// each light faced the surface.
pub struct Estimates {
    /// `rho_d[k * 3 + c]` for the usable lights, in the order of [`Estimates::lights`].
    rho_d: [f64; 3 * MAX_LIGHTS],
    cos_i: [f64; MAX_LIGHTS],
    used: usize,
    /// The sum of p / cos θi over the usable lights and channels (see [`Spread::level`]).
    level_sum: f64,
}

impl Default for Estimates {
    fn default() -> Self {
        Estimates {
            rho_d: [0.0; 3 * MAX_LIGHTS],
            cos_i: [0.0; MAX_LIGHTS],
            used: 0,
            level_sum: 0.0,
        }
    }
}

/// The mean and spread of one pixel's texture estimates.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Spread {
    /// ρd per channel: the mean over lights.
    pub mean: [f64; 3],
    /// The sample variance over lights, averaged over the channels (Fig. 4's map).
    pub variance: f64,
    /// The mean of p / cos θi over lights and channels: the level the sensor saw, which
    /// its noise grows with.
    pub level: f64,
    /// Lights used.
    pub lights: usize,
}

impl Estimates {
    /// Fill in the estimates of `obs` under normal `n` and `lobe`; false where fewer than
    /// three lights face the surface (or the camera does not).
    pub fn compute(&mut self, obs: &Observation<'_>, n: DVec3, lobe: &WardLobe) -> bool {
        self.used = 0;
        self.level_sum = 0.0;
        if n.dot(obs.view) < MIN_COS {
            return false;
        }
        for (k, l) in obs.lights.iter().enumerate() {
            let cos_i = n.dot(*l);
            if cos_i < MIN_COS {
                continue;
            }
            let spec = std::f64::consts::PI * lobe.specular(n, *l, obs.view);
            let u = self.used;
            let mut seen_sum = 0.0;
            for c in 0..3 {
                let seen = obs.responses[k * 3 + c] as f64 / cos_i;
                seen_sum += seen;
                self.rho_d[u * 3 + c] = seen - spec;
            }
            self.level_sum += seen_sum;
            self.cos_i[u] = cos_i;
            self.used += 1;
        }
        self.used >= 3
    }

    pub fn spread(&self) -> Spread {
        let k = self.used;
        let mut mean = [0.0; 3];
        for u in 0..k {
            for (c, m) in mean.iter_mut().enumerate() {
                *m += self.rho_d[u * 3 + c];
            }
        }
        mean = mean.map(|m| m / k as f64);
        let mut squares = 0.0;
        for u in 0..k {
            for (c, m) in mean.iter().enumerate() {
                squares += (self.rho_d[u * 3 + c] - m).powi(2);
            }
        }
        Spread {
            mean,
            variance: squares / (3.0 * (k as f64 - 1.0)),
            level: self.level_sum / (3.0 * k as f64),
            lights: k,
        }
    }

    /// RMS misfit in response units of the model cos θi (ρd + π f_s) with ρd = `mean`.
    pub fn residual(&self, mean: &[f64; 3]) -> f64 {
        let mut sum = 0.0;
        for u in 0..self.used {
            for (c, m) in mean.iter().enumerate() {
                sum += (self.cos_i[u] * (self.rho_d[u * 3 + c] - m)).powi(2);
            }
        }
        (sum / (3 * self.used.max(1)) as f64).sqrt()
    }
}

/// The sensor noise's variance of a pixel's texture estimates, as a function of the level
/// it saw, learnt from the sample itself: the paper's premise is a nominally flat
/// surface, so most pixels vary across lights by noise alone. The pixels are split into
/// bins of equal count by level; each bin's median variance, divided by the median of a
/// χ² of the estimates' degrees of freedom over them, is its noise variance.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct NoiseCurve {
    /// (level, noise variance) at each bin's median level, ascending.
    pub bins: Vec<(f64, f64)>,
}

/// Bins of the noise curve.
const NOISE_BINS: usize = 24;

impl NoiseCurve {
    /// Pixels needed to learn from: a few per bin.
    pub const MIN_PIXELS: usize = NOISE_BINS * 8;

    /// From (level, variance, lights) triples; None with fewer than [`Self::MIN_PIXELS`].
    pub fn learn(samples: &mut [(f64, f64, usize)]) -> Option<NoiseCurve> {
        if samples.len() < Self::MIN_PIXELS {
            return None;
        }
        samples.sort_by(|a, b| a.0.total_cmp(&b.0));
        let per = samples.len() / NOISE_BINS;
        let bins = samples
            .chunks(per)
            .filter(|bin| bin.len() * 2 >= per)
            .map(|bin| {
                let mut levels: Vec<f64> = bin.iter().map(|s| s.0).collect();
                let mut scaled: Vec<f64> = bin
                    .iter()
                    .map(|s| s.1 / chi2_median_ratio(dof(s.2)))
                    .collect();
                (
                    crate::evaluate::quantile(&mut levels, 0.5),
                    crate::evaluate::quantile(&mut scaled, 0.5).max(1e-20),
                )
            })
            .collect();
        Some(NoiseCurve { bins })
    }

    /// The noise variance at `level`, linear between bins and flat beyond them.
    pub fn variance(&self, level: f64) -> f64 {
        let bins = &self.bins;
        let i = bins.partition_point(|b| b.0 < level);
        if i == 0 {
            return bins[0].1;
        }
        if i == bins.len() {
            return bins[bins.len() - 1].1;
        }
        let ((x0, y0), (x1, y1)) = (bins[i - 1], bins[i]);
        let t = if x1 > x0 {
            (level - x0) / (x1 - x0)
        } else {
            0.0
        };
        y0 + t * (y1 - y0)
    }
}

/// Degrees of freedom of a pixel's variance: K − 1 per channel, three channels.
pub fn dof(lights: usize) -> f64 {
    3.0 * (lights as f64 - 1.0)
}

/// The median of χ²_d / d (Wilson–Hilferty).
fn chi2_median_ratio(d: f64) -> f64 {
    (1.0 - 2.0 / (9.0 * d)).powi(3)
}

/// The `1 - false_alarm` quantile of χ²_d / d (Wilson–Hilferty), for `false_alarm` in
/// (0, 0.5): a variance above this many times the noise's is beyond noise.
pub fn chi2_upper_ratio(d: f64, false_alarm: f64) -> f64 {
    let z = normal_upper_quantile(false_alarm);
    let s = (2.0 / (9.0 * d)).sqrt();
    (1.0 - 2.0 / (9.0 * d) + z * s).powi(3)
}

/// z with P(Z > z) = p for a standard normal (Acklam's rational approximation, central
/// and upper-tail pieces; |error| < 1.2e-9).
fn normal_upper_quantile(p: f64) -> f64 {
    let q = 1.0 - p;
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.38357751867269e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    if q > 0.97575 {
        let r = (-2.0 * (1.0 - q).ln()).sqrt();
        -(((((C[0] * r + C[1]) * r + C[2]) * r + C[3]) * r + C[4]) * r + C[5])
            / ((((D[0] * r + D[1]) * r + D[2]) * r + D[3]) * r + 1.0)
    } else {
        let r = q - 0.5;
        let s = r * r;
        (((((A[0] * s + A[1]) * s + A[2]) * s + A[3]) * s + A[4]) * s + A[5]) * r
            / (((((B[0] * s + B[1]) * s + B[2]) * s + B[3]) * s + B[4]) * s + 1.0)
    }
}

/// The simulated annealing over one pixel's normal (§3.3, [9]): the state is the normal's
/// slopes in the plane's frame, the energy the variance of the texture estimates in
/// units of the pixel's noise variance. The chain starts from the best of a coarse grid
/// of slopes: a dark, glossy pixel's energy has more than one valley (a highlight can be
/// explained by a wrong tilt), and a chain started in the wrong one cools there.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Annealing {
    /// Grid points per slope axis over ±`max_slope` for the start.
    pub grid: usize,
    pub iterations: usize,
    /// Proposal spread (slope units) at the start and the end, falling geometrically.
    pub step_start: f64,
    pub step_end: f64,
    /// The temperature at the start, as a fraction of the starting energy, and at the
    /// end (noise units), falling geometrically.
    pub temperature_start: f64,
    pub temperature_end: f64,
    /// The largest slope searched (tan of the tilt from the plane's normal).
    pub max_slope: f64,
    pub seed: u64,
}

impl Default for Annealing {
    fn default() -> Self {
        Annealing {
            grid: 21,
            iterations: 1200,
            step_start: 0.1,
            step_end: 0.002,
            temperature_start: 0.3,
            temperature_end: 0.05,
            max_slope: 1.0,
            seed: 0x5eed_3a11,
        }
    }
}

/// Where one pixel's annealing ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Annealed {
    pub normal: DVec3,
    /// The energy (variance over the noise's) at the plane's normal and at the end.
    pub start: f64,
    pub end: f64,
}

impl Annealing {
    /// Anneal pixel `pixel`'s normal, from the best of the plane's normal and the coarse
    /// grid; its own random stream, drawn from the seed and the pixel's index, so the
    /// result never depends on the threads.
    pub fn run(
        &self,
        pixel: usize,
        obs: &Observation<'_>,
        frame: &SurfaceFrame,
        lobe: &WardLobe,
        noise_variance: f64,
        scratch: &mut Estimates,
    ) -> Option<Annealed> {
        let g = self.grid.max(2);
        let at = |k: usize| self.max_slope * (2.0 * k as f64 / (g - 1) as f64 - 1.0);
        let grid = (0..g * g).map(|i| (at(i % g), at(i / g)));
        let starts = std::iter::once((0.0, 0.0)).chain(grid);
        let mut pixel_energy = Energy::new(obs, frame, lobe, noise_variance, scratch);
        let start = pixel_energy.at(0.0, 0.0)?;
        let end = self.chain(pixel, &mut pixel_energy, starts, self.step_start)?;
        Some(Annealed { start, ..end })
    }

    /// Anneal again from `starts` (the neighbours' normals, as slopes), with a chain
    /// that starts `step_start` wide: where the first run ended in a valley that does
    /// not explain the pixel, a neighbour on the same deformation is a start in the right
    /// one. A draw of its own, apart from the first run's.
    #[allow(clippy::too_many_arguments)]
    pub fn rerun(
        &self,
        pixel: usize,
        pass: u64,
        obs: &Observation<'_>,
        frame: &SurfaceFrame,
        lobe: &WardLobe,
        noise_variance: f64,
        starts: &[(f64, f64)],
        scratch: &mut Estimates,
    ) -> Option<Annealed> {
        let mut pixel_energy = Energy::new(obs, frame, lobe, noise_variance, scratch);
        let start = pixel_energy.at(0.0, 0.0)?;
        let stream = pixel ^ (pass as usize).wrapping_mul(0x2545_f491);
        let step = self.step_start * REFINE_STEP;
        let end = self.chain(stream, &mut pixel_energy, starts.iter().copied(), step)?;
        Some(Annealed { start, ..end })
    }

    /// The chain: from the lowest of `starts`, `iterations` Metropolis steps while the
    /// temperature and the proposal spread fall geometrically; the lowest state seen.
    fn chain(
        &self,
        stream: usize,
        energy: &mut Energy<'_, '_>,
        starts: impl Iterator<Item = (f64, f64)>,
        step_start: f64,
    ) -> Option<Annealed> {
        let mut best: Option<(f64, f64, f64)> = None;
        for (a, b) in starts {
            if a.hypot(b) > self.max_slope {
                continue;
            }
            if let Some(e) = energy.at(a, b).filter(|e| best.is_none_or(|b| *e < b.2)) {
                best = Some((a, b, e));
            }
        }
        let mut best = best?;
        let mut rng =
            SplitMix64::new(self.seed ^ (stream as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let (mut a, mut b, mut e) = best;
        let t0 = (self.temperature_start * e).max(self.temperature_end);
        let steps = self.iterations.max(2);
        for i in 0..steps {
            let f = i as f64 / (steps - 1) as f64;
            let t = t0 * (self.temperature_end / t0).powf(f);
            let step = step_start * (self.step_end / step_start).powf(f);
            let (da, db) = rng.normal_pair();
            let (na, nb) = (a + step * da, b + step * db);
            if na.hypot(nb) > self.max_slope {
                continue;
            }
            let Some(ne) = energy.at(na, nb) else {
                continue;
            };
            if ne <= e || rng.uniform() < (-(ne - e) / t).exp() {
                (a, b, e) = (na, nb, ne);
                if e < best.2 {
                    best = (a, b, e);
                }
            }
        }
        Some(Annealed {
            normal: energy.frame.normal(best.0, best.1),
            start: f64::NAN,
            end: best.2,
        })
    }
}

/// A rerun's first proposals, as a fraction of the first run's: it starts near the
/// answer.
const REFINE_STEP: f64 = 0.2;

/// One pixel's annealing energy: the spread of its texture estimates under a normal
/// (given as slopes in the plane's frame), in noise variances.
struct Energy<'o, 's> {
    obs: &'o Observation<'o>,
    frame: &'o SurfaceFrame,
    lobe: &'o WardLobe,
    noise_variance: f64,
    scratch: &'s mut Estimates,
}

impl<'o, 's> Energy<'o, 's> {
    fn new(
        obs: &'o Observation<'o>,
        frame: &'o SurfaceFrame,
        lobe: &'o WardLobe,
        noise_variance: f64,
        scratch: &'s mut Estimates,
    ) -> Self {
        Energy {
            obs,
            frame,
            lobe,
            noise_variance,
            scratch,
        }
    }

    fn at(&mut self, a: f64, b: f64) -> Option<f64> {
        let n = self.frame.normal(a, b);
        self.scratch
            .compute(self.obs, n, self.lobe)
            .then(|| self.scratch.spread().variance / self.noise_variance)
    }
}

/// SplitMix64 (Steele, Lea and Flood 2014): small, fast and seedable per pixel.
struct SplitMix64(u64);

impl SplitMix64 {
    fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }

    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1].
    fn uniform(&mut self) -> f64 {
        ((self.next() >> 11) + 1) as f64 / (1u64 << 53) as f64
    }

    /// Two independent standard normal variates (Box–Muller).
    fn normal_pair(&mut self) -> (f64, f64) {
        let r = (-2.0 * self.uniform().ln()).sqrt();
        let t = std::f64::consts::TAU * self.uniform();
        (r * t.cos(), r * t.sin())
    }
}

/// What one pixel says about the lobe's ρs at a given α, under the plane's normal. Each
/// light's estimate is y − ρs s (y = p / cos θi, s = π f_s at ρs = 1), so the squared
/// spread about the pixel's own ρd is quadratic in ρs: C − 2 ρs A + ρs² B, summed over
/// lights and channels. Summed over pixels, ρs = A / B minimises it, leaving the
/// Ward model's misfit with the texture solved in closed form for every pixel.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LobeMoments {
    pub a: f64,
    pub b: f64,
    pub c: f64,
}

impl LobeMoments {
    pub fn of(obs: &Observation<'_>, n: DVec3, alpha: f64) -> Option<LobeMoments> {
        let unit = WardLobe { rho_s: 1.0, alpha };
        let (mut y, mut s) = ([[0.0; 3]; MAX_LIGHTS], [0.0; MAX_LIGHTS]);
        let mut k = 0;
        if n.dot(obs.view) < MIN_COS {
            return None;
        }
        for (j, l) in obs.lights.iter().enumerate() {
            let cos_i = n.dot(*l);
            if cos_i < MIN_COS {
                continue;
            }
            s[k] = std::f64::consts::PI * unit.specular(n, *l, obs.view);
            y[k] = std::array::from_fn(|c| obs.responses[j * 3 + c] as f64 / cos_i);
            k += 1;
        }
        if k < 3 {
            return None;
        }
        let s_mean = s[..k].iter().sum::<f64>() / k as f64;
        let y_mean: [f64; 3] =
            std::array::from_fn(|c| y[..k].iter().map(|v| v[c]).sum::<f64>() / k as f64);
        let mut m = LobeMoments::default();
        for (yk, sk) in y[..k].iter().zip(&s[..k]) {
            let ds = sk - s_mean;
            for c in 0..3 {
                let dy = yk[c] - y_mean[c];
                m.a += dy * ds;
                m.b += ds * ds;
                m.c += dy * dy;
            }
        }
        Some(m)
    }

    /// The best ρs (within [`RHO_S_RANGE`]) and the misfit it leaves.
    pub fn solve(&self) -> (f64, f64) {
        let rho_s = if self.b > 0.0 { self.a / self.b } else { 0.0 };
        let rho_s = rho_s.clamp(RHO_S_RANGE.0, RHO_S_RANGE.1);
        (
            rho_s,
            self.c - 2.0 * rho_s * self.a + rho_s * rho_s * self.b,
        )
    }
}

impl std::ops::Add for LobeMoments {
    type Output = LobeMoments;

    fn add(self, other: LobeMoments) -> LobeMoments {
        LobeMoments {
            a: self.a + other.a,
            b: self.b + other.b,
            c: self.c + other.c,
        }
    }
}

/// The lobe that best explains a flat sample's spread (Eqs. 5–6 fitted to the whole
/// sample): for each α, ρs in closed form ([`LobeMoments`]); α by a scan over
/// [`ALPHA_RANGE`] in log steps, then golden-section search around the best. `moments`
/// sums the pixels' moments at an α. Returns the lobe and the misfit it leaves.
pub fn fit_lobe(moments: impl Fn(f64) -> LobeMoments) -> (WardLobe, f64) {
    let (lo, hi) = (ALPHA_RANGE.0.ln(), ALPHA_RANGE.1.ln());
    let cost = |x: f64| moments(x.exp()).solve().1;
    const SCAN: usize = 24;
    let xs: Vec<f64> = (0..SCAN)
        .map(|i| lo + (hi - lo) * i as f64 / (SCAN - 1) as f64)
        .collect();
    let costs: Vec<f64> = xs.iter().map(|x| cost(*x)).collect();
    let best = (0..SCAN)
        .min_by(|a, b| costs[*a].total_cmp(&costs[*b]))
        .unwrap_or(0);
    // Golden section on the bracket around the scan's best.
    let (mut a, mut b) = (xs[best.saturating_sub(1)], xs[(best + 1).min(SCAN - 1)]);
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut x1, mut x2) = (b - g * (b - a), a + g * (b - a));
    let (mut f1, mut f2) = (cost(x1), cost(x2));
    while b - a > 1e-4 {
        if f1 < f2 {
            (b, x2, f2) = (x2, x1, f1);
            x1 = b - g * (b - a);
            f1 = cost(x1);
        } else {
            (a, x1, f1) = (x1, x2, f2);
            x2 = a + g * (b - a);
            f2 = cost(x2);
        }
    }
    let alpha = (0.5 * (a + b)).exp();
    let (rho_s, misfit) = moments(alpha).solve();
    (WardLobe { rho_s, alpha }, misfit)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pixel of albedo `rho` (per channel) with normal `n`, under `lights`, rendered
    /// with `lobe`: p = cos θi (ρd + π f_s).
    fn render(rho: [f64; 3], n: DVec3, lights: &[DVec3], v: DVec3, lobe: &WardLobe) -> Vec<f32> {
        lights
            .iter()
            .flat_map(|l| {
                let cos = n.dot(*l).max(0.0);
                let s = std::f64::consts::PI * lobe.specular(n, *l, v);
                rho.map(|r| (cos * (r + s)) as f32)
            })
            .collect()
    }

    fn lights() -> Vec<DVec3> {
        let mut l: Vec<DVec3> = (0..4)
            .map(|k| {
                let a = k as f64 * std::f64::consts::FRAC_PI_2;
                DVec3::new(0.5 * a.cos(), 0.5 * a.sin(), 0.866).normalize()
            })
            .collect();
        l.push(DVec3::new(0.06, 0.06, 1.0).normalize());
        l
    }

    #[test]
    fn the_ward_lobe_peaks_at_the_mirror_direction_with_eq_6_s_height() {
        let lobe = WardLobe {
            rho_s: 0.05,
            alpha: 0.15,
        };
        let (n, v) = (DVec3::Z, DVec3::Z);
        // At the mirror direction δ = 0: ρs / (4π α²).
        let peak = lobe.specular(n, DVec3::Z, v);
        let want = 0.05 / (4.0 * std::f64::consts::PI * 0.0225);
        assert!((peak - want).abs() < 1e-12, "{peak} vs {want}");
        // δ with tan δ = α: e⁻¹ of the peak (times the 1/√cos cos factor).
        let l = DVec3::new(
            (2.0 * 0.15f64.atan()).sin(),
            0.0,
            (2.0 * 0.15f64.atan()).cos(),
        );
        let ratio = lobe.specular(n, l, v) * l.z.sqrt() / want;
        assert!((ratio - (-1.0f64).exp()).abs() < 1e-9, "{ratio}");
        // Behind the surface: nothing.
        assert_eq!(lobe.specular(n, DVec3::NEG_Z, v), 0.0);
    }

    #[test]
    fn a_flat_pixel_s_estimates_agree_only_with_the_lobe_subtracted() {
        let lobe = WardLobe {
            rho_s: 0.06,
            alpha: 0.12,
        };
        let lights = lights();
        let v = DVec3::Z;
        let responses = render([0.2, 0.5, 0.7], DVec3::Z, &lights, v, &lobe);
        let obs = Observation {
            responses: &responses,
            lights: &lights,
            view: v,
        };
        let mut e = Estimates::default();
        assert!(e.compute(&obs, DVec3::Z, &lobe));
        let s = e.spread();
        assert!(s.variance < 1e-12, "{}", s.variance);
        for (m, want) in s.mean.iter().zip([0.2, 0.5, 0.7]) {
            assert!((m - want).abs() < 1e-6, "{m} vs {want}");
        }
        // Without the lobe the highlight under the near-camera light shows as spread.
        assert!(e.compute(&obs, DVec3::Z, &WardLobe::NONE));
        assert!(e.spread().variance > 1e-3);
    }

    #[test]
    fn annealing_finds_a_tilted_normal_and_repeats_exactly() {
        let lobe = WardLobe {
            rho_s: 0.05,
            alpha: 0.15,
        };
        let lights = lights();
        let v = DVec3::Z;
        let truth = DVec3::new(0.18, -0.12, 1.0).normalize();
        let responses = render([0.3, 0.3, 0.3], truth, &lights, v, &lobe);
        let obs = Observation {
            responses: &responses,
            lights: &lights,
            view: v,
        };
        let frame = SurfaceFrame::new(DVec3::Z);
        let sa = Annealing::default();
        let mut scratch = Estimates::default();
        let a = sa.run(7, &obs, &frame, &lobe, 1e-6, &mut scratch).unwrap();
        let err = a.normal.angle_between(truth).to_degrees();
        assert!(err < 0.2, "{err}° off; energy {} -> {}", a.start, a.end);
        assert!(a.end < a.start * 1e-3);
        let again = sa.run(7, &obs, &frame, &lobe, 1e-6, &mut scratch).unwrap();
        assert_eq!(a, again);
    }

    #[test]
    fn the_lobe_fit_recovers_a_rendered_lobe_from_textured_flat_pixels() {
        let lobe = WardLobe {
            rho_s: 0.045,
            alpha: 0.13,
        };
        let lights = lights();
        // A 20 x 20 patch of varied texture seen by a camera 0.8 m up, lights 0.45 m
        // away: every pixel sees each light and the camera from its own angle.
        let pixels: Vec<(DVec3, Vec<DVec3>, Vec<f32>)> = (0..400)
            .map(|i| {
                let x = DVec3::new(
                    (i % 20) as f64 * 0.004 - 0.04,
                    (i / 20) as f64 * 0.004 - 0.04,
                    0.0,
                );
                let ls: Vec<DVec3> = lights.iter().map(|l| (*l * 0.45 - x).normalize()).collect();
                let v = (DVec3::new(0.0, 0.0, 0.8) - x).normalize();
                let rho = [0.1 + 0.002 * i as f64, 0.4, 0.8 - 0.001 * i as f64];
                let p = render(rho, DVec3::Z, &ls, v, &lobe);
                (v, ls, p)
            })
            .collect();
        let (fitted, misfit) = fit_lobe(|alpha| {
            pixels
                .iter()
                .filter_map(|(v, ls, p)| {
                    let obs = Observation {
                        responses: p,
                        lights: ls,
                        view: *v,
                    };
                    LobeMoments::of(&obs, DVec3::Z, alpha)
                })
                .fold(LobeMoments::default(), |sum, m| sum + m)
        });
        assert!((fitted.rho_s / lobe.rho_s - 1.0).abs() < 1e-3, "{fitted:?}");
        assert!((fitted.alpha / lobe.alpha - 1.0).abs() < 1e-3, "{fitted:?}");
        // What f32 responses leave.
        assert!(misfit < 1e-6, "{misfit}");
    }

    #[test]
    fn the_chi_square_quantiles_are_wilson_hilferty_s() {
        // χ²_12: median 11.34, 99.9 % point 32.91 (tables).
        assert!((chi2_median_ratio(12.0) * 12.0 - 11.34).abs() < 0.02);
        assert!((chi2_upper_ratio(12.0, 1e-3) * 12.0 - 32.91).abs() < 0.3);
        assert!((normal_upper_quantile(0.025) - 1.959964).abs() < 1e-6);
        assert!((normal_upper_quantile(1e-3) - 3.090232).abs() < 1e-6);
    }

    #[test]
    fn the_noise_curve_recovers_a_known_variance() {
        // Variances drawn as σ² χ²_12 / 12 with σ² = 1e-4 level, by a fixed stream.
        let mut rng = SplitMix64::new(3);
        let mut samples: Vec<(f64, f64, usize)> = (0..5000)
            .map(|i| {
                let level = i as f64 / 5000.0;
                let chi: f64 = (0..12).map(|_| rng.normal_pair().0.powi(2)).sum::<f64>() / 12.0;
                (level, 1e-4 * (1.0 + level) * chi, 5)
            })
            .collect();
        let curve = NoiseCurve::learn(&mut samples).unwrap();
        for level in [0.1, 0.5, 0.9] {
            let got = curve.variance(level);
            let want = 1e-4 * (1.0 + level);
            assert!(
                (got / want - 1.0).abs() < 0.12,
                "{got} vs {want} at {level}"
            );
        }
    }
}
