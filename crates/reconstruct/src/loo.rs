//! The paintings paper's leave-one-out test (§5.3, Fig. 10, Table 1): for each light, fit
//! without it (and correct the glossy region, where one is given), predict the left-out
//! light's response from the fitted maps, and compare with what the camera recorded; and
//! report how stable F̄0 and σ̄ are across the runs.
//!
//! Runs on an evenly spread sample of pixels, so a whole stack evaluates in minutes.

use serde::Serialize;

use super::correct;
use super::fit::{FitOptions, LightMask, PixelFit, StackFit, fit_pixel};
use super::model::terms;
use super::{Accumulator, ReconstructError};

#[derive(Clone, Debug, Serialize)]
pub struct LightError {
    pub light: usize,
    /// RMS of (predicted - observed) over the sample, relative to the mean observed
    /// response (brightest channel): the image error of the render under this light.
    pub rms_relative_error: f64,
    pub pixels: usize,
    /// F̄0 and σ̄ of the glossy-region correction without this light, where a region is given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub f0: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sigma: Option<f64>,
}

/// Mean, min, max and standard deviation, as the paper's Table 1.
#[derive(Clone, Debug, Serialize)]
pub struct Spread {
    pub mean: f64,
    pub min: f64,
    pub max: f64,
    pub std: f64,
}

impl Spread {
    fn of(values: &[f64]) -> Option<Spread> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        Some(Spread {
            mean,
            min: values.iter().copied().fold(f64::INFINITY, f64::min),
            max: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            std: (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt(),
        })
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct LeaveOneOut {
    pub sample_pixels: usize,
    pub per_light: Vec<LightError>,
    pub mean_rms_relative_error: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub f0: Option<Spread>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sigma: Option<Spread>,
}

/// Every `stride`-th pixel in both directions.
pub fn sample(width: u32, height: u32, stride: usize) -> Vec<usize> {
    let stride = stride.max(1);
    (0..height as usize)
        .step_by(stride)
        .flat_map(|j| {
            (0..width as usize)
                .step_by(stride)
                .map(move |i| j * width as usize + i)
        })
        .collect()
}

pub fn leave_one_out(
    acc: &Accumulator,
    options: &FitOptions,
    region: Option<&[bool]>,
    pixels: &[usize],
) -> Result<LeaveOneOut, ReconstructError> {
    acc.check_complete()?;
    let n = acc.geometry().lights.len();
    if n < 4 {
        // Leaving one out must leave the three a normal needs.
        return Err(ReconstructError::TooFewLights {
            count: n,
            needed: 4,
        });
    }
    let frame = acc.surface_frame();
    let mut in_sample = vec![false; acc.geometry().camera.pixel_count()];
    for p in pixels {
        in_sample[*p] = true;
    }
    let mut per_light = Vec::with_capacity(n);
    for left_out in 0..n {
        let opts = FitOptions {
            lights: options.lights & !((1 as LightMask) << left_out),
            ..*options
        };
        let mut fits: Vec<Option<PixelFit>> = vec![None; in_sample.len()];
        for (p, f) in pixels
            .iter()
            .zip(acc.map_some_pixels(pixels, |_, obs| fit_pixel(obs, &frame, &opts)))
        {
            fits[*p] = f;
        }
        let mut stack_fit = StackFit {
            fits,
            model: opts.model,
        };
        let mut correction = None;
        if let Some(region) = region {
            let region: Vec<bool> = region
                .iter()
                .zip(&in_sample)
                .map(|(r, s)| *r && *s)
                .collect();
            correction = correct::joint(acc, None, &stack_fit, &region, &opts, None)?;
            if let Some(c) = &correction {
                correct::apply(acc, &mut stack_fit, &region, c, &opts)?;
            }
        }
        let errors: Vec<(f64, f64)> = acc
            .map_some_pixels(pixels, |pixel, obs| {
                let fit = stack_fit.fits[pixel].as_ref()?;
                let l = obs.lights[left_out];
                let t = terms(opts.model, fit.normal, l, obs.view, fit.f0, fit.sigma);
                let channel = (0..3)
                    .max_by(|a, b| fit.albedo[*a].total_cmp(&fit.albedo[*b]))
                    .unwrap_or(1);
                let predicted = t.diffuse * fit.albedo[channel] + t.specular;
                let observed = obs.responses[left_out * 3 + channel] as f64;
                Some((predicted - observed, observed))
            })
            .into_iter()
            .flatten()
            .collect();
        let k = errors.len().max(1) as f64;
        let mean_observed = errors.iter().map(|e| e.1).sum::<f64>() / k;
        let rms = (errors.iter().map(|e| e.0 * e.0).sum::<f64>() / k).sqrt();
        per_light.push(LightError {
            light: left_out,
            rms_relative_error: rms / mean_observed.max(1e-12),
            pixels: errors.len(),
            f0: correction.as_ref().map(|c| c.f0),
            sigma: correction.as_ref().map(|c| c.sigma),
        });
    }
    let f0s: Vec<f64> = per_light.iter().filter_map(|l| l.f0).collect();
    let sigmas: Vec<f64> = per_light.iter().filter_map(|l| l.sigma).collect();
    Ok(LeaveOneOut {
        sample_pixels: pixels.len(),
        mean_rms_relative_error: per_light.iter().map(|l| l.rms_relative_error).sum::<f64>()
            / per_light.len().max(1) as f64,
        per_light,
        f0: Spread::of(&f0s),
        sigma: Spread::of(&sigmas),
    })
}
