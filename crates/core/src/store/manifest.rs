//! `stack.json`: the manifest beside every stack of frames (format in the design brief).
//! reflectd writes it for its captures, and reads it for any stack, including ones made by
//! other tools, so it is validated as carefully as a rig profile.

use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::StoreError;
use crate::geometry::{CameraModel, Plane, directions_span_3d};

pub const MANIFEST_FILE: &str = "stack.json";
pub const FORMAT: &str = "reflectd-stack/1";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StackManifest {
    pub format: String,
    pub camera: CameraModel,
    pub surface: Plane,
    /// Reflectance of the white board in the flat-field frames, where they are given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub white_reflectance: Option<f64>,
    pub frames: Vec<FrameEntry>,
    /// Ground-truth maps, for simulated scenes only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_truth: Option<GroundTruthFiles>,
    /// Who made the stack and how (free-form, kept as is).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture: Option<serde_json::Value>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameEntry {
    /// Frame file, relative to the stack folder.
    pub image: String,
    pub light: LightSpec,
    /// White-board frame under the same light, relative to the stack folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flat_field: Option<String>,
    /// Exposure times of the bracket this frame was merged from, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposures_s: Option<Vec<f64>>,
    /// LED index on the panel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub led: Option<u32>,
    /// The arm's lamp pose, degrees (arm rigs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub azimuth_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zenith_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub current_ma: Option<u16>,
    /// RFC 3339 time the light went off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub captured_at: Option<String>,
    /// Light on-time for this frame on the computer's clock, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub light_on_s: Option<f64>,
    /// Light on-time for this frame as the light's controller accounts it (the
    /// firmware's per-LED on-time counter, the simulated clock, the lamp's driver),
    /// seconds: what the light dose is reckoned from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller_on_s: Option<f64>,
    /// The light's illuminance at the frame's brightest point of the artwork at
    /// `current_ma`, lux (the rig's metered lux, scaled by current and flat field).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lux: Option<f64>,
    /// The frame's light dose at the artwork's brightest point: `lux` x
    /// `controller_on_s`, lx·s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dose_lux_s: Option<f64>,
    /// Fraction of samples saturated in every exposure of the bracket.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub saturated_fraction: Option<f64>,
}

