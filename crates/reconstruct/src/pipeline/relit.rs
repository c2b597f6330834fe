//! A reconstructed stack under new lights: rendered here ([`relight_image`]), or handed
//! to the web page's viewer as textures its shader renders with the same model
//! ([`viewer_model`]).

use std::path::Path;

use glam::DVec3;
use serde::Serialize;

use super::PipelineError;
use crate::enhance::{self, Mode};
use crate::model::Model;
use crate::results::{REPORT_FILE, RESULTS_DIR, read_maps};
use crate::{Channel, F0, Maps, ROUGHNESS, StackGeometry, evaluate};
use reflectd_core::geometry::surface_points;
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{LightSpec, Stack};

/// The share of a render's values below white in its preview: the 99.5th percentile.
const WHITE_QUANTILE: f64 = 0.995;

/// A reconstructed stack's geometry, maps and the model its fit chose.
struct Relightable {
    geometry: StackGeometry,
    maps: Maps,
    model: Model,
    /// Whether the method mapped F0 and roughness per pixel (the fit), rather than one
    /// lobe for the whole sample (ward-bump) or none (photometric stereo).
    mapped_specular: bool,
}

impl Relightable {
    fn open(dir: &Path) -> Result<Relightable, PipelineError> {
        let stack = Stack::open(dir)?;
        let geometry = StackGeometry::from_manifest(&stack.manifest);
        let results = dir.join(RESULTS_DIR);
        let mut maps = read_maps(&results)?;
        let report: serde_json::Value = std::fs::read_to_string(results.join(REPORT_FILE))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        let mapped_specular = maps.specular().is_some();
        let lobe = &report["ward"]["lobe"];
        let model = match (lobe["rho_s"].as_f64(), lobe["alpha"].as_f64()) {
            // ward-bump's one lobe for the whole sample, as every pixel's.
            (Some(rho_s), Some(alpha)) if report["method"] == "ward-bump" => {
                let n = maps.normal.len();
                for (name, value) in [(F0, rho_s), (ROUGHNESS, alpha)] {
                    maps.channels.retain(|c| c.name != name);
                    maps.channels.push(Channel {
                        name: name.into(),
                        values: vec![value as f32; n],
                    });
                }
                Model::Ward
            }
            _ => match report["model"].as_str() {
                Some("microfacet") => Model::Microfacet,
                _ => Model::Paper,
            },
        };
        Ok(Relightable {
            geometry,
            maps,
            model,
            mapped_specular,
        })
    }

    /// The stack's own point lights' mean intensity (W/sr), so a render is exposed like
    /// its frames.
    fn mean_intensity(&self) -> Option<f64> {
        let known: Vec<f64> = self
            .geometry
            .lights
            .iter()
            .filter_map(|l| match l {
                LightSpec::Point { intensity, .. } => *intensity,
                _ => None,
            })
            .collect();
        (!known.is_empty()).then(|| known.iter().sum::<f64>() / known.len() as f64)
    }

    /// The light at `light` (a position, or with `directional` a direction toward it),
    /// refused where it is behind the surface.
    fn light(
        &self,
        light: DVec3,
        intensity: Option<f64>,
        directional: bool,
    ) -> Result<LightSpec, PipelineError> {
        if directional {
            if light.z <= 0.0 {
                return Err(PipelineError::BadLight(
                    "a directional light must come from in front of the surface (z > 0)".into(),
                ));
            }
            return Ok(LightSpec::Directional {
                direction: light,
                intensity,
            });
        }
        if self.geometry.surface.signed_distance(light) <= 0.0 {
            return Err(PipelineError::BadLight(
                "the light is behind the surface plane; give a position in front of it".into(),
            ));
        }
        Ok(LightSpec::Point {
            position: light,
            intensity: intensity.or(self.mean_intensity()),
        })
    }

    fn render(&self, light: &LightSpec) -> Image {
        crate::relight::render(&self.geometry, &self.maps, self.model, light)
    }

