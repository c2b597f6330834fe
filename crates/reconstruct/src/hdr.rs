//! HDR merge of one light's bracket (a linear sensor): per sample, black level subtracted,
//! exposure-normalised, saturated exposures left out, and the rest averaged with weights
//! from a noise model (shot noise from the signal, read noise, quantisation).

use rayon::prelude::*;

use reflectd_core::image::Image;
use reflectd_core::image::RawFrame;
use reflectd_core::profile::SensorConfig;

/// Exposures predicted to come within this many standard deviations of saturation are left
/// out even when this sample happens to read below it: otherwise noise near the clip point
/// biases the merge low.
const SATURATION_MARGIN_SIGMA: f64 = 3.0;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HdrError {
    #[error("the bracket is empty")]
    Empty,
    #[error(
        "exposure {index} is {found:?} px but the first is {expected:?} px; a bracket must be one size"
    )]
    SizeMismatch {
        index: usize,
        expected: (u32, u32),
        found: (u32, u32),
    },
    #[error("exposure {index} has a non-positive exposure time {exposure_s} s")]
    BadExposure { index: usize, exposure_s: f64 },
}

/// A merged frame and how much of it was clipped.
#[derive(Clone, Debug)]
pub struct Merged {
    /// Linear radiance (DN/s divided by the radiometric scale), RGB.
    pub radiance: Image,
    /// Fraction of samples saturated in every exposure (their value is a lower bound).
    pub saturated_fraction: f64,
}

/// Merge one sample: `raw[k]` taken at `exposure_s[k]`. Returns (DN/s, saturated everywhere).
pub fn merge_sample(raw: &[u16], exposure_s: &[f64], sensor: &SensorConfig) -> (f64, bool) {
    let black = sensor.black_level as f64;
    let var_fixed = (sensor.read_noise / sensor.gain).powi(2) + 1.0 / 12.0;
    let valid = |k: usize| raw[k] < sensor.saturation;
    // First estimate: total signal over total time (the Poisson maximum likelihood).
    let (mut sum_v, mut sum_t) = (0.0, 0.0);
    for k in (0..raw.len()).filter(|k| valid(*k)) {
        sum_v += raw[k] as f64 - black;
        sum_t += exposure_s[k];
    }
    if sum_t == 0.0 {
        // Saturated everywhere: the shortest exposure's clip level is a lower bound.
        let shortest = (0..raw.len())
            .min_by(|a, b| exposure_s[*a].total_cmp(&exposure_s[*b]))
            .unwrap_or(0);
        return (
            (sensor.saturation as f64 - black) / exposure_s[shortest],
            true,
        );
    }
    let rate0 = (sum_v / sum_t).max(0.0);
    // Inverse-variance weights of each exposure's rate estimate v/t, with the variance
    // taken from the predicted signal, not the noisy sample.
    let (mut num, mut den) = (0.0, 0.0);
    for k in (0..raw.len()).filter(|k| valid(*k)) {
        let t = exposure_s[k];
        let predicted = rate0 * t;
        let var = predicted / sensor.gain + var_fixed;
        if k_is_near_clip(predicted + black, var, sensor) && den > 0.0 {
            continue;
        }
        let w = t * t / var;
        num += w * (raw[k] as f64 - black) / t;
        den += w;
    }
    (num / den, false)
}

fn k_is_near_clip(predicted_dn: f64, var: f64, sensor: &SensorConfig) -> bool {
    predicted_dn + SATURATION_MARGIN_SIGMA * var.sqrt() >= sensor.saturation as f64
}

/// Merge a bracket of raw frames into linear radiance.
pub fn merge(bracket: &[RawFrame], sensor: &SensorConfig) -> Result<Merged, HdrError> {
    let first = bracket.first().ok_or(HdrError::Empty)?;
    let (w, h) = (first.width, first.height);
    for (index, f) in bracket.iter().enumerate() {
        if (f.width, f.height) != (w, h) || f.data.len() != first.data.len() {
            return Err(HdrError::SizeMismatch {
                index,
                expected: (w, h),
                found: (f.width, f.height),
            });
        }
        if !(f.exposure_s > 0.0 && f.exposure_s.is_finite()) {
            return Err(HdrError::BadExposure {
                index,
                exposure_s: f.exposure_s,
            });
        }
    }
    // Shortest first, so the near-clip rule can always keep one exposure.
    let mut order: Vec<&RawFrame> = bracket.iter().collect();
    order.sort_by(|a, b| a.exposure_s.total_cmp(&b.exposure_s));
    let times: Vec<f64> = order.iter().map(|f| f.exposure_s).collect();
    let scale = 1.0 / sensor.radiometric_scale;
    let mut radiance = Image::new(w, h, 3);
    let saturated: usize = radiance
        .data
        .par_chunks_mut(w as usize * 3)
        .enumerate()
        .map_init(
            || vec![0u16; order.len()],
            |raw, (row, out)| {
                let base = row * w as usize * 3;
                let mut clipped = 0;
                for (s, value) in out.iter_mut().enumerate() {
                    for (k, f) in order.iter().enumerate() {
                        raw[k] = f.data[base + s];
                    }
                    let (rate, all_clipped) = merge_sample(raw, &times, sensor);
                    *value = (rate * scale) as f32;
                    clipped += all_clipped as usize;
                }
                clipped
            },
        )
        .sum();
    Ok(Merged {
        saturated_fraction: saturated as f64 / radiance.data.len() as f64,
        radiance,
    })
}
