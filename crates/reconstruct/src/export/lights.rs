//! A stack's lights as the RTI tools read them: a relight/RTIBuilder `.lp` file and a
//! relight `.dome` JSON.
//!
//! Axis convention: RTIBuilder's and relight's, x to the right of the image, y up the
//! image, z out of the image toward the camera. That is reflectd's world frame only when
//! the camera looks down -z with +y up (the simulated rigs), so every direction is
//! expressed in the stack's own camera axes ([`CameraAxes`]): a tilted or rotated camera
//! still gets x along its image rows and z toward it, which is what a viewer assumes when
//! it lights the image.
//!
//! `.lp` (RTIBuilder's light positions, read by relight's `Dome::parseLP`): the first line
//! is the number of images, then one line per image, `filename x y z`, a unit direction
//! from the surface centre (where the camera's optical axis meets the surface plane)
//! toward the light.
//!
//! `.dome` (relight's `Dome::toJson`, units millimetres, origin at the image centre, z up
//! toward the camera): `label`, `notes`, `imageWidth` (the width the image covers on the
//! surface), `domeDiameter`, `verticalOffset`, `lightConfiguration` (`"directional"`, or
//! `"lights3d"` where every light is a point light with a position), `directions`,
//! `positionsSphere`, `positions3d` (arrays of `{x, y, z}`) and `ledAdjust` (`{r, g, b}`
//! per light, the factor relight multiplies a pixel by to even out the lights; from each
//! light's radiant intensity where the manifest gives every one, else left empty).

use glam::DVec3;
use serde_json::{Value, json};

use reflectd_core::geometry::CameraModel;
use reflectd_core::store::manifest::{LightSpec, StackManifest};

use super::ExportError;

/// The camera's image axes in the world frame: `right` along image rows, `up` against
/// them, `toward` from the surface to the camera (RTI's x, y, z).
#[derive(Clone, Copy, Debug)]
pub struct CameraAxes {
    pub right: DVec3,
    pub up: DVec3,
    pub toward: DVec3,
}

impl CameraAxes {
    pub fn of(camera: &CameraModel) -> Option<CameraAxes> {
        let b = camera.basis()?;
        Some(CameraAxes {
            right: b.right,
            up: -b.down,
            toward: -b.forward,
        })
    }

    /// A world-frame vector in RTI's axes.
    pub fn rti(&self, v: DVec3) -> DVec3 {
        DVec3::new(v.dot(self.right), v.dot(self.up), v.dot(self.toward))
    }
}

/// One frame's light as the RTI files give it.
#[derive(Clone, Debug, PartialEq)]
pub struct LightEntry {
    /// The frame's image, as the manifest names it.
    pub image: String,
    /// Unit direction from the surface centre toward the light, RTI axes.
    pub direction: DVec3,
    /// A point light's position relative to the surface centre, RTI axes, millimetres.
    pub position_mm: Option<DVec3>,
    pub intensity: Option<f64>,
}

/// The lights of a manifest (parsed, not necessarily a whole stack), in frame order.
pub fn lights(m: &StackManifest) -> Result<(Vec<LightEntry>, f64), ExportError> {
    if m.frames.is_empty() {
        return Err(ExportError::NoLights);
    }
    let axes = CameraAxes::of(&m.camera).ok_or(ExportError::BadCamera)?;
    let basis = m.camera.basis().ok_or(ExportError::BadCamera)?;
    let centre = m
        .surface
        .intersect(m.camera.pose.position, basis.forward)
        .ok_or(ExportError::BadCamera)?;
    let entries = m
        .frames
        .iter()
        .map(|f| LightEntry {
            image: f.image.clone(),
            direction: axes.rti(f.light.direction_from(centre)).normalize_or_zero(),
            position_mm: match f.light {
                LightSpec::Point { position, .. } => Some(axes.rti(position - centre) * 1e3),
                LightSpec::Directional { .. } => None,
            },
            intensity: f.light.intensity(),
        })
        .collect();
    // The width the image covers on the surface at its centre, mm.
    let distance = (m.camera.pose.position - centre).length();
    let image_width_mm = m.camera.width as f64 * distance / m.camera.intrinsics.fx * 1e3;
    Ok((entries, image_width_mm))
}

/// The `.lp` text.
pub fn lp_text(entries: &[LightEntry]) -> String {
    let mut s = format!("{}\n", entries.len());
    for e in entries {
        let d = e.direction;
        s.push_str(&format!("{} {:.6} {:.6} {:.6}\n", e.image, d.x, d.y, d.z));
    }
    s
}

/// The `.dome` JSON.
pub fn dome_json(entries: &[LightEntry], image_width_mm: f64, label: &str) -> String {
    let xyz = |v: DVec3| json!({ "x": v.x, "y": v.y, "z": v.z });
    let positions: Option<Vec<DVec3>> = entries.iter().map(|e| e.position_mm).collect();
    let intensities: Option<Vec<f64>> = entries.iter().map(|e| e.intensity).collect();
    let (configuration, positions3d, diameter) = match &positions {
        Some(p) => {
            let mean = p.iter().map(|v| v.length()).sum::<f64>() / p.len() as f64;
            ("lights3d", p.iter().map(|v| xyz(*v)).collect(), 2.0 * mean)
        }
        None => ("directional", Vec::new(), 0.0),
    };
    // Each light evened out to the lights' mean intensity; grey, since the manifest gives
    // one intensity per light, not per channel.
    let led_adjust: Vec<Value> = match &intensities {
        Some(i) => {
            let mean = i.iter().sum::<f64>() / i.len() as f64;
            i.iter()
                .map(|v| {
                    let k = mean / v;
                    json!({ "r": k, "g": k, "b": k })
                })
                .collect()
        }
        None => Vec::new(),
    };
    let dome = json!({
        "label": label,
        "notes": "written by reflectd export from stack.json; millimetres, origin at the image centre on the surface, x right, y up, z toward the camera",
        "imageWidth": image_width_mm,
        "domeDiameter": diameter,
        "verticalOffset": 0.0,
        "lightConfiguration": configuration,
        "directions": entries.iter().map(|e| xyz(e.direction)).collect::<Vec<_>>(),
        "positionsSphere": Vec::<Value>::new(),
        "positions3d": positions3d,
        "ledAdjust": led_adjust,
    });
    serde_json::to_string_pretty(&dome).expect("a JSON value serialises")
}
