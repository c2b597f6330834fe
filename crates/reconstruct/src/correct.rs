//! The paintings paper's parameter correction (§5.3): on a varnished region the specular
//! lobe is narrow, so sparse lights leave most pixels without a highlight and their F0 and
//! σ undetermined. Assuming the varnish is uniform, one F̄0 and σ̄ are found for the region,
//! then every pixel of it is refitted with them fixed (only the normal free) and its
//! albedo re-derived.
//!
//! Two estimates of F̄0 and σ̄:
//! - [`paper_band`]: the paper's, the mean of the per-pixel F0 and σ over the region's
//!   pixels ranked between the top 0.5 % and the top 5 % by modelled specular magnitude.
//!   Measured on the simulated painting it is biased (F̄0 about 2.5x, σ̄ about 7x the truth):
//!   where fewer than 5 % of the region's pixels see a highlight, the band fills with
//!   pixels whose broad lobes only absorb diffuse model error, and even highlight pixels
//!   seen under one light cannot separate F0 from σ.
//! - [`joint`] (used): the pixels whose free fit found a narrow lobe that makes up most of
//!   the response under their brightest highlight are pooled, and F̄0 and σ̄ minimise the sum of their Eq. 16 costs, each
//!   pixel's normal refitted for every candidate (F̄0, σ̄). Pooling many highlights seen
//!   under different lights determines both parameters.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::ReconstructError;
use super::bands::{self, Bands, PixelSet};
use super::evaluate::quantile;
pub use super::fit::Highlight;
use super::fit::{
    F0_RANGE, FitOptions, PixelFit, SIGMA_RANGE, StackFit, refit_normal, refit_normals,
    refit_normals_until, start_normal,
};
use super::kernel;
use super::observation::Observation;

/// The paper's band of pixels by specular magnitude: from the top 0.5 % to the top 5 %.
pub const PAPER_BAND: (f64, f64) = (0.005, 0.05);
/// A pixel joins the joint estimate when its brightest modelled highlight is at least
/// this share of its modelled response there.
const HIGHLIGHT_SHARE: f64 = 0.5;
/// The brightest of the highlight pixels (by modelled peak) left out, as the paper does:
/// HDR errors and hot pixels look like highlights. (A share of the highlights, not of the
/// region: where few pixels see a highlight, 0.5 % of the region would remove the best.)
const TOP_EXCLUDED: f64 = 0.005;
/// At most this many pixels enter the joint estimate (evenly spread over the candidates).
const JOINT_PIXELS: usize = 1500;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Correction {
    /// How F̄0 and σ̄ were found.
    pub method: LobeEstimate,
    pub region_pixels: usize,
    /// Pixels the estimate used.
    pub selected_pixels: usize,
    pub f0: f64,
    pub sigma: f64,
    /// The paper's band average, for comparison (where the region has enough pixels).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub paper_band: Option<PaperBand>,
}

/// How a [`Correction`]'s F̄0 and σ̄ were found.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LobeEstimate {
    /// [`joint`]: the pooled fit (the one used where the region has the pixels).
    Joint,
    /// [`paper_band`]: the paper's band average.
    PaperBand,
}

/// The paper's estimate: mean F0 and σ of the pixels in the band.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PaperBand {
    pub f0: f64,
    pub sigma: f64,
    pub pixels: usize,
}

/// The (peak, share, pixel) of each fitted pixel of `region`, by the highlight its fit
/// found (`PixelFit::highlight`: a refit keeps its free fit's).
fn ranked(fit: &StackFit, region: &[bool]) -> Vec<(f64, f64, usize)> {
    fit.fits
        .iter()
        .zip(region)
        .enumerate()
        .filter_map(|(pixel, (f, inside))| {
            let h = f.filter(|_| *inside)?.highlight;
            Some((h.peak as f64, h.share as f64, pixel))
        })
        .collect()
}

