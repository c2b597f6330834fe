//! reflectd's shared vocabulary, used by every other crate: the world frame and camera
//! model ([`geometry`]), images ([`image`]), rig profiles parsed and validated
//! ([`profile`]), and the stack on disk: the `stack.json` manifest, EXR and PNG files
//! ([`store`]).

pub mod geometry;
pub mod image;
pub mod profile;
pub mod store;
