//! Reconstruction: all of reflectd's numeric code, synchronous (rayon; this crate has no
//! async runtime), and the [`pipeline`] that runs it on a stack. The [`hdr`] merge turns
//! a bracket into one radiance frame. Frames are added to an
//! [`Accumulator`] as they arrive (each is normalised to the paper's sensor responses at
//! once), and the per-pixel fit runs when the last one lands.
//!
//! Methods: [`ps`] near-light photometric stereo with the paintings paper's §4.3 outlier
//! rule. [`evaluate`] compares maps with a simulated scene's ground truth.

pub mod bands;
pub mod correct;
pub mod enhance;
pub mod evaluate;
pub mod export;
pub mod fit;
pub mod hdr;
pub mod height;
pub mod kernel;
pub mod loo;
pub mod mesh;
pub mod methods;
pub mod model;
pub mod nelder_mead;
pub mod observation;
pub mod pipeline;
pub mod ps;
pub mod relight;
pub mod results;
pub mod sampling;
pub mod ward;

use glam::DVec3;
use rayon::prelude::*;

use reflectd_core::geometry::{CameraModel, Plane, SurfacePoints};
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{LightSpec, StackManifest};

/// What the fit needs to know about a stack: where the camera and lights are.
#[derive(Clone, Debug)]
pub struct StackGeometry {
    pub camera: CameraModel,
    pub surface: Plane,
    pub lights: Vec<LightSpec>,
    pub white_reflectance: Option<f64>,
}

impl StackGeometry {
    /// The size of one pixel on the surface plane at the image centre, metres (x, y).
    pub fn pixel_pitch(&self) -> (f64, f64) {
        let distance = self
            .surface
            .signed_distance(self.camera.pose.position)
            .abs();
        let k = &self.camera.intrinsics;
        (distance / k.fx, distance / k.fy)
    }

    pub fn from_manifest(m: &StackManifest) -> StackGeometry {
        StackGeometry {
            camera: m.camera,
            surface: m.surface,
            lights: m.frames.iter().map(|f| f.light).collect(),
            white_reflectance: m.white_reflectance,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReconstructError {
    #[error("the camera pose is degenerate; check camera.pose in the manifest")]
    BadCamera,
    #[error("frame {index} does not exist: the stack has {count} lights")]
    NoSuchLight { index: usize, count: usize },
    #[error("frame {index} is {found:?} but the camera is {expected:?}")]
    FrameSize {
        index: usize,
        expected: (u32, u32),
        found: (u32, u32),
    },
    #[error(
        "results/{map} is {found:?} but the camera is {expected:?}: reconstruct the stack again"
    )]
    MapSize {
        map: &'static str,
        expected: (u32, u32),
        found: (u32, u32),
    },
    #[error("frame {index} was added twice")]
    Duplicate { index: usize },
    #[error("the stack has {count} lights; this needs at least {needed}")]
    TooFewLights { count: usize, needed: usize },
    #[error("the stack has {count} lights; the per-pixel fit takes at most {max}")]
    TooManyLights { count: usize, max: usize },
    #[error("frames {missing:?} never arrived; the fit needs every light")]
    Incomplete { missing: Vec<usize> },
    /// A band of the stack could not be read from disk.
    #[error(transparent)]
    Stack(#[from] reflectd_core::store::manifest::StackError),
    #[error("only {found} pixels see the surface with enough lights; this needs at least {needed}")]
    TooFewPixels { found: usize, needed: usize },
    #[error("the reconstruction was cancelled")]
    Cancelled,
    /// The photometric-sampling method's stack or files.
    #[error(transparent)]
    Sampling(Box<sampling::characterise::CharacteriseError>),
}

/// How each frame's irradiance is known, for the report.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Irradiance {
    /// Every light has a radiant intensity (or a flat field): albedo is absolute.
    Absolute,
    /// Some light has neither: those are taken as intensity 1, so albedo is relative.
    Relative,
}

impl Irradiance {
    /// How one frame's irradiance is known: from its flat field or its light's intensity.
    pub fn of_frame(light: &LightSpec, has_flat_field: bool) -> Irradiance {
        if has_flat_field || light.intensity().is_some() {
            Irradiance::Absolute
        } else {
            Irradiance::Relative
        }
    }
}

/// Normalised sensor responses of every pixel under every light, pixel-major:
/// `responses[(pixel * lights + light) * 3 + channel]` is the paper's p_{c,n} (§4.1):
/// pi * radiance / irradiance-facing-the-light, so a Lambertian surface gives albedo * (n.l).
pub struct Accumulator {
    geometry: StackGeometry,
    /// Each pixel's point on the surface plane (None where its ray misses the plane).
    points: SurfacePoints,
    responses: Vec<f32>,
    received: Vec<bool>,
    irradiance: Irradiance,
}

/// One light's frame for [`Accumulator::add_frames`]: its index among the stack's
/// lights, its radiance, and its white-board frame where it has one.
#[derive(Clone, Copy)]
pub struct LightFrame<'a> {
    pub index: usize,
    pub frame: &'a Image,
    pub flat_field: Option<&'a Image>,
}