/// Brightest peak first; ties in pixel order (a total order, so a partial sort and a
/// full one rank alike).
fn brightest_first(a: &(f64, f64, usize), b: &(f64, f64, usize)) -> std::cmp::Ordering {
    b.0.total_cmp(&a.0).then(a.2.cmp(&b.2))
}

/// The paper's estimate: mean F0 and σ of the pixels ranked in `band` by specular peak.
/// `ranked` is reordered (only the band is put in rank order: the rest need not be).
pub fn paper_band(
    fit: &StackFit,
    ranked: &mut [(f64, f64, usize)],
    band: (f64, f64),
) -> Option<PaperBand> {
    let n = ranked.len();
    let (from, to) = (
        (band.0 * n as f64).floor() as usize,
        ((band.1 * n as f64).ceil() as usize).min(n),
    );
    if to <= from + 2 {
        return None;
    }
    // The band alone in rank order, as a full sort would leave it.
    if to < n {
        ranked.select_nth_unstable_by(to, brightest_first);
    }
    let top = &mut ranked[..to];
    if from > 0 {
        top.select_nth_unstable_by(from, brightest_first);
    }
    let band = &mut top[from..];
    band.sort_unstable_by(brightest_first);
    let params: Vec<&PixelFit> = band
        .iter()
        .filter_map(|(_, _, p)| fit.fits[*p].as_ref())
        .collect();
    let k = params.len() as f64;
    Some(PaperBand {
        f0: params.iter().map(|f| f.f0).sum::<f64>() / k,
        sigma: params.iter().map(|f| f.sigma).sum::<f64>() / k,
        pixels: params.len(),
    })
}

/// The joint estimate over the region's highlight pixels (see the module doc), ranked by
/// the highlight each pixel's free fit found. The search starts at `start` where given (a
/// provisional lobe), else at the median free fit of the pooled pixels. The pool's
/// observations come from `kept` where given (every [`is_highlight`] pixel's, as the
/// fit kept them), else from the bands. None where the region has too few pixels for
/// either estimate.
pub fn joint<B: Bands + ?Sized>(
    bands: &B,
    kept: Option<&PixelSet>,
    fit: &StackFit,
    region: &[bool],
    options: &FitOptions,
    start: Option<[f64; 2]>,
) -> Result<Option<Correction>, ReconstructError> {
    let mut all = ranked(fit, region);
    let region_pixels = all.len();
    let paper = paper_band(fit, &mut all, PAPER_BAND);
    let mut highlights: Vec<(f64, f64, usize)> = all
        .into_iter()
        .filter(|(_, _, p)| fit.fits[*p].as_ref().is_some_and(is_highlight))
        .collect();
    highlights.sort_unstable_by(brightest_first);
    let highlights: Vec<usize> = highlights.into_iter().map(|(_, _, p)| p).collect();
    let skip = (TOP_EXCLUDED * highlights.len() as f64).ceil() as usize;
    let candidates = &highlights[skip.min(highlights.len())..];
    if candidates.len() < 20 {
        return Ok(paper.map(|band| Correction {
            method: LobeEstimate::PaperBand,
            region_pixels,
            selected_pixels: band.pixels,
            f0: band.f0,
            sigma: band.sigma,
            paper_band: Some(band),
        }));
    }
    let stride = candidates.len().div_ceil(JOINT_PIXELS);
    let mut pooled: Vec<usize> = candidates.iter().step_by(stride).copied().collect();
    pooled.sort_unstable();
    let start = start.unwrap_or_else(|| {
        let median = |param: fn(&PixelFit) -> f64| {
            let mut values: Vec<f64> = pooled
                .iter()
                .filter_map(|p| fit.fits[*p].as_ref().map(param))
                .collect();
            quantile(&mut values, 0.5)
        };
        [median(|f| f.f0), median(|f| f.sigma)]
    });
    let set = match kept {
        Some(kept) => kept.subset(&pooled),
        None => PixelSet::gather(bands, &pooled)?,
    };
    debug_assert_eq!(
        set.pixels(),
        pooled,
        "every pooled pixel has its observations"
    );
    let lobe = pooled_lobe(&set, &bands.surface_frame(), fit, options, start);
    Ok(Some(Correction {
        method: LobeEstimate::Joint,
        region_pixels,
        selected_pixels: pooled.len(),
        f0: lobe[0],
        sigma: lobe[1],
        paper_band: paper,
    }))
}

