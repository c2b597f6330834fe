//! Capture: a pure [`plan`] (profile -> ordered steps), the [`runner`] that walks it on the
//! devices, and the [`hdr`] merge of each light's bracket.

pub mod hdr;
pub mod plan;
pub mod runner;

pub use plan::{Step, plan, planned_lights};
pub use runner::{
    Capture, CaptureError, CaptureEvent, CaptureSummary, Control, FrameReady, Target, run,
};
