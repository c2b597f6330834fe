//! A white calibration board (a flat, ideally diffuse target of known reflectance, such as
//! a PTFE tile) laid in the painting's plane z = 0, as the paintings paper's §5.1 does to
//! measure each light's per-pixel irradiance. It hides the painting, casts no shadows and
//! has no gloss, so its radiance is reflectance / pi times the true irradiance.

use rayon::prelude::*;

use crate::camera::{Lighting, Pinhole, PointLight, RadianceImage};

/// Render the board under `lights` (of the `lighting`'s character, room light included)
/// as `camera` sees it.
pub fn render_white_board(
    camera: &Pinhole,
    lights: &[PointLight],
    lighting: &Lighting,
    reflectance: f64,
) -> RadianceImage {
    let lights: Vec<PointLight> = lights
        .iter()
        .flat_map(|l| lighting.samples(l.position, l.intensity))
        .collect();
    let w = camera.width as usize;
    let mut img = RadianceImage::zeros(camera.width, camera.height);
    img.data
        .par_chunks_mut(w * 3)
        .enumerate()
        .for_each(|(j, row)| {
            for (i, px) in row.chunks_exact_mut(3).enumerate() {
                let (origin, dir) = camera.ray(i as f64 + 0.5, j as f64 + 0.5);
                if dir.z >= 0.0 {
                    continue;
                }
                let point = origin + dir * (-origin.z / dir.z);
                let irradiance: f64 = lights
                    .iter()
                    .map(|light| {
                        let to_light = light.position - point;
                        let d2 = to_light.length_squared();
                        let cos = (to_light.z / d2.sqrt()).max(0.0);
                        light.intensity * cos / d2
                    })
                    .sum();
                for (c, v) in px.iter_mut().enumerate() {
                    let e = irradiance * lighting.spectrum[c] + lighting.ambient[c];
                    *v = (reflectance / std::f64::consts::PI * e) as f32;
                }
            }
        });
    img
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn board_radiance_is_reflectance_over_pi_times_irradiance() {
        let camera = Pinhole::nadir(32, 24, 100.0, 0.5);
        let light = PointLight {
            position: DVec3::new(0.0, 0.0, 0.4),
            intensity: 2.0,
        };
        let img = render_white_board(&camera, &[light], &Lighting::NEUTRAL, 0.9);
        // The centre pixel sees the point under the light (to within half a pixel).
        let centre = img.pixel(16, 12)[1] as f64;
        let expected = 0.9 / std::f64::consts::PI * 2.0 / 0.16;
        assert!(
            (centre / expected - 1.0).abs() < 1e-3,
            "{centre} vs {expected}"
        );
        // Off-centre pixels receive less (distance and angle).
        assert!((img.pixel(0, 0)[1] as f64) < centre);
    }
}