/// The (F̄0, σ̄) that minimise the summed Eq. 16 cost of the `pooled` pixels, each
/// pixel's normal refitted for every candidate. Levenberg–Marquardt over the two shared
/// parameters: at each candidate every pixel's refit gives its cost, its gradient in
/// (F0, σ) (its normal is at a minimum, so no term for the normal's move) and its
/// Gauss–Newton curvature with the normal eliminated (the Schur complement of its 4 x 4
/// normal equations), summed over the pool.
fn pooled_lobe(
    pooled: &PixelSet,
    frame: &super::fit::SurfaceFrame,
    fit: &StackFit,
    options: &FitOptions,
    start: [f64; 2],
) -> [f64; 2] {
    let frame = *frame;
    // The lanes refit to the fit's own stop (f32 cannot go further); each pixel is then
    // polished in f64 to the tight one, from there, in a few evaluations.
    let lanes = options;
    let options = &FitOptions {
        lm_stop: kernel::Stop::TIGHT,
        ..*options
    };
    let setup = kernel::Setup {
        model: fit.model,
        albedo_penalty: options.albedo_penalty,
        prior: None,
    };
    // At the first candidate each pixel is refitted from its free fit's normal and from
    // its robust photometric-stereo start, and the better kept: with a narrow lobe every
    // light's highlight makes a basin in the normal, and the free fit's normal (bent to
    // suit its own lobe) can sit in the wrong one for the candidate's. (Seen while this
    // was written, on the paper-size simulated varnish: F̄0 16 % high from the free
    // normal alone, within 0.3 % from both.) Later candidates are near the last accepted
    // one, so each pixel goes on from its minimum there (`warm`) in a few f64 steps: on
    // the same varnish the lobes came out as from both starts every time, to 1e-8, in
    // 0.6x the time.
    let starts = pooled.map(|_, obs| start_normal(obs, options.start));
    // A pass at `lobe`: each pixel's refit, polished, with its share of the pooled cost.
    let pass =
        |lobe: [f64; 2], warm: Option<&[Option<PixelFit>]>| -> (Pooled, Vec<Option<PixelFit>>) {
            let per_pixel = pooled.map_runs(|run, observations| {
                let refits: Vec<Option<PixelFit>> = match warm {
                    Some(warm) => warm[run].to_vec(),
                    None => {
                        let previous: Vec<Option<&PixelFit>> = (pooled.pixels()[run.clone()])
                            .iter()
                            .map(|p| fit.fits[*p].as_ref())
                            .collect();
                        refit_from_both(observations, &previous, &starts[run], &frame, lanes, lobe)
                    }
                };
                observations
                    .iter()
                    .zip(refits)
                    .map(|(obs, best)| {
                        let (obs, best) = (obs.as_ref()?, best?);
                        let best = refit_normal(obs, &frame, options, &best, lobe[0], lobe[1]);
                        let (sa, sb) = frame.slopes(best.normal);
                        let e = kernel::evaluate::<4>(
                            &setup,
                            &frame,
                            &kernel::Pixel::new(obs, best.mask),
                            &[sa, sb, lobe[0], lobe[1]],
                        );
                        Some((Pooled::of_pixel(&e), best))
                    })
                    .collect()
            });
            let sum = per_pixel
                .iter()
                .flatten()
                .fold(Pooled::default(), |sum, (p, _)| sum.add(p));
            (
                sum,
                per_pixel
                    .into_iter()
                    .map(|p| p.map(|(_, fit)| fit))
                    .collect(),
            )
        };
    let (lower, upper) = ([F0_RANGE.0, SIGMA_RANGE.0], [F0_RANGE.1, SIGMA_RANGE.1]);
    let mut x = start;
    let (mut at, mut minima) = pass(x, None);
    let mut lambda = 1e-3;
    for _ in 1..JOINT_PASSES {
        let mut h = at.hessian;
        h[0][0] *= 1.0 + lambda;
        h[1][1] *= 1.0 + lambda;
        let det = h[0][0] * h[1][1] - h[0][1] * h[1][0];
        if det.is_nan() || det.abs() < 1e-300 {
            break;
        }
        let g = at.gradient;
        let step = [
            -(h[1][1] * g[0] - h[0][1] * g[1]) / det,
            -(h[0][0] * g[1] - h[1][0] * g[0]) / det,
        ];
        // At most half the value per pass: the pool's cost is only piecewise smooth.
        let shrink = (0..2)
            .map(|k| 0.5 * x[k] / step[k].abs().max(1e-300))
            .fold(1.0, f64::min);
        let trial: [f64; 2] =
            std::array::from_fn(|k| (x[k] + shrink * step[k]).clamp(lower[k], upper[k]));
        let change = (0..2)
            .map(|k| (trial[k] - x[k]).abs() / x[k].max(1e-6))
            .fold(0.0, f64::max);
        if change < JOINT_STEP {
            break;
        }
        let (next, next_minima) = pass(trial, Some(&minima));
        if next.cost < at.cost {
            x = trial;
            at = next;
            minima = next_minima;
            lambda = (lambda / 3.0).max(1e-9);
        } else {
            lambda *= 4.0;
        }
    }
    x
}

