//! A session's journal, `journal.jsonl`: one [`JournalEvent`] per line, each line
//! appended and fsynced before anyone is told of what it records, and read back by
//! [`read`] (what a resumed session is rebuilt from). A crash can cut the last line short;
//! that torn tail is reported, never trusted, and nothing before it is lost.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub const JOURNAL_FILE: &str = "journal.jsonl";

/// What happened to a session, in the order it happened.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "kebab-case", deny_unknown_fields)]
pub enum JournalEvent {
    /// The folder and its empty manifest exist.
    SessionCreated,
    /// The white board's frame under LED (or light position) `led` is on disk.
    FlatField { led: usize, image: String },
    /// Frame `index` of `stack.json` is on disk (the manifest lists it next).
    Frame { index: usize, image: String },
    /// The light was not as set when its bracket ended; the bracket was taken again.
    BracketRetaken { light: usize, reason: String },
    /// A device fault suspended the capture, dark (`light`: where it was; None while
    /// homing).
    Suspended {
        light: Option<usize>,
        reason: String,
    },
    /// The operator resumed it.
    Resumed { light: Option<usize> },
    /// A capture pass ended with every frame taken.
    CaptureFinished { frames: usize },
    /// A capture pass ended early.
    CaptureFailed { error: String },
}

/// One line: the event and when it was written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JournalLine {
    #[serde(flatten)]
    pub event: JournalEvent,
    /// RFC 3339, UTC, milliseconds.
    pub at: String,
}

impl JournalLine {
    /// The line as written: compact JSON and a newline.
    pub fn to_line(&self) -> String {
        let mut line = serde_json::to_string(self).expect("journal lines serialise");
        line.push('\n');
        line
    }
}

/// A journal read back.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Journal {
    pub lines: Vec<JournalLine>,
    /// Bytes at the end that do not make a whole line (a write cut short by a crash),
    /// and where they begin; they record nothing.
    pub torn_tail: Option<(u64, String)>,
}

#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("cannot read the journal {}: {error}", path.display())]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    /// A whole line (not the last) that is not a journal event: the journal was changed
    /// by something else, and cannot be trusted.
    #[error("{} line {line} is not a journal event ({error}): the journal is damaged; keep the folder and reconstruct what is in stack.json", path.display())]
    Corrupt {
        path: PathBuf,
        line: usize,
        error: String,
    },
}

/// Read the journal at `path`.
pub fn read(path: &Path) -> Result<Journal, JournalError> {
    let bytes = std::fs::read(path).map_err(|error| JournalError::Read {
        path: path.to_owned(),
        error,
    })?;
    parse(&bytes).map_err(|(line, error)| JournalError::Corrupt {
        path: path.to_owned(),
        line,
        error,
    })
}

/// The journal in `bytes`; a bad whole line is `(its number from 1, why)`.
pub fn parse(bytes: &[u8]) -> Result<Journal, (usize, String)> {
    let mut journal = Journal::default();
    let mut start = 0;
    for (number, chunk) in bytes.split_inclusive(|b| *b == b'\n').enumerate() {
        let whole = chunk.ends_with(b"\n");
        let parsed = std::str::from_utf8(chunk)
            .map_err(|e| e.to_string())
            .and_then(|text| serde_json::from_str::<JournalLine>(text).map_err(|e| e.to_string()));
        match (parsed, whole) {
            (Ok(line), true) => journal.lines.push(line),
            // The last bytes, with no newline: the write that a crash cut short.
            (_, false) => {
                journal.torn_tail = Some((start as u64, String::from_utf8_lossy(chunk).into()));
            }
            (Err(error), true) => return Err((number + 1, error)),
        }
        start += chunk.len();
    }
    Ok(journal)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(event: JournalEvent) -> JournalLine {
        JournalLine {
            event,
            at: "2026-12-16T20:00:00.000Z".into(),
        }
    }

    #[test]
    fn lines_keep_the_format_readers_already_match() {
        let l = line(JournalEvent::Frame {
            index: 3,
            image: "frames/light_03.exr".into(),
        });
        assert_eq!(
            l.to_line(),
            "{\"event\":\"frame\",\"index\":3,\"image\":\"frames/light_03.exr\",\"at\":\"2026-12-16T20:00:00.000Z\"}\n"
        );
        assert_eq!(
            line(JournalEvent::SessionCreated).to_line(),
            "{\"event\":\"session-created\",\"at\":\"2026-12-16T20:00:00.000Z\"}\n"
        );
    }

    #[test]
    fn a_journal_cut_anywhere_reads_back_every_whole_line_and_reports_the_rest() {
        let events = [
            JournalEvent::SessionCreated,
            JournalEvent::FlatField {
                led: 0,
                image: "flat/white_00.exr".into(),
            },
            JournalEvent::Suspended {
                light: Some(1),
                reason: "panel: timeout".into(),
            },
            JournalEvent::Resumed { light: Some(1) },
            JournalEvent::Frame {
                index: 0,
                image: "frames/light_00.exr".into(),
            },
            JournalEvent::CaptureFinished { frames: 1 },
        ];
        let text: String = events.iter().cloned().map(|e| line(e).to_line()).collect();
        let ends: Vec<usize> = text.match_indices('\n').map(|(i, _)| i + 1).collect();
        for cut in 0..=text.len() {
            let journal = parse(&text.as_bytes()[..cut]).unwrap();
            let whole = ends.iter().filter(|e| **e <= cut).count();
            let read: Vec<JournalEvent> = journal.lines.into_iter().map(|l| l.event).collect();
            assert_eq!(read, events[..whole], "cut at byte {cut}");
            let torn = cut > ends.get(whole.wrapping_sub(1)).copied().unwrap_or(0);
            assert_eq!(journal.torn_tail.is_some(), torn, "cut at byte {cut}");
        }
    }

    #[test]
    fn a_damaged_line_before_the_end_is_an_error_that_names_it() {
        let good = line(JournalEvent::SessionCreated).to_line();
        let text = format!("{good}{{\"event\":\"frame\"}}\n{good}");
        let (number, _) = parse(text.as_bytes()).unwrap_err();
        assert_eq!(number, 2);
    }
}