    /// Where the surface plane meets the camera's optical axis: the centre lights are
    /// placed around.
    fn centre(&self) -> DVec3 {
        enhance::centre(&self.geometry)
    }

    /// The stack's lights' mean distance from the centre (the camera's, for a stack of
    /// directional lights).
    fn light_distance(&self, centre: DVec3) -> f64 {
        enhance::light_distance(&self.geometry, centre)
    }
}

/// The stack's fitted maps rendered under `light` (a position, or with `directional` a
/// direction toward it), with the model the reconstruction chose.
pub fn relight_image(
    dir: &Path,
    light: DVec3,
    intensity: Option<f64>,
    directional: bool,
) -> Result<Image, PipelineError> {
    relight_mode(dir, Some((light, directional)), intensity, &Mode::Plain)
}

/// The stack's fitted maps rendered in `mode` ([`crate::enhance`]) under `light` (a
/// position, or with its flag a direction toward it); [`Mode::Raking`] places its own
/// light ([`enhance::raking_light`]) and takes none here.
pub fn relight_mode(
    dir: &Path,
    light: Option<(DVec3, bool)>,
    intensity: Option<f64>,
    mode: &Mode,
) -> Result<Image, PipelineError> {
    let r = Relightable::open(dir)?;
    let spec = match (mode, light) {
        (
            Mode::Raking {
                azimuth_deg,
                elevation_deg,
            },
            None,
        ) => r.light(
            enhance::raking_light(&r.geometry, *azimuth_deg, *elevation_deg),
            intensity,
            false,
        )?,
        (Mode::Raking { .. }, Some(_)) => {
            return Err(PipelineError::BadLight(
                "the raking mode places its own light: give its elevation and azimuth, not a light"
                    .into(),
            ));
        }
        (_, Some((light, directional))) => r.light(light, intensity, directional)?,
        (_, None) => {
            return Err(PipelineError::BadLight(format!(
                "mode {} needs a light: give its position (or direction)",
                mode.name()
            )));
        }
    };
    Ok(enhance::render(&r.geometry, &r.maps, r.model, &spec, mode))
}

/// The radiance a render's preview maps to white: its 99.5th percentile.
pub fn white_point(image: &Image) -> f32 {
    let mut values: Vec<f64> = image.data.iter().map(|v| *v as f64).collect();
    evaluate::quantile(&mut values, WHITE_QUANTILE).max(1e-12) as f32
}

