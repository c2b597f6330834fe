//! Near-light photometric stereo (the paintings paper's §4.3 initial normal): per pixel,
//! light directions from the pixel's surface point, responses already inverse-square
//! compensated by the accumulator, the channel with the largest response, responses
//! outside m ± 2s dropped, then the least-squares normal; albedo per channel in closed form.

use glam::{DMat3, DVec3};
use rayon::prelude::*;

use super::bands::Bands;
use super::{Maps, ReconstructError};

/// Fewer usable lights than this and a pixel is left invalid.
const MIN_LIGHTS: usize = 3;

/// One pixel's photometric-stereo result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelFit {
    pub normal: DVec3,
    pub albedo: [f64; 3],
    pub residual: f64,
    pub lights_used: usize,
}

/// Fit one pixel. `responses[n * 3 + c]` is p_{c,n}; `directions[n]` the unit vector to
/// light n. Returns None when the usable lights do not determine a normal.
pub fn fit_pixel(responses: &[f32], directions: &[DVec3]) -> Option<PixelFit> {
    let n = directions.len();
    let p = |light: usize, c: usize| responses[light * 3 + c] as f64;
    // The channel with the largest response is the least noisy (§4.3).
    let channel = (0..3)
        .max_by(|a, b| {
            let sa: f64 = (0..n).map(|l| p(l, *a)).sum();
            let sb: f64 = (0..n).map(|l| p(l, *b)).sum();
            sa.total_cmp(&sb)
        })
        .unwrap_or(0);
    let values: Vec<f64> = (0..n).map(|l| p(l, channel)).collect();
    let mean = values.iter().sum::<f64>() / n as f64;
    let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
    // Above m + 2s: likely specular; below m - 2s: likely shadowed or grazing.
    let inlier = |v: f64| (v - mean).abs() <= 2.0 * std;
    let chosen: Vec<usize> = (0..n).filter(|l| inlier(values[*l])).collect();
    let all: Vec<usize> = (0..n).collect();
    solve(&values, directions, &chosen)
        .map(|normal| (chosen, normal))
        .or_else(|| solve(&values, directions, &all).map(|normal| (all, normal)))
        .map(|(chosen, normal)| {
            let shading: Vec<f64> = chosen.iter().map(|l| normal.dot(directions[*l])).collect();
            let ss: f64 = shading.iter().map(|s| s * s).sum();
            let albedo = std::array::from_fn(|c| {
                chosen
                    .iter()
                    .zip(&shading)
                    .map(|(l, s)| p(*l, c) * s)
                    .sum::<f64>()
                    / ss
            });
            let rho = albedo[channel];
            let residual = (chosen
                .iter()
                .zip(&shading)
                .map(|(l, s)| (values[*l] - rho * s).powi(2))
                .sum::<f64>()
                / chosen.len() as f64)
                .sqrt();
            PixelFit {
                normal,
                albedo,
                residual,
                lights_used: chosen.len(),
            }
        })
}

/// Least-squares g = argmin sum (l.g - v)^2 over the chosen lights; normal = g/|g|.
pub(crate) fn solve(values: &[f64], directions: &[DVec3], chosen: &[usize]) -> Option<DVec3> {
    if chosen.len() < MIN_LIGHTS {
        return None;
    }
    let mut a = DMat3::ZERO;
    let mut b = DVec3::ZERO;
    for &l in chosen {
        let d = directions[l];
        a += DMat3::from_cols(d * d.x, d * d.y, d * d.z);
        b += d * values[l];
    }
    let trace = a.x_axis.x + a.y_axis.y + a.z_axis.z;
    if a.determinant().abs() < 1e-9 * trace.powi(3) {
        return None;
    }
    let g = a.inverse() * b;
    let normal = g.try_normalize()?;
    // A normal facing away from every light is noise, not a surface.
    (normal.dot(chosen.iter().map(|l| directions[*l]).sum::<DVec3>()) > 0.0).then_some(normal)
}

