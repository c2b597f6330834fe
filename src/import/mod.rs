//! `reflectd import-lp`: a folder of RTI captures as archives hold them (JPEG, PNG or
//! TIFF frames with a `.lp` or `.dome` light file) turned into a stack folder
//! (`stack.json` with the lights, one linear radiance EXR per image) that every method
//! reconstructs.
//!
//! Archives have no calibrated camera, so the stack gets a nominal one: looking straight
//! down the world z axis at the surface plane z = 0, image up along +y, its pixel grid the
//! images', and so far away (a thousand image widths) that its rays are parallel to
//! within 0.03°: orthographic for every purpose here. The pixel pitch is nominal (0.1 mm)
//! for a `.lp`, or the `.dome`'s `imageWidth` over the image width where the lights are
//! positions; heights come out in those units. Radiance is relative: the linearised
//! samples (times a `.dome`'s `ledAdjust`), with directional lights of unknown intensity.
//!
//! Nothing is left half-made: the stack is written to a fresh folder beside `--out`,
//! checked as `reflectd reconstruct` would open it, and renamed into place last.

pub mod decode;
pub mod lights;

use std::path::{Path, PathBuf};

use glam::DVec3;
use reflectd_core::geometry::{CameraModel, Intrinsics, Plane, Pose};
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{
    FORMAT, FrameEntry, MANIFEST_FILE, Stack, StackError, StackManifest,
};
use reflectd_core::store::{StoreError, exr_io, write_atomic};

pub use decode::{Curve, Encoding};

/// The pixel pitch assumed where the archive gives no scale, metres.
pub const NOMINAL_PITCH_M: f64 = 1e-4;
/// The nominal camera's distance, in image widths: rays parallel to within 0.03°.
const DISTANCE_IN_WIDTHS: f64 = 1000.0;

/// Why an archive cannot be imported. Each says what to fix.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("cannot read {}: {error}", path.display())]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{} is empty: a .lp starts with the image count, then `filename x y z` per image", path.display())]
    Empty { path: PathBuf },
    #[error("{} line {line} ({text:?}): {problem}", path.display())]
    BadLine {
        path: PathBuf,
        line: usize,
        text: String,
        problem: String,
    },
    #[error("{} declares {declared} images but has {found} {what}; make the count match", path.display())]
    CountMismatch {
        path: PathBuf,
        declared: usize,
        found: usize,
        what: String,
    },
    #[error("{} line {line}: image {name:?} not found (looked beside the .lp and in {}); copy it there or fix the name", path.display(), looked_in.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" and "))]
    MissingImage {
        path: PathBuf,
        line: usize,
        name: String,
        looked_in: Vec<PathBuf>,
    },
    #[error("{}: {key}: {problem}", path.display())]
    Dome {
        path: PathBuf,
        key: String,
        problem: String,
    },
    #[error("{} is not a readable image: {message}", path.display())]
    Unreadable { path: PathBuf, message: String },
    #[error("{} is {}x{} but {} is {}x{}; every image of a capture must be the same size", path.display(), found.0, found.1, first.display(), expected.0, expected.1)]
    ImageSize {
        path: PathBuf,
        found: (u32, u32),
        first: PathBuf,
        expected: (u32, u32),
    },
    #[error("{} is not empty; give --out a new or empty folder", dir.display())]
    OutNotEmpty { dir: PathBuf },
    #[error("{} has extension {ext:?}; give a .lp or a .dome file", path.display())]
    UnknownLightFile { path: PathBuf, ext: String },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("the imported stack does not open: {0}")]
    Stack(#[from] StackError),
}

/// How to import.
#[derive(Clone, Debug, Default)]
pub struct ImportOptions {
    /// Every image's encoding, overriding what the files say.
    pub encoding: Option<Encoding>,
    /// A `.dome`'s image folder (default: the `.dome`'s own).
    pub images: Option<PathBuf>,
}

/// What an import made.
#[derive(Clone, Debug)]
pub struct Imported {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    /// Each image's encoding as decided (the same list is in `stack.json`'s `capture`).
    pub encodings: Vec<Curve>,
}