/// Each pixel's normal refitted at `lobe` from its `previous` fit's normal and from its
/// `start` normal, the lower cost kept (see [`pooled_lobe`]'s first candidate).
fn refit_from_both(
    observations: &[Option<Observation<'_>>],
    previous: &[Option<&PixelFit>],
    starts: &[Option<DVec3>],
    frame: &super::fit::SurfaceFrame,
    options: &FitOptions,
    lobe: [f64; 2],
) -> Vec<Option<PixelFit>> {
    let from_fit = refit_normals(observations, previous, frame, options, lobe[0], lobe[1]);
    let others: Vec<Option<PixelFit>> = previous
        .iter()
        .zip(starts)
        .map(|(previous, normal)| {
            Some(PixelFit {
                normal: (*normal)?,
                ..*(*previous)?
            })
        })
        .collect();
    let others: Vec<Option<&PixelFit>> = others.iter().map(Option::as_ref).collect();
    let from_start = refit_normals(observations, &others, frame, options, lobe[0], lobe[1]);
    from_fit
        .into_iter()
        .zip(from_start)
        .map(|(a, b)| match (a, b) {
            (Some(a), Some(b)) if b.cost < a.cost => Some(b),
            (Some(a), _) => Some(a),
            (None, b) => b,
        })
        .collect()
}

/// Passes of the pooled (F̄0, σ̄) search at most (it takes about a dozen).
const JOINT_PASSES: usize = 30;
/// It stops when a proposed step changes F̄0 and σ̄ by less than this (relative).
const JOINT_STEP: f64 = 1e-4;

/// Summed cost, gradient and curvature in (F0, σ) over the pooled pixels.
#[derive(Clone, Copy, Default)]
struct Pooled {
    cost: f64,
    gradient: [f64; 2],
    hessian: [[f64; 2]; 2],
}

impl Pooled {
    /// One pixel's share, its normal eliminated: H = A_ss - A_sn A_nn⁻¹ A_ns.
    fn of_pixel(e: &kernel::Evaluation) -> Pooled {
        let a = &e.jtj;
        let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
        let mut hessian = [[a[2][2], a[2][3]], [a[3][2], a[3][3]]];
        if det.abs() > 1e-300 {
            let inv = [
                [a[1][1] / det, -a[0][1] / det],
                [-a[1][0] / det, a[0][0] / det],
            ];
            for p in 0..2 {
                for q in 0..2 {
                    let mut sum = 0.0;
                    for i in 0..2 {
                        for j in 0..2 {
                            sum += a[p + 2][i] * inv[i][j] * a[j][q + 2];
                        }
                    }
                    hessian[p][q] -= sum;
                }
            }
        }
        Pooled {
            cost: e.cost,
            gradient: [e.jtr[2], e.jtr[3]],
            hessian,
        }
    }

    fn add(mut self, other: &Pooled) -> Pooled {
        self.cost += other.cost;
        for p in 0..2 {
            self.gradient[p] += other.gradient[p];
            for q in 0..2 {
                self.hessian[p][q] += other.hessian[p][q];
            }
        }
        self
    }
}

/// Refit every pixel of `region` with the uniform F0 and σ fixed.
pub fn apply<B: Bands + ?Sized>(
    bands: &B,
    fit: &mut StackFit,
    region: &[bool],
    correction: &Correction,
    options: &FitOptions,
) -> Result<(), ReconstructError> {
    let frame = bands.surface_frame();
    let pixels: Vec<usize> = (0..region.len())
        .filter(|p| region[*p] && fit.fits[*p].is_some())
        .collect();
    // A run at a time: a second frame of fits would be a third of the stack's size again.
    bands::update_some_runs(bands, &mut fit.fits, &pixels, |run, observations, fits| {
        let previous: Vec<Option<&PixelFit>> = run.iter().map(|p| fits[*p].as_ref()).collect();
        refit_normals(
            observations,
            &previous,
            &frame,
            options,
            correction.f0,
            correction.sigma,
        )
        .into_iter()
        .map(|refit| refit.map(Some))
        .collect()
    })
}

/// How the varnished region was found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Pixels with a clear narrow highlight in the free fit (they start the search).
    pub seed_pixels: usize,
    /// The provisional varnish lobe fitted to the seeds.
    pub f0: f64,
    pub sigma: f64,
    /// Pixels in the detected region.
    pub region_pixels: usize,
}

