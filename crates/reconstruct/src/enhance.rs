//! The enhancement modes conservators use in RTIViewer, on the fitted maps: plain
//! scalar references for the daemon's `/relight?mode=...` render and for the web
//! viewer's shader (`src/daemon/web/viewer.js`), which renders the same math.
//!
//! Every mode shades each pixel under one light, as [`crate::relight::render`] does (the
//! pixel's surface point, its light direction l and irradiance E, the view direction v
//! toward the camera), and gives radiance p_c E / pi for a reflectance p_c per channel:
//!
//! - [`Mode::Plain`]: the fitted model, p_c = d t_c + s ([`crate::model::terms`]).
//! - [`Mode::Specular`], specular enhancement: a grey Blinn–Phong surface on the fitted
//!   normals, p_c = (n·l) (kd t_c + ks (n·h)^exponent), h the half vector of l and v. With
//!   `kd = 0` (the default) the albedo's colour is gone and only the narrow lobe shows
//!   the surface's shape. RTIViewer's own (`SpecularEnhancement`) is
//!   (kd rgb + ks (n·h)^exp) lum, with `lum` the PTM's luminance under the light and h
//!   halfway to a view straight down; its "Diffuse color", "Specularity" and "Highlight
//!   size" are our `kd`, `ks` and `exponent` (its defaults 0.4, 0.7, 75 of 1..150; ours
//!   take kd 0 so no colour is left). Ours has the fitted Lambertian n·l where RTIViewer
//!   has the PTM's luminance, and the view from each pixel to the camera.
//! - [`Mode::DiffuseGain`], RTIViewer's "Diffuse gain" (Malzbender et al., *Polynomial
//!   texture maps*, 2001, §5.2): it scales the curvature of each pixel's biquadratic
//!   reflectance function by the gain g while keeping its maximum (at the normal's
//!   direction) where it is and as bright, which is L'(l) = L(n) + g (L(l) - L(n)). Ours
//!   is exactly that on the fitted Lambertian response L(l) = t_c (n·l):
//!   p_c = t_c max(0, 1 - g (1 - n·l)) (no specular lobe: the diffuse response only).
//!   Near the normal 1 - n·l ≈ θ²/2, so the angle θ between light and normal acts as if
//!   multiplied by √g: the light's fall-off over the surface's relief is exaggerated,
//!   and a pixel lit head-on keeps its albedo. Gain 1 is the Lambertian render;
//!   RTIViewer's range is 1..10, default 2, as ours.
//! - [`Mode::Unsharp`], normal unsharp masking: the normal map n minus its blur n̄ (a
//!   Gaussian of σ = `radius` pixels, over the fitted pixels only, see [`blur_normals`]),
//!   scaled by `gain` and added back, n' = normalize(n + gain (n - n̄)), then shaded with
//!   the fitted model as the plain mode. RTIViewer's `NormalEnhancement` does the same
//!   with five passes of a 5 x 5 box (about a Gaussian of σ = 3.2 px) and its gain of
//!   0.01..4 (default 1), shading a Lambertian with an ambient term; ours keeps the fitted
//!   model, so gain 0 (or a smooth normal map) is the plain render.
//! - [`Mode::Raking`], a raking-light preset: the light at `elevation_deg` above the
//!   surface plane (the viewer's distance from the centre, [`raking_light`]), at the
//!   azimuth the viewer gives, with exposure that follows the light: the plain render
//!   multiplied by 1 / cos θ, θ the light's incidence on the surface plane at the centre
//!   ([`raking_exposure`]). A flat surface at the centre then renders at the level it has
//!   under the same light straight above (so a flat surface of the median albedo stays
//!   at its overhead level whatever the elevation), and what changes with the elevation
//!   is the relief's shading and shadowing of itself.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use super::model::{Model, terms};
use super::relight::incidence;
use super::{Maps, StackGeometry};
use reflectd_core::geometry::surface_points;
use reflectd_core::image::Image;
use reflectd_core::store::manifest::LightSpec;

/// A rendering mode and its parameters (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    Plain,
    Specular {
        kd: f64,
        ks: f64,
        exponent: f64,
    },
    DiffuseGain {
        gain: f64,
    },
    Unsharp {
        gain: f64,
        radius: f64,
    },
    Raking {
        azimuth_deg: f64,
        elevation_deg: f64,
    },
}

