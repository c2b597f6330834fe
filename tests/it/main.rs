//! Every integration test in one binary (one link instead of fourteen, as rust-analyzer
//! does), a module per boundary; `common` holds the one helper each boundary needs
//! (a simulated rig's profile, a daemon on a free port, a panel on a pseudo-terminal, a
//! session folder).

mod common;

mod api_contract;
mod daemon_api;
mod dose;
mod export;
mod fit_sim;
mod fuzz;
mod hdr;
mod hil_arm;
mod hil_pty;
mod import;
mod large_frames;
mod load;
mod mesh;
mod metadata;
mod panel_link;
mod profiles;
mod reconstruct_stack;
mod resume;
mod sampling;
mod scan_sim;
mod sim_arm;
mod sim_stack;
mod slurm;
mod soak;
mod tls;
mod ward;
mod web_page;