/// A seed has a fitted lobe this narrow (σ) and at least [`HIGHLIGHT_SHARE`] specular.
const SEED_MAX_SIGMA: f64 = 0.15;
/// Fewer seeds than this and no varnish is reported.
const MIN_SEEDS: usize = 50;
/// A pixel is varnish-like when holding the varnish lobe raises its cost by at most this
/// factor over its free fit (plus a noise floor, per light and channel).
const COST_RATIO: f64 = 1.2;
const COST_FLOOR: f64 = 2e-5;
/// Side of the majority filter that cleans the region, as a fraction of the image's
/// shorter side.
const MAJORITY_WINDOW: f64 = 0.05;

/// Find the varnished region without a mask: seed it with the clear narrow highlights,
/// fit their common lobe, then take every pixel whose data that lobe explains about as
/// well as its own free fit does (a matte pixel's broad lobe cannot be replaced by the
/// varnish's narrow one), cleaned by a majority filter. The steps are public for a
/// reconstruction split into parts (`pipeline::parts`): [`glossy_seeds`] and
/// [`seed_lobe`] need the whole frame's fits, [`glossy_verdicts`] one band's pixels,
/// [`region_from_verdicts`] every band's verdicts. `kept`: as [`joint`]'s.
pub fn detect_glossy<B: Bands + ?Sized>(
    bands: &B,
    kept: Option<&PixelSet>,
    fit: &StackFit,
    options: &FitOptions,
) -> Result<Option<(Vec<bool>, Detection)>, ReconstructError> {
    let seeds = glossy_seeds(fit);
    let Some(lobe) = seed_lobe(bands, kept, fit, &seeds, options)? else {
        return Ok(None);
    };
    let cam = &bands.geometry().camera;
    let tested = tested_pixels(
        cam.width as usize,
        cam.height as usize,
        0..cam.pixel_count(),
    );
    let verdicts = glossy_verdicts(bands, fit, &lobe, &tested, options)?;
    Ok(Some(region_from_verdicts(
        &seeds, &lobe, &tested, &verdicts, cam.width, cam.height,
    )))
}

