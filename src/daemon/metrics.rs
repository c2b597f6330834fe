//! What the daemon counts, for Prometheus (`GET /metrics`, text format 0.0.4): frames
//! captured, sessions by how they ended, capture and reconstruction time, device faults,
//! and the light dose the artworks received.

use std::fmt::Write;
use std::sync::Mutex;

#[derive(Debug, Default)]
struct Counts {
    frames: u64,
    sessions_completed: u64,
    sessions_aborted: u64,
    sessions_failed: u64,
    capture_s: f64,
    reconstruction_s: f64,
    device_faults: u64,
    bracket_retakes: u64,
    light_dose_s: f64,
    light_dose_lux_s: f64,
}

#[derive(Debug, Default)]
pub struct Metrics(Mutex<Counts>);

/// How a session ended, for the counters.
pub enum Ended {
    Completed,
    Aborted,
    Failed,
}

impl Metrics {
    fn with(&self, f: impl FnOnce(&mut Counts)) {
        f(&mut self.0.lock().unwrap_or_else(|e| e.into_inner()));
    }

    pub fn frame(&self) {
        self.with(|c| c.frames += 1);
    }

    pub fn device_fault(&self) {
        self.with(|c| c.device_faults += 1);
    }

    pub fn retake(&self) {
        self.with(|c| c.bracket_retakes += 1);
    }

    /// A bracket gave an artwork `lux_s` lx·s (the ledger has committed it).
    pub fn dose(&self, lux_s: f64) {
        self.with(|c| c.light_dose_lux_s += lux_s);
    }

    /// A session ended after `capture_s` of capture and `reconstruction_s` of fitting,
    /// its lights on for `dose_s` in all.
    pub fn ended(&self, how: Ended, capture_s: f64, reconstruction_s: f64, dose_s: f64) {
        self.with(|c| {
            match how {
                Ended::Completed => c.sessions_completed += 1,
                Ended::Aborted => c.sessions_aborted += 1,
                Ended::Failed => c.sessions_failed += 1,
            }
            c.capture_s += capture_s;
            c.reconstruction_s += reconstruction_s;
            c.light_dose_s += dose_s;
        });
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let c = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let mut out = String::new();
        let mut counter = |name: &str, help: &str, samples: &[(&str, f64)]| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} counter");
            for (labels, value) in samples {
                let _ = writeln!(out, "{name}{labels} {value}");
            }
        };
        counter(
            "reflectd_frames_captured_total",
            "HDR frames written (white-board frames included).",
            &[("", c.frames as f64)],
        );
        counter(
            "reflectd_sessions_total",
            "Sessions ended, by how.",
            &[
                ("{outcome=\"completed\"}", c.sessions_completed as f64),
                ("{outcome=\"aborted\"}", c.sessions_aborted as f64),
                ("{outcome=\"failed\"}", c.sessions_failed as f64),
            ],
        );
        counter(
            "reflectd_capture_seconds_total",
            "Wall time sessions spent capturing and reconstructing.",
            &[("", c.capture_s)],
        );
        counter(
            "reflectd_reconstruction_seconds_total",
            "Time the per-pixel fits took (report.json timings).",
            &[("", c.reconstruction_s)],
        );
        counter(
            "reflectd_device_faults_total",
            "Device faults that suspended a capture.",
            &[("", c.device_faults as f64)],
        );
        counter(
            "reflectd_bracket_retakes_total",
            "Brackets taken again because the light was not as set.",
            &[("", c.bracket_retakes as f64)],
        );
        counter(
            "reflectd_light_dose_seconds_total",
            "Seconds of light on artworks (every frame's on-time).",
            &[("", c.light_dose_s)],
        );
        counter(
            "reflectd_light_dose_lux_hours_total",
            "Light dose given to artworks at their brightest point, lx·h (every bracket, from the controllers' on-time).",
            &[("", c.light_dose_lux_s / crate::dose::LUX_S_PER_LUX_H)],
        );
        out
    }
}
