//! The paintings paper's per-pixel fit (§4.2, Fig. 1): a search over the normal (two
//! degrees of freedom), F0 and σ (the paper's Nelder–Mead, or by default
//! Levenberg–Marquardt on the same cost, see [`Solver`]); for every candidate the specular response is computed
//! (step 2), subtracted (step 3), the RGB albedo solved in closed form (step 4, Eq. 15),
//! the diffuse response predicted (step 5), and the cost of Eq. 16 formed (step 6), with
//! the range penalty that keeps albedo in [0, 1].
//!
//! Starting values (§4.3): photometric stereo on the channel with the largest response,
//! F0 = 0.05, σ = 0.4. The photometric-stereo start drops the brightest responses first
//! (see [`Start`]): a start contaminated by a highlight can fall into a false minimum with
//! F0 near 0.65. After the fit, responses far darker than the model predicts (cast
//! shadows, which the model cannot produce) are dropped and the pixel refitted.

use glam::DVec3;
use rayon::prelude::*;

use super::bands::{Bands, PixelSet};
use super::kernel;
use super::model::{self, Model, terms};
use super::nelder_mead::{self, Tolerances};
use super::{Accumulator, Channel, F0, Maps, ROUGHNESS, ReconstructError, StackGeometry, ps};
// The pixel's observation types are a leaf of their own, which the fit, its fast path
// and the bands all use.
pub use super::observation::{
    F0_RANGE, LightMask, MAX_LIGHTS, Observation, SIGMA_RANGE, SurfaceFrame,
};

/// The optimiser of the free fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Solver {
    /// The paper's downhill simplex: the plain scalar reference (through
    /// [`Problem::cost`]), about 10x slower.
    NelderMead,
    /// Levenberg–Marquardt with the analytic Jacobian of [`kernel`] in f64, the
    /// albedo eliminated. The simplex finishes a pixel where it stalls, drives σ (or F0)
    /// to a bound, or stops at a misfit far above the noise. On the seeded simulated
    /// stacks it is as accurate as the simplex (tested in `tests/it/fit_sim.rs`).
    LevenbergMarquardt,
    /// The same Levenberg–Marquardt fit, several pixels at once in f32 SIMD lanes
    /// ([`kernel::simd`]) where a whole run of pixels is fitted
    /// ([`Accumulator::fit_some_pixels`], [`fit_stack`], [`fit_observations`]); a single
    /// pixel ([`fit_pixel`]), the §5.3 refit and the Ward model take the f64 path. What LM
    /// leaves to the simplex goes on in f64. The default where the CPU has vector lanes
    /// ([`Solver::preferred`]).
    SimdLevenbergMarquardt,
}

impl Solver {
    /// The fastest solver this CPU has: the SIMD lanes where it has vectors of 4 f32 or
    /// more (SSE-only or unknown CPUs get pulp's one-lane portable fallback, no faster
    /// than f64), else the f64 fast path.
    pub fn preferred() -> Solver {
        if kernel::simd::instruction_set().lanes >= 4 {
            Solver::SimdLevenbergMarquardt
        } else {
            Solver::LevenbergMarquardt
        }
    }
}

/// How the normal is started.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Start {
    /// The paper's §4.3 start: photometric stereo after the m ± 2s rule.
    Paper,
    /// Drop the `k` brightest responses, then the m ± 2s rule, then photometric stereo.
    DropBrightest(usize),
}

#[derive(Clone, Copy, Debug)]
pub struct FitOptions {
    pub model: Model,
    pub start: Start,
    pub f0_start: f64,
    pub sigma_start: f64,
    /// Drop responses far below the model (cast shadows) and refit.
    pub reject_shadows: bool,
    /// Eq. 16's penalty on albedo outside [0, 1]; off where irradiance is only relative.
    pub albedo_penalty: bool,
    /// Lights the fit may use (all by default; leave-one-out clears one).
    pub lights: LightMask,
    pub solver: Solver,
    /// The simplex's stop.
    pub tolerances: Tolerances,
    /// The Levenberg–Marquardt fast path's stop.
    pub lm_stop: kernel::Stop,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            model: Model::Paper,
            start: Start::DropBrightest(3),
            f0_start: 0.05,
            sigma_start: 0.4,
            reject_shadows: true,
            albedo_penalty: true,
            lights: LightMask::MAX,
            solver: Solver::preferred(),
            tolerances: Tolerances {
                x_tol: 1e-4,
                f_tol: 1e-12,
                max_evals: 1500,
            },
            lm_stop: kernel::Stop::PIXEL,
        }
    }
}

/// What one pixel's fit minimises: Eq. 16 over the lights in `mask`.
#[derive(Clone, Copy, Debug)]
pub struct Problem<'a> {
    pub model: Model,
    pub obs: &'a Observation<'a>,
    pub mask: LightMask,
    /// Eq. 16's penalty on albedo outside [0, 1].
    pub albedo_penalty: bool,
}

impl Problem<'_> {
    fn new<'a>(obs: &'a Observation<'a>, options: &FitOptions, mask: LightMask) -> Problem<'a> {
        Problem {
            model: options.model,
            obs,
            mask,
            albedo_penalty: options.albedo_penalty,
        }
    }

    /// The fit at these parameters: Eq. 16's cost (no prior), Eq. 15's albedo, and the
    /// highlight (as [`PixelFit::specular_peak`], from the same evaluation of the lights).
    fn fit_at(&self, normal: DVec3, f0: f64, sigma: f64, evals: usize) -> PixelFit {
        self.fit_seen(normal, f0, sigma, evals).0
    }

    /// [`Problem::fit_at`], and the lights of the mask it predicts lit that the pixel
    /// shows dark: cast shadows (§4.3's outliers, in the brightest channel: predicted
    /// above 0.02, observed under 0.6 of that). One evaluation of the lights gives all.
    fn fit_seen(&self, normal: DVec3, f0: f64, sigma: f64, evals: usize) -> (PixelFit, LightMask) {
        // Each used light's (diffuse, specular) terms.
        let mut seen = [(0.0, 0.0); MAX_LIGHTS];
        let (cost, albedo) = self.cost_watching(normal, f0, sigma, |n, t| {
            if let Some(at) = seen.get_mut(n) {
                *at = (t.diffuse, t.specular);
            }
        });
        let fit = PixelFit {
            normal,
            albedo,
            f0,
            sigma,
            cost,
            mask: self.mask,
            evals,
            highlight: Highlight::default(),
        };
        self.seen(fit, |n| seen[n])
    }

    /// `fit` with its highlight, and its cast shadows (as [`Problem::fit_seen`]), from
    /// `terms`: each light's (diffuse factor, specular response) at the fit.
    fn seen(&self, fit: PixelFit, terms: impl Fn(usize) -> (f64, f64)) -> (PixelFit, LightMask) {
        let obs = self.obs;
        let albedo = fit.albedo;
        let channel = brightest_channel(obs.responses, obs.lights.len());
        // The brightest specular light's terms; ties to the earlier.
        let (mut peak, mut peak_diffuse) = (0.0, 0.0);
        let mut shadows = 0;
        for n in 0..obs.lights.len().min(MAX_LIGHTS) {
            if self.mask & (1 << n) == 0 {
                continue;
            }
            let (diffuse, specular) = terms(n);
            if specular > peak {
                (peak, peak_diffuse) = (specular, diffuse);
            }
            let predicted = diffuse * albedo[channel] + specular;
            if predicted > 0.02 && (obs.responses[n * 3 + channel] as f64) < 0.6 * predicted {
                shadows |= 1 << n;
            }
        }
        let total = peak + peak_diffuse * albedo[channel].max(0.0);
        let highlight = Highlight {
            peak: peak as f32,
            share: (peak / total.max(1e-12)) as f32,
        };
        (PixelFit { highlight, ..fit }, shadows)
    }

    /// Eq. 16's cost at the optimisers' parameters (the plane's slopes, F0, σ).
    fn cost_at(&self, frame: &SurfaceFrame, x: &[f64; 4]) -> f64 {
        self.cost(frame.normal(x[0], x[1]), x[2], x[3]).0
    }

    /// The cost of Eq. 16 for a normal, F0 and σ, and the albedo of Eq. 15.
    pub fn cost(&self, normal: DVec3, f0: f64, sigma: f64) -> (f64, [f64; 3]) {
        self.cost_watching(normal, f0, sigma, |_, _| {})
    }

    /// [`Problem::cost`], showing `watch` each used light's index and terms in turn.
    #[inline(always)]
    fn cost_watching(
        &self,
        normal: DVec3,
        f0: f64,
        sigma: f64,
        mut watch: impl FnMut(usize, &model::Terms),
    ) -> (f64, [f64; 3]) {
        let (model, obs, mask) = (self.model, self.obs, self.mask);
        let mut residual2 = [0.0f64; 3];
        let mut cross = [0.0f64; 3];
        let mut dd = 0.0f64;
        for (n, l) in obs.lights.iter().enumerate() {
            if mask & (1 << n) == 0 {
                continue;
            }
            let t = terms(model, normal, *l, obs.view, f0, sigma);
            watch(n, &t);
            for c in 0..3 {
                // Step 3: the observed response less the modelled specular.
                let r = obs.responses[n * 3 + c] as f64 - t.specular;
                residual2[c] += r * r;
                cross[c] += r * t.diffuse;
            }
            dd += t.diffuse * t.diffuse;
        }
        if dd <= 1e-12 {
            // No light reaches this normal: nothing to explain the data with.
            return (residual2.iter().sum::<f64>() + 1.0, [0.0; 3]);
        }
        let albedo = cross.map(|x| x / dd);
        // Least squares in closed form: sum (r - d t)^2 = sum r^2 - (sum r d)^2 / sum d^2.
        let fit: f64 = (0..3)
            .map(|c| (residual2[c] - cross[c] * cross[c] / dd).max(0.0))
            .sum();
        let penalty: f64 = if self.albedo_penalty {
            albedo
                .iter()
                .map(|t| ((t - 0.5).abs() - 0.5).max(0.0).powi(2))
                .sum()
        } else {
            0.0
        };
        (fit + penalty, albedo)
    }
}

