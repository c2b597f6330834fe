//! Rendering fitted maps under a new light (the paintings paper's §5.2, Figs. 5 and 10):
//! per pixel, the fitted model's normalised response d t_c + s for that light, turned back
//! into radiance with the light's irradiance, L = p E / pi.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use super::model::{Model, terms};
use super::{Maps, StackGeometry};
use reflectd_core::geometry::surface_points;
use reflectd_core::image::Image;
use reflectd_core::store::manifest::LightSpec;

/// Radiance (linear RGB, the stack's units) of the maps under `light`, as the camera of
/// `geometry` sees them; zero where a pixel has no fit. Without F0 / roughness maps (a
/// photometric-stereo result) the surface is Lambertian.
pub fn render(geometry: &StackGeometry, maps: &Maps, model: Model, light: &LightSpec) -> Image {
    let points = surface_points(&geometry.camera, &geometry.surface).unwrap_or_default();
    let camera = geometry.camera.pose.position;
    let mut image = Image::new(maps.width, maps.height, 3);
    image
        .data
        .par_chunks_mut(3)
        .enumerate()
        .for_each(|(pixel, out)| {
            let Some(Some(x)) = points.get(pixel) else {
                return;
            };
            if !maps.valid[pixel] {
                return;
            }
            let n = Vec3::from(maps.normal[pixel]).as_dvec3().normalize();
            let (f0, sigma) = match maps.specular() {
                Some((f0, r)) => (f0[pixel] as f64, r[pixel] as f64),
                None => (0.0, 1.0),
            };
            let (l, irradiance) = incidence(light, *x);
            let v = (camera - *x).normalize();
            let t = terms(model, n, l, v, f0, sigma);
            for (value, albedo) in out.iter_mut().zip(maps.albedo[pixel]) {
                let p = t.diffuse * albedo as f64 + t.specular;
                *value = (p * irradiance / std::f64::consts::PI) as f32;
            }
        });
    image
}

/// Direction to the light from `x`, and the irradiance on a surface facing it.
pub(crate) fn incidence(light: &LightSpec, x: DVec3) -> (DVec3, f64) {
    match *light {
        LightSpec::Point {
            position,
            intensity,
        } => (
            (position - x).normalize(),
            intensity.unwrap_or(1.0) / (position - x).length_squared(),
        ),
        LightSpec::Directional {
            direction,
            intensity,
        } => (direction.normalize(), intensity.unwrap_or(1.0)),
    }
}
