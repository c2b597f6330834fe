//! A session folder as capture writes it: frames first (fsynced), then a journal line
//! (fsynced), then the manifest rewritten atomically. Only after that is anyone told that
//! a frame exists, so a crash never leaves a manifest pointing at a missing frame.
//!
//! ```text
//! <session>/
//!   stack.json          the manifest (frames so far)
//!   journal.jsonl       one line per event, append-only (see `journal`)
//!   frames/light_00.exr linear f32 RGB radiance per light
//!   flat/white_00.exr   the white board under each light (flat-field calibration)
//!   truth/              ground-truth maps (simulated scenes only)
//!   results/            written by reconstruction
//! ```

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use super::journal::{self, JOURNAL_FILE, Journal, JournalError, JournalEvent, JournalLine};
use super::manifest::{
    FORMAT, FrameEntry, GroundTruthFiles, MANIFEST_FILE, Stack, StackError, StackManifest,
};
use super::{StoreError, exr_io, write_atomic};
use reflectd_core::geometry::{CameraModel, Plane};
use reflectd_core::image::Image;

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
        // The manifest first: a crash before it leaves an empty folder (scan into it
        // again), one after it a session that resumes.
        std::fs::create_dir_all(dir).map_err(write_err)?;
        let manifest = StackManifest {
            format: FORMAT.to_string(),
            camera,
            surface,
            white_reflectance: None,
            frames: Vec::new(),
            ground_truth: None,
            capture: Some(capture),
        };
        write_atomic(&dir.join(MANIFEST_FILE), manifest.to_json().as_bytes())?;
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
            manifest,
            journal,
            flat_fields: Default::default(),
        };
        session.journal(JournalEvent::SessionCreated)?;
        Ok(session)
    }

    /// Open a session folder written before (a capture that stopped part-way) to go on
    /// writing it, and what it holds: rebuilt from its journal and its manifest, trusting
    /// only what both record and what is on disk. A frame is kept when the journal lists
    /// it, the manifest lists it, and its file decodes whole at the camera's size (and so
    /// is every frame before it); a flat field when the journal lists it and its file
    /// decodes so. A journal line cut short by a crash is dropped from the file (it
    /// recorded nothing).
    pub fn reopen(dir: &Path) -> Result<(SessionWriter, Reopened), ReopenError> {
        let mut manifest = Stack::read_manifest(dir)?;
        let journal_path = dir.join(JOURNAL_FILE);
        // A crash right after the manifest's first write leaves no journal: it had
        // recorded nothing.
        let Journal { lines, torn_tail } = match journal_path.exists() {
            true => journal::read(&journal_path)?,
            false => Journal::default(),
        };
        std::fs::create_dir_all(dir.join("frames")).map_err(|error| StoreError::Write {
            path: dir.join("frames"),
            error,
        })?;
        let size = (manifest.camera.width, manifest.camera.height);
        let mut rejected = Vec::new();
        // On disk, whole, and the manifest's size: a file that fails is reported and its
        // light taken again, never trusted.
        let mut sound = |name: &str| match exr_io::read_rgb(&dir.join(name)) {
            Ok(image) if (image.width, image.height) == size => true,
            Ok(image) => {
                rejected.push(format!(
                    "{name} is {}x{} but the stack's camera is {}x{}",
                    image.width, image.height, size.0, size.1
                ));
                false
            }
            Err(e) => {
                rejected.push(e.to_string());
                false
            }
        };
        let mut journalled_frames = std::collections::BTreeSet::new();
        let mut flat_fields = std::collections::BTreeMap::new();
        for line in &lines {
            match &line.event {
                JournalEvent::Frame { index, image } => {
                    journalled_frames.insert((*index, image.clone()));
                }
                JournalEvent::FlatField { led, image } if sound(image) => {
                    flat_fields.insert(*led, image.clone());
                }
                _ => {}
            }
        }
        // The frames in order, up to the first that is not durable: the stack's indices
        // stay the manifest's.
        let kept = manifest
            .frames
            .iter()
            .enumerate()
            .take_while(|(i, f)| {
                journalled_frames.contains(&(*i, f.image.clone())) && sound(&f.image)
            })
            .count();
        let dropped = manifest.frames.len() - kept;
        manifest.frames.truncate(kept);
        let journal = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&journal_path)
            .map_err(|error| StoreError::Write {
                path: journal_path.clone(),
                error,
            })?;
        if let Some((at, _)) = &torn_tail {
            journal.set_len(*at).map_err(|error| StoreError::Write {
                path: journal_path.clone(),
                error,
            })?;
        }
        let reopened = Reopened {
            events: lines.into_iter().map(|l| l.event).collect(),
            frames: kept,
            dropped_frames: dropped,
            torn_tail: torn_tail.map(|(_, text)| text),
            rejected,
        };
        let session = SessionWriter {
            dir: dir.to_owned(),
            manifest,
            journal,
            flat_fields,
        };
        Ok((session, reopened))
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
        self.journal(JournalEvent::Frame {
            index: self.manifest.frames.len(),
            image: entry.image.clone(),
        })?;
        self.manifest.frames.push(entry);
        if let Err(e) = self.write_manifest() {
            // Not listed after all: the light is taken again and listed then.
            self.manifest.frames.pop();
            return Err(e);
        }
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
        self.journal(JournalEvent::FlatField {
            led,
            image: name.clone(),
        })?;
        let before = self.manifest.white_reflectance.replace(white_reflectance);
        if let Err(e) = self.write_manifest() {
            self.manifest.white_reflectance = before;
            return Err(e);
        }
        self.flat_fields.insert(led, name);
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

    /// The white-board frames on disk, by light.
    pub fn flat_fields(&self) -> &std::collections::BTreeMap<usize, String> {
        &self.flat_fields
    }

    /// Append one event line, stamped now, and fsync it.
    pub fn journal(&mut self, event: JournalEvent) -> Result<(), StoreError> {
        let err = |error| StoreError::Write {
            path: self.dir.join(JOURNAL_FILE),
            error,
        };
        let line = JournalLine {
            event,
            at: now_rfc3339(),
        };
        self.journal
            .write_all(line.to_line().as_bytes())
            .map_err(err)?;
        self.journal.sync_data().map_err(err)
    }

    fn write_manifest(&mut self) -> Result<(), StoreError> {
        write_atomic(
            &self.dir.join(MANIFEST_FILE),
            self.manifest.to_json().as_bytes(),
        )
    }
}

