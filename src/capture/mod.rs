//! Capture: a pure [`plan`] (profile -> ordered steps), and the [`runner`] that walks it
//! on the devices (each light's bracket merged by `reflectd_reconstruct::hdr`).

pub mod plan;
pub mod runner;

pub use plan::{Step, plan, planned_lights};
pub use runner::{
    Capture, CaptureError, CaptureEvent, CaptureSummary, Control, FrameReady, Target, run,
};
