//! A session folder as capture writes it: frames first (fsynced), then a journal line
//! (fsynced), then the manifest rewritten atomically. Only after that is anyone told that
//! a frame exists, so a crash never leaves a manifest pointing at a missing frame.
//!
//! ```text
//! <session>/
//!   stack.json          the manifest (frames so far)
//!   journal.jsonl       one line per event, append-only
//!   frames/light_00.exr linear f32 RGB radiance per light
//!   flat/white_00.exr   the white board under each light (flat-field calibration)
//!   truth/              ground-truth maps (simulated scenes only)
//!   results/            written by reconstruction
//! ```

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::json;

use super::manifest::{FORMAT, FrameEntry, GroundTruthFiles, MANIFEST_FILE, StackManifest};
use super::{StoreError, exr_io, write_atomic};
use reflectd_core::geometry::{CameraModel, Plane};
use reflectd_core::image::Image;

pub const JOURNAL_FILE: &str = "journal.jsonl";

pub struct SessionWriter {
    dir: PathBuf,
    manifest: StackManifest,
    journal: File,
    /// White-board frames captured so far, by LED: later frames under that LED list them.
    flat_fields: std::collections::BTreeMap<usize, String>,
}

impl SessionWriter {
    /// Create the folder (it must not exist yet, or be empty) and an empty manifest.
    pub fn create(
        dir: &Path,
        camera: CameraModel,
        surface: Plane,
        capture: serde_json::Value,
    ) -> Result<SessionWriter, StoreError> {
        let write_err = |error| StoreError::Write {
            path: dir.to_owned(),
            error,
        };
        if dir.exists() && std::fs::read_dir(dir).map_err(write_err)?.next().is_some() {
            return Err(StoreError::Write {
                path: dir.to_owned(),
                error: std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "the session folder exists and is not empty; choose another --out",
                ),
            });
        }
        std::fs::create_dir_all(dir.join("frames")).map_err(write_err)?;
        let journal_path = dir.join(JOURNAL_FILE);
        let journal = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&journal_path)
            .map_err(|error| StoreError::Write {
                path: journal_path,
                error,
            })?;
        let mut session = SessionWriter {
            dir: dir.to_owned(),
            manifest: StackManifest {
                format: FORMAT.to_string(),
                camera,
                surface,
                white_reflectance: None,
                frames: Vec::new(),
                ground_truth: None,
                capture: Some(capture),
            },
            journal,
            flat_fields: Default::default(),
        };
        session.write_manifest()?;
        session.journal(json!({ "event": "session-created" }))?;
        Ok(session)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &StackManifest {
        &self.manifest
    }

    /// Put a merged frame on disk and list it. Returns its path once it is durable.
    pub fn add_frame(&mut self, image: &Image, entry: FrameEntry) -> Result<PathBuf, StoreError> {
        let path = self.dir.join(&entry.image);
        exr_io::write(&path, image)?;
        self.journal(json!({
            "event": "frame",
            "index": self.manifest.frames.len(),
            "image": entry.image,
            "at": now_rfc3339(),
        }))?;
        self.manifest.frames.push(entry);
        self.write_manifest()?;
        Ok(path)
    }

    /// Put a white-board frame under LED `led` on disk (`flat/white_NN.exr`); frames added
    /// later under the same LED list it as their `flat_field`.
    pub fn add_flat_field(
        &mut self,
        led: usize,
        image: &Image,
        white_reflectance: f64,
    ) -> Result<PathBuf, StoreError> {
        let name = format!("flat/white_{led:02}.exr");
        let path = self.dir.join(&name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|error| StoreError::Write {
                path: parent.to_owned(),
                error,
            })?;
        }
        exr_io::write(&path, image)?;
        self.journal(json!({ "event": "flat-field", "led": led, "image": name }))?;
        self.flat_fields.insert(led, name);
        self.manifest.white_reflectance = Some(white_reflectance);
        self.write_manifest()?;
        Ok(path)
    }

    /// The white-board frame captured under LED `led`, if any.
    pub fn flat_field(&self, led: usize) -> Option<&str> {
        self.flat_fields.get(&led).map(String::as_str)
    }

    pub fn set_ground_truth(&mut self, files: GroundTruthFiles) -> Result<(), StoreError> {
        self.manifest.ground_truth = Some(files);
        self.write_manifest()
    }

    /// Append one event line and fsync it.
    pub fn journal(&mut self, mut event: serde_json::Value) -> Result<(), StoreError> {
        if let Some(obj) = event.as_object_mut() {
            obj.entry("at").or_insert_with(|| now_rfc3339().into());
        }
        let err = |error| StoreError::Write {
            path: self.dir.join(JOURNAL_FILE),
            error,
        };
        let mut line = event.to_string();
        line.push('\n');
        self.journal.write_all(line.as_bytes()).map_err(err)?;
        self.journal.sync_data().map_err(err)
    }

    fn write_manifest(&mut self) -> Result<(), StoreError> {
        write_atomic(
            &self.dir.join(MANIFEST_FILE),
            self.manifest.to_json().as_bytes(),
        )
    }
}

pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string()
}
