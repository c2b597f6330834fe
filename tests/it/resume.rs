//! Crash-safe sessions: `reflectd scan` killed (SIGKILL, as a crash or a power cut would
//! stop it) at seeded random moments, then `reflectd scan --resume DIR`. Every resumed
//! session holds the frames and flat fields of an uninterrupted run of the same plan, bit
//! for bit, and the same manifest but for its wall-clock fields (when each frame was
//! taken and how long its light was on, by the computer's clock); no frame is lost.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use serde_json::Value;

use crate::common;

fn reflectd() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_reflectd"));
    command.stdout(Stdio::null()).stderr(Stdio::piped());
    command
}

/// The manifest without what the computer's clock decides.
fn manifest_without_clocks(dir: &Path) -> Value {
    let mut m: Value =
        serde_json::from_slice(&std::fs::read(dir.join("stack.json")).unwrap()).unwrap();
    for f in m["frames"].as_array_mut().unwrap() {
        let f = f.as_object_mut().unwrap();
        f.remove("captured_at");
        f.remove("light_on_s");
    }
    m["capture"].as_object_mut().unwrap().remove("started");
    m
}

fn frames_in_journal(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("journal.jsonl"))
        .map(|j| j.matches("\"event\":\"frame\"").count())
        .unwrap_or(0)
}

/// Wait until the session's manifest exists (or the process has ended); how long that took.
fn until_the_folder(dir: &Path, child: &mut std::process::Child) -> Duration {
    let started = Instant::now();
    while !dir.join("stack.json").is_file() && child.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(2));
    }
    started.elapsed()
}

/// What the kills found and what resuming did.
#[derive(Debug, Default)]
struct Sweep {
    kills: usize,
    /// Killed before the manifest's first write: an empty folder, scanned into again.
    before_the_folder: usize,
    /// Killed with some but not all frames durable.
    mid_capture: usize,
    /// Killed with every frame durable (in the reconstruction).
    after_capture: usize,
    frames_compared: usize,
}

/// Run `profile` once uninterrupted, then `kills` times killed at a seeded random moment
/// within the uninterrupted run's time and resumed; compare each with the first.
fn kill_and_resume(profile: &toml::Table, kills: usize, seed: u64) -> Sweep {
    let work = tempfile::tempdir().unwrap();
    let file = work.path().join("rig.toml");
    std::fs::write(&file, toml::to_string(profile).unwrap()).unwrap();
    let scan = |out: &Path| {
        let mut c = reflectd();
        c.args(["scan", "--method", "ps", "--profile"])
            .arg(&file)
            .arg("--out")
            .arg(out);
        c
    };
    // The uninterrupted run, timed: from its start, and from its folder's first write
    // (building the simulated scene comes before it).
    let reference = work.path().join("reference");
    let started = Instant::now();
    let mut child = scan(&reference).spawn().unwrap();
    let folder_at = until_the_folder(&reference, &mut child);
    let done = child.wait_with_output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let whole = started.elapsed();
    let after_folder = whole.saturating_sub(folder_at);
    let frames = frames_in_journal(&reference);
    let expected = manifest_without_clocks(&reference);

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut sweep = Sweep::default();
    for k in 0..kills {
        let dir: PathBuf = work.path().join(format!("killed-{k}"));
        let mut child = scan(&dir).spawn().unwrap();
        // Most kills fall while the session writes (frames, journal lines, manifests);
        // one in five anywhere in the run, its start included.
        let at = if k % 5 == 4 {
            whole.mul_f64(rng.random_range(0.0..1.0))
        } else {
            until_the_folder(&dir, &mut child);
            after_folder.mul_f64(rng.random_range(0.0..1.0))
        };
        std::thread::sleep(at);
        let _ = child.kill();
        child.wait().unwrap();
        sweep.kills += 1;
        let resumed = if dir.join("stack.json").is_file() {
            match frames_in_journal(&dir) {
                n if n == frames => sweep.after_capture += 1,
                _ => sweep.mid_capture += 1,
            }
            reflectd()
                .arg("scan")
                .arg("--resume")
                .arg(&dir)
                .output()
                .unwrap()
        } else {
            sweep.before_the_folder += 1;
            scan(&dir).output().unwrap()
        };
        assert!(
            resumed.status.success(),
            "kill {k} at {at:?}: {}",
            String::from_utf8_lossy(&resumed.stderr)
        );
        let compared = common::assert_same_frames(&reference, &dir);
        assert_eq!(compared, common::assert_same_frames(&dir, &reference));
        sweep.frames_compared += compared;
        assert_eq!(
            manifest_without_clocks(&dir),
            expected,
            "kill {k} at {at:?}"
        );
        assert!(dir.join("results/normal.exr").is_file());
    }
    eprintln!("{frames} frames a session, uninterrupted in {whole:?}: {sweep:?}");
    sweep
}

#[test]
fn an_led_session_killed_anywhere_resumes_to_the_uninterrupted_stack() {
    let sweep = kill_and_resume(&common::scaled(common::default_table(), 32), 10, 14);
    assert_eq!(sweep.kills, 10);
    // Four kills in five wait for the folder, so they find a session to resume (where in
    // it they fall, the machine's speed decides; each is checked whatever it hit).
    assert!(sweep.mid_capture + sweep.after_capture >= 8, "{sweep:?}");
}

#[test]
fn an_arm_session_killed_anywhere_resumes_to_the_uninterrupted_stack() {
    let mut t: toml::Table = include_str!("../../rig-profiles/hil-arm.toml")
        .parse()
        .unwrap();
    common::set(&mut t, "arm.device.link", "in-process".into());
    let sweep = kill_and_resume(&common::scaled(t, 32), 10, 15);
    assert!(sweep.mid_capture + sweep.after_capture >= 8, "{sweep:?}");
}

/// The longer sweep: `cargo test --test it resume::long -- --ignored`.
#[test]
#[ignore]
fn long_sweep_of_kills_on_both_rigs() {
    let led = kill_and_resume(&common::scaled(common::default_table(), 32), 100, 21);
    let mut t: toml::Table = include_str!("../../rig-profiles/hil-arm.toml")
        .parse()
        .unwrap();
    common::set(&mut t, "arm.device.link", "in-process".into());
    let arm = kill_and_resume(&common::scaled(t, 32), 100, 22);
    eprintln!("LED {led:?}\narm {arm:?}");
}