/// One parameter of a mode: its name in the API, its range and default.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Param {
    pub name: &'static str,
    pub min: f64,
    pub max: f64,
    pub default: f64,
    pub what: &'static str,
}

/// Specular enhancement: the albedo's colour mixed in (RTIViewer's "Diffuse color").
pub const KD: Param = Param {
    name: "kd",
    min: 0.0,
    max: 1.0,
    default: 0.0,
    what: "the albedo's share (0: a grey surface)",
};
/// Specular enhancement: the lobe's strength (RTIViewer's "Specularity").
pub const KS: Param = Param {
    name: "ks",
    min: 0.0,
    max: 1.0,
    default: 0.7,
    what: "the lobe's strength",
};
/// Specular enhancement: the Blinn–Phong exponent (RTIViewer's "Highlight size").
pub const EXPONENT: Param = Param {
    name: "exponent",
    min: 1.0,
    max: 500.0,
    default: 75.0,
    what: "the lobe's Blinn-Phong exponent (higher: narrower)",
};
/// Diffuse gain: the curvature's gain.
pub const DIFFUSE_GAIN: Param = Param {
    name: "gain",
    min: 1.0,
    max: 10.0,
    default: 2.0,
    what: "the diffuse response's curvature gain (1: Lambertian)",
};
/// Normal unsharp masking: the gain on the normals' detail.
pub const UNSHARP_GAIN: Param = Param {
    name: "gain",
    min: 0.0,
    max: 10.0,
    default: 1.0,
    what: "the gain on the normals less their blur (0: the plain render)",
};
/// Normal unsharp masking: the blur's σ, pixels.
pub const RADIUS: Param = Param {
    name: "radius",
    min: 0.5,
    max: 16.0,
    default: 3.0,
    what: "the blur's Gaussian sigma in pixels",
};
/// Raking light: the light's elevation above the surface plane, degrees.
pub const ELEVATION: Param = Param {
    name: "elevation",
    min: 1.0,
    max: 45.0,
    default: 12.0,
    what: "the light's elevation above the surface plane in degrees",
};
/// Raking light: the light's azimuth round the surface normal, degrees (0: to the
/// image's right, 90: up it).
pub const AZIMUTH: Param = Param {
    name: "azimuth",
    min: -360.0,
    max: 360.0,
    default: 0.0,
    what: "the light's azimuth in degrees, 0 to the image's right, 90 up it",
};

/// The modes by their API names, with the parameters each takes.
pub const MODES: [(&str, &[Param]); 5] = [
    ("plain", &[]),
    ("specular", &[KD, KS, EXPONENT]),
    ("diffuse-gain", &[DIFFUSE_GAIN]),
    ("unsharp", &[UNSHARP_GAIN, RADIUS]),
    ("raking", &[ELEVATION, AZIMUTH]),
];

/// A mode or parameter the API was given that cannot be rendered, saying what to give.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnhanceError {
    #[error("mode {0:?} is not a rendering mode: give one of {modes}", modes = mode_names())]
    UnknownMode(String),
    #[error("{param} is not a parameter of mode={mode}: it takes {takes}")]
    NotThisMode {
        param: String,
        mode: &'static str,
        takes: String,
    },
    #[error("{param} = {value} is outside {min}..={max} ({what}): give a value in that range")]
    OutOfRange {
        param: &'static str,
        value: f64,
        min: f64,
        max: f64,
        what: &'static str,
    },
}

fn mode_names() -> String {
    MODES.map(|(name, _)| name).join(", ")
}