/// One pixel's fitted parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelFit {
    pub normal: DVec3,
    pub albedo: [f64; 3],
    pub f0: f64,
    pub sigma: f64,
    pub cost: f64,
    pub mask: LightMask,
    pub evals: usize,
    /// The brightest modelled highlight at the free fit's parameters (a §5.3 refit keeps
    /// its fit's: detection and the pooled estimate rank the free fits).
    pub highlight: Highlight,
}

/// A fitted pixel's brightest modelled highlight: its specular response and that
/// response's share of the modelled response there (see [`PixelFit::specular_peak`]).
/// Glossy detection and the pooled estimate rank pixels by it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Highlight {
    pub peak: f32,
    pub share: f32,
}

impl PixelFit {
    pub fn lights_used(&self) -> u32 {
        self.mask.count_ones()
    }

    /// The largest modelled specular response over the lights used, and its share of the
    /// modelled response under that light (brightest channel).
    pub fn specular_peak(&self, model: Model, obs: &Observation<'_>) -> (f64, f64) {
        let channel = brightest_channel(obs.responses, obs.lights.len());
        // The brightest specular light first; only its diffuse part is needed.
        let Some((peak, l)) = obs
            .lights
            .iter()
            .enumerate()
            .filter(|(n, _)| self.mask & (1 << n) != 0)
            .map(|(_, l)| {
                let s = model::specular(model, self.normal, *l, obs.view, self.f0, self.sigma);
                (s, *l)
            })
            .fold(None, |best: Option<(f64, DVec3)>, x| match best {
                Some(b) if x.0 <= b.0 => Some(b),
                _ if x.0 > 0.0 => Some(x),
                _ => best,
            })
        else {
            return (0.0, 0.0);
        };
        let diffuse = model::diffuse(model, self.normal, l, obs.view, self.f0);
        let total = peak + diffuse * self.albedo[channel].max(0.0);
        (peak, peak / total.max(1e-12))
    }
}

