//! deploy/slurm/'s array jobs on a real one-node Slurm cluster (Debian's slurm-wlm and
//! munge, started by `tests/slurm/start-cluster`, which `tests/setup` runs): a simulated
//! stack reconstructed in three parts by `submit-stack.sh` (an array job per phase, each
//! after the last, then the merge), its maps checked against a single run's bit for bit;
//! and `reprocess-sessions.sbatch` over two session folders. Where no cluster can be
//! started (not root, no packages) it is skipped, saying why; with
//! `REFLECTD_REQUIRE_SLURM=1` (CI) that is a failure instead.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common;
use reflectd_reconstruct::pipeline::Recipe;
use tokio_util::sync::CancellationToken;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Start the cluster (or find it running); the reason where it cannot be.
fn cluster() -> Result<(), String> {
    let out = Command::new(repo().join("tests/slurm/start-cluster"))
        .output()
        .map_err(|e| format!("cannot run tests/slurm/start-cluster: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(String::from_utf8_lossy(&out.stderr).trim().to_string())
    }
}

/// Run a submission with a time limit, its logs (the jobs' `*.out` in `logs`) shown where
/// it fails.
fn run(mut command: Command, logs: &Path) {
    let out = command.output().unwrap();
    if !out.status.success() {
        let mut shown = String::new();
        for entry in std::fs::read_dir(logs).unwrap().flatten() {
            if entry.path().extension().is_some_and(|e| e == "out") {
                let text = std::fs::read_to_string(entry.path()).unwrap_or_default();
                shown += &format!("--- {}\n{text}\n", entry.path().display());
            }
        }
        panic!(
            "{command:?} failed: {}\n{}{}\n{shown}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// `command` with the reflectd under test, and at most five minutes.
fn submit(script: &str, args: &[&str]) -> Command {
    let mut c = Command::new("timeout");
    c.arg("300")
        .arg(repo().join("deploy/slurm").join(script))
        .args(args)
        .env("REFLECTD", env!("CARGO_BIN_EXE_reflectd"));
    c
}

#[test]
fn the_slurm_array_jobs_make_the_maps_of_one_run() {
    if let Err(why) = cluster() {
        if std::env::var_os("REFLECTD_REQUIRE_SLURM").is_some_and(|v| v == "1") {
            panic!("no Slurm cluster, and REFLECTD_REQUIRE_SLURM=1: {why}");
        }
        eprintln!("skipped: no Slurm cluster here: {why}");
        return;
    }
    let captured = tempfile::tempdir().unwrap();
    let stack = captured.path().join("s");
    tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(reflectd::scan::scan_simulated(
            &common::small_profile(160),
            &stack,
            &Recipe {
                method: &reflectd_reconstruct::methods::PhotometricStereo,
                ..Default::default()
            },
            &mut |_| {},
            &CancellationToken::new(),
        ))
        .unwrap();
    let single = common::copy_of_stack(&stack);
    reflectd_reconstruct::pipeline::reconstruct_dir(single.path(), &Recipe::default()).unwrap();

    // One large stack in three parts, read in bands of 16 rows.
    let parts = common::copy_of_stack(&stack);
    let dir = parts.path().to_str().unwrap();
    let mut c = submit("submit-stack.sh", &[dir, "3", "--band-rows", "16"]);
    c.env("WAIT", "1");
    run(c, parts.path());
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(parts.path().join("results/report.json")).unwrap())
            .unwrap();
    assert_eq!(report["parts"], 3);
    assert!(report["correction"].is_object(), "{report}");
    common::assert_same_maps(single.path(), parts.path());
    // Three parts' files for each of the three phases.
    let files = std::fs::read_dir(parts.path().join("parts"))
        .unwrap()
        .count();
    assert_eq!(files, 9);

    // Many sessions, one task each.
    let (a, b) = (common::copy_of_stack(&stack), common::copy_of_stack(&stack));
    let list = captured.path().join("sessions.txt");
    std::fs::write(
        &list,
        format!("{}\n{}\n", a.path().display(), b.path().display()),
    )
    .unwrap();
    let mut c = Command::new("timeout");
    c.arg("300")
        .arg("sbatch")
        .arg("--wait")
        .arg("--array=1-2")
        .arg(format!("--chdir={}", captured.path().display()))
        .arg(repo().join("deploy/slurm/reprocess-sessions.sbatch"))
        .arg(&list)
        .env("REFLECTD", env!("CARGO_BIN_EXE_reflectd"));
    run(c, captured.path());
    for session in [&a, &b] {
        common::assert_same_maps(single.path(), session.path());
    }
}
