//! The roughness-to-displacements paper as a method (`--method ward-bump`), for a
//! nominally flat, textured, glossy sample seen by a few lights (the paper uses five):
//!
//! 1. §3.1: the isotropic Ward lobe (ρs, α; Eqs. 5–6) fitted to the whole sample under
//!    the plane's normal, with every pixel's ρd solved in closed form; fitted twice, the
//!    second time without the pixels the first fit's spread marks as displaced.
//! 2. §3.2: the highlight-eliminated texture, each pixel's ρd with the lobe subtracted
//!    (written as `texture_uncorrected`, the paper's Fig. 5(a)).
//! 3. §3.3: the variance of each pixel's ρd estimates across lights, in units of the
//!    sensor noise's (`texture_variance`, Fig. 4); where it is beyond noise
//!    (`displacement_candidates`), a seeded simulated annealing over the normal. The
//!    result: the bump map (`normal`, the plane's normal elsewhere), the height map
//!    integrated from it, and the corrected texture (`albedo`, Fig. 5(b)).
//!
//! The noise is learnt from the sample itself (see [`NoiseCurve`]), so a stack from any
//! camera, an imported archive capture included, needs no sensor model.

use std::time::Instant;

use glam::DVec3;
use serde::Serialize;

use super::{Input, Method, MethodReport, Output, Stage, Timings, check_cancelled};
use crate::bands::{self, PixelSet};
use crate::observation::{MAX_LIGHTS, Observation};
use crate::ward::{
    Annealed, Annealing, Estimates, LobeMoments, NoiseCurve, Spread, WardLobe, chi2_upper_ratio,
    dof, fit_lobe,
};
use crate::{Channel, Maps, ReconstructError};

pub struct WardBump;

/// Pixels the lobe is fitted on, spread evenly over the frame.
const LOBE_PIXELS: usize = 20_000;
/// The chance that a flat pixel's spread is taken for a displacement.
pub const FALSE_ALARM: f64 = 1e-3;
/// The per-pixel variance map under the plane's normal (Fig. 4), over the variance
/// beyond which it is taken for a displacement: 1 at that threshold, about
/// 1 / (the threshold's multiple of the noise) where noise alone spreads it.
pub const TEXTURE_VARIANCE: &str = "texture_variance";
/// The mask of pixels annealed.
pub const CANDIDATES: &str = "displacement_candidates";
/// §3.2's texture before the displacements are found (Fig. 5(a)).
pub const TEXTURE_UNCORRECTED: &str = "texture_uncorrected";

const DETAIL: &str = "a global isotropic Ward lobe fitted to the flat sample with closed-form texture (roughness-to-displacements paper §3.1, Eqs. 5-6), the highlight-eliminated texture (§3.2), and, where the texture's spread across lights is beyond the noise learnt from the sample, the normal found by seeded simulated annealing on that spread (§3.3)";

/// The method's section of `report.json`.
#[derive(Clone, Debug, Serialize)]
pub struct WardReport {
    pub lobe: WardLobe,
    pub lobe_fit: LobeFit,
    /// The sensor noise's variance of a pixel's ρd estimates against the level it saw.
    pub noise: NoiseCurve,
    pub false_alarm: f64,
    /// Pixels whose spread was beyond noise, annealed.
    pub candidates: usize,
    pub candidate_fraction: f64,
    pub annealing: Annealing,
    /// Annealings run again from the neighbours' normals, over every pass.
    pub reruns: usize,
    /// Candidates whose spread is still beyond noise at the end.
    pub unexplained: usize,
    /// The candidates' median spread (noise variances) under the plane's normal, and
    /// under the annealed normals.
    pub median_spread_before: f64,
    pub median_spread_after: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct LobeFit {
    /// Pixels the lobe was fitted on, and those left out of the second fit.
    pub pixels: usize,
    pub left_out: usize,
    /// The first fit's lobe, before the displaced pixels were left out.
    pub first: WardLobe,
    /// The misfit per pixel of the second fit (summed squared spread of ρd).
    pub misfit_per_pixel: f64,
}

impl Method for WardBump {
    fn name(&self) -> &'static str {
        "ward-bump"
    }

