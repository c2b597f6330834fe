//! Capture: a pure [`plan`] (profile -> ordered steps), the pure [`walk`] through it (next
//! step, retake, suspend, pause at a light boundary, where to begin again), and the
//! [`runner`] that executes the walk on the devices (each light's bracket merged by
//! `reflectd_reconstruct::hdr`).

pub mod plan;
pub mod runner;
pub mod walk;

pub use plan::{Step, plan, planned_lights};
pub use runner::{
    Capture, CaptureError, CaptureEvent, CaptureSummary, Control, FrameReady, Target, run,
};
