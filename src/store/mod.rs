//! Session folders: frames, the [`journal`] and the manifest, written durably and read
//! back ([`session`]). The files themselves (EXR, PNG, `stack.json`) are `reflectd-core`'s.

pub mod journal;
pub mod session;

pub use reflectd_core::store::{StoreError, exr_io, manifest, png_io, write_atomic};