/// Import the `.lp` or `.dome` at `light_file` into a new stack folder `out` (absent or
/// empty).
pub fn import(
    light_file: &Path,
    out: &Path,
    options: &ImportOptions,
) -> Result<Imported, ImportError> {
    if let Ok(mut entries) = std::fs::read_dir(out) {
        if entries.next().is_some() {
            return Err(ImportError::OutNotEmpty {
                dir: out.to_owned(),
            });
        }
    }
    let ext = light_file
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let lights = match ext.as_str() {
        "lp" => lights::read_lp(light_file)?,
        "dome" => lights::read_dome(light_file, options.images.as_deref())?,
        _ => {
            return Err(ImportError::UnknownLightFile {
                path: light_file.to_owned(),
                ext,
            });
        }
    };
    // Everything is written beside `out` and renamed over it once it opens as a stack.
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "stack".into());
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|error| StoreError::Write {
        path: parent.clone(),
        error,
    })?;
    let staging = parent.join(format!(".{name}.importing-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&staging);
    let result = write_stack(light_file, &lights, &staging, options).and_then(|imported| {
        Stack::open(&staging)?;
        // An empty `out` is replaced by the rename; a missing one is made by it.
        let _ = std::fs::remove_dir(out);
        std::fs::rename(&staging, out).map_err(|error| StoreError::Write {
            path: out.to_owned(),
            error,
        })?;
        Ok(imported)
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    result
}

/// The nominal camera for `width` x `height` pixels of `pitch` metres (module docs).
pub fn nominal_camera(width: u32, height: u32, pitch: f64) -> CameraModel {
    let distance = DISTANCE_IN_WIDTHS * width as f64 * pitch;
    CameraModel {
        width,
        height,
        intrinsics: Intrinsics {
            fx: distance / pitch,
            fy: distance / pitch,
            cx: 0.5 * width as f64,
            cy: 0.5 * height as f64,
        },
        pose: Pose {
            position: DVec3::new(0.0, 0.0, distance),
            look_at: DVec3::ZERO,
            up: DVec3::Y,
        },
    }
}

fn write_stack(
    light_file: &Path,
    lights: &lights::Lights,
    dir: &Path,
    options: &ImportOptions,
) -> Result<Imported, ImportError> {
    let frames_dir = dir.join("frames");
    std::fs::create_dir_all(&frames_dir).map_err(|error| StoreError::Write {
        path: frames_dir.clone(),
        error,
    })?;
    let mut size: Option<((u32, u32), PathBuf)> = None;
    let mut frames = Vec::with_capacity(lights.entries.len());
    let mut record = Vec::with_capacity(lights.entries.len());
    let mut encodings = Vec::with_capacity(lights.entries.len());
    for (index, entry) in lights.entries.iter().enumerate() {
        let decoded = decode::decode(&entry.image, options.encoding).map_err(|message| {
            ImportError::Unreadable {
                path: entry.image.clone(),
                message,
            }
        })?;
        let found = (decoded.width, decoded.height);
        match &size {
            Some((expected, first)) if *expected != found => {
                return Err(ImportError::ImageSize {
                    path: entry.image.clone(),
                    found,
                    first: first.clone(),
                    expected: *expected,
                });
            }
            Some(_) => {}
            None => size = Some((found, entry.image.clone())),
        }
        let mut image = Image {
            width: decoded.width,
            height: decoded.height,
            channels: 3,
            data: decoded.rgb,
        };
        if entry.gain != [1.0; 3] {
            for px in image.data.chunks_exact_mut(3) {
                for (v, g) in px.iter_mut().zip(entry.gain) {
                    *v = (*v as f64 * g) as f32;
                }
            }
        }
        let name = format!("frames/light_{index:03}.exr");
        exr_io::write(&dir.join(&name), &image)?;
        frames.push(FrameEntry::new(name, entry.light));
        record.push(serde_json::json!({
            "source": entry.image.display().to_string(),
            "encoding": decoded.encoding,
            "decided_by": decoded.why,
            "gain": entry.gain,
        }));
        encodings.push(decoded.encoding);
    }
    let ((width, height), _) = size.expect("a light file lists at least one image");
    let pitch = lights
        .image_width_m
        .map(|w| w / width as f64)
        .unwrap_or(NOMINAL_PITCH_M);
    let manifest = StackManifest {
        format: FORMAT.to_string(),
        camera: nominal_camera(width, height, pitch),
        surface: Plane {
            point: DVec3::ZERO,
            normal: DVec3::Z,
        },
        white_reflectance: None,
        frames,
        ground_truth: None,
        capture: Some(serde_json::json!({
            "imported_from": light_file.display().to_string(),
            "camera": "nominal: orthographic, looking down -z at the plane z = 0",
            "pixel_pitch_m": pitch,
            "images": record,
        })),
    };
    write_atomic(&dir.join(MANIFEST_FILE), manifest.to_json().as_bytes())?;
    Ok(Imported {
        frames: lights.entries.len(),
        width,
        height,
        encodings,
    })
}
