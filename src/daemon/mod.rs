//! The daemon operators drive through HTTP (issue 5, being built): a scan session's state
//! machine ([`state`]) first.

pub mod state;
