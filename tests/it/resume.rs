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

/// What happens to the output drive mid-capture, on the camera's `at`-th exposure.
#[derive(Clone, Copy, Debug, PartialEq)]
enum DriveFault {
    /// The session's folder turns read-only (a read-only bind mount laid over it).
    ReadOnly,
    /// The drive is unplugged: the mount holding the sessions goes (lazily, as the
    /// kernel does when a USB drive vanishes), leaving an empty folder in its place.
    Unplugged,
}

fn run(program: &str, args: &[&str]) -> bool {
    Command::new(program)
        .args(args)
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// A camera that does `fault` to the drive at its `at`-th exposure.
struct DriveFaulting {
    camera: reflectd_devices::sim::SimCamera,
    fault: DriveFault,
    root: PathBuf,
    session: PathBuf,
    at: usize,
    taken: usize,
}

#[async_trait::async_trait]
impl reflectd_devices::Camera for DriveFaulting {
    fn resolution(&self) -> (u32, u32) {
        self.camera.resolution()
    }

    async fn capture(
        &mut self,
        exposure_s: f64,
    ) -> Result<reflectd_core::image::RawFrame, reflectd_devices::DeviceError> {
        self.taken += 1;
        if self.taken == self.at {
            let session = self.session.to_str().unwrap();
            let done = match self.fault {
                DriveFault::ReadOnly => {
                    run("mount", &["--bind", session, session])
                        && run("mount", &["-o", "remount,bind,ro", session])
                }
                DriveFault::Unplugged => run("umount", &["-l", self.root.to_str().unwrap()]),
            };
            assert!(done, "{:?} could not be done", self.fault);
        }
        self.camera.capture(exposure_s).await
    }
}

/// Why a capture was suspended, and what was lit meanwhile.
type Suspension = (String, Option<(usize, u16)>);

/// The operator who puts the drive right while the capture is suspended, and checks it
/// is dark meanwhile.
struct MendsTheDrive {
    rig: reflectd_devices::sim::SimRig,
    fault: DriveFault,
    backing: PathBuf,
    root: PathBuf,
    session: PathBuf,
    reasons: std::sync::Mutex<Vec<Suspension>>,
}

#[async_trait::async_trait]
impl reflectd::capture::Control for MendsTheDrive {
    async fn boundary(&self) {}
    async fn suspended(&self, reason: &str) -> bool {
        self.reasons
            .lock()
            .unwrap()
            .push((reason.to_string(), self.rig.lit()));
        let mended = match self.fault {
            DriveFault::ReadOnly => run("umount", &[self.session.to_str().unwrap()]),
            DriveFault::Unplugged => run(
                "mount",
                &[
                    "--bind",
                    self.backing.to_str().unwrap(),
                    self.root.to_str().unwrap(),
                ],
            ),
        };
        assert!(mended, "{:?} could not be mended", self.fault);
        true
    }
}

/// The session's folder turns read-only, or its drive is unplugged, in the middle of a
/// capture: the capture suspends dark, saying what happened and what to do; what was
/// durable stays; once the drive is right again, resume takes the light again and the
/// stack is an uninterrupted capture's, frame for frame. Real mounts (a bind mount of
/// the sessions' folder), where the test may make them; skipped with a reason elsewhere.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_folder_turned_read_only_or_an_unplugged_drive_suspends_dark_until_mended() {
    use reflectd::capture::{self, Capture, Target};
    use reflectd_devices::sim::SimRig;
    let profile = common::small_profile(48);
    let exposures = profile.bracket.exposures.len();
    let clean = tempfile::tempdir().unwrap();
    let capture_into =
        async |dir: &Path,
               camera: &mut dyn reflectd_devices::Camera,
               rig: &SimRig,
               control: Option<&dyn reflectd::capture::Control>| {
            let mut session = common::session(&profile, dir);
            let steps = capture::plan(&profile, None);
            capture::run(Capture {
                profile: &profile,
                target: Target::Object,
                steps: &steps,
                lights: &mut rig.lights(),
                positioner: None,
                camera,
                session: &mut session,
                frames_out: None,
                on_event: &mut |_| {},
                cancel: &tokio_util::sync::CancellationToken::new(),
                control,
                from_light: 0,
                dose: None,
            })
            .await
            .unwrap()
        };
    let rig = SimRig::from_profile(&profile).unwrap();
    capture_into(&clean.path().join("s"), &mut rig.camera(), &rig, None).await;
    for fault in [DriveFault::ReadOnly, DriveFault::Unplugged] {
        let backing = tempfile::tempdir().unwrap();
        let root = tempfile::tempdir().unwrap();
        let (backing_path, root_path) = (backing.path().to_owned(), root.path().to_owned());
        if !run(
            "mount",
            &[
                "--bind",
                backing_path.to_str().unwrap(),
                root_path.to_str().unwrap(),
            ],
        ) {
            eprintln!("skipped: cannot make a bind mount here (it needs root or CAP_SYS_ADMIN)");
            return;
        }
        let session = root_path.join("s");
        // Whatever an assertion leaves mounted goes with the test.
        struct Unmount(Vec<PathBuf>);
        impl Drop for Unmount {
            fn drop(&mut self) {
                for path in &self.0 {
                    let _ = run("umount", &["-l", path.to_str().unwrap()]);
                }
            }
        }
        let _unmount = Unmount(vec![session.clone(), root_path.clone()]);
        let rig = SimRig::from_profile(&profile).unwrap();
        let mut camera = DriveFaulting {
            camera: rig.camera(),
            fault,
            root: root_path.clone(),
            session: session.clone(),
            // The second exposure of the sixth light.
            at: 5 * exposures + 2,
            taken: 0,
        };
        let operator = MendsTheDrive {
            rig: rig.clone(),
            fault,
            backing: backing_path.clone(),
            root: root_path.clone(),
            session: session.clone(),
            reasons: Default::default(),
        };
        let summary = capture_into(&session, &mut camera, &rig, Some(&operator)).await;
        assert_eq!(summary.frames, 16, "{fault:?}");
        assert_eq!(rig.lit(), None);
        let reasons = operator.reasons.lock().unwrap().clone();
        assert_eq!(reasons.len(), 1, "{fault:?}: {reasons:?}");
        let (reason, lit) = &reasons[0];
        assert_eq!(*lit, None, "lit while suspended for {fault:?}");
        let said = match fault {
            DriveFault::ReadOnly => "Read-only file system",
            DriveFault::Unplugged => "No such file or directory",
        };
        assert!(reason.contains(said), "{fault:?}: {reason}");
        assert!(
            reason.contains("bring the drive back, then resume"),
            "{reason}"
        );
        // Every frame is on the drive's own folder, as an uninterrupted capture took it.
        assert_eq!(
            common::assert_same_frames(&clean.path().join("s"), &backing_path.join("s")),
            16,
            "{fault:?}"
        );
    }
}