/// A highlight pixel: its free fit found a narrow lobe ([`SEED_MAX_SIGMA`]) making up
/// most ([`HIGHLIGHT_SHARE`]) of the response under its brightest highlight. Both pools
/// (the seeds' and the region's) are drawn from these.
pub fn is_highlight(fit: &PixelFit) -> bool {
    fit.sigma < SEED_MAX_SIGMA && fit.highlight.share as f64 >= HIGHLIGHT_SHARE
}

/// At most this many bytes per pixel of the frame go to the highlight pixels'
/// observations that the fit keeps for the pools (a few hundred bytes each: at 16 lights,
/// one pixel in 80 of the frame); more, and the pools gather theirs from the bands.
pub const KEPT_HIGHLIGHT_BYTES_PER_PIXEL: usize = 8;

/// The pixels that can seed a varnished region: highlight pixels ([`is_highlight`])
/// with a highlight.
pub fn glossy_seeds(fit: &StackFit) -> Vec<bool> {
    fit.fits
        .iter()
        .map(|f| f.is_some_and(|f| is_highlight(&f) && f.highlight.peak > 0.0))
        .collect()
}

/// The seeds' common lobe (the provisional varnish), None where there are too few seeds
/// ([`MIN_SEEDS`]) or too few highlights among them. `kept`: as [`joint`]'s.
pub fn seed_lobe<B: Bands + ?Sized>(
    bands: &B,
    kept: Option<&PixelSet>,
    fit: &StackFit,
    seeds: &[bool],
    options: &FitOptions,
) -> Result<Option<Correction>, ReconstructError> {
    if seeds.iter().filter(|s| **s).count() < MIN_SEEDS {
        return Ok(None);
    }
    joint(bands, kept, fit, seeds, options, None)
}

/// The pixels of `range` (frame indices) whose verdict is tested: one of each 2 x 2 block,
/// its verdict given to the block (the majority filter that follows votes over windows
/// of thousands of pixels, so a quarter of the refits decide the same region).
pub fn tested_pixels(w: usize, h: usize, range: std::ops::Range<usize>) -> Vec<usize> {
    (0..h)
        .step_by(2)
        .flat_map(|j| (0..w).step_by(2).map(move |i| j * w + i))
        .filter(|p| range.contains(p))
        .collect()
}

/// Whether the varnish `lobe` explains each `tested` pixel (ascending frame indices)
/// about as well as its free fit does; None where the pixel was not fitted.
pub fn glossy_verdicts<B: Bands + ?Sized>(
    bands: &B,
    fit: &StackFit,
    lobe: &Correction,
    tested: &[usize],
    options: &FitOptions,
) -> Result<Vec<Option<bool>>, ReconstructError> {
    let frame = bands.surface_frame();
    bands::map_some_runs(bands, tested, |pixels, observations| {
        // Each pixel's bar; a refit stops as soon as it is under it (at its free normal,
        // often: the varnish lobe already explains the data there).
        let free: Vec<Option<&PixelFit>> = pixels.iter().map(|p| fit.fits[*p].as_ref()).collect();
        let bars: Vec<f64> = free
            .iter()
            .map(|f| {
                f.map_or(0.0, |f| {
                    COST_RATIO * f.cost + COST_FLOOR * 3.0 * f.lights_used() as f64
                })
            })
            .collect();
        refit_normals_until(
            observations,
            &free,
            &frame,
            options,
            lobe.f0,
            lobe.sigma,
            &bars,
        )
        .into_iter()
        .zip(&bars)
        .map(|(refit, bar)| Some(refit?.cost <= *bar))
        .collect()
    })
}