impl Mode {
    /// The mode's API name.
    pub fn name(&self) -> &'static str {
        match self {
            Mode::Plain => "plain",
            Mode::Specular { .. } => "specular",
            Mode::DiffuseGain { .. } => "diffuse-gain",
            Mode::Unsharp { .. } => "unsharp",
            Mode::Raking { .. } => "raking",
        }
    }

    /// The mode called `name` with the parameters `given` (name, value; others take
    /// their defaults), each checked against its range; a parameter the mode does not
    /// take is refused.
    pub fn from_params(name: &str, given: &[(&str, f64)]) -> Result<Mode, EnhanceError> {
        let (mode, params) = MODES
            .iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| EnhanceError::UnknownMode(name.to_string()))?;
        for (param, _) in given {
            if !params.iter().any(|p| p.name == *param) {
                let takes = if params.is_empty() {
                    "no parameters".to_string()
                } else {
                    params.iter().map(|p| p.name).collect::<Vec<_>>().join(", ")
                };
                return Err(EnhanceError::NotThisMode {
                    param: param.to_string(),
                    mode,
                    takes,
                });
            }
        }
        let value = |p: Param| -> Result<f64, EnhanceError> {
            let v = given
                .iter()
                .find(|(n, _)| *n == p.name)
                .map_or(p.default, |(_, v)| *v);
            if !(v.is_finite() && (p.min..=p.max).contains(&v)) {
                return Err(EnhanceError::OutOfRange {
                    param: p.name,
                    value: v,
                    min: p.min,
                    max: p.max,
                    what: p.what,
                });
            }
            Ok(v)
        };
        Ok(match *mode {
            "plain" => Mode::Plain,
            "specular" => Mode::Specular {
                kd: value(KD)?,
                ks: value(KS)?,
                exponent: value(EXPONENT)?,
            },
            "diffuse-gain" => Mode::DiffuseGain {
                gain: value(DIFFUSE_GAIN)?,
            },
            "unsharp" => Mode::Unsharp {
                gain: value(UNSHARP_GAIN)?,
                radius: value(RADIUS)?,
            },
            _ => Mode::Raking {
                elevation_deg: value(ELEVATION)?,
                azimuth_deg: value(AZIMUTH)?,
            },
        })
    }
}

/// Where the surface plane meets the camera's optical axis: the centre the viewer's
/// lights are placed around.
pub fn centre(geometry: &StackGeometry) -> DVec3 {
    let camera = &geometry.camera;
    camera
        .basis()
        .and_then(|basis| {
            let k = &camera.intrinsics;
            let ray = camera.ray_direction(&basis, k.cx, k.cy);
            geometry.surface.intersect(camera.pose.position, ray)
        })
        .unwrap_or(geometry.surface.point)
}

/// The stack's lights' mean distance from `centre` (the camera's, for a stack of
/// directional lights): how far the viewer puts its light.
pub fn light_distance(geometry: &StackGeometry, centre: DVec3) -> f64 {
    let distances: Vec<f64> = geometry
        .lights
        .iter()
        .filter_map(|l| match l {
            LightSpec::Point { position, .. } => Some((*position - centre).length()),
            _ => None,
        })
        .collect();
    if distances.is_empty() {
        (geometry.camera.pose.position - centre).length()
    } else {
        distances.iter().sum::<f64>() / distances.len() as f64
    }
}

/// The surface's own axes, as the viewer drags its light in them: (normal, right, up),
/// right = normalize(y × n) (the image's right for a surface facing the camera), up =
/// n × right.
pub fn surface_axes(geometry: &StackGeometry) -> (DVec3, DVec3, DVec3) {
    let n = geometry.surface.normal.normalize_or_zero();
    let right = DVec3::Y.cross(n).normalize_or_zero();
    (n, right, n.cross(right))
}

/// The raking preset's light: a point `elevation_deg` above the surface plane at
/// `azimuth_deg` round its normal (0: toward the image's right, 90: up it), at the
/// viewer's distance from the centre ([`light_distance`]).
pub fn raking_light(geometry: &StackGeometry, azimuth_deg: f64, elevation_deg: f64) -> DVec3 {
    let c = centre(geometry);
    let (n, right, up) = surface_axes(geometry);
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    let dir = (right * az.cos() + up * az.sin()) * el.cos() + n * el.sin();
    c + dir * light_distance(geometry, c)
}

/// The smallest cosine of incidence the raking exposure divides by: sin 1°, the
/// preset's lowest elevation.
const MIN_INCIDENCE_COS: f64 = 0.017_452_406_437_283_51;

/// The raking mode's exposure for `light`: 1 / cos θ, θ the light's incidence on the
/// surface plane at the centre (at most 1 / sin 1°).
pub fn raking_exposure(geometry: &StackGeometry, light: &LightSpec) -> f64 {
    let c = centre(geometry);
    let (n, _, _) = surface_axes(geometry);
    let l = match *light {
        LightSpec::Point { position, .. } => (position - c).normalize_or_zero(),
        LightSpec::Directional { direction, .. } => direction.normalize_or_zero(),
    };
    1.0 / n.dot(l).max(MIN_INCIDENCE_COS)
}