/// Photometric stereo over the whole accumulated stack.
pub fn photometric_stereo<B: Bands + ?Sized>(bands: &B) -> Result<Maps, ReconstructError> {
    let cam = &bands.geometry().camera;
    let mut maps = Maps::empty(cam.width, cam.height);
    bands.visit(&mut |acc, _| {
        acc.check_complete()?;
        let lights = acc.geometry.lights.len();
        let fits: Vec<Option<PixelFit>> = (0..acc.geometry.camera.pixel_count())
            .into_par_iter()
            .map_init(Vec::new, |dirs, pixel| {
                let x = acc.points.get(pixel)?;
                acc.light_directions(x, dirs);
                fit_pixel(
                    &acc.responses[pixel * lights * 3..(pixel + 1) * lights * 3],
                    dirs,
                )
            })
            .collect();
        for fit in fits {
            let fit = fit.unwrap_or(PixelFit {
                normal: acc.geometry.surface.normal.normalize(),
                albedo: [0.0; 3],
                residual: f64::NAN,
                lights_used: 0,
            });
            maps.valid.push(fit.lights_used >= MIN_LIGHTS);
            maps.normal.push(fit.normal.as_vec3().to_array());
            maps.albedo.push(fit.albedo.map(|a| a as f32));
            maps.residual.push(fit.residual as f32);
            maps.lights_used.push(fit.lights_used.min(255) as u8);
        }
        Ok(())
    })?;
    Ok(maps)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ring_lights() -> Vec<DVec3> {
        (0..12)
            .map(|k| {
                let az = k as f64 * std::f64::consts::TAU / 12.0;
                let el = if k % 2 == 0 { 30f64 } else { 55f64 }.to_radians();
                DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin())
            })
            .collect()
    }

    fn lambert(normal: DVec3, albedo: [f64; 3], dirs: &[DVec3]) -> Vec<f32> {
        dirs.iter()
            .flat_map(|d| {
                let s = normal.dot(*d).max(0.0);
                albedo.map(|a| (a * s) as f32)
            })
            .collect()
    }

    #[test]
    fn recovers_a_lambertian_normal_exactly() {
        let dirs = ring_lights();
        let normal = DVec3::new(0.2, -0.1, 1.0).normalize();
        let fit = fit_pixel(&lambert(normal, [0.6, 0.4, 0.2], &dirs), &dirs).unwrap();
        let err = fit.normal.angle_between(normal).to_degrees();
        assert!(err < 1e-3, "angular error {err} deg");
        assert!((fit.albedo[0] - 0.6).abs() < 1e-5);
        assert!((fit.albedo[2] - 0.2).abs() < 1e-5);
    }

    #[test]
    fn drops_a_specular_highlight_and_a_cast_shadow() {
        let dirs = ring_lights();
        let normal = DVec3::new(-0.15, 0.1, 1.0).normalize();
        let all: Vec<usize> = (0..dirs.len()).collect();
        // A highlight several times the diffuse level under light 3; a cast shadow under light 8.
        for (light, value) in [(3, 1.8f32), (8, 0.0)] {
            let mut r = lambert(normal, [0.5, 0.5, 0.5], &dirs);
            for c in 0..3 {
                r[light * 3 + c] = value;
            }
            let fit = fit_pixel(&r, &dirs).unwrap();
            let err = fit.normal.angle_between(normal).to_degrees();
            assert!(
                err < 1e-3,
                "light {light}: the outlier rule should drop it: {err} deg"
            );
            assert_eq!(fit.lights_used, 11);
            // Without the rule the same data is degrees off.
            let values: Vec<f64> = (0..dirs.len()).map(|l| r[l * 3] as f64).collect();
            let naive = solve(&values, &dirs, &all).unwrap();
            assert!(naive.angle_between(normal).to_degrees() > 1.0);
        }
    }

    #[test]
    fn too_few_usable_lights_is_no_fit() {
        let dirs = &ring_lights()[..2];
        assert!(fit_pixel(&lambert(DVec3::Z, [0.5; 3], dirs), dirs).is_none());
    }
}
