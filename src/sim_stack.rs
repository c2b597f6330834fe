//! `reflectd sim-stack`: a simulated LED rig's stack folder (`stack.json` and one linear
//! RGB f32 EXR frame per LED) written straight from the simulator, a band of rows at a
//! time, at any camera size.
//!
//! Why it exists: reconstructing frames larger than memory (a 24-megapixel, 16-light
//! stack) needs such stacks to run on, and a simulated scan cannot make them on a small
//! machine: its camera renders, brackets and merges whole frames (several copies of each
//! in memory at once) and captures a white board under every light first. This writes
//! the frames that scan would take of the artwork, bit for bit (the same render, the
//! sensor's noise drawn as the simulated camera draws it, the same HDR merge; tested in
//! `tests/it/sim_stack.rs`), holding only a band of rows of the scene and of each frame
//! at a time: the simulator's camera is cropped to the band's rows
//! ([`reflectd_sim::Pinhole::rows`]), the sensor exposes those rows of the frame
//! ([`reflectd_sim::Sensor::expose_rows`]), and each frame's EXR is encoded as its rows
//! arrive ([`reflectd_core::store::exr_io::RowWriter`]).
//!
//! No flat fields: the manifest gives each LED's true radiant intensity (what a rig whose
//! LEDs were each measured would record) so the albedo is absolute, and the noise, where
//! asked for, is the sensor's (seeded by the profile, so a run repeats). No ground truth.
//! The manifest is written last: a folder that stopped part-way holds no `stack.json`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use reflectd_core::image::{Image, RawFrame};
use reflectd_core::profile::Profile;
use reflectd_core::store::exr_io::RowWriter;
use reflectd_core::store::manifest::{FORMAT, FrameEntry, LightSpec, MANIFEST_FILE, StackManifest};
use reflectd_core::store::{StoreError, write_atomic};
use reflectd_devices::sim as twin;
use reflectd_reconstruct::hdr::{self, HdrError};
use reflectd_sim::{PointLight, SceneView};

/// How to write the stack.
#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Rows rendered, sensed and handed to the encoders at a time (64, a tile's height,
    /// keeps the encoders' buffers to one tile row).
    pub band_rows: u32,
    /// The sensor's noise, through the profile's bracket and the HDR merge, as a
    /// simulated scan takes frames; without it, each frame is the noise-free radiance.
    pub noise: bool,
}

impl Default for Options {
    fn default() -> Options {
        Options {
            band_rows: 64,
            noise: true,
        }
    }
}

/// What was written.
#[derive(Clone, Debug)]
pub struct Written {
    pub frames: usize,
    /// The folder's bytes on disk (frames and manifest).
    pub bytes: u64,
    pub seconds: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum SimStackError {
    #[error(
        "rig profile {0} has no simulated camera and LED panel; sim-stack writes the stacks of simulated LED rigs (backend = \"sim\")"
    )]
    NotSimulated(String),
    #[error("{}: the folder exists and is not empty; choose another --out", .0.display())]
    NotEmpty(PathBuf),
    #[error("camera: {0}")]
    Camera(String),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("LED {light}: {error}")]
    Hdr { light: usize, error: HdrError },
}

/// `profile` with its camera scaled to `width` pixels across the same field of view
/// (intrinsics scaled with it, so the painting is the same physical patch and only the
/// pixel count grows), `height` rows high: by default the profile's aspect; another
/// height crops or extends the rows about the same centre at the same pixel pitch.
pub fn scaled_profile(
    profile: &Profile,
    width: u32,
    height: Option<u32>,
) -> Result<Profile, SimStackError> {
    let mut p = profile.clone();
    let cam = &mut p.camera;
    let scale = width as f64 / cam.width as f64;
    let natural = cam.height as f64 * scale;
    let k = &mut cam.intrinsics;
    k.fx *= scale;
    k.fy *= scale;
    k.cx *= scale;
    k.cy *= scale;
    if let Some(h) = height {
        k.cy -= 0.5 * (natural - h as f64);
    }
    cam.width = width;
    cam.height = height.unwrap_or(natural.round() as u32);
    let problems = p.violations();
    if !problems.is_empty() {
        let text: Vec<String> = problems.iter().map(|v| v.to_string()).collect();
        return Err(SimStackError::Camera(text.join("; ")));
    }
    Ok(p)
}