/// The region from every tested pixel's verdict: each given to its 2 x 2 block, cleaned
/// by the majority filter, and kept where a patch holds enough seeds.
pub fn region_from_verdicts(
    seeds: &[bool],
    lobe: &Correction,
    tested: &[usize],
    verdicts: &[Option<bool>],
    width: u32,
    height: u32,
) -> (Vec<bool>, Detection) {
    let (w, h) = (width as usize, height as usize);
    let seed_pixels = seeds.iter().filter(|s| **s).count();
    let mut compatible = vec![false; w * h];
    for (&pixel, verdict) in tested.iter().zip(verdicts) {
        let (i, j) = (pixel % w, pixel / w);
        for jj in j..(j + 2).min(h) {
            for ii in i..(i + 2).min(w) {
                compatible[jj * w + ii] = verdict.unwrap_or(false);
            }
        }
    }
    let cleaned = majority(
        &compatible,
        w,
        h,
        ((MAJORITY_WINDOW * w.min(h) as f64) as usize) | 1,
    );
    // Matte paint with a faint lobe is as well explained by the varnish's; only patches
    // where the varnish shows itself (seeded with highlights) count.
    let region = seeded_components(&cleaned, seeds, w, h, (seed_pixels / 200).max(5));
    let region_pixels = region.iter().filter(|r| **r).count();
    (
        region,
        Detection {
            seed_pixels,
            f0: lobe.f0,
            sigma: lobe.sigma,
            region_pixels,
        },
    )
}

/// The 4-connected components of `mask` holding at least `min_seeds` seeds.
fn seeded_components(
    mask: &[bool],
    seeds: &[bool],
    w: usize,
    h: usize,
    min_seeds: usize,
) -> Vec<bool> {
    let mut label = vec![u32::MAX; w * h];
    let mut keep = vec![false; w * h];
    let mut stack = Vec::new();
    let mut members = Vec::new();
    for start in 0..w * h {
        if !mask[start] || label[start] != u32::MAX {
            continue;
        }
        label[start] = start as u32;
        stack.push(start);
        members.clear();
        let mut seeded = 0;
        while let Some(k) = stack.pop() {
            members.push(k);
            seeded += seeds[k] as usize;
            let (i, j) = (k % w, k / w);
            let neighbours = [
                (i > 0).then(|| k - 1),
                (i + 1 < w).then(|| k + 1),
                (j > 0).then(|| k - w),
                (j + 1 < h).then(|| k + w),
            ];
            for n in neighbours.into_iter().flatten() {
                if mask[n] && label[n] == u32::MAX {
                    label[n] = start as u32;
                    stack.push(n);
                }
            }
        }
        if seeded >= min_seeds {
            for &k in &members {
                keep[k] = true;
            }
        }
    }
    keep
}

/// True where more than half of the `window` x `window` neighbourhood is true.
fn majority(mask: &[bool], w: usize, h: usize, window: usize) -> Vec<bool> {
    // Summed-area table.
    let mut sat = vec![0u32; (w + 1) * (h + 1)];
    for j in 0..h {
        let mut row = 0u32;
        for i in 0..w {
            row += mask[j * w + i] as u32;
            sat[(j + 1) * (w + 1) + i + 1] = sat[j * (w + 1) + i + 1] + row;
        }
    }
    let r = window / 2;
    (0..w * h)
        .map(|k| {
            let (i, j) = (k % w, k / w);
            let (i0, i1) = (i.saturating_sub(r), (i + r + 1).min(w));
            let (j0, j1) = (j.saturating_sub(r), (j + r + 1).min(h));
            let count = sat[j1 * (w + 1) + i1] + sat[j0 * (w + 1) + i0]
                - sat[j0 * (w + 1) + i1]
                - sat[j1 * (w + 1) + i0];
            let area = ((i1 - i0) * (j1 - j0)) as u32;
            2 * count > area
        })
        .collect()
}