/// What a reopened session folder holds.
#[derive(Clone, Debug, PartialEq)]
pub struct Reopened {
    /// Every whole line of its journal, in order.
    pub events: Vec<JournalEvent>,
    /// Frames durable on disk: the manifest's first `frames`.
    pub frames: usize,
    /// Frames the manifest listed beyond those, not trusted (not journalled, or their
    /// file is missing): to be taken again.
    pub dropped_frames: usize,
    /// The end of the journal a crash cut short, dropped.
    pub torn_tail: Option<String>,
    /// Frames and flat fields the journal lists whose file is missing, cut short, not an
    /// EXR, or not the camera's size: why each is taken again.
    pub rejected: Vec<String>,
}

/// Why a session folder cannot be reopened.
#[derive(Debug, thiserror::Error)]
pub enum ReopenError {
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Journal(#[from] JournalError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::manifest::LightSpec;
    use reflectd_core::profile::Profile;

    /// A session of a white board pass (2 flat fields) and 3 frames, as capture writes it.
    fn written(dir: &Path) -> String {
        let p = Profile::embedded_default();
        let mut s =
            SessionWriter::create(dir, p.camera_model(), p.surface, serde_json::json!({})).unwrap();
        let camera = p.camera_model();
        let image = Image::new(camera.width, camera.height, 3);
        for led in 0..2 {
            s.add_flat_field(led, &image, 0.95).unwrap();
        }
        for light in 0..3 {
            let entry = FrameEntry {
                led: Some(light),
                ..FrameEntry::new(
                    format!("frames/light_{light:02}.exr"),
                    LightSpec::Directional {
                        direction: glam::DVec3::Z,
                        intensity: None,
                    },
                )
            };
            s.add_frame(&image, entry).unwrap();
        }
        s.journal(JournalEvent::CaptureFinished { frames: 3 })
            .unwrap();
        std::fs::read_to_string(dir.join(JOURNAL_FILE)).unwrap()
    }

    #[test]
    fn a_session_reopens_with_what_its_journal_cut_at_any_line_records() {
        let dir = tempfile::tempdir().unwrap();
        let journal = written(dir.path());
        let lines: Vec<&str> = journal.split_inclusive('\n').collect();
        assert_eq!(lines.len(), 1 + 2 + 3 + 1);
        for cut in 0..=lines.len() {
            // Whole lines, then (short of the end) half of the next one.
            for torn in [false, true] {
                if torn && cut == lines.len() {
                    continue;
                }
                let mut text: String = lines[..cut].concat();
                if torn {
                    text.push_str(&lines[cut][..lines[cut].len() / 2]);
                }
                std::fs::write(dir.path().join(JOURNAL_FILE), &text).unwrap();
                let (session, reopened) = SessionWriter::reopen(dir.path()).unwrap();
                let flats = cut.saturating_sub(1).min(2);
                let frames = cut.saturating_sub(3).min(3);
                assert_eq!(session.flat_fields().len(), flats, "cut {cut} torn {torn}");
                assert_eq!(reopened.frames, frames, "cut {cut} torn {torn}");
                assert_eq!(session.manifest().frames.len(), frames);
                assert_eq!(reopened.dropped_frames, 3 - frames);
                assert_eq!(reopened.events.len(), cut);
                assert_eq!(reopened.torn_tail.is_some(), torn);
                // The torn half-line is gone from the file: what follows appends whole.
                let on_disk = std::fs::read_to_string(dir.path().join(JOURNAL_FILE)).unwrap();
                assert_eq!(on_disk, lines[..cut].concat());
            }
        }
    }

    #[test]
    fn a_frame_listed_but_missing_on_disk_is_not_trusted_nor_any_after_it() {
        let dir = tempfile::tempdir().unwrap();
        written(dir.path());
        std::fs::remove_file(dir.path().join("frames/light_01.exr")).unwrap();
        let (session, reopened) = SessionWriter::reopen(dir.path()).unwrap();
        assert_eq!((reopened.frames, reopened.dropped_frames), (1, 2));
        assert_eq!(session.manifest().frames.len(), 1);
    }

    #[test]
    fn a_frame_cut_short_or_of_the_wrong_size_is_reported_and_taken_again() {
        let dir = tempfile::tempdir().unwrap();
        written(dir.path());
        // Frame 1 half-written (a crash in a write the journal had not yet recorded
        // would not be listed; a disk that lost its tail would); frame 2 the wrong size.
        let one = dir.path().join("frames/light_01.exr");
        let bytes = std::fs::read(&one).unwrap();
        std::fs::write(&one, &bytes[..bytes.len() / 2]).unwrap();
        exr_io::write(
            &dir.path().join("frames/light_02.exr"),
            &Image::new(4, 3, 3),
        )
        .unwrap();
        let (session, reopened) = SessionWriter::reopen(dir.path()).unwrap();
        assert_eq!((reopened.frames, reopened.dropped_frames), (1, 2));
        assert_eq!(session.manifest().frames.len(), 1);
        assert_eq!(reopened.rejected.len(), 1, "{:?}", reopened.rejected);
        assert!(
            reopened.rejected[0].contains("light_01"),
            "{:?}",
            reopened.rejected
        );
        // With frame 1 whole again, frame 2's size is what stops the trust.
        std::fs::write(&one, &bytes).unwrap();
        let (_, reopened) = SessionWriter::reopen(dir.path()).unwrap();
        assert_eq!(reopened.frames, 2);
        assert!(
            reopened.rejected[0].contains("is 4x3 but the stack's camera is"),
            "{:?}",
            reopened.rejected
        );
    }

    #[test]
    fn a_folder_without_a_manifest_or_with_a_damaged_journal_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            SessionWriter::reopen(dir.path()),
            Err(ReopenError::Stack(StackError::NoManifest { .. }))
        ));
        let journal = written(dir.path());
        let damaged = journal.replacen("\"event\":\"frame\"", "\"event\":\"frme\"", 1);
        std::fs::write(dir.path().join(JOURNAL_FILE), damaged).unwrap();
        let e = SessionWriter::reopen(dir.path()).err().unwrap();
        assert!(e.to_string().contains("line 4"), "{e}");
    }
}