/// What the viewer's shader needs besides the textures: the model and the scene.
#[derive(Clone, Debug, Serialize)]
pub struct ViewerHeader {
    /// Texture size: the maps taken every `step` pixels.
    pub width: u32,
    pub height: u32,
    pub step: u32,
    /// `paper` (Eq. 7) or `microfacet`: the model the fit chose; `ward` for ward-bump
    /// (its lobe's ρs and α in every pixel's F0 and roughness).
    pub model: &'static str,
    /// Whether the maps have F0 and roughness files (a fit; photometric stereo and
    /// ward-bump have not).
    pub specular: bool,
    /// World frame, metres.
    pub camera: [f64; 3],
    /// Where the optical axis meets the surface, and the surface's normal.
    pub centre: [f64; 3],
    pub surface_normal: [f64; 3],
    /// The stack's lights' mean distance from the centre, and their mean intensity.
    pub light_distance: f64,
    pub intensity: Option<f64>,
    /// The stack's point lights, to show where it was lit from.
    pub lights: Vec<[f64; 3]>,
    /// A light straight above the centre at `light_distance`, and the radiance its
    /// render maps to white (the 99.5th percentile, as `/relight` exposes it).
    pub default_light: [f64; 3],
    pub white: f32,
    /// The three RGBA f32 textures that follow, in order, each `width * height * 4`
    /// little-endian floats, rows from the top.
    pub textures: [&'static str; 3],
    /// The rendering modes ([`crate::enhance::MODES`]) with each parameter's range and
    /// default, as `/relight` takes them: the page builds its controls from these.
    pub modes: Vec<ViewerMode>,
}

/// A rendering mode as the viewer offers it.
#[derive(Clone, Debug, Serialize)]
pub struct ViewerMode {
    pub name: &'static str,
    pub params: &'static [enhance::Param],
}

/// A finished session's model for the viewer: a header and three RGBA f32 textures,
/// (surface point xyz, valid), (normal xyz, F0), (albedo rgb, roughness), each a
/// sample of every `step`-th pixel, where `step` keeps both sides within `max_side`.
pub struct ViewerModel {
    pub header: ViewerHeader,
    pub textures: Vec<f32>,
}

impl ViewerModel {
    /// The header (JSON, its length first as a little-endian u32, padded with spaces to
    /// four bytes) and then the textures.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut json = serde_json::to_vec(&self.header).expect("the header serialises");
        while (json.len() + 4) % 4 != 0 {
            json.push(b' ');
        }
        let mut bytes = Vec::with_capacity(4 + json.len() + self.textures.len() * 4);
        bytes.extend_from_slice(&(json.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&json);
        for v in &self.textures {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes
    }
}

pub fn viewer_model(dir: &Path, max_side: u32) -> Result<ViewerModel, PipelineError> {
    let r = Relightable::open(dir)?;
    let maps = &r.maps;
    let step = maps.width.max(maps.height).div_ceil(max_side.max(1)).max(1);
    let (width, height) = (maps.width.div_ceil(step), maps.height.div_ceil(step));
    let points = surface_points(&r.geometry.camera, &r.geometry.surface).unwrap_or_default();
    let texels = (width * height) as usize;
    let mut textures = vec![0f32; texels * 12];
    let (point_tex, rest) = textures.split_at_mut(texels * 4);
    let (normal_tex, albedo_tex) = rest.split_at_mut(texels * 4);
    for row in 0..height {
        for col in 0..width {
            let texel = (row * width + col) as usize * 4;
            let pixel = ((row * step) * maps.width + col * step) as usize;
            let Some(Some(x)) = points.get(pixel) else {
                continue;
            };
            if !maps.valid[pixel] {
                continue;
            }
            point_tex[texel..texel + 4].copy_from_slice(&[x.x as f32, x.y as f32, x.z as f32, 1.0]);
            // As `relight::render` takes them: a surface without both is Lambertian.
            let (f0, sigma) = match maps.specular() {
                Some((f0, r)) => (f0[pixel], r[pixel]),
                None => (0.0, 1.0),
            };
            let [nx, ny, nz] = maps.normal[pixel];
            normal_tex[texel..texel + 4].copy_from_slice(&[nx, ny, nz, f0]);
            let [ar, ag, ab] = maps.albedo[pixel];
            albedo_tex[texel..texel + 4].copy_from_slice(&[ar, ag, ab, sigma]);
        }
    }
    let centre = r.centre();
    let normal = r.geometry.surface.normal.normalize_or_zero();
    let light_distance = r.light_distance(centre);
    let default_light = centre + normal * light_distance;
    let white = white_point(&r.render(&r.light(default_light, None, false)?));
    let header = ViewerHeader {
        width,
        height,
        step,
        model: r.model.name(),
        specular: r.mapped_specular,
        camera: r.geometry.camera.pose.position.to_array(),
        centre: centre.to_array(),
        surface_normal: normal.to_array(),
        light_distance,
        intensity: r.mean_intensity(),
        lights: r
            .geometry
            .lights
            .iter()
            .filter_map(|l| match l {
                LightSpec::Point { position, .. } => Some(position.to_array()),
                _ => None,
            })
            .collect(),
        default_light: default_light.to_array(),
        white,
        textures: ["point_valid", "normal_f0", "albedo_roughness"],
        modes: enhance::MODES
            .iter()
            .map(|(name, params)| ViewerMode { name, params })
            .collect(),
    };
    Ok(ViewerModel { header, textures })
}