/// An empty lane batch for a run of pixels: as many lights as the run's most (at most
/// [`MAX_LIGHTS`]).
fn batch_for(observations: &[Option<Observation<'_>>]) -> kernel::simd::Batch {
    let lights = observations
        .iter()
        .flatten()
        .map(|o| o.lights.len().min(MAX_LIGHTS))
        .max()
        .unwrap_or(0);
    kernel::simd::Batch::with_capacity(lights, observations.len())
}

fn all_lights(n: usize) -> LightMask {
    if n >= MAX_LIGHTS {
        LightMask::MAX
    } else {
        (1 << n) - 1
    }
}

/// Penalised cost for the optimiser: parameters outside their range are evaluated at
/// the range's edge plus a steep quadratic wall.
fn bounded(value: f64, (lo, hi): (f64, f64)) -> (f64, f64) {
    let clamped = value.clamp(lo, hi);
    (clamped, 1e4 * (value - clamped).powi(2))
}

/// The normal that starts the fit.
pub fn start_normal(obs: &Observation<'_>, start: Start) -> Option<DVec3> {
    match start {
        Start::Paper => ps::fit_pixel(obs.responses, obs.lights).map(|f| f.normal),
        Start::DropBrightest(k) => {
            // On stack arrays: this runs once per pixel.
            let n = obs.lights.len().min(MAX_LIGHTS);
            let channel = brightest_channel(obs.responses, n);
            let mut values = [0.0; MAX_LIGHTS];
            let mut order = [0usize; MAX_LIGHTS];
            for l in 0..n {
                values[l] = obs.responses[l * 3 + channel] as f64;
                order[l] = l;
            }
            order[..n].sort_unstable_by(|a, b| values[*b].total_cmp(&values[*a]));
            let kept = &order[k.min(n.saturating_sub(3))..n];
            let mean = kept.iter().map(|l| values[*l]).sum::<f64>() / kept.len() as f64;
            let std = (kept
                .iter()
                .map(|l| (values[*l] - mean).powi(2))
                .sum::<f64>()
                / kept.len() as f64)
                .sqrt();
            let mut inliers = [0usize; MAX_LIGHTS];
            let mut count = 0;
            for &l in kept {
                if (values[l] - mean).abs() <= 2.0 * std {
                    inliers[count] = l;
                    count += 1;
                }
            }
            let values = &values[..n];
            ps::solve(values, obs.lights, &inliers[..count])
                .or_else(|| ps::solve(values, obs.lights, kept))
        }
    }
}

fn brightest_channel(responses: &[f32], n: usize) -> usize {
    let sum = |c: usize| (0..n).map(|l| responses[l * 3 + c] as f64).sum::<f64>();
    (0..3)
        .max_by(|a, b| sum(*a).total_cmp(&sum(*b)))
        .unwrap_or(0)
}

/// Fit one pixel (§4.2) from the §4.3 start; None when no start exists.
pub fn fit_pixel(
    obs: &Observation<'_>,
    frame: &SurfaceFrame,
    options: &FitOptions,
) -> Option<PixelFit> {
    let normal = start_normal(obs, options.start)?;
    Some(fit_from(
        obs,
        frame,
        options,
        normal,
        options.f0_start,
        options.sigma_start,
    ))
}

/// Fit one pixel from the given starting values (then drop cast shadows and refit).
pub fn fit_from(
    obs: &Observation<'_>,
    frame: &SurfaceFrame,
    options: &FitOptions,
    normal: DVec3,
    f0: f64,
    sigma: f64,
) -> PixelFit {
    let n = obs.lights.len().min(MAX_LIGHTS);
    let (mut fit, shadows) = minimise(
        obs,
        frame,
        options,
        all_lights(n) & options.lights,
        normal,
        f0,
        sigma,
    );
    if options.reject_shadows && shadows != 0 && (fit.mask & !shadows).count_ones() >= 4 {
        // From the first fit's normal but fresh specular values: the shadow may have
        // dragged F0 and σ anywhere.
        let (refit, _) = minimise(
            obs,
            frame,
            options,
            fit.mask & !shadows,
            fit.normal,
            options.f0_start,
            options.sigma_start,
        );
        fit = PixelFit {
            evals: fit.evals + refit.evals,
            ..refit
        };
    }
    fit
}

fn minimise(
    obs: &Observation<'_>,
    frame: &SurfaceFrame,
    options: &FitOptions,
    mask: LightMask,
    normal: DVec3,
    f0: f64,
    sigma: f64,
) -> (PixelFit, LightMask) {
    let problem = Problem::new(obs, options, mask);
    let (a, b) = frame.slopes(normal);
    let start = [a, b, f0, sigma];
    let (x, evals) = match options.solver {
        Solver::NelderMead => {
            let m = simplex(&problem, frame, start, options.tolerances);
            (m.x, m.evals)
        }
        // One pixel alone has no lanes to share: the f64 fast path.
        Solver::LevenbergMarquardt | Solver::SimdLevenbergMarquardt => {
            let pixel = kernel::Pixel::new(obs, mask);
            let setup = lm_setup(options);
            let m = kernel::minimize::<4>(&setup, frame, &pixel, start, options.lm_stop);
            if needs_simplex(&m, pixel.signal()) {
                let cost = |x: &[f64; 4]| problem.cost_at(frame, x);
                simplex_fallback(cost, frame, options, &setup, &pixel, start, &m)
            } else {
                (m.x, m.evals)
            }
        }
    };
    fit_at_params(&problem, frame, x, evals)
}

/// The fit at the optimiser's parameters, F0 and σ within their ranges, and its cast
/// shadows ([`Problem::fit_seen`]).
fn fit_at_params(
    problem: &Problem<'_>,
    frame: &SurfaceFrame,
    x: [f64; 4],
    evals: usize,
) -> (PixelFit, LightMask) {
    problem.fit_seen(
        frame.normal(x[0], x[1]),
        x[2].clamp(F0_RANGE.0, F0_RANGE.1),
        x[3].clamp(SIGMA_RANGE.0, SIGMA_RANGE.1),
        evals,
    )
}

/// The paper's simplex on Eq. 16 over (a, b, F0, σ), walls at the ranges.
fn simplex(
    problem: &Problem<'_>,
    frame: &SurfaceFrame,
    from: [f64; 4],
    tolerances: Tolerances,
) -> nelder_mead::Minimum<4> {
    simplex_on(|x| problem.cost_at(frame, x), from, tolerances)
}

/// [`simplex`] on a `cost` of (a, b, F0, σ), F0 and σ within their ranges.
fn simplex_on(
    mut cost: impl FnMut(&[f64; 4]) -> f64,
    from: [f64; 4],
    tolerances: Tolerances,
) -> nelder_mead::Minimum<4> {
    nelder_mead::minimize::<4, 5>(
        |x| {
            let (f0, wall_f0) = bounded(x[2], F0_RANGE);
            let (sigma, wall_sigma) = bounded(x[3], SIGMA_RANGE);
            cost(&[x[0], x[1], f0, sigma]) + wall_f0 + wall_sigma
        },
        from,
        [0.05, 0.05, 0.02, 0.1],
        tolerances,
    )
}

/// The fast path's regularised problem (see [`kernel::Setup::prior`]).
fn lm_setup(options: &FitOptions) -> kernel::Setup {
    kernel::Setup {
        model: options.model,
        albedo_penalty: options.albedo_penalty,
        prior: Some(kernel::Prior {
            f0: options.f0_start,
            sigma: options.sigma_start,
            f0_weight: LM_PRIOR_WEIGHTS.0,
            sigma_weight: LM_PRIOR_WEIGHTS.1,
        }),
    }
}

/// Whether a Levenberg–Marquardt minimum is checked with the simplex. A lobe driven to a
/// σ bound has left the lights behind (or F0 to its top, where the diffuse vanishes): no
/// gradient brings it back, and the simplex, from the same start, does better there. Or
/// it stopped at a misfit well above the noise (perhaps a worse minimum), or was still
/// going at its evaluation budget.
fn needs_simplex(m: &kernel::Minimum, signal: f64) -> bool {
    let at_bound = m.x[3] <= SIGMA_RANGE.0 * 1.0001
        || m.x[3] >= SIGMA_RANGE.1 * 0.9999
        || m.x[2] >= F0_RANGE.1 * 0.9999;
    let poor = m.cost > LM_POOR_FIT * signal;
    at_bound || poor || !m.converged
}

/// The simplex (on `cost`, Eq. 16 at (a, b, F0, σ)) from the start, or from where LM
/// stopped if it was still going, polished by LM so that both ends are compared on the
/// same cost; the better of that and `m`.
fn simplex_fallback(
    cost: impl FnMut(&[f64; 4]) -> f64,
    frame: &SurfaceFrame,
    options: &FitOptions,
    setup: &kernel::Setup,
    pixel: &kernel::Pixel,
    start: [f64; 4],
    m: &kernel::Minimum,
) -> ([f64; 4], usize) {
    let loose = Tolerances {
        x_tol: FALLBACK_X_TOL,
        f_tol: FALLBACK_F_TOL * m.cost,
        ..options.tolerances
    };
    let n = simplex_on(cost, if m.converged { start } else { m.x }, loose);
    let p = kernel::minimize::<4>(setup, frame, pixel, n.x, options.lm_stop);
    let evals = m.evals + n.evals + p.evals;
    if p.cost < m.cost {
        (p.x, evals)
    } else {
        (m.x, evals)
    }
}

/// Whether `options` fit in f32 SIMD lanes ([`Solver::SimdLevenbergMarquardt`] and a model
/// the lanes cover; the other models keep the f64 fast path).
fn uses_lanes(options: &FitOptions) -> bool {
    options.solver == Solver::SimdLevenbergMarquardt && kernel::simd::supports(options.model)
}

/// Fit a run of pixels in SIMD lanes (§4.2 as [`fit_pixel`] does it: the start, the fit,
/// the simplex where LM needs it, cast shadows dropped and refitted); None where a pixel
/// has no observation or no start. The lanes take the Levenberg–Marquardt iterations of
/// the first fit, then those of the shadow refits; what LM leaves to the simplex goes on
/// in f64, pixel by pixel, as on the f64 path.
fn fit_run_in_lanes(
    observations: &[Option<Observation<'_>>],
    frame: &SurfaceFrame,
    options: &FitOptions,
) -> Vec<Option<PixelFit>> {
    let setup = lm_setup(options);
    let mut fits = vec![None; observations.len()];
    // The first fit: every light, from the photometric-stereo start.
    let mut batch = batch_for(observations);
    let mut pending = Vec::new();
    for (i, obs) in observations.iter().enumerate() {
        let Some(obs) = obs else { continue };
        let Some(normal) = start_normal(obs, options.start) else {
            continue;
        };
        let mask = all_lights(obs.lights.len().min(MAX_LIGHTS)) & options.lights;
        let (a, b) = frame.slopes(normal);
        let start = [a, b, options.f0_start, options.sigma_start];
        batch.push(obs, mask, start);
        pending.push((i, mask, start));
    }
    // A batch's pixels fitted in the lanes, then each checked and finished.
    let fit_batch = |batch: &kernel::simd::Batch, pending: &[(usize, LightMask, [f64; 4])]| {
        let minima = kernel::simd::minimize(&setup, frame, batch, options.lm_stop);
        let at = evaluate_minima(options, frame, batch, &minima);
        (pending.iter().zip(minima).enumerate())
            .map(|(k, (&(i, mask, start), m))| {
                let obs = observations[i]
                    .as_ref()
                    .expect("pending pixels are observed");
                let signal = batch.signal(k);
                finish_lanes_fit(
                    obs,
                    frame,
                    options,
                    &setup,
                    mask,
                    start,
                    m,
                    signal,
                    at.get(k),
                )
            })
            .collect::<Vec<(PixelFit, LightMask)>>()
    };
    let mut refits = batch_for(observations);
    let mut refit_pending = Vec::new();
    for (&(i, ..), (fit, shadows)) in pending.iter().zip(fit_batch(&batch, &pending)) {
        if options.reject_shadows && shadows != 0 && (fit.mask & !shadows).count_ones() >= 4 {
            // From the first fit's normal but fresh specular values (as `fit_from`).
            let mask = fit.mask & !shadows;
            let (a, b) = frame.slopes(fit.normal);
            let start = [a, b, options.f0_start, options.sigma_start];
            let obs = observations[i]
                .as_ref()
                .expect("pending pixels are observed");
            refits.push(obs, mask, start);
            refit_pending.push((i, mask, start));
        }
        fits[i] = Some(fit);
    }
    if !refits.is_empty() {
        for (&(i, ..), (refit, _)) in refit_pending.iter().zip(fit_batch(&refits, &refit_pending)) {
            // The evaluations of both fits.
            let evals = fits[i].map_or(0, |first| first.evals) + refit.evals;
            fits[i] = Some(PixelFit { evals, ..refit });
        }
    }
    fits
}

/// Eq. 16's cost (no prior), the albedo and the lights' terms at each of `batch`'s
/// `minima`, in the lanes.
fn evaluate_minima(
    options: &FitOptions,
    frame: &SurfaceFrame,
    batch: &kernel::simd::Batch,
    minima: &[kernel::Minimum],
) -> kernel::simd::Evaluated {
    let points: Vec<[f64; 4]> = minima.iter().map(|m| m.x).collect();
    kernel::simd::evaluate_at(&plain_setup(options), frame, batch, &points)
}

/// A pixel's fit from its lanes minimum and the lanes' evaluation there (`at`): checked
/// as the f64 path checks its own, and handed to the simplex (in f64) where that asks
/// for it.
#[allow(clippy::too_many_arguments)]
fn finish_lanes_fit(
    obs: &Observation<'_>,
    frame: &SurfaceFrame,
    options: &FitOptions,
    setup: &kernel::Setup,
    mask: LightMask,
    start: [f64; 4],
    m: kernel::Minimum,
    signal: f64,
    at: kernel::simd::EvaluatedAt<'_>,
) -> (PixelFit, LightMask) {
    let problem = Problem::new(obs, options, mask);
    if needs_simplex(&m, signal) {
        let pixel = kernel::Pixel::new(obs, mask);
        // The lanes' minimum at f64's cost, comparable with the polished simplex's.
        let m = kernel::Minimum {
            cost: kernel::evaluate::<4>(setup, frame, &pixel, &m.x).cost,
            ..m
        };
        // The simplex's hundreds of evaluations of this pixel, its lights in the lanes.
        let mut lanes = kernel::simd::PixelCost::new(&plain_setup(options), frame, obs, mask);
        let cost = |x: &[f64; 4]| lanes.cost(x);
        let (x, evals) = simplex_fallback(cost, frame, options, setup, &pixel, start, &m);
        return fit_at_params(&problem, frame, x, evals);
    }
    // The lanes' evaluation at their minimum, as `fit_at_params` makes it in f64.
    let fit = PixelFit {
        normal: frame.normal(m.x[0], m.x[1]),
        albedo: at.albedo,
        f0: m.x[2].clamp(F0_RANGE.0, F0_RANGE.1),
        sigma: m.x[3].clamp(SIGMA_RANGE.0, SIGMA_RANGE.1),
        cost: at.cost,
        mask,
        evals: m.evals,
        highlight: Highlight::default(),
    };
    problem.seen(fit, |n| {
        at.terms
            .get(n)
            .map_or((0.0, 0.0), |t| (t[0] as f64, t[1] as f64))
    })
}

/// Fit a run of observations with `options`' solver: in lanes where it uses them, else
/// pixel by pixel.
fn fit_run(
    observations: &[Option<Observation<'_>>],
    frame: &SurfaceFrame,
    options: &FitOptions,
) -> Vec<Option<PixelFit>> {
    if uses_lanes(options) {
        fit_run_in_lanes(observations, frame, options)
    } else {
        observations
            .iter()
            .map(|obs| fit_pixel(obs.as_ref()?, frame, options))
            .collect()
    }
}

/// Fit every observation (§4.2, as [`fit_pixel`]), in parallel runs of
/// [`PIXELS_PER_TASK`]; in SIMD lanes with [`Solver::SimdLevenbergMarquardt`]. A pixel's
/// fit does not depend on the others or on the threads.
pub fn fit_observations(
    observations: &[Observation<'_>],
    frame: &SurfaceFrame,
    options: &FitOptions,
) -> Vec<Option<PixelFit>> {
    observations
        .par_chunks(PIXELS_PER_TASK)
        .map(|run| {
            let run: Vec<Option<Observation<'_>>> = run.iter().copied().map(Some).collect();
            fit_run(&run, frame, options)
        })
        .flatten_iter()
        .collect()
}

/// The simplex fallback stops when its vertices are within 1e-3 of each other and their
/// costs within 1e-4 of the cost (relative), then LM polishes: the simplex is there to
/// find the basin (where LM stalled, hit a bound or fitted poorly it found a lower one for
/// about half the pixels), not to converge in it (it took 450 evaluations a pixel to
/// the reference's absolute tolerances, against 220 so).
const FALLBACK_X_TOL: f64 = 1e-3;
const FALLBACK_F_TOL: f64 = 1e-4;

/// A Levenberg–Marquardt fit whose cost exceeds this share of the squared responses is
/// checked with the simplex (1 % noise gives about 1e-4).
const LM_POOR_FIT: f64 = 2e-3;

/// The fast path's weak pull of F0 and σ toward their starting values (see
/// [`kernel::Setup::prior`]).
const LM_PRIOR_WEIGHTS: (f64, f64) = (1e-3, 1e-4);

/// Refit the normal with F0 and σ held (the paper's §5.3 second pass).
pub fn refit_normal(
    obs: &Observation<'_>,
    frame: &SurfaceFrame,
    options: &FitOptions,
    previous: &PixelFit,
    f0: f64,
    sigma: f64,
) -> PixelFit {
    let mask = previous.mask;
    let problem = Problem::new(obs, options, mask);
    let (a, b) = frame.slopes(previous.normal);
    match options.solver {
        Solver::NelderMead => {
            let m = refit_simplex(&problem, frame, options, [a, b], f0, sigma);
            PixelFit {
                highlight: previous.highlight,
                ..problem.fit_at(frame.normal(m.x[0], m.x[1]), f0, sigma, m.evals)
            }
        }
        Solver::LevenbergMarquardt | Solver::SimdLevenbergMarquardt => {
            let pixel = kernel::Pixel::new(obs, mask);
            let m = kernel::minimize::<2>(
                &plain_setup(options),
                frame,
                &pixel,
                [a, b, f0, sigma],
                options.lm_stop,
            );
            finish_refit(&problem, frame, options, previous, &m, m.cost, f0, sigma)
        }
    }
}

/// Eq. 16 as it is, without the fast path's prior: what a refit minimises (F0 and σ do
/// not move) and what a fit's cost reports.
fn plain_setup(options: &FitOptions) -> kernel::Setup {
    kernel::Setup {
        model: options.model,
        albedo_penalty: options.albedo_penalty,
        prior: None,
    }
}

/// The simplex over the normal's slopes alone, F0 and σ held.
fn refit_simplex(
    problem: &Problem<'_>,
    frame: &SurfaceFrame,
    options: &FitOptions,
    from: [f64; 2],
    f0: f64,
    sigma: f64,
) -> nelder_mead::Minimum<2> {
    nelder_mead::minimize::<2, 3>(
        |x| problem.cost(frame.normal(x[0], x[1]), f0, sigma).0,
        from,
        [0.03, 0.03],
        options.tolerances,
    )
}

/// A refit from its Levenberg–Marquardt minimum `m` (whose cost, comparable with the
/// simplex's, is `cost`): as it is where LM converged, at the cost and albedo LM found
/// there; else still going along a curved valley, and the simplex finishes from there.
/// It keeps the `previous` fit's mask and highlight (pixels are ranked by the free fit's).
#[allow(clippy::too_many_arguments)]
fn finish_refit(
    problem: &Problem<'_>,
    frame: &SurfaceFrame,
    options: &FitOptions,
    previous: &PixelFit,
    m: &kernel::Minimum,
    cost: f64,
    f0: f64,
    sigma: f64,
) -> PixelFit {
    let refit = if m.converged {
        PixelFit {
            normal: frame.normal(m.x[0], m.x[1]),
            albedo: m.albedo,
            f0,
            sigma,
            cost: m.cost,
            evals: m.evals,
            ..*previous
        }
    } else {
        let lm = [m.x[0], m.x[1]];
        let n = refit_simplex(problem, frame, options, lm, f0, sigma);
        let (x, evals) = if n.f < cost {
            (n.x, m.evals + n.evals)
        } else {
            (lm, m.evals + n.evals)
        };
        problem.fit_at(frame.normal(x[0], x[1]), f0, sigma, evals)
    };
    PixelFit {
        highlight: previous.highlight,
        ..refit
    }
}

/// Refit a run of pixels' normals with F0 and σ held, each from its `previous` fit (as
/// [`refit_normal`]; None where either is missing): the Levenberg–Marquardt iterations
/// in SIMD lanes where `options` use them, what LM leaves to the simplex in f64.
pub fn refit_normals(
    observations: &[Option<Observation<'_>>],
    previous: &[Option<&PixelFit>],
    frame: &SurfaceFrame,
    options: &FitOptions,
    f0: f64,
    sigma: f64,
) -> Vec<Option<PixelFit>> {
    refit_run(observations, previous, frame, options, [f0, sigma], None)
}

/// [`refit_normals`], each pixel's refit stopping once its cost is at most `enough[i]`
/// (one per observation), its start included: where the held lobe already explains the
/// pixel that well at its previous normal, it is not refitted at all. What glossy
/// detection asks ("does the varnish explain this pixel about as well as its own lobe?")
/// needs no more.
pub fn refit_normals_until(
    observations: &[Option<Observation<'_>>],
    previous: &[Option<&PixelFit>],
    frame: &SurfaceFrame,
    options: &FitOptions,
    f0: f64,
    sigma: f64,
    enough: &[f64],
) -> Vec<Option<PixelFit>> {
    assert_eq!(enough.len(), observations.len(), "one cost per observation");
    refit_run(
        observations,
        previous,
        frame,
        options,
        [f0, sigma],
        Some(enough),
    )
}

fn refit_run(
    observations: &[Option<Observation<'_>>],
    previous: &[Option<&PixelFit>],
    frame: &SurfaceFrame,
    options: &FitOptions,
    [f0, sigma]: [f64; 2],
    enough: Option<&[f64]>,
) -> Vec<Option<PixelFit>> {
    let pairs = observations.iter().zip(previous);
    if !uses_lanes(options) {
        return pairs
            .enumerate()
            .map(|(i, (obs, previous))| {
                let (obs, previous) = (obs.as_ref()?, previous.as_ref()?);
                if let Some(enough) = enough {
                    let at_start = PixelFit {
                        highlight: previous.highlight,
                        ..Problem::new(obs, options, previous.mask).fit_at(
                            previous.normal,
                            f0,
                            sigma,
                            1,
                        )
                    };
                    if at_start.cost <= enough[i] {
                        return Some(at_start);
                    }
                }
                Some(refit_normal(obs, frame, options, previous, f0, sigma))
            })
            .collect();
    }
    let mut batch = batch_for(observations);
    let (mut pending, mut targets) = (Vec::new(), Vec::new());
    for (i, (obs, previous)) in pairs.enumerate() {
        let (Some(obs), Some(previous)) = (obs, previous) else {
            continue;
        };
        let (a, b) = frame.slopes(previous.normal);
        batch.push(obs, previous.mask, [a, b, f0, sigma]);
        pending.push(i);
        if let Some(enough) = enough {
            targets.push(enough[i]);
        }
    }
    let setup = plain_setup(options);
    let minima = match enough {
        Some(_) => {
            kernel::simd::minimize_normal_until(&setup, frame, &batch, options.lm_stop, &targets)
        }
        None => kernel::simd::minimize_normal(&setup, frame, &batch, options.lm_stop),
    };
    let mut out = vec![None; observations.len()];
    for (i, m) in pending.into_iter().zip(minima) {
        let (Some(obs), Some(previous)) = (&observations[i], previous[i]) else {
            continue;
        };
        let problem = Problem::new(obs, options, previous.mask);
        // The lanes' minimum at f64's cost, comparable with the simplex's.
        let cost = if m.converged {
            m.cost
        } else {
            problem.cost(frame.normal(m.x[0], m.x[1]), f0, sigma).0
        };
        out[i] = Some(finish_refit(
            &problem, frame, options, previous, &m, cost, f0, sigma,
        ));
    }
    out
}

/// The run of pixels one pool task takes. Fixed, not left to rayon's adaptive split: a
/// pixel's cost varies several-fold with its lobe, and the split's few large ranges left
/// one of two threads idle for a fifth of the fit once the other's range held the glossy
/// region (measured: 86k px/s against 103k with fixed runs).
pub(crate) const PIXELS_PER_TASK: usize = 256;

/// Per-pixel fits over a whole stack, and the maps they make.
pub struct StackFit {
    pub fits: Vec<Option<PixelFit>>,
    pub model: Model,
}

impl Accumulator {
    /// Fit the listed pixels (§4.2, as [`fit_pixel`] fits one), results in the list's
    /// order; None where the ray misses the surface or no start exists. The batched
    /// counterpart of `map_some_pixels(pixels, |_, obs| fit_pixel(obs, frame, options))`:
    /// with [`Solver::SimdLevenbergMarquardt`] each pool task's run of pixels is fitted in
    /// SIMD lanes. A pixel's fit does not depend on the others or on the threads.
    pub fn fit_some_pixels(
        &self,
        pixels: &[usize],
        frame: &SurfaceFrame,
        options: &FitOptions,
    ) -> Vec<Option<PixelFit>> {
        self.fit_some_pixels_reporting(pixels, frame, options, &|_| true)
    }

    /// [`Accumulator::fit_some_pixels`], telling `before_run` each run's pixel count before
    /// the run is fitted; a run it answers false to is not fitted (None).
    fn fit_some_pixels_reporting(
        &self,
        pixels: &[usize],
        frame: &SurfaceFrame,
        options: &FitOptions,
        before_run: &(dyn Fn(usize) -> bool + Sync),
    ) -> Vec<Option<PixelFit>> {
        self.map_runs(pixels, |run, observations| {
            if !before_run(run.len()) {
                return vec![None; run.len()];
            }
            fit_run(observations, frame, options)
        })
    }

    /// Run `f` on the listed pixels in parallel runs of [`PIXELS_PER_TASK`], each run's
    /// observations held together (for the lanes); None where the ray misses. `f` gives
    /// one value per pixel of its run; results in the list's order.
    pub fn map_runs<T: Send>(
        &self,
        pixels: &[usize],
        f: impl Fn(&[usize], &[Option<Observation<'_>>]) -> Vec<Option<T>> + Sync + Send,
    ) -> Vec<Option<T>> {
        let n = self.geometry.lights.len();
        let camera = self.geometry.camera.pose.position;
        // Each run's results written in their place: collected, a frame of results
        // would be copied once more from the runs' own.
        let mut out: Vec<Option<T>> = Vec::with_capacity(pixels.len());
        out.resize_with(pixels.len(), || None);
        out.par_chunks_mut(PIXELS_PER_TASK)
            .zip(pixels.par_chunks(PIXELS_PER_TASK))
            .for_each(|(out, run)| {
                // The run's light directions side by side, so that its observations can
                // be held together for the lanes.
                let mut dirs = vec![DVec3::ZERO; run.len() * n];
                let mut views = vec![None; run.len()];
                let mut one = Vec::with_capacity(n);
                for (k, &pixel) in run.iter().enumerate() {
                    if let Some(x) = self.points.get(pixel) {
                        self.light_directions(x, &mut one);
                        dirs[k * n..(k + 1) * n].copy_from_slice(&one);
                        views[k] = Some((camera - x).normalize());
                    }
                }
                let observations: Vec<Option<Observation<'_>>> = run
                    .iter()
                    .zip(&views)
                    .enumerate()
                    .map(|(k, (&pixel, view))| {
                        Some(Observation {
                            responses: &self.responses[pixel * n * 3..(pixel + 1) * n * 3],
                            lights: &dirs[k * n..(k + 1) * n],
                            view: (*view)?,
                        })
                    })
                    .collect();
                let results = f(run, &observations);
                assert_eq!(results.len(), run.len(), "one result per pixel of the run");
                for (at, result) in out.iter_mut().zip(results) {
                    *at = result;
                }
            });
        out
    }

    /// Run `f` for every pixel's observation, in parallel; None where the ray misses.
    pub fn map_pixels<T: Send>(
        &self,
        f: impl Fn(usize, &Observation<'_>) -> Option<T> + Sync + Send,
    ) -> Vec<Option<T>> {
        let pixels: Vec<usize> = (0..self.points.len()).collect();
        self.map_some_pixels(&pixels, f)
    }

    /// Like [`Accumulator::map_pixels`], for the listed pixels only (results in that order).
    pub fn map_some_pixels<T: Send>(
        &self,
        pixels: &[usize],
        f: impl Fn(usize, &Observation<'_>) -> Option<T> + Sync + Send,
    ) -> Vec<Option<T>> {
        let n = self.geometry.lights.len();
        let camera = self.geometry.camera.pose.position;
        pixels
            .par_iter()
            .with_min_len(PIXELS_PER_TASK)
            .with_max_len(PIXELS_PER_TASK)
            .map_init(Vec::new, |dirs, &pixel| {
                let x = self.points.get(pixel)?;
                self.light_directions(x, dirs);
                let obs = Observation {
                    responses: &self.responses[pixel * n * 3..(pixel + 1) * n * 3],
                    lights: dirs,
                    view: (camera - x).normalize(),
                };
                f(pixel, &obs)
            })
            .collect()
    }

    pub fn surface_frame(&self) -> SurfaceFrame {
        SurfaceFrame::new(self.geometry.surface.normal)
    }
}

/// Mean fit cost of each model on an evenly spread sample of pixels, and the one that fits
/// best ("chosen automatically by residual").
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelSelection {
    pub chosen: Model,
    pub sample_pixels: usize,
    pub mean_cost: Vec<(Model, f64)>,
}

/// About `count` pixels on an even grid over a `width` x `height` frame (every pixel of a
/// frame with fewer), row by row. A grid, not every n-th pixel: on a frame as wide as
/// the stride that would be one column.
pub fn grid_sample(width: usize, height: usize, count: usize) -> Vec<usize> {
    let step = ((width * height) as f64 / count.max(1) as f64)
        .sqrt()
        .max(1.0);
    let cols = ((width as f64 / step).ceil() as usize).clamp(1, width.max(1));
    let rows = ((height as f64 / step).ceil() as usize).clamp(1, height.max(1));
    let at = |k: usize, n: usize, size: usize| ((k * size + size / 2) / n).min(size - 1);
    (0..rows)
        .flat_map(|j| (0..cols).map(move |i| at(j, rows, height) * width + at(i, cols, width)))
        .collect()
}

/// Fit each of `candidates` on a grid sample of about `sample_pixels` pixels, by the
/// solver the stack's fit will use (the lanes, where it uses them), and choose the one
/// whose mean cost is lowest.
pub fn choose_model<B: Bands + ?Sized>(
    bands: &B,
    options: &FitOptions,
    candidates: &[Model],
    sample_pixels: usize,
) -> Result<ModelSelection, ReconstructError> {
    let cam = &bands.geometry().camera;
    let sample = grid_sample(cam.width as usize, cam.height as usize, sample_pixels);
    let set = PixelSet::gather(bands, &sample)?;
    let frame = bands.surface_frame();
    let mean_cost: Vec<(Model, f64)> = candidates
        .iter()
        .map(|&model| {
            let options = FitOptions { model, ..*options };
            let costs: Vec<f64> = set
                .map_runs(|_, observations| fit_run(observations, &frame, &options))
                .into_iter()
                .flatten()
                .map(|f| f.cost)
                .collect();
            (model, costs.iter().sum::<f64>() / costs.len().max(1) as f64)
        })
        .collect();
    let chosen = mean_cost
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|m| m.0)
        .unwrap_or(options.model);
    Ok(ModelSelection {
        chosen,
        sample_pixels: sample.len(),
        mean_cost,
    })
}

/// Fit every pixel of a complete stack.
pub fn fit_stack<B: Bands + ?Sized>(
    bands: &B,
    options: &FitOptions,
) -> Result<StackFit, ReconstructError> {
    fit_stack_reporting(bands, options, &|_, _| {}, &|| false, &Keep::NOTHING).map(|(fit, _)| fit)
}

/// How many progress reports a whole fit makes (one each hundredth of the pixels).
const PROGRESS_REPORTS: usize = 100;

/// Which fitted pixels' observations [`fit_stack_reporting`] keeps while it has their
/// band, for steps after the fit that look at them again (the §5.3 pools draw on the
/// highlight pixels): no visit of the frames to gather them later.
pub struct Keep<'a> {
    pub pixels: &'a (dyn Fn(&PixelFit) -> bool + Sync),
    /// More than this and none are kept.
    pub max_bytes: usize,
}

impl Keep<'_> {
    /// No pixel's observations.
    pub const NOTHING: Keep<'static> = Keep {
        pixels: &|_| false,
        max_bytes: 0,
    };
}

/// [`fit_stack`], telling `progress` (pixels fitted, of how many) every hundredth of the
/// way; it is called from the fit's threads.
/// Asked as often, `cancelled` stops the fit early with [`ReconstructError::Cancelled`].
/// With the fits, the observations of the pixels `keep` asks for (None where they would
/// take more than its bytes).
pub fn fit_stack_reporting<B: Bands + ?Sized>(
    bands: &B,
    options: &FitOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
    cancelled: &(dyn Fn() -> bool + Sync),
    keep: &Keep<'_>,
) -> Result<(StackFit, Option<PixelSet>), ReconstructError> {
    let count = bands.geometry().lights.len();
    if count > MAX_LIGHTS {
        return Err(ReconstructError::TooManyLights {
            count,
            max: MAX_LIGHTS,
        });
    }
    let frame = bands.surface_frame();
    let total = bands.geometry().camera.pixel_count();
    let every = total.div_ceil(PROGRESS_REPORTS).max(1);
    let fitted = std::sync::atomic::AtomicUsize::new(0);
    let stopped = std::sync::atomic::AtomicBool::new(false);
    let mut fits = Vec::new();
    let max_kept = keep.max_bytes / PixelSet::bytes_per_pixel(count);
    let mut kept = Some(PixelSet::new(count));
    bands.visit(&mut |band, first| {
        band.check_complete()?;
        let pixels: Vec<usize> = (0..band.geometry().camera.pixel_count()).collect();
        let before_run = |run: usize| {
            let before = fitted.fetch_add(run, std::sync::atomic::Ordering::Relaxed);
            if (before + run) / every > before / every {
                if cancelled() {
                    stopped.store(true, std::sync::atomic::Ordering::Relaxed);
                }
                progress((before + run).min(total), total);
            }
            // Once cancelled, the rest of the frame's runs cost next to nothing.
            !stopped.load(std::sync::atomic::Ordering::Relaxed)
        };
        let band_fits = band.fit_some_pixels_reporting(&pixels, &frame, options, &before_run);
        if let Some(set) = &mut kept {
            let wanted: Vec<usize> = (band_fits.iter().enumerate())
                .filter(|(_, f)| f.as_ref().is_some_and(keep.pixels))
                .map(|(p, _)| p)
                .collect();
            if set.pixels().len() + wanted.len() <= max_kept {
                set.extend_from_band(band, first, &wanted);
            } else {
                kept = None;
            }
        }
        super::bands::append(&mut fits, band_fits);
        Ok(())
    })?;
    if stopped.into_inner() {
        return Err(ReconstructError::Cancelled);
    }
    // Pixels whose ray misses the surface are not fitted, and not counted above.
    progress(total, total);
    let fit = StackFit {
        fits,
        model: options.model,
    };
    Ok((fit, kept))
}

impl StackFit {
    /// The maps of these fits (F0 and roughness included).
    pub fn maps(&self, geometry: &StackGeometry) -> Maps {
        let cam = &geometry.camera;
        let fallback = geometry.surface.normal.normalize();
        let mut maps = Maps::empty(cam.width, cam.height);
        let mut f0 = Vec::with_capacity(self.fits.len());
        let mut roughness = Vec::with_capacity(self.fits.len());
        for fit in &self.fits {
            match fit {
                Some(fit) => {
                    maps.normal.push(fit.normal.as_vec3().to_array());
                    maps.albedo.push(fit.albedo.map(|a| a as f32));
                    let used = fit.lights_used().max(1) as f64;
                    maps.residual.push((fit.cost / (3.0 * used)).sqrt() as f32);
                    maps.lights_used.push(fit.lights_used().min(255) as u8);
                    maps.valid.push(true);
                    f0.push(fit.f0 as f32);
                    roughness.push(fit.sigma as f32);
                }
                None => {
                    maps.normal.push(fallback.as_vec3().to_array());
                    maps.albedo.push([0.0; 3]);
                    maps.residual.push(f32::NAN);
                    maps.lights_used.push(0);
                    maps.valid.push(false);
                    f0.push(0.0);
                    roughness.push(0.0);
                }
            }
        }
        maps.channels = vec![
            Channel {
                name: F0.into(),
                values: f0,
            },
            Channel {
                name: ROUGHNESS.into(),
                values: roughness,
            },
        ];
        maps
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_model_choice_sample_spreads_over_rows_and_columns() {
        // A 6000 x 4000 frame: every 6000th pixel would be one column.
        let sample = super::grid_sample(6000, 4000, 4000);
        assert!((3900..=4100).contains(&sample.len()), "{}", sample.len());
        let columns: std::collections::BTreeSet<usize> = sample.iter().map(|p| p % 6000).collect();
        let rows: std::collections::BTreeSet<usize> = sample.iter().map(|p| p / 6000).collect();
        assert!(
            columns.len() > 70 && rows.len() > 50,
            "{} x {}",
            columns.len(),
            rows.len()
        );
        assert!(sample.is_sorted() && sample.iter().all(|p| *p < 6000 * 4000));
        // A frame smaller than the sample is taken whole.
        assert_eq!(
            super::grid_sample(64, 48, 4000),
            (0..64 * 48).collect::<Vec<_>>()
        );
    }

    use super::*;

    /// Directions of the default rig's 16 LEDs from the patch centre.
    use crate::kernel::tests::lights as rig_lights;

    fn render(
        model: Model,
        normal: DVec3,
        albedo: [f64; 3],
        f0: f64,
        sigma: f64,
        lights: &[DVec3],
    ) -> Vec<f32> {
        lights
            .iter()
            .flat_map(|l| {
                let t = terms(model, normal, *l, DVec3::Z, f0, sigma);
                albedo.map(|a| (a * t.diffuse + t.specular) as f32)
            })
            .collect()
    }

    /// A pixel seen by a camera straight above it.
    fn seen_from_above<'a>(responses: &'a [f32], lights: &'a [DVec3]) -> Observation<'a> {
        Observation {
            responses,
            lights,
            view: DVec3::Z,
        }
    }

    /// The highlight a fit carries, found in the same pass over the lights as its cost,
    /// is the separate f64 reference's ([`PixelFit::specular_peak`]) to the bit, for both
    /// models, narrow lobes and broad, with lights dropped from the masks.
    #[test]
    fn a_fit_carries_the_highlight_the_reference_finds() {
        use rand::{Rng, SeedableRng};
        let lights = rig_lights();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(41);
        for model in [Model::Paper, Model::Microfacet] {
            let options = FitOptions {
                model,
                ..FitOptions::default()
            };
            let mut highlights = 0;
            for _ in 0..300 {
                let normal = DVec3::new(
                    rng.random_range(-0.4..0.4),
                    rng.random_range(-0.4..0.4),
                    1.0,
                )
                .normalize();
                let albedo = [(); 3].map(|_| rng.random_range(0.05..0.9));
                let (f0, sigma) = (rng.random_range(0.02..0.1), rng.random_range(0.04..0.5));
                let responses = render(model, normal, albedo, f0, sigma, &lights);
                // About one light in eight dropped, as cast shadows are.
                let mask = (0..lights.len())
                    .filter(|_| rng.random_range(0..8) != 0)
                    .fold(0, |m: LightMask, n| m | 1 << n);
                let obs = seen_from_above(&responses, &lights);
                let fit = Problem::new(&obs, &options, mask).fit_at(normal, f0, sigma, 0);
                let (peak, share) = fit.specular_peak(model, &obs);
                assert_eq!(
                    fit.highlight,
                    Highlight {
                        peak: peak as f32,
                        share: share as f32
                    },
                    "{model:?}"
                );
                highlights += (share > 0.5) as usize;
            }
            // Both kinds of pixel were there: specular-dominated and diffuse.
            assert!((30..270).contains(&highlights), "{model:?}: {highlights}");
        }
    }

    fn tight() -> FitOptions {
        FitOptions {
            tolerances: Tolerances {
                x_tol: 1e-8,
                f_tol: 1e-16,
                max_evals: 4000,
            },
            ..FitOptions::default()
        }
    }

    #[test]
    fn recovers_the_parameters_of_data_from_its_own_model() {
        let lights = rig_lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        for model in [Model::Paper, Model::Microfacet, Model::Ward] {
            // A broad lobe the rig's lights sample well.
            let normal = DVec3::new(0.12, -0.08, 1.0).normalize();
            let responses = render(model, normal, [0.6, 0.35, 0.15], 0.06, 0.3, &lights);
            let obs = seen_from_above(&responses, &lights);
            let fit = fit_pixel(&obs, &frame, &FitOptions { model, ..tight() }).unwrap();
            let err = fit.normal.angle_between(normal).to_degrees();
            assert!(err < 0.01, "{model:?}: normal off by {err} deg");
            assert!(
                (fit.f0 / 0.06 - 1.0).abs() < 0.01,
                "{model:?}: F0 {}",
                fit.f0
            );
            assert!(
                (fit.sigma / 0.3 - 1.0).abs() < 0.01,
                "{model:?}: sigma {}",
                fit.sigma
            );
            assert!((fit.albedo[0] - 0.6).abs() < 1e-3 && (fit.albedo[2] - 0.15).abs() < 1e-3);
            assert_eq!(fit.lights_used(), 16);
        }
    }

    #[test]
    fn the_levenberg_marquardt_path_agrees_with_nelder_mead() {
        let lights = rig_lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        for (normal, f0, sigma) in [
            (DVec3::new(0.12, -0.08, 1.0), 0.06, 0.3),
            (DVec3::new(-0.2, 0.1, 1.0), 0.04, 0.45),
        ] {
            let normal = normal.normalize();
            let responses = render(
                Model::Microfacet,
                normal,
                [0.5, 0.4, 0.3],
                f0,
                sigma,
                &lights,
            );
            let obs = seen_from_above(&responses, &lights);
            let nm = fit_pixel(
                &obs,
                &frame,
                &FitOptions {
                    model: Model::Microfacet,
                    solver: Solver::NelderMead,
                    ..tight()
                },
            )
            .unwrap();
            let lm = fit_pixel(
                &obs,
                &frame,
                &FitOptions {
                    model: Model::Microfacet,
                    solver: Solver::LevenbergMarquardt,
                    ..tight()
                },
            )
            .unwrap();
            assert!(lm.normal.angle_between(nm.normal).to_degrees() < 0.01);
            assert!(
                (lm.f0 - nm.f0).abs() < 1e-3 && (lm.sigma - nm.sigma).abs() < 1e-3,
                "{lm:?} {nm:?}"
            );
            assert!(
                lm.evals * 2 < nm.evals,
                "LM {} evaluations, NM {}",
                lm.evals,
                nm.evals
            );
        }
    }

    /// The observations of `noisy_pixels` under `lights`.
    fn observations_of<'a>(
        pixels: &'a [(Vec<f32>, DVec3, DVec3)],
        lights: &'a [DVec3],
    ) -> Vec<Observation<'a>> {
        pixels
            .iter()
            .map(|(responses, view, _)| Observation {
                responses,
                lights,
                view: *view,
            })
            .collect()
    }

    /// `count` seeded pixels of `model` seen from near above: normals up to about 30°
    /// from the plane's, random albedo, F0 in [0.02, 0.08], broad and narrow lobes, 1 %
    /// Gaussian noise, and one pixel in twenty with a cast shadow. Each with its true
    /// normal.
    fn noisy_pixels(model: Model, count: usize, seed: u64) -> Vec<(Vec<f32>, DVec3, DVec3)> {
        use rand::{Rng, SeedableRng};
        let lights = rig_lights();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let gauss = move |rng: &mut rand_chacha::ChaCha8Rng| {
            // Box–Muller.
            let (u, v): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        (0..count)
            .map(|_| {
                let normal = DVec3::new(
                    rng.random_range(-0.5..0.5),
                    rng.random_range(-0.5..0.5),
                    1.0,
                )
                .normalize();
                let view = DVec3::new(
                    rng.random_range(-0.15..0.15),
                    rng.random_range(-0.15..0.15),
                    1.0,
                )
                .normalize();
                let albedo: [f64; 3] = std::array::from_fn(|_| rng.random_range(0.1..0.9));
                let f0 = rng.random_range(0.02..0.08);
                let sigma = if rng.random_bool(0.3) {
                    rng.random_range(0.06..0.15)
                } else {
                    rng.random_range(0.2..0.6)
                };
                let shadow = rng
                    .random_bool(0.05)
                    .then(|| rng.random_range(0..lights.len()));
                let mut responses = Vec::with_capacity(lights.len() * 3);
                for (n, l) in lights.iter().enumerate() {
                    let t = terms(model, normal, *l, view, f0, sigma);
                    for a in albedo {
                        let p = a * t.diffuse + t.specular;
                        let p = p * (1.0 + 0.01 * gauss(&mut rng));
                        responses.push(if shadow == Some(n) { p * 0.05 } else { p } as f32);
                    }
                }
                (responses, view, normal)
            })
            .collect()
    }

    #[test]
    fn the_simd_lanes_make_the_maps_of_the_f64_fast_path() {
        let lights = rig_lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        for (model, seed) in [(Model::Paper, 3), (Model::Microfacet, 4)] {
            let pixels = noisy_pixels(model, 3000, seed);
            let observations = observations_of(&pixels, &lights);
            let fit = |solver| {
                fit_observations(
                    &observations,
                    &frame,
                    &FitOptions {
                        model,
                        solver,
                        ..FitOptions::default()
                    },
                )
            };
            let (lanes, f64_path) = (
                fit(Solver::SimdLevenbergMarquardt),
                fit(Solver::LevenbergMarquardt),
            );
            let mut apart = Vec::new();
            let (mut f0_apart, mut sigma_apart, mut albedo_apart) =
                (Vec::new(), Vec::new(), Vec::new());
            let (mut error_lanes, mut error_f64) = (0.0, 0.0);
            for ((l, f), (_, _, truth)) in lanes.iter().zip(&f64_path).zip(&pixels) {
                let (l, f) = (l.unwrap(), f.unwrap());
                apart.push(l.normal.angle_between(f.normal).to_degrees());
                error_lanes += l.normal.angle_between(*truth).to_degrees();
                error_f64 += f.normal.angle_between(*truth).to_degrees();
                f0_apart.push((l.f0 - f.f0).abs());
                sigma_apart.push((l.sigma / f.sigma - 1.0).abs());
                albedo_apart.push(
                    (0..3)
                        .map(|c| (l.albedo[c] - f.albedo[c]).abs())
                        .fold(0.0, f64::max),
                );
            }
            let count = pixels.len() as f64;
            let (error_lanes, error_f64) = (error_lanes / count, error_f64 / count);
            let quantile = |values: &mut Vec<f64>, q: f64| {
                values.sort_by(f64::total_cmp);
                values[((values.len() - 1) as f64 * q) as usize]
            };
            let normal = [0.5, 0.99, 1.0].map(|q| quantile(&mut apart, q));
            let show = |v: &[f64]| {
                v.iter()
                    .map(|v| format!("{v:.2e}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let f0 = [0.5, 0.99].map(|q| quantile(&mut f0_apart, q));
            let sigma = [0.5, 0.99].map(|q| quantile(&mut sigma_apart, q));
            let albedo = [0.5, 0.99].map(|q| quantile(&mut albedo_apart, q));
            eprintln!(
                "{model:?}: mean error vs truth {error_lanes:.4} deg (lanes) vs {error_f64:.4} (f64); \
                 lanes vs f64 (median, p99): normal {} deg (max {:.2}), F0 {}, sigma {} (relative), \
                 albedo {}",
                show(&normal[..2]),
                normal[2],
                show(&f0),
                show(&sigma),
                show(&albedo),
            );
            assert!(
                (error_lanes - error_f64).abs() < 0.01,
                "{model:?}: mean error {error_lanes} vs {error_f64} deg"
            );
            // Measured on AVX2 + FMA: medians near 2e-6 deg, p99 2e-3 deg; F0 and albedo
            // p99 8e-4, σ p99 0.5 % (the F0/σ valley where no light meets the lobe). A few
            // pixels (of 3000) end in another minimum on one path than the other.
            assert!(
                normal[0] < 1e-4 && normal[1] < 0.01,
                "{model:?}: normals {normal:?}"
            );
            assert!(
                f0[1] < 5e-3 && albedo[1] < 5e-3,
                "{model:?}: F0 {f0:?} albedo {albedo:?}"
            );
            assert!(sigma[1] < 0.02, "{model:?}: sigma {sigma:?}");
        }
    }

    #[test]
    fn a_pixel_fitted_in_lanes_does_not_depend_on_its_neighbours_or_the_threads() {
        let lights = rig_lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        let pixels = noisy_pixels(Model::Microfacet, 700, 5);
        let observations = observations_of(&pixels, &lights);
        let options = FitOptions {
            model: Model::Microfacet,
            solver: Solver::SimdLevenbergMarquardt,
            ..FitOptions::default()
        };
        let on = |threads: usize, observations: &[Observation<'_>]| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| fit_observations(observations, &frame, &options))
        };
        let (one, two) = (on(1, &observations), on(2, &observations));
        assert!(one == two, "one thread and two differ");
        // Every third pixel alone: other neighbours in its vector, other lanes, same fit.
        let some: Vec<Observation<'_>> = observations.iter().copied().step_by(3).collect();
        let alone = on(2, &some);
        for (k, fit) in alone.iter().enumerate() {
            assert_eq!(*fit, one[3 * k], "pixel {}", 3 * k);
        }
        assert!(one.iter().all(Option::is_some));
    }

    #[test]
    fn a_cast_shadow_is_dropped_and_the_pixel_refitted() {
        let lights = rig_lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        let normal = DVec3::new(-0.1, 0.05, 1.0).normalize();
        let mut responses = render(Model::Paper, normal, [0.5, 0.5, 0.5], 0.05, 0.35, &lights);
        // Light 2 is blocked by a brush ridge: its response is ambient-dark.
        for c in 0..3 {
            responses[2 * 3 + c] *= 0.05;
        }
        let obs = seen_from_above(&responses, &lights);
        let fit = fit_pixel(&obs, &frame, &tight()).unwrap();
        assert_eq!(
            fit.mask & (1 << 2),
            0,
            "the shadowed light should be dropped"
        );
        assert_eq!(fit.lights_used(), 15);
        let err = fit.normal.angle_between(normal).to_degrees();
        assert!(err < 0.05, "normal off by {err} deg");
        let without = fit_pixel(
            &obs,
            &frame,
            &FitOptions {
                reject_shadows: false,
                ..tight()
            },
        )
        .unwrap();
        assert!(
            without.normal.angle_between(normal).to_degrees() > 1.0,
            "the shadow should matter"
        );
    }

    #[test]
    fn the_albedo_penalty_of_eq_16_is_added() {
        let lights = rig_lights();
        let normal = DVec3::Z;
        // Albedo 1.3 in red: beyond [0, 1] by 0.3, penalty 0.09.
        let responses = render(Model::Paper, normal, [1.3, 0.5, 0.5], 0.05, 0.3, &lights);
        let obs = seen_from_above(&responses, &lights);
        let problem = Problem {
            model: Model::Paper,
            obs: &obs,
            mask: all_lights(16),
            albedo_penalty: true,
        };
        let (c, albedo) = problem.cost(normal, 0.05, 0.3);
        assert!((albedo[0] - 1.3).abs() < 1e-6);
        assert!((c - 0.09).abs() < 1e-6, "cost {c}");
    }

    #[test]
    fn fixed_specular_refit_moves_only_the_normal() {
        let lights = rig_lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        let normal = DVec3::new(0.2, 0.1, 1.0).normalize();
        let responses = render(
            Model::Microfacet,
            normal,
            [0.4, 0.4, 0.4],
            0.05,
            0.05,
            &lights,
        );
        let obs = seen_from_above(&responses, &lights);
        let start = PixelFit {
            normal: DVec3::new(0.15, 0.12, 1.0).normalize(),
            albedo: [0.0; 3],
            f0: 0.5,
            sigma: 0.9,
            cost: 1.0,
            mask: all_lights(16),
            evals: 0,
            highlight: Highlight::default(),
        };
        let opts = FitOptions {
            model: Model::Microfacet,
            ..tight()
        };
        let refit = refit_normal(&obs, &frame, &opts, &start, 0.05, 0.05);
        assert_eq!((refit.f0, refit.sigma), (0.05, 0.05));
        assert!(refit.normal.angle_between(normal).to_degrees() < 0.01);
        assert!((refit.albedo[1] - 0.4).abs() < 1e-4);
    }
}