impl Accumulator {
    pub fn new(geometry: StackGeometry) -> Result<Accumulator, ReconstructError> {
        let points = SurfacePoints::new(&geometry.camera, &geometry.surface)
            .ok_or(ReconstructError::BadCamera)?;
        let n = geometry.lights.len();
        Ok(Accumulator {
            responses: vec![0.0; points.len() * n * 3],
            received: vec![false; n],
            points,
            irradiance: Irradiance::Absolute,
            geometry,
        })
    }

    pub fn geometry(&self) -> &StackGeometry {
        &self.geometry
    }

    pub fn is_complete(&self) -> bool {
        self.received.iter().all(|r| *r)
    }

    pub fn received_count(&self) -> usize {
        self.received.iter().filter(|r| **r).count()
    }

    pub fn irradiance(&self) -> Irradiance {
        self.irradiance
    }

    /// Normalise one light's radiance frame (and its white-board frame, if any) into the
    /// response buffer.
    pub fn add_frame(
        &mut self,
        index: usize,
        frame: &Image,
        flat_field: Option<&Image>,
    ) -> Result<(), ReconstructError> {
        self.add_frames(&[LightFrame {
            index,
            frame,
            flat_field,
        }])
    }

    /// Normalise several lights' frames in one pass over the responses, each as
    /// [`Accumulator::add_frame`] would. The responses are pixel-major, so a frame at a
    /// time reads and writes every pixel's responses once per frame; a pass for several
    /// does it once for them all. Nothing is added if any frame is refused.
    pub fn add_frames(&mut self, frames: &[LightFrame<'_>]) -> Result<(), ReconstructError> {
        let count = self.geometry.lights.len();
        let expected = (self.geometry.camera.width, self.geometry.camera.height);
        for (k, f) in frames.iter().enumerate() {
            let index = f.index;
            if index >= count {
                return Err(ReconstructError::NoSuchLight { index, count });
            }
            if self.received[index] || frames[..k].iter().any(|e| e.index == index) {
                return Err(ReconstructError::Duplicate { index });
            }
            for image in std::iter::once(f.frame).chain(f.flat_field) {
                if (image.width, image.height) != expected || image.channels != 3 {
                    return Err(ReconstructError::FrameSize {
                        index,
                        expected,
                        found: (image.width, image.height),
                    });
                }
            }
        }
        let plane_normal = self.geometry.surface.normal.normalize();
        let white = self.geometry.white_reflectance.unwrap_or(1.0);
        let lights: Vec<(LightSpec, f64)> = frames
            .iter()
            .map(|f| {
                let light = self.geometry.lights[f.index];
                (light, light.intensity().unwrap_or(1.0))
            })
            .collect();
        for (f, (light, _)) in frames.iter().zip(&lights) {
            if Irradiance::of_frame(light, f.flat_field.is_some()) == Irradiance::Relative {
                self.irradiance = Irradiance::Relative;
            }
        }
        let points = &self.points;
        self.responses
            .par_chunks_mut(count * 3)
            .enumerate()
            .for_each(|(pixel, responses)| {
                let x = points.get(pixel);
                for (f, &(light, intensity)) in frames.iter().zip(&lights) {
                    let out = &mut responses[f.index * 3..f.index * 3 + 3];
                    let Some(x) = x else {
                        out.fill(0.0);
                        continue;
                    };
                    let radiance = f.frame.pixel(pixel);
                    // Irradiance on a surface facing the light, per channel.
                    let facing: [f64; 3] = match (f.flat_field, light) {
                        (Some(flat), _) => {
                            // The board's radiance is white/pi * E_facing * (plane normal . l).
                            let cos = light.direction_from(x).dot(plane_normal).max(1e-3);
                            let w = flat.pixel(pixel);
                            std::array::from_fn(|c| {
                                std::f64::consts::PI * w[c] as f64 / (white * cos)
                            })
                        }
                        (None, LightSpec::Point { position, .. }) => {
                            [intensity / (position - x).length_squared(); 3]
                        }
                        (None, LightSpec::Directional { .. }) => [intensity; 3],
                    };
                    for c in 0..3 {
                        out[c] = if facing[c] > 0.0 {
                            (std::f64::consts::PI * radiance[c] as f64 / facing[c]) as f32
                        } else {
                            0.0
                        };
                    }
                }
            });
        for f in frames {
            self.received[f.index] = true;
        }
        Ok(())
    }

    pub(crate) fn check_complete(&self) -> Result<(), ReconstructError> {
        let missing: Vec<usize> = (0..self.received.len())
            .filter(|i| !self.received[*i])
            .collect();
        if missing.is_empty() {
            Ok(())
        } else {
            Err(ReconstructError::Incomplete { missing })
        }
    }

    /// Unit directions from pixel `pixel`'s surface point toward every light.
    fn light_directions(&self, x: DVec3, out: &mut Vec<DVec3>) {
        out.clear();
        out.extend(self.geometry.lights.iter().map(|l| l.direction_from(x)));
    }
}

/// Maps recovered per pixel (row-major, top-left first).
#[derive(Clone, Debug)]
pub struct Maps {
    pub width: u32,
    pub height: u32,
    /// Unit normals in the world frame.
    pub normal: Vec<[f32; 3]>,
    /// Diffuse albedo, linear RGB.
    pub albedo: Vec<[f32; 3]>,
    /// RMS misfit of the model on the responses it used.
    pub residual: Vec<f32>,
    /// How many lights the fit used at each pixel (after outlier rejection).
    pub lights_used: Vec<u8>,
    /// False where no fit was possible (ray missed the surface, too few usable lights).
    pub valid: Vec<bool>,
    /// The method's own per-pixel maps beyond these, by name (the fit's [`F0`] and
    /// [`ROUGHNESS`]); each is written as `<name>.exr` with a grey preview over [0, 1].
    pub channels: Vec<Channel>,
    /// Height in metres integrated from the normals, plane-flattened.
    pub height_map: Option<Vec<f32>>,
}

impl Maps {
    /// Empty maps with room for every pixel.
    pub fn empty(width: u32, height: u32) -> Maps {
        let n = width as usize * height as usize;
        Maps {
            width,
            height,
            normal: Vec::with_capacity(n),
            albedo: Vec::with_capacity(n),
            residual: Vec::with_capacity(n),
            lights_used: Vec::with_capacity(n),
            valid: Vec::with_capacity(n),
            channels: Vec::new(),
            height_map: None,
        }
    }

    /// F0 and roughness, where the method estimated both (a specular lobe to render).
    pub fn specular(&self) -> Option<(&[f32], &[f32])> {
        Some((self.channel(F0)?, self.channel(ROUGHNESS)?))
    }

    /// The channel called `name`, where the method made one.
    pub fn channel(&self, name: &str) -> Option<&[f32]> {
        self.channels
            .iter()
            .find(|c| c.name == name)
            .map(|c| &c.values[..])
    }
}

/// A named per-pixel scalar map.
#[derive(Clone, Debug, PartialEq)]
pub struct Channel {
    pub name: String,
    pub values: Vec<f32>,
}

/// Fresnel reflectance at normal incidence.
pub const F0: &str = "f0";
/// Roughness σ (the paper's; the Beckmann slope spread for the microfacet model).
pub const ROUGHNESS: &str = "roughness";
