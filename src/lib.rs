//! reflectd: a capture daemon for museum reflectance imaging.
//!
//! See `ARCHITECTURE.md` for the bird's-eye view. This crate is the top of the workspace:
//! [`capture`] plans and runs a session on the devices of `reflectd-devices`, [`store`]
//! keeps its folder durable, [`pool`] hands the frames to the synchronous pipeline of
//! `reflectd-reconstruct` and runs the reconstructions, [`scan`] is the one session flow,
//! and [`daemon`] and [`cli`] are what operators drive. The shared vocabulary (geometry, images, profiles, the stack
//! manifest) is `reflectd-core`.

pub mod capture;
pub mod cli;
pub mod daemon;
pub mod dose;
pub mod import;
pub mod pool;
pub mod priority;
pub mod scan;
pub mod sim_stack;
pub mod store;