    fn about(&self) -> &'static str {
        "the roughness-to-displacements paper: a global Ward lobe, the highlight-free texture, and a bump map where the texture varies beyond noise (a flat sample, four or more lights)"
    }

    fn check(&self, lights: usize) -> Result<(), ReconstructError> {
        // Three lights would let any normal explain the spread away.
        if lights < 4 {
            return Err(ReconstructError::TooFewLights {
                count: lights,
                needed: 4,
            });
        }
        if lights > MAX_LIGHTS {
            return Err(ReconstructError::TooManyLights {
                count: lights,
                max: MAX_LIGHTS,
            });
        }
        Ok(())
    }

    fn reconstruct(
        &self,
        input: &Input<'_>,
        timings: &mut Timings,
    ) -> Result<Output, ReconstructError> {
        let bands = input.bands;
        let listener = input.listener;
        let frame = bands.surface_frame();
        let flat = frame.n;

        // §3.1: the lobe, on a sample of pixels.
        let t = Instant::now();
        listener.stage(Stage::ModelSelection);
        let total = bands.pixel_count();
        let stride = total.div_ceil(LOBE_PIXELS).max(1);
        let chosen: Vec<usize> = (0..total).step_by(stride).collect();
        let sample = PixelSet::gather(bands, &chosen)?;
        let sample_moments = |keep: &[bool], alpha: f64| {
            sample
                .map(|_, obs| LobeMoments::of(obs, flat, alpha))
                .into_iter()
                .zip(keep)
                .filter_map(|(m, keep)| m.filter(|_| *keep))
                .fold(LobeMoments::default(), |sum, m| sum + m)
        };
        let everything = vec![true; sample.pixels().len()];
        let (first, _) = fit_lobe(|alpha| sample_moments(&everything, alpha));
        // Leave out what the first lobe cannot explain as noise, and fit again.
        let spreads = sample.map(|_, obs| spread_at(obs, flat, &first));
        let keep = match learn_noise(spreads.iter().flatten()) {
            Some(noise) => spreads
                .iter()
                .map(|s| s.is_some_and(|s| !beyond_noise(&s, &noise)))
                .collect(),
            None => everything.clone(),
        };
        let left_out = keep.iter().filter(|k| !**k).count();
        let (lobe, misfit) = fit_lobe(|alpha| sample_moments(&keep, alpha));
        let fitted = keep.iter().filter(|k| **k).count().max(1);
        timings.model_selection_s = t.elapsed().as_secs_f64();
        check_cancelled(listener)?;

        // §3.2: the highlight-eliminated texture and its spread, everywhere.
        let t = Instant::now();
        listener.stage(Stage::Fit { done: 0, total });
        let flat_pixels = bands::map_pixels(bands, |_, obs| {
            let mut e = Estimates::default();
            e.compute(obs, flat, &lobe).then(|| {
                let s = e.spread();
                (s, e.residual(&s.mean) as f32)
            })
        })?;
        let noise = learn_noise(flat_pixels.iter().flatten().map(|(s, _)| s)).ok_or(
            ReconstructError::TooFewPixels {
                found: flat_pixels.iter().flatten().count(),
                needed: NoiseCurve::MIN_PIXELS,
            },
        )?;
        let candidates: Vec<usize> = flat_pixels
            .iter()
            .enumerate()
            .filter(|(_, p)| p.as_ref().is_some_and(|(s, _)| beyond_noise(s, &noise)))
            .map(|(i, _)| i)
            .collect();
        listener.stage(Stage::Fit {
            done: total - candidates.len(),
            total,
        });
        check_cancelled(listener)?;

        // §3.3: anneal the candidates' normals, then again from their neighbours' where
        // the first run left a pixel unexplained.
        let annealing = Annealing::default();
        let noise_at = |pixel: usize| {
            flat_pixels[pixel]
                .as_ref()
                .map(|(s, _)| noise.variance(s.level))
        };
        let solve = |obs: &Observation<'_>, a: Annealed, e: &mut Estimates| {
            e.compute(obs, a.normal, &lobe).then(|| {
                let s = e.spread();
                Solved {
                    annealed: a,
                    mean: s.mean,
                    residual: e.residual(&s.mean) as f32,
                    lights: s.lights,
                }
            })
        };
        let mut solved = bands::map_some_pixels(bands, &candidates, |pixel, obs| {
            let mut e = Estimates::default();
            let a = annealing.run(pixel, obs, &frame, &lobe, noise_at(pixel)?, &mut e)?;
            solve(obs, a, &mut e)
        })?;
        let width = bands.geometry().camera.width as usize;
        let mut reruns = 0;
        for pass in 1..=RERUN_PASSES {
            check_cancelled(listener)?;
            let unexplained: Vec<usize> = candidates
                .iter()
                .zip(&solved)
                .filter(|(_, s)| s.as_ref().is_some_and(|s| !s.explained()))
                .map(|(p, _)| *p)
                .collect();
            if unexplained.is_empty() {
                break;
            }
            let neighbours = |pixel: usize| -> Vec<(f64, f64)> {
                let (x, y) = ((pixel % width) as i64, (pixel / width) as i64);
                let mut starts = Vec::with_capacity(8);
                for (dx, dy) in NEIGHBOURS {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= width as i64 {
                        continue;
                    }
                    let q = ny as usize * width + nx as usize;
                    if let Ok(k) = candidates.binary_search(&q)
                        && let Some(s) = &solved[k]
                    {
                        starts.push(frame.slopes(s.annealed.normal));
                    }
                }
                starts
            };
            let again = bands::map_some_pixels(bands, &unexplained, |pixel, obs| {
                let k = candidates.binary_search(&pixel).ok()?;
                let current = solved[k].as_ref()?.annealed.end;
                let starts = neighbours(pixel);
                let mut e = Estimates::default();
                let a = annealing.rerun(
                    pixel,
                    pass,
                    obs,
                    &frame,
                    &lobe,
                    noise_at(pixel)?,
                    &starts,
                    &mut e,
                )?;
                (a.end < current).then(|| solve(obs, a, &mut e)).flatten()
            })?;
            let mut improved = 0;
            for (pixel, better) in unexplained.iter().zip(again) {
                if let (Some(better), Ok(k)) = (better, candidates.binary_search(pixel)) {
                    solved[k] = Some(better);
                    improved += 1;
                }
            }
            reruns += unexplained.len();
            if improved == 0 {
                break;
            }
        }
        check_cancelled(listener)?;
        listener.stage(Stage::Fit { done: total, total });
        timings.fit_s = t.elapsed().as_secs_f64();

        let cam = &bands.geometry().camera;
        let mut maps = Maps::empty(cam.width, cam.height);
        let mut variance = Vec::with_capacity(total);
        let mut uncorrected = Vec::with_capacity(total);
        for p in &flat_pixels {
            let (s, residual) = p.unwrap_or_default();
            let valid = p.is_some();
            maps.normal.push(if valid {
                flat.as_vec3().to_array()
            } else {
                [0.0; 3]
            });
            maps.albedo.push(s.mean.map(|v| v as f32));
            maps.residual.push(residual);
            maps.lights_used.push(s.lights as u8);
            maps.valid.push(valid);
            variance.push(if valid {
                (s.variance
                    / (noise.variance(s.level) * chi2_upper_ratio(dof(s.lights), FALSE_ALARM)))
                    as f32
            } else {
                0.0
            });
        }
        uncorrected.extend_from_slice(&maps.albedo);
        let mut mask = vec![false; total];
        let (mut before, mut after) = (Vec::new(), Vec::new());
        let mut unexplained = 0;
        for (&pixel, result) in candidates.iter().zip(&solved) {
            mask[pixel] = true;
            let Some(s) = result else {
                continue;
            };
            maps.normal[pixel] = s.annealed.normal.as_vec3().to_array();
            maps.albedo[pixel] = s.mean.map(|v| v as f32);
            maps.residual[pixel] = s.residual;
            before.push(s.annealed.start);
            after.push(s.annealed.end);
            unexplained += usize::from(!s.explained());
        }
        maps.channels.push(Channel {
            name: TEXTURE_VARIANCE.into(),
            values: variance,
        });
        let report = WardReport {
            lobe,
            lobe_fit: LobeFit {
                pixels: sample.pixels().len(),
                left_out,
                first,
                misfit_per_pixel: misfit / fitted as f64,
            },
            noise,
            false_alarm: FALSE_ALARM,
            candidates: candidates.len(),
            candidate_fraction: candidates.len() as f64 / total.max(1) as f64,
            annealing,
            reruns,
            unexplained,
            median_spread_before: crate::evaluate::quantile(&mut before, 0.5),
            median_spread_after: crate::evaluate::quantile(&mut after, 0.5),
        };
        Ok(Output {
            maps,
            masks: vec![(CANDIDATES, mask)],
            images: vec![(TEXTURE_UNCORRECTED, uncorrected)],
            report: MethodReport::Ward {
                ward: Box::new(report),
            },
            detail: DETAIL,
        })
    }
}

