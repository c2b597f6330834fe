//! A UVC (USB video class) camera. [`settle`] decides which frames to keep and which mode
//! to stream, and is always built and tested; the camera itself ([`UvcCamera`], through
//! `nokhwa`'s V4L2 backend) needs the `uvc` cargo feature, whose bindings need
//! `libclang1-14` at build time.

pub mod settle;

#[cfg(feature = "uvc")]
mod camera;
#[cfg(feature = "uvc")]
pub use camera::UvcCamera;
