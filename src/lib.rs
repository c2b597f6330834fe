//! reflectd: a capture daemon for museum reflectance imaging.
//!
//! See `ARCHITECTURE.md` for the bird's-eye view. In short: [`profile`] describes a rig,
//! [`device`] talks to its lights and camera, [`capture`] plans and runs a session and
//! merges each light's bracket to HDR, [`store`] puts frames and manifests on disk,
//! [`reconstruct`] turns a stack into normal and albedo maps, and [`worker`] bridges the
//! async capture side to the synchronous reconstruction.

pub mod capture;
pub mod cli;
pub mod daemon;
pub mod device;
pub mod geometry;
pub mod image;
pub mod profile;
pub mod reconstruct;
pub mod scan;
pub mod store;
pub mod worker;