/// The half-width of the blur's kernel for σ = `radius`: ⌈3σ⌉ pixels.
pub fn blur_reach(radius: f64) -> usize {
    (3.0 * radius).ceil() as usize
}

/// The normal map blurred by a Gaussian of σ = `radius` pixels (weights
/// exp(-k² / 2σ²) for |k| ≤ ⌈3σ⌉, rows then columns), over fitted pixels only: each
/// pixel's blur is the weighted sum of the valid normals in reach divided by the sum of
/// their weights, then normalised (the pixel's own normal where that is zero). Invalid
/// pixels get zero. Input normals are normalised first.
pub fn blur_normals(maps: &Maps, radius: f64) -> Vec<DVec3> {
    let (w, h) = (maps.width as usize, maps.height as usize);
    let reach = blur_reach(radius) as isize;
    let weights: Vec<f64> = (-reach..=reach)
        .map(|k| (-((k * k) as f64) / (2.0 * radius * radius)).exp())
        .collect();
    let normal = |pixel: usize| -> DVec3 {
        if maps.valid[pixel] {
            Vec3::from(maps.normal[pixel])
                .as_dvec3()
                .normalize_or_zero()
        } else {
            DVec3::ZERO
        }
    };
    // Rows: (weighted sum of normals, sum of weights) per pixel.
    let mut across = vec![(DVec3::ZERO, 0.0); w * h];
    across
        .par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(row, out)| {
            for (col, o) in out.iter_mut().enumerate() {
                for (k, weight) in (-reach..=reach).zip(&weights) {
                    let c = col as isize + k;
                    if c < 0 || c >= w as isize {
                        continue;
                    }
                    let pixel = row * w + c as usize;
                    if maps.valid[pixel] {
                        o.0 += normal(pixel) * *weight;
                        o.1 += *weight;
                    }
                }
            }
        });
    let mut blurred = vec![DVec3::ZERO; w * h];
    blurred
        .par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(row, out)| {
            for (col, o) in out.iter_mut().enumerate() {
                let pixel = row * w + col;
                if !maps.valid[pixel] {
                    continue;
                }
                let (mut sum, mut total) = (DVec3::ZERO, 0.0);
                for (k, weight) in (-reach..=reach).zip(&weights) {
                    let r = row as isize + k;
                    if r < 0 || r >= h as isize {
                        continue;
                    }
                    let (s, t) = across[r as usize * w + col];
                    sum += s * *weight;
                    total += t * *weight;
                }
                let mean = if total > 0.0 {
                    sum / total
                } else {
                    DVec3::ZERO
                };
                *o = if mean.length_squared() > 0.0 {
                    mean.normalize()
                } else {
                    normal(pixel)
                };
            }
        });
    blurred
}

/// The unsharp-masked normal map: n' = normalize(n + gain (n - n̄)), n̄ the
/// [`blur_normals`] of σ = `radius` (zero where a pixel has no fit).
pub fn unsharp_normals(maps: &Maps, radius: f64, gain: f64) -> Vec<DVec3> {
    let blurred = blur_normals(maps, radius);
    (0..blurred.len())
        .into_par_iter()
        .map(|pixel| {
            if !maps.valid[pixel] {
                return DVec3::ZERO;
            }
            let n = Vec3::from(maps.normal[pixel])
                .as_dvec3()
                .normalize_or_zero();
            (n + (n - blurred[pixel]) * gain).normalize_or_zero()
        })
        .collect()
}

/// Radiance (linear RGB, the stack's units) of the maps under `light` in `mode`, as the
/// camera of `geometry` sees them; zero where a pixel has no fit. [`Mode::Plain`] is
/// [`crate::relight::render`]. For [`Mode::Raking`] `light` is the light (the preset's
/// is [`raking_light`]) and the exposure follows it ([`raking_exposure`]).
pub fn render(
    geometry: &StackGeometry,
    maps: &Maps,
    model: Model,
    light: &LightSpec,
    mode: &Mode,
) -> Image {
    let points = surface_points(&geometry.camera, &geometry.surface).unwrap_or_default();
    let camera = geometry.camera.pose.position;
    let sharpened = match *mode {
        Mode::Unsharp { gain, radius } => Some(unsharp_normals(maps, radius, gain)),
        _ => None,
    };
    let exposure = match mode {
        Mode::Raking { .. } => raking_exposure(geometry, light),
        _ => 1.0,
    };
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
            let n = match &sharpened {
                Some(s) => s[pixel],
                None => Vec3::from(maps.normal[pixel]).as_dvec3().normalize(),
            };
            let (f0, sigma) = match maps.specular() {
                Some((f0, r)) => (f0[pixel] as f64, r[pixel] as f64),
                None => (0.0, 1.0),
            };
            let (l, irradiance) = incidence(light, *x);
            let v = (camera - *x).normalize();
            let albedo = maps.albedo[pixel].map(f64::from);
            let p = reflectance(mode, model, n, l, v, f0, sigma, albedo);
            for (value, p) in out.iter_mut().zip(p) {
                *value = (p * irradiance / std::f64::consts::PI * exposure) as f32;
            }
        });
    image
}