/// Passes of annealing again from the neighbours.
const RERUN_PASSES: u64 = 4;

const NEIGHBOURS: [(i64, i64); 8] = [
    (-1, -1),
    (0, -1),
    (1, -1),
    (-1, 0),
    (1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
];

/// A candidate's annealed normal and what it gives.
struct Solved {
    annealed: Annealed,
    /// The corrected texture.
    mean: [f64; 3],
    residual: f32,
    lights: usize,
}

impl Solved {
    /// Whether its spread is now within noise.
    fn explained(&self) -> bool {
        self.annealed.end <= chi2_upper_ratio(dof(self.lights), FALSE_ALARM)
    }
}

/// A pixel's spread under `n` with `lobe`, with the level it saw.
fn spread_at(obs: &Observation<'_>, n: DVec3, lobe: &WardLobe) -> Option<Spread> {
    let mut e = Estimates::default();
    e.compute(obs, n, lobe).then(|| e.spread())
}

fn learn_noise<'a>(spreads: impl Iterator<Item = &'a Spread>) -> Option<NoiseCurve> {
    let mut samples: Vec<(f64, f64, usize)> =
        spreads.map(|s| (s.level, s.variance, s.lights)).collect();
    NoiseCurve::learn(&mut samples)
}

/// True where a spread is more than noise would give, but once in 1 / [`FALSE_ALARM`].
fn beyond_noise(s: &Spread, noise: &NoiseCurve) -> bool {
    s.variance > noise.variance(s.level) * chi2_upper_ratio(dof(s.lights), FALSE_ALARM)
}