impl FrameEntry {
    /// A frame of `image` under `light` with nothing else recorded (no capture: an
    /// imported or transferred stack); set the optional fields that apply.
    pub fn new(image: String, light: LightSpec) -> FrameEntry {
        FrameEntry {
            image,
            light,
            flat_field: None,
            exposures_s: None,
            led: None,
            azimuth_deg: None,
            zenith_deg: None,
            current_ma: None,
            captured_at: None,
            light_on_s: None,
            controller_on_s: None,
            lux: None,
            dose_lux_s: None,
            saturated_fraction: None,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum LightSpec {
    /// A point light; `intensity` is radiant intensity in the frame's units.
    Point {
        position: DVec3,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        intensity: Option<f64>,
    },
    /// A distant light; `direction` points from the surface toward the light.
    Directional {
        direction: DVec3,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        intensity: Option<f64>,
    },
}

impl LightSpec {
    /// The radiant intensity (W/sr), where the manifest gives it.
    pub fn intensity(&self) -> Option<f64> {
        match *self {
            LightSpec::Point { intensity, .. } | LightSpec::Directional { intensity, .. } => {
                intensity
            }
        }
    }

    /// Unit direction from `point` toward the light.
    pub fn direction_from(&self, point: DVec3) -> DVec3 {
        match *self {
            LightSpec::Point { position, .. } => (position - point).normalize_or_zero(),
            LightSpec::Directional { direction, .. } => direction.normalize_or_zero(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundTruthFiles {
    /// World-frame normals (RGB = xyz).
    pub normal: String,
    /// Diffuse albedo, linear RGB.
    pub albedo: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub f0: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub roughness: Option<String>,
    /// 8-bit PNG, non-zero where the surface is varnished (glossy).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub glossy_mask: Option<String>,
}

/// Why a stack cannot be reconstructed. Each says what to fix.
#[derive(Debug, thiserror::Error)]
pub enum StackError {
    #[error("no {MANIFEST_FILE} in {}: a stack folder needs one (format in DESIGN.md)", dir.display())]
    NoManifest { dir: PathBuf },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{}: {message}", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("{}: {key}: {problem}", path.display())]
    Invalid {
        path: PathBuf,
        key: String,
        problem: String,
    },
    #[error("{}: frames[{index}] lists {}, which does not exist", path.display(), file.display())]
    MissingFrame {
        path: PathBuf,
        index: usize,
        file: PathBuf,
    },
    #[error("{}: is {}x{} but the manifest's camera is {}x{}; every frame must match camera.width x camera.height", file.display(), found.0, found.1, expected.0, expected.1)]
    FrameSize {
        file: PathBuf,
        expected: (u32, u32),
        found: (u32, u32),
    },
    #[error("{}: pixel ({x}, {y}) is NaN or infinite; frames must hold finite linear radiance", file.display())]
    NonFinite { file: PathBuf, x: u32, y: u32 },
}

/// A manifest that has been read and checked, with the folder it lives in.
#[derive(Clone, Debug)]
pub struct Stack {
    pub dir: PathBuf,
    pub manifest: StackManifest,
}

impl Stack {
    pub fn open(dir: &Path) -> Result<Stack, StackError> {
        let manifest = Stack::read_manifest(dir)?;
        validate(&manifest, dir, &dir.join(MANIFEST_FILE))?;
        Ok(Stack {
            dir: dir.to_owned(),
            manifest,
        })
    }

    /// The manifest as written so far, parsed but not checked as a whole stack (a
    /// capture in progress may list fewer lights than a reconstruction needs).
    pub fn read_manifest(dir: &Path) -> Result<StackManifest, StackError> {
        let path = dir.join(MANIFEST_FILE);
        if !path.is_file() {
            return Err(StackError::NoManifest {
                dir: dir.to_owned(),
            });
        }
        let text = std::fs::read_to_string(&path).map_err(|error| StoreError::Read {
            path: path.clone(),
            error,
        })?;
        let mut de = serde_json::Deserializer::from_str(&text);
        serde_path_to_error::deserialize(&mut de).map_err(|e| StackError::Parse {
            path: path.clone(),
            message: format!("key `{}`: {}", e.path(), e.inner()),
        })
    }

    pub fn frame_path(&self, index: usize) -> PathBuf {
        self.dir.join(&self.manifest.frames[index].image)
    }

    pub fn resolve(&self, relative: &str) -> PathBuf {
        self.dir.join(relative)
    }
}

fn validate(m: &StackManifest, dir: &Path, path: &Path) -> Result<(), StackError> {
    let invalid = |key: &str, problem: String| StackError::Invalid {
        path: path.to_owned(),
        key: key.to_string(),
        problem,
    };
    if m.format != FORMAT {
        return Err(invalid(
            "format",
            format!("is {:?}; this reflectd reads {FORMAT:?}", m.format),
        ));
    }
    let cam = &m.camera;
    if cam.width == 0 || cam.height == 0 || cam.width > 50_000 || cam.height > 50_000 {
        return Err(invalid(
            "camera",
            format!(
                "size is {}x{}; width and height must be 1 to 50000",
                cam.width, cam.height
            ),
        ));
    }
    let k = &cam.intrinsics;
    if !(k.fx > 0.0 && k.fy > 0.0 && k.cx.is_finite() && k.cy.is_finite()) {
        return Err(invalid(
            "camera.intrinsics",
            "fx and fy must be positive and cx, cy finite".into(),
        ));
    }
    let basis = cam.basis().ok_or_else(|| {
        invalid(
            "camera.pose",
            "is degenerate: look_at must differ from position and up must not be parallel to the view".into(),
        )
    })?;
    if !(m.surface.point.is_finite() && m.surface.normal.length() > 1e-9) {
        return Err(invalid(
            "surface",
            "needs a finite point and a non-zero normal".into(),
        ));
    }
    let centre = m
        .surface
        .intersect(cam.pose.position, basis.forward)
        .ok_or_else(|| {
            invalid(
                "camera.pose",
                "the camera's optical axis does not meet the surface plane in front of it".into(),
            )
        })?;
    if let Some(w) = m.white_reflectance {
        if !(w > 0.0 && w <= 1.0) {
            return Err(invalid(
                "white_reflectance",
                format!("is {w}; allowed range is above 0 to 1"),
            ));
        }
    }
    if m.frames.len() < 3 {
        return Err(invalid(
            "frames",
            format!(
                "lists {} frames; photometric stereo needs at least 3 lights",
                m.frames.len()
            ),
        ));
    }
    let mut directions = Vec::with_capacity(m.frames.len());
    for (index, frame) in m.frames.iter().enumerate() {
        let key = format!("frames[{index}].light");
        let (v, intensity) = match frame.light {
            LightSpec::Point {
                position,
                intensity,
            } => (position, intensity),
            LightSpec::Directional {
                direction,
                intensity,
            } => (direction, intensity),
        };
        if !v.is_finite() || v.length() < 1e-12 {
            return Err(invalid(
                &key,
                format!("{v} is not a usable position or direction"),
            ));
        }
        if let Some(i) = intensity {
            if !(i.is_finite() && i > 0.0) {
                return Err(invalid(
                    &format!("{key}.intensity"),
                    format!("is {i}; it must be positive (leave it out when unknown)"),
                ));
            }
        }
        if let LightSpec::Point { position, .. } = frame.light {
            if m.surface.signed_distance(position) <= 0.0 {
                return Err(invalid(
                    &format!("{key}.position"),
                    "is behind the surface plane; a light must be in front of the object".into(),
                ));
            }
        }
        let d = frame.light.direction_from(centre);
        if d.dot(m.surface.normal.normalize()) <= 0.0 {
            return Err(invalid(
                &key,
                "points from behind the surface; directions go from the surface toward the light"
                    .into(),
            ));
        }
        directions.push(d);
        inside(&frame.image).map_err(|p| invalid(&format!("frames[{index}].image"), p))?;
        if let Some(flat) = &frame.flat_field {
            inside(flat).map_err(|p| invalid(&format!("frames[{index}].flat_field"), p))?;
        }
        let image = dir.join(&frame.image);
        if !image.is_file() {
            return Err(StackError::MissingFrame {
                path: path.to_owned(),
                index,
                file: image,
            });
        }
        if let Some(flat) = &frame.flat_field {
            if !dir.join(flat).is_file() {
                return Err(invalid(
                    &format!("frames[{index}].flat_field"),
                    format!("{} does not exist", dir.join(flat).display()),
                ));
            }
        }
    }
    if let Some(truth) = &m.ground_truth {
        let named = [
            ("normal", Some(&truth.normal)),
            ("albedo", Some(&truth.albedo)),
            ("f0", truth.f0.as_ref()),
            ("roughness", truth.roughness.as_ref()),
            ("glossy_mask", truth.glossy_mask.as_ref()),
        ];
        for (key, name) in named {
            if let Some(name) = name {
                inside(name).map_err(|p| invalid(&format!("ground_truth.{key}"), p))?;
            }
        }
    }
    if m.frames.iter().any(|f| f.flat_field.is_some()) && m.white_reflectance.is_none() {
        return Err(invalid(
            "white_reflectance",
            "is missing; flat-field frames need the white board's known reflectance".into(),
        ));
    }
    if !directions_span_3d(&directions) {
        return Err(invalid(
            "frames",
            "the light directions all lie in one plane (or line) as seen from the surface; photometric stereo needs at least three lights that are not coplanar with the surface".into(),
        ));
    }
    Ok(())
}

/// A file name in a manifest must stay inside the stack's folder: a relative path of
/// plain components, no `..`, no root or drive, and no backslash (which Windows would
/// take for a separator). What is wrong, otherwise.
pub fn inside(name: &str) -> Result<(), String> {
    use std::path::Component;
    let plain = !name.is_empty()
        && !name.contains('\\')
        && !name.contains('\0')
        && Path::new(name)
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if plain {
        Ok(())
    } else {
        Err(format!(
            "{name:?} is not a file inside the stack folder; give a relative path such as frames/light_00.exr"
        ))
    }
}

impl StackManifest {
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("manifest serialises")
    }
}