/// One pixel's reflectance p_c in `mode` (the module doc's formulas).
#[allow(clippy::too_many_arguments)]
fn reflectance(
    mode: &Mode,
    model: Model,
    n: DVec3,
    l: DVec3,
    v: DVec3,
    f0: f64,
    sigma: f64,
    albedo: [f64; 3],
) -> [f64; 3] {
    match *mode {
        Mode::Plain | Mode::Unsharp { .. } | Mode::Raking { .. } => {
            let t = terms(model, n, l, v, f0, sigma);
            albedo.map(|a| t.diffuse * a + t.specular)
        }
        Mode::Specular { kd, ks, exponent } => {
            let (cos_l, cos_v) = (n.dot(l), n.dot(v));
            if cos_l <= 0.0 || cos_v <= 0.0 {
                return [0.0; 3];
            }
            let cos_h = n.dot((l + v).normalize()).clamp(0.0, 1.0);
            let lobe = ks * cos_h.powf(exponent);
            albedo.map(|a| cos_l * (kd * a + lobe))
        }
        Mode::DiffuseGain { gain } => {
            let (cos_l, cos_v) = (n.dot(l), n.dot(v));
            if cos_l <= 0.0 || cos_v <= 0.0 {
                return [0.0; 3];
            }
            let shading = (1.0 - gain * (1.0 - cos_l)).max(0.0);
            albedo.map(|a| a * shading)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Channel, F0, ROUGHNESS};
    use reflectd_core::geometry::{CameraModel, Intrinsics, Plane, Pose};

    const W: u32 = 41;
    const H: u32 = 31;

    /// A camera 1 m above the plane z = 0 looking straight down (image up along +y),
    /// 1 mm pixels at the centre, and one point light 0.5 m away.
    fn geometry() -> StackGeometry {
        geometry_at(1000.0)
    }

    /// The same with focal length `fx` pixels (pixels of 1 / fx m at the centre).
    fn geometry_at(fx: f64) -> StackGeometry {
        StackGeometry {
            camera: CameraModel {
                width: W,
                height: H,
                intrinsics: Intrinsics {
                    fx,
                    fy: fx,
                    cx: W as f64 / 2.0,
                    cy: H as f64 / 2.0,
                },
                pose: Pose {
                    position: DVec3::new(0.0, 0.0, 1.0),
                    look_at: DVec3::ZERO,
                    up: DVec3::Y,
                },
            },
            surface: Plane {
                point: DVec3::ZERO,
                normal: DVec3::Z,
            },
            lights: vec![LightSpec::Point {
                position: DVec3::new(0.3, 0.0, 0.4),
                intensity: Some(2.0),
            }],
            white_reflectance: None,
        }
    }

    /// Maps of a flat surface (normal `normal` everywhere) with a coloured albedo.
    fn flat(normal: [f32; 3], specular: bool) -> Maps {
        let n = (W * H) as usize;
        let mut maps = Maps::empty(W, H);
        maps.normal = vec![normal; n];
        maps.albedo = vec![[0.6, 0.3, 0.1]; n];
        maps.residual = vec![0.0; n];
        maps.lights_used = vec![16; n];
        maps.valid = vec![true; n];
        if specular {
            maps.channels = vec![
                Channel {
                    name: F0.into(),
                    values: vec![0.04; n],
                },
                Channel {
                    name: ROUGHNESS.into(),
                    values: vec![0.3; n],
                },
            ];
        }
        maps
    }

    /// Maps with a bump: normals tilted by a smooth ridge along x in the middle rows.
    fn ridged() -> Maps {
        let mut maps = flat([0.0, 0.0, 1.0], true);
        for row in 0..H as usize {
            for col in 0..W as usize {
                let t = (col as f64 - 20.0) / 3.0;
                let slope = 0.3 * t * (-t * t).exp();
                let n = DVec3::new(slope, 0.0, 1.0).normalize();
                maps.normal[row * W as usize + col] = n.as_vec3().to_array();
            }
        }
        maps.valid[0] = false;
        maps
    }

    fn luminance(image: &Image, pixel: usize) -> f64 {
        let p = &image.data[pixel * 3..pixel * 3 + 3];
        (p[0] + p[1] + p[2]) as f64 / 3.0
    }

    #[test]
    fn plain_is_the_relight_render() {
        let g = geometry();
        let maps = ridged();
        let light = g.lights[0];
        for model in [Model::Paper, Model::Microfacet] {
            let plain = render(&g, &maps, model, &light, &Mode::Plain);
            let reference = crate::relight::render(&g, &maps, model, &light);
            assert_eq!(plain.data, reference.data);
        }
    }

    #[test]
    fn specular_enhancement_of_a_flat_plane_peaks_at_the_mirror_pixel_and_is_grey() {
        // 10 mm pixels, so the lobe's fall-off shows within the frame.
        let g = geometry_at(100.0);
        let maps = flat([0.0, 0.0, 1.0], true);
        // A directional light (E / pi = 1) whose mirror direction from the plane meets
        // the camera (0, 0, 1) at (l_x, l_y) / l_z = (133.3, 66.7) mm: pixel column
        // 20.5 + 13.33 = 33.8, row 15.5 - 6.67 = 8.8, so the nearest pixel centre is
        // (33, 8).
        let l = DVec3::new(0.4 / 3.0, 0.2 / 3.0, 1.0).normalize();
        let light = LightSpec::Directional {
            direction: l,
            intensity: Some(std::f64::consts::PI),
        };
        let mode = Mode::from_params("specular", &[]).unwrap();
        assert_eq!(
            mode,
            Mode::Specular {
                kd: 0.0,
                ks: 0.7,
                exponent: 75.0
            }
        );
        let image = render(&g, &maps, Model::Paper, &light, &mode);
        let brightest = (0..(W * H) as usize)
            .max_by(|a, b| luminance(&image, *a).total_cmp(&luminance(&image, *b)))
            .unwrap();
        let (col, row) = (brightest % W as usize, brightest / W as usize);
        assert_eq!((col, row), (33, 8), "the peak is at pixel ({col}, {row})");
        // Grey: the albedo's colour (0.6, 0.3, 0.1) is gone.
        for p in image.data.chunks(3) {
            assert!(p[0] == p[1] && p[1] == p[2], "{p:?}");
        }
        // The peak is ks (n.l) with the half vector on the normal: 0.7, less the lobe's
        // fall-off over the pixel centre's 4.7 mm from the mirror point.
        let peak = luminance(&image, brightest) / l.z;
        assert!(
            (peak - 0.7).abs() < 0.01,
            "the peak's reflectance is {peak}"
        );
        // A higher exponent narrows the lobe as (n.h)^exponent: 10 pixels to the left,
        // the share of the peak at exponent 300 is the share at 75 to the 4th.
        let share = |exponent: f64| {
            let mode = Mode::Specular {
                kd: 0.0,
                ks: 0.7,
                exponent,
            };
            let image = render(&g, &maps, Model::Paper, &light, &mode);
            luminance(&image, brightest - 10) / luminance(&image, brightest)
        };
        let (s75, s300) = (share(75.0), share(300.0));
        assert!(
            s75 < 0.95 && (s300 - s75.powi(4)).abs() < 1e-4,
            "{s75} {s300}"
        );
        // kd mixes the colour back in.
        let coloured = render(
            &g,
            &maps,
            Model::Paper,
            &light,
            &Mode::Specular {
                kd: 1.0,
                ks: 0.0,
                exponent: 75.0,
            },
        );
        let p = &coloured.data[brightest * 3..brightest * 3 + 3];
        assert!((p[0] / p[1] - 2.0).abs() < 1e-5 && (p[1] / p[2] - 3.0).abs() < 1e-5);
    }

    #[test]
    fn diffuse_gain_scales_the_fall_off_from_the_normal() {
        let g = geometry();
        let maps = flat([0.0, 0.0, 1.0], false);
        // A directional light 30 deg from the normal: n.l = 0.866.
        let tilt = 30f64.to_radians();
        let light = LightSpec::Directional {
            direction: DVec3::new(tilt.sin(), 0.0, tilt.cos()),
            intensity: Some(std::f64::consts::PI),
        };
        let level = |gain: f64| {
            let image = render(&g, &maps, Model::Paper, &light, &Mode::DiffuseGain { gain });
            image.data[(15 * W as usize + 20) * 3] as f64 / 0.6
        };
        // Gain 1 is Lambert's n.l; gain 2: 1 - 2 (1 - 0.866) = 0.732; gain 10: none.
        assert!((level(1.0) - 0.866_025).abs() < 1e-5, "{}", level(1.0));
        assert!((level(2.0) - 0.732_051).abs() < 1e-5, "{}", level(2.0));
        assert_eq!(level(10.0), 0.0);
        // Lit head-on, a pixel keeps its albedo whatever the gain.
        let above = LightSpec::Directional {
            direction: DVec3::Z,
            intensity: Some(std::f64::consts::PI),
        };
        let image = render(
            &g,
            &maps,
            Model::Paper,
            &above,
            &Mode::DiffuseGain { gain: 5.0 },
        );
        assert!((image.data[0] - 0.6).abs() < 1e-6, "{}", image.data[0]);
    }

    #[test]
    fn unsharp_masking_of_a_constant_normal_map_is_a_no_op() {
        let g = geometry();
        let tilted = DVec3::new(0.2, -0.1, 1.0).normalize().as_vec3().to_array();
        let maps = flat(tilted, true);
        for (radius, gain) in [(0.5, 1.0), (3.0, 4.0), (16.0, 10.0)] {
            let sharp = unsharp_normals(&maps, radius, gain);
            for n in &sharp {
                assert!((*n - Vec3::from(tilted).as_dvec3()).length() < 1e-6, "{n}");
            }
        }
        let light = g.lights[0];
        let plain = render(&g, &maps, Model::Paper, &light, &Mode::Plain);
        let unsharp = render(
            &g,
            &maps,
            Model::Paper,
            &light,
            &Mode::Unsharp {
                gain: 3.0,
                radius: 2.0,
            },
        );
        let worst = plain
            .data
            .iter()
            .zip(&unsharp.data)
            .map(|(a, b)| ((a - b) / a.max(1e-12)).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "relative difference {worst}");
    }

    #[test]
    fn unsharp_masking_exaggerates_a_ridge_and_gain_zero_is_plain() {
        let g = geometry();
        let maps = ridged();
        let tilt = |normals: &[DVec3]| {
            // The ridge's steepest slope, on row 15: col 20 - 3/sqrt(2).
            let n = normals[15 * W as usize + 18];
            n.x.atan2(n.z).to_degrees()
        };
        let before: Vec<DVec3> = maps
            .normal
            .iter()
            .map(|n| Vec3::from(*n).as_dvec3())
            .collect();
        let after = unsharp_normals(&maps, 3.0, 2.0);
        let (t0, t1) = (tilt(&before), tilt(&after));
        assert!(t0.abs() > 5.0 && t1.abs() > t0.abs() * 1.5, "{t0} -> {t1}");
        // The invalid pixel stays out of it.
        assert_eq!(after[0], DVec3::ZERO);
        let light = g.lights[0];
        let plain = render(&g, &maps, Model::Paper, &light, &Mode::Plain);
        let zero = render(
            &g,
            &maps,
            Model::Paper,
            &light,
            &Mode::Unsharp {
                gain: 0.0,
                radius: 3.0,
            },
        );
        for (a, b) in plain.data.iter().zip(&zero.data) {
            assert!((a - b).abs() <= 1e-6 * a.abs(), "{a} {b}");
        }
    }

    #[test]
    fn the_blur_of_a_step_is_its_gaussian_average_over_valid_pixels() {
        // Left half tilted one way, right half the other: the blurred x component at
        // the step's edge is the weighted mean of the two, 0 in the middle.
        let mut maps = flat([0.0, 0.0, 1.0], false);
        let a = DVec3::new(0.3, 0.0, 1.0).normalize();
        let b = DVec3::new(-0.3, 0.0, 1.0).normalize();
        for row in 0..H as usize {
            for col in 0..W as usize {
                let n = if col < 20 {
                    a
                } else if col > 20 {
                    b
                } else {
                    DVec3::Z
                };
                maps.normal[row * W as usize + col] = n.as_vec3().to_array();
            }
        }
        let blurred = blur_normals(&maps, 2.0);
        let middle = blurred[15 * W as usize + 20];
        assert!(middle.x.abs() < 1e-9 && (middle.length() - 1.0).abs() < 1e-12);
        // Far from the step (more than 3 sigma) the blur is the normal itself.
        let far = blurred[15 * W as usize + 5];
        assert!((far - a).length() < 1e-6, "{far}");
    }

    #[test]
    fn raking_exposure_keeps_a_flat_plane_s_level_from_5_to_30_degrees() {
        let g = geometry();
        let maps = flat([0.0, 0.0, 1.0], false);
        let c = centre(&g);
        assert!(c.length() < 1e-12, "{c}");
        let level = |elevation: f64, exposed: bool| {
            let position = raking_light(&g, 30.0, elevation);
            // 0.5 m away (the stack's light), at the elevation asked.
            assert!((position.length() - 0.5).abs() < 1e-12);
            assert!((position.z / 0.5 - elevation.to_radians().sin()).abs() < 1e-12);
            let light = LightSpec::Point {
                position,
                intensity: Some(2.0),
            };
            let mode = if exposed {
                Mode::Raking {
                    azimuth_deg: 30.0,
                    elevation_deg: elevation,
                }
            } else {
                Mode::Plain
            };
            let image = render(&g, &maps, Model::Paper, &light, &mode);
            // The four pixels round the centre.
            let w = W as usize;
            let centre_pixels = [15 * w + 20, 15 * w + 21, 16 * w + 20, 16 * w + 21];
            centre_pixels
                .iter()
                .map(|p| image.data[p * 3] as f64)
                .sum::<f64>()
                / 4.0
        };
        // Lambertian, 0.6 albedo, 2 W/sr at 0.5 m: 0.6 * 8 / pi straight above.
        let overhead = 0.6 * 2.0 / 0.25 / std::f64::consts::PI;
        let mut worst: f64 = 0.0;
        for elevation in [5.0, 10.0, 12.0, 20.0, 30.0] {
            let ratio = level(elevation, true) / overhead;
            worst = worst.max((ratio - 1.0).abs());
        }
        assert!(
            worst < 0.01,
            "the raking level moves by {:.2} %",
            worst * 100.0
        );
        // Without the exposure it would fall with sin(elevation): 5.7 times from 30 to 5.
        let unexposed = level(30.0, false) / level(5.0, false);
        assert!(
            (unexposed - 0.5 / 5f64.to_radians().sin()).abs() < 0.05,
            "{unexposed}"
        );
    }

    #[test]
    fn modes_and_parameters_are_checked_with_what_to_fix() {
        assert_eq!(Mode::from_params("plain", &[]), Ok(Mode::Plain));
        assert_eq!(
            Mode::from_params("unsharp", &[("radius", 5.0)]),
            Ok(Mode::Unsharp {
                gain: 1.0,
                radius: 5.0
            })
        );
        assert_eq!(
            Mode::from_params("raking", &[]),
            Ok(Mode::Raking {
                azimuth_deg: 0.0,
                elevation_deg: 12.0
            })
        );
        let e = Mode::from_params("emboss", &[]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "mode \"emboss\" is not a rendering mode: give one of plain, specular, diffuse-gain, unsharp, raking"
        );
        let e = Mode::from_params("raking", &[("kd", 0.5)]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "kd is not a parameter of mode=raking: it takes elevation, azimuth"
        );
        let e = Mode::from_params("plain", &[("gain", 2.0)]).unwrap_err();
        assert!(e.to_string().ends_with("it takes no parameters"), "{e}");
        let e = Mode::from_params("diffuse-gain", &[("gain", 0.5)]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "gain = 0.5 is outside 1..=10 (the diffuse response's curvature gain (1: Lambertian)): give a value in that range"
        );
        assert!(matches!(
            Mode::from_params("specular", &[("exponent", f64::NAN)]),
            Err(EnhanceError::OutOfRange {
                param: "exponent",
                ..
            })
        ));
        for (name, _) in MODES {
            assert_eq!(Mode::from_params(name, &[]).unwrap().name(), name);
        }
    }
}
