//! Errors against ground truth, for stacks of simulated scenes: angular error of the normal
//! in degrees and albedo error, over the whole frame and per finish (glossy / matte).

use glam::Vec3;
use serde::Serialize;

use super::Maps;

/// Ground-truth maps, same size and layout as [`Maps`].
pub struct Truth {
    pub normal: Vec<[f32; 3]>,
    pub albedo: Vec<[f32; 3]>,
    /// True where the surface is varnished (glossy); None when the stack has no mask.
    pub glossy: Option<Vec<bool>>,
    pub f0: Option<Vec<f32>>,
    pub roughness: Option<Vec<f32>>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AngularStats {
    pub pixels: usize,
    pub mean_deg: f64,
    pub median_deg: f64,
    pub p95_deg: f64,
    pub max_deg: f64,
    pub fraction_above_5deg: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AlbedoStats {
    /// Mean |estimate - truth| per channel.
    pub mean_abs_error: [f64; 3],
    /// Mean |estimate - truth| / truth over all channels.
    pub mean_relative_error: f64,
    /// Median estimate / truth per channel: a scale bias shows here.
    pub median_ratio: [f64; 3],
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RegionErrors {
    pub normal: AngularStats,
    pub albedo: AlbedoStats,
    /// Where both the maps and the truth have F0 and roughness.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub specular: Option<SpecularStats>,
}

/// Region means of the fitted and true specular parameters.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SpecularStats {
    pub f0_mean: f64,
    pub f0_true_mean: f64,
    /// (fitted mean - true mean) / true mean.
    pub f0_relative_error: f64,
    pub roughness_mean: f64,
    pub roughness_true_mean: f64,
    pub roughness_relative_error: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TruthComparison {
    /// Every pixel with a valid fit.
    pub all: RegionErrors,
    /// Away from the varnish (the region photometric stereo is meant for).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matte: Option<RegionErrors>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub glossy: Option<RegionErrors>,
    /// Pixels without a fit.
    pub invalid_pixels: usize,
}

pub fn compare(maps: &Maps, truth: &Truth) -> TruthComparison {
    let all: Vec<usize> = (0..maps.valid.len()).filter(|i| maps.valid[*i]).collect();
    let region = |want_glossy: bool| -> Option<RegionErrors> {
        let mask = truth.glossy.as_ref()?;
        let pixels: Vec<usize> = all
            .iter()
            .copied()
            .filter(|i| mask[*i] == want_glossy)
            .collect();
        (!pixels.is_empty()).then(|| region_errors(maps, truth, &pixels))
    };
    TruthComparison {
        all: region_errors(maps, truth, &all),
        matte: region(false),
        glossy: region(true),
        invalid_pixels: maps.valid.len() - all.len(),
    }
}

fn region_errors(maps: &Maps, truth: &Truth, pixels: &[usize]) -> RegionErrors {
    let mut angles: Vec<f64> = pixels
        .iter()
        .map(|&i| angle_deg(maps.normal[i], truth.normal[i]))
        .collect();
    let mut abs = [0.0f64; 3];
    let mut rel = 0.0;
    let mut ratios: [Vec<f64>; 3] = Default::default();
    for &i in pixels {
        for c in 0..3 {
            let (e, t) = (maps.albedo[i][c] as f64, truth.albedo[i][c] as f64);
            abs[c] += (e - t).abs();
            rel += (e - t).abs() / t.max(1e-6);
            ratios[c].push(e / t.max(1e-6));
        }
    }
    let n = pixels.len().max(1) as f64;
    let mean = |v: &[f32]| pixels.iter().map(|&i| v[i] as f64).sum::<f64>() / n;
    let specular = match (maps.specular(), &truth.f0, &truth.roughness) {
        (Some((f0, r)), Some(tf0), Some(tr)) => {
            let (f0_mean, f0_true_mean) = (mean(f0), mean(tf0));
            let (roughness_mean, roughness_true_mean) = (mean(r), mean(tr));
            Some(SpecularStats {
                f0_mean,
                f0_true_mean,
                f0_relative_error: (f0_mean - f0_true_mean) / f0_true_mean,
                roughness_mean,
                roughness_true_mean,
                roughness_relative_error: (roughness_mean - roughness_true_mean)
                    / roughness_true_mean,
            })
        }
        _ => None,
    };
    RegionErrors {
        specular,
        normal: angular_stats(&mut angles),
        albedo: AlbedoStats {
            mean_abs_error: abs.map(|a| a / n),
            mean_relative_error: rel / (3.0 * n),
            median_ratio: ratios.map(|mut r| quantile(&mut r, 0.5)),
        },
    }
}

/// Angle between two (not necessarily unit) vectors, degrees.
pub fn angle_deg(a: [f32; 3], b: [f32; 3]) -> f64 {
    let (a, b) = (Vec3::from(a).as_dvec3(), Vec3::from(b).as_dvec3());
    a.angle_between(b).to_degrees()
}

pub fn angular_stats(angles: &mut [f64]) -> AngularStats {
    let n = angles.len();
    let mean = angles.iter().sum::<f64>() / n.max(1) as f64;
    let above = angles.iter().filter(|a| **a > 5.0).count();
    AngularStats {
        pixels: n,
        mean_deg: mean,
        median_deg: quantile(angles, 0.5),
        p95_deg: quantile(angles, 0.95),
        max_deg: angles.iter().copied().fold(0.0, f64::max),
        fraction_above_5deg: above as f64 / n.max(1) as f64,
    }
}

/// The q-quantile (nearest rank) of `values`; reorders them. NaN for no values.
pub fn quantile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let k = ((values.len() - 1) as f64 * q).round() as usize;
    let (_, v, _) = values.select_nth_unstable_by(k, f64::total_cmp);
    *v
}