/// Write the stack of `profile`'s artwork under each of its LEDs into `dir` (new or
/// empty): `frames/light_NN.exr` and `stack.json`.
pub fn write(profile: &Profile, dir: &Path, options: &Options) -> Result<Written, SimStackError> {
    let started = Instant::now();
    let not_simulated = || SimStackError::NotSimulated(profile.name.clone());
    let (sensor, scene) = twin::sensor(profile).ok_or_else(not_simulated)?;
    let panel = twin::led_panel(profile).ok_or_else(not_simulated)?;
    let write_err = |error| StoreError::Write {
        path: dir.to_owned(),
        error,
    };
    if dir.exists() && std::fs::read_dir(dir).map_err(write_err)?.next().is_some() {
        return Err(SimStackError::NotEmpty(dir.to_owned()));
    }
    std::fs::create_dir_all(dir.join("frames")).map_err(write_err)?;

    let pinhole = twin::pinhole(profile);
    let (width, height) = (pinhole.width, pinhole.height);
    let surface = twin::scene_surface(scene);
    let lighting = twin::scene_lighting(scene);
    let current_ma = profile.lights.drive_current_ma;
    // As the simulated panel emits each LED at the drive current (the same product, so
    // the same bits: the noise is drawn from them).
    let scale = current_ma as f64 / current_ma.max(1) as f64;
    let lights: Vec<PointLight> = profile
        .lights
        .leds
        .iter()
        .zip(panel.true_intensities())
        .map(|(led, intensity)| PointLight {
            position: led.position,
            intensity: intensity * scale,
        })
        .collect();
    let exposures = &profile.bracket.exposures;
    let names: Vec<String> = (0..lights.len())
        .map(|k| format!("frames/light_{k:02}.exr"))
        .collect();
    let mut writers = names
        .iter()
        .map(|name| RowWriter::create(&dir.join(name), width, height))
        .collect::<Result<Vec<_>, _>>()?;
    let mut saturated = vec![0f64; lights.len()];

    let band_rows = options.band_rows.max(1);
    for top in (0..height).step_by(band_rows as usize) {
        let rows = top..(top + band_rows).min(height);
        let view = SceneView::with_shared(pinhole.rows(rows.clone()), Arc::clone(&surface))
            .with_lighting(lighting);
        for (k, light) in lights.iter().enumerate() {
            let radiance = view.render(std::slice::from_ref(light));
            let band = if options.noise {
                let bracket: Vec<RawFrame> = exposures
                    .iter()
                    .map(|&t| {
                        let index =
                            twin::exposure_noise_index(std::slice::from_ref(light), None, t);
                        let raw = sensor.expose_rows(
                            &radiance, t, index, rows.start, height, pinhole.cx, pinhole.cy,
                        );
                        RawFrame {
                            width: raw.width,
                            height: raw.height,
                            exposure_s: raw.exposure_s,
                            data: raw.data,
                        }
                    })
                    .collect();
                let merged = hdr::merge(&bracket, &profile.camera.sensor)
                    .map_err(|error| SimStackError::Hdr { light: k, error })?;
                saturated[k] += merged.saturated_fraction * merged.radiance.data.len() as f64;
                merged.radiance
            } else {
                Image {
                    width: radiance.width,
                    height: radiance.height,
                    channels: 3,
                    data: radiance.data,
                }
            };
            writers[k].write_rows(band)?;
        }
    }
    for writer in writers {
        writer.finish()?;
    }

    let samples = width as f64 * height as f64 * 3.0;
    let frames = names
        .into_iter()
        .zip(&lights)
        .enumerate()
        .map(|(k, (image, light))| FrameEntry {
            led: Some(k as u32),
            current_ma: Some(current_ma),
            exposures_s: options.noise.then(|| exposures.clone()),
            saturated_fraction: options.noise.then(|| saturated[k] / samples.max(1.0)),
            ..FrameEntry::new(
                image,
                LightSpec::Point {
                    position: light.position,
                    intensity: Some(light.intensity),
                },
            )
        })
        .collect();
    let manifest = StackManifest {
        format: FORMAT.to_string(),
        camera: profile.camera_model(),
        surface: profile.surface,
        white_reflectance: None,
        frames,
        ground_truth: None,
        capture: Some(serde_json::json!({
            "software": format!("reflectd {} sim-stack", env!("CARGO_PKG_VERSION")),
            "profile": profile.name,
            "simulated": true,
            "sensor_noise": options.noise,
            "intensities": "each LED's true radiant intensity (no flat fields)",
        })),
    };
    write_atomic(&dir.join(MANIFEST_FILE), manifest.to_json().as_bytes())?;
    Ok(Written {
        frames: lights.len(),
        bytes: folder_bytes(dir),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Bytes of the files in `dir` and its folders.
pub fn folder_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => folder_bytes(&e.path()),
            Ok(_) => e.metadata().map_or(0, |m| m.len()),
            Err(_) => 0,
        })
        .sum()
}
