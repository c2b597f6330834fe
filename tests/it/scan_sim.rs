//! End to end on the simulated 16-LED rig: capture, HDR, photometric stereo, checked
//! against the scene's ground truth; and the lights are off whatever ends a capture.

use crate::common;

use std::sync::{Arc, Mutex};

use async_trait::async_trait;
use reflectd::capture::{self, Capture, CaptureError, CaptureEvent, Target};
use reflectd_core::store::manifest::Stack;
use reflectd_devices::sim::{SimCamera, SimLights, SimRig};
use reflectd_devices::{Camera, DeviceError, LightInfo, LightSource, LightStatus, RawFrame};
use tokio_util::sync::CancellationToken;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_writes_sixteen_frames_and_maps_within_three_degrees_off_the_varnish() {
    let profile = common::small_profile(400);
    let dir = tempfile::tempdir().unwrap();
    let session = dir.path().join("session");
    let mut events = Vec::new();
    let ps = reflectd_reconstruct::pipeline::Recipe {
        method: &reflectd_reconstruct::methods::PhotometricStereo,
        ..Default::default()
    };
    let outcome = reflectd::scan::scan_simulated(
        &profile,
        &session,
        &ps,
        &mut |e| events.push(e),
        &CancellationToken::new(),
    )
    .await
    .unwrap();
    assert_eq!(outcome.capture.frames, 16);
    assert_eq!(outcome.capture.exposures, 16 * 4);
    let written = events
        .iter()
        .filter(|e| matches!(e, CaptureEvent::FrameWritten { .. }))
        .count();
    assert_eq!(
        written, 32,
        "16 white-board frames, then 16 of the painting"
    );

    // Frames on disk, listed in the manifest, which reads back as a valid stack.
    let stack = Stack::open(&session).unwrap();
    assert_eq!(stack.manifest.frames.len(), 16);
    for (k, f) in stack.manifest.frames.iter().enumerate() {
        assert_eq!(f.image, format!("frames/light_{k:02}.exr"));
        let flat = f
            .flat_field
            .as_ref()
            .expect("the default rig takes flat fields");
        assert_eq!(flat, &format!("flat/white_{k:02}.exr"));
        assert!(session.join(flat).is_file());
        assert!(session.join(&f.image).is_file());
        assert_eq!(f.exposures_s.as_ref().unwrap().len(), 4);
    }
    let journal = std::fs::read_to_string(session.join("journal.jsonl")).unwrap();
    assert_eq!(journal.matches("\"event\":\"frame\"").count(), 16);
    assert_eq!(journal.matches("\"event\":\"flat-field\"").count(), 16);
    assert_eq!(stack.manifest.white_reflectance, Some(0.95));
    for f in [
        "normal.exr",
        "albedo.exr",
        "normal.png",
        "albedo.png",
        "report.json",
    ] {
        assert!(session.join("results").join(f).is_file(), "{f}");
    }

    let gt = outcome
        .report
        .ground_truth
        .expect("simulated scenes carry ground truth");
    let matte = gt.matte.expect("the scene has a matte region");
    let glossy = gt.glossy.expect("the scene has a glossy region");
    eprintln!(
        "normal error: all {:.2} deg (median {:.2}, p95 {:.2}); matte {:.2}; glossy {:.2}",
        gt.all.normal.mean_deg,
        gt.all.normal.median_deg,
        gt.all.normal.p95_deg,
        matte.normal.mean_deg,
        glossy.normal.mean_deg
    );
    assert!(
        matte.normal.mean_deg < 3.0,
        "matte mean {:.2} deg",
        matte.normal.mean_deg
    );
    assert!(matte.normal.median_deg < 3.0);
    assert!(
        gt.all.normal.mean_deg < 5.0,
        "all {:.2} deg",
        gt.all.normal.mean_deg
    );
    assert_eq!(gt.invalid_pixels, 0);
    // The Fresnel-attenuated diffuse and the unknown LED spread bias albedo by a few percent, no more.
    for r in matte.albedo.median_ratio {
        assert!((0.8..1.1).contains(&r), "albedo ratio {r}");
    }
}

/// A camera that fails (or panics) at its `fail_at`-th exposure.
struct Faulty {
    inner: SimCamera,
    taken: usize,
    fail_at: usize,
    panic: bool,
}

#[async_trait]
impl Camera for Faulty {
    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }

    async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        self.taken += 1;
        if self.taken == self.fail_at {
            if self.panic {
                panic!("the camera driver crashed");
            }
            return Err(DeviceError::Disconnected {
                device: "test camera".into(),
                message: "USB cable pulled".into(),
            });
        }
        self.inner.capture(exposure_s).await
    }
}

async fn capture_with(
    rig: &SimRig,
    camera: &mut dyn Camera,
    cancel_at_light: Option<usize>,
) -> (
    Result<capture::CaptureSummary, CaptureError>,
    Option<(usize, u16)>,
    tempfile::TempDir,
) {
    capture_lit_by(rig, &mut rig.lights(), camera, cancel_at_light).await
}

/// [`capture_with`], the rig's lights driven through `lights`.
async fn capture_lit_by(
    rig: &SimRig,
    lights: &mut dyn LightSource,
    camera: &mut dyn Camera,
    cancel_at_light: Option<usize>,
) -> (
    Result<capture::CaptureSummary, CaptureError>,
    Option<(usize, u16)>,
    tempfile::TempDir,
) {
    let profile = common::small_profile(64);
    let dir = tempfile::tempdir().unwrap();
    let mut session = common::session(&profile, &dir.path().join("s"));
    let steps = capture::plan(&profile, None);
    let cancel = CancellationToken::new();
    let trigger = cancel.clone();
    let mut on_event = move |e: CaptureEvent| {
        if let (CaptureEvent::LightStarted { frame, .. }, Some(at)) = (e, cancel_at_light) {
            if frame == at {
                trigger.cancel();
            }
        }
    };
    let result = capture::run(Capture {
        profile: &profile,
        target: Target::Object,
        steps: &steps,
        lights,
        positioner: None,
        camera,
        session: &mut session,
        frames_out: None,
        on_event: &mut on_event,
        cancel: &cancel,
        control: None,
        from_light: 0,
        dose: None,
    })
    .await;
    (result, rig.lit(), dir)
}

#[tokio::test]
async fn lights_are_off_after_a_camera_error_mid_bracket() {
    let rig = SimRig::from_profile(&common::small_profile(64)).unwrap();
    let mut camera = Faulty {
        inner: rig.camera(),
        taken: 0,
        fail_at: 7,
        panic: false,
    };
    let (result, lit, dir) = capture_with(&rig, &mut camera, None).await;
    let err = result.unwrap_err();
    assert!(matches!(err, CaptureError::Device { .. }), "{err}");
    assert!(err.to_string().contains("USB cable pulled"), "{err}");
    assert_eq!(lit, None, "a light was left on");
    // Exposure 7 is in the second light's bracket: only the first frame landed.
    let stack: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("s/stack.json")).unwrap())
            .unwrap();
    assert_eq!(stack["frames"].as_array().unwrap().len(), 1);
}

#[tokio::test]
async fn lights_are_off_after_a_panic_in_a_device() {
    let rig = SimRig::from_profile(&common::small_profile(64)).unwrap();
    let mut camera = Faulty {
        inner: rig.camera(),
        taken: 0,
        fail_at: 3,
        panic: true,
    };
    let (result, lit, _dir) = capture_with(&rig, &mut camera, None).await;
    match result {
        Err(CaptureError::Panicked(message)) => assert!(message.contains("camera driver crashed")),
        other => panic!("expected a panic to be caught, got {other:?}"),
    }
    assert_eq!(lit, None, "a light was left on");
}

#[tokio::test]
async fn lights_are_off_after_cancellation_mid_light() {
    let rig = SimRig::from_profile(&common::small_profile(64)).unwrap();
    let mut camera = rig.camera();
    let (result, lit, dir) = capture_with(&rig, &mut camera, Some(5)).await;
    assert!(matches!(result, Err(CaptureError::Cancelled)), "{result:?}");
    assert_eq!(lit, None, "a light was left on");
    let journal = std::fs::read_to_string(dir.path().join("s/journal.jsonl")).unwrap();
    assert!(
        journal.contains("capture-failed") && journal.contains("cancelled"),
        "{journal}"
    );
    assert_eq!(journal.matches("\"event\":\"frame\"").count(), 5);
}

#[test]
fn the_scan_command_writes_a_session_and_refuses_to_overwrite_one() {
    let dir = tempfile::tempdir().unwrap();
    let mut table = common::default_table();
    common::set(&mut table, "camera.width", 96.into());
    common::set(&mut table, "camera.height", 72.into());
    for (key, value) in [("fx", 432.0), ("fy", 432.0), ("cx", 48.0), ("cy", 36.0)] {
        common::set(
            &mut table,
            &format!("camera.intrinsics.{key}"),
            value.into(),
        );
    }
    let profile = dir.path().join("small.toml");
    std::fs::write(&profile, toml::to_string(&table).unwrap()).unwrap();
    let session = dir.path().join("session");
    let scan = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
            .args(["scan", "--profile"])
            .arg(&profile)
            .arg("--out")
            .arg(&session)
            .output()
            .unwrap()
    };
    let out = scan();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("normal error  matte: mean"), "{stdout}");
    let frames = std::fs::read_dir(session.join("frames")).unwrap().count();
    assert_eq!(frames, 16);
    let before = std::fs::read(session.join("stack.json")).unwrap();

    let again = scan();
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert_eq!(again.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("exists and is not empty"), "{stderr}");
    assert_eq!(std::fs::read(session.join("stack.json")).unwrap(), before);
}

/// `reflectd scan` on a simulated rig whose white board the operator lays: it asks at
/// the terminal, twice, and goes on at each Enter; with no answer (input closed) it stops
/// and says why.
#[test]
fn the_cli_asks_the_operator_to_lay_the_white_board() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let mut t = common::scaled(common::default_table(), 64);
    common::set(&mut t, "calibration.white_board_by", "operator".into());
    let profile = dir.path().join("operator.toml");
    std::fs::write(&profile, toml::to_string(&t).unwrap()).unwrap();
    let scan = |answers: &'static [u8], out: &str| {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
            .args(["scan", "--method", "ps", "--profile"])
            .arg(&profile)
            .arg("--out")
            .arg(dir.path().join(out))
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(answers).unwrap();
        child.wait_with_output().unwrap()
    };
    let done = scan(b"\n\n", "answered");
    let stdout = String::from_utf8_lossy(&done.stdout);
    assert!(
        done.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let laid = stdout
        .find("Lay the white board (reflectance 0.95)")
        .expect("asked to lay it");
    let away = stdout
        .find("Take the white board away")
        .expect("asked to take it away");
    assert!(laid < away);
    let stack = Stack::open(&dir.path().join("answered")).unwrap();
    assert_eq!(stack.manifest.frames.len(), 16);

    let unanswered = scan(b"", "unanswered");
    assert!(!unanswered.status.success());
    let stderr = String::from_utf8_lossy(&unanswered.stderr);
    assert!(stderr.contains("standard input is closed"), "{stderr}");
}

/// The fit of an aborted session stops part-way: cancelled at its first progress report,
/// the pool's job ends `Cancelled` and writes no results, and the pool goes on to
/// reconstruct the next job whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_reconstruction_stops_its_fit_and_writes_nothing() {
    use reflectd::pool::ReconstructionPool;
    use reflectd::scan::{self, Links, Plan, RigSource, Steering};
    use reflectd_reconstruct::ReconstructError;
    use reflectd_reconstruct::pipeline::{PipelineError, Recipe, Stage};

    let profile = common::small_profile(64);
    let dir = tempfile::tempdir().unwrap();
    let sim = scan::build_sim_rig(&profile).await.unwrap();
    let recipe = Recipe::default();
    let plan = Plan {
        profile: &profile,
        lights: None,
        recipe: &recipe,
        artwork: None,
    };
    let pool = ReconstructionPool::start(reflectd::pool::Threads::EveryCore).unwrap();
    let mut captures = Vec::new();
    for name in ["aborted", "next"] {
        let rig = scan::open_rig(
            &profile,
            RigSource::Simulated {
                rig: &sim,
                links: Links::default(),
            },
        )
        .await
        .unwrap();
        let steering = Steering {
            on_event: &mut |_| {},
            cancel: &CancellationToken::new(),
            control: None,
            dose: None,
        };
        let captured = scan::capture(plan, rig, &dir.path().join(name), None, steering)
            .await
            .unwrap();
        assert_eq!(captured.summary.frames, 16);
        captures.push(captured);
    }
    let next = captures.pop().unwrap();
    let aborted = captures.pop().unwrap();

    let abort = CancellationToken::new();
    let stop = abort.clone();
    let on_stage = Arc::new(move |stage| {
        if let Stage::Fit { done, .. } = stage {
            if done > 0 {
                stop.cancel();
            }
        }
    });
    let e = pool
        .reconstruct(aborted.intake, on_stage, abort)
        .await
        .unwrap_err();
    assert!(
        matches!(e, PipelineError::Reconstruct(ReconstructError::Cancelled)),
        "{e}"
    );
    assert!(!dir.path().join("aborted/results/report.json").exists());

    let report = pool
        .reconstruct(next.intake, Arc::new(|_| {}), CancellationToken::new())
        .await
        .unwrap();
    assert_eq!(report.lights, 16);
    assert!(dir.path().join("next/results/report.json").is_file());
}

/// A camera that takes its `wrong_at`-th exposure at twice the time asked (an
/// auto-exposure that came back on, a shutter that rounded), and says so.
struct WrongExposure {
    inner: SimCamera,
    taken: usize,
    wrong_at: usize,
}

#[async_trait]
impl Camera for WrongExposure {
    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }

    async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        self.taken += 1;
        let asked = if self.taken == self.wrong_at {
            2.0 * exposure_s
        } else {
            exposure_s
        };
        self.inner.capture(asked).await
    }
}

/// No frame is kept from an exposure the camera did not take as asked: the bracket is
/// taken again, and the stack is the one a camera that never erred gives, bit for bit.
#[tokio::test]
async fn a_frame_at_the_wrong_exposure_is_taken_again() {
    let rig = SimRig::from_profile(&common::small_profile(64)).unwrap();
    let mut clean = rig.camera();
    let (clean_result, _, clean_dir) = capture_with(&rig, &mut clean, None).await;
    clean_result.unwrap();
    let rig = SimRig::from_profile(&common::small_profile(64)).unwrap();
    // The third exposure of the fourth light (LED 3).
    let exposures = common::small_profile(64).bracket.exposures.len();
    let mut camera = WrongExposure {
        inner: rig.camera(),
        taken: 0,
        wrong_at: 3 * exposures + 3,
    };
    let (result, lit, dir) = capture_with(&rig, &mut camera, None).await;
    let summary = result.unwrap();
    assert_eq!(lit, None);
    assert_eq!(summary.frames, 16);
    // The bad exposure, and the ones of the bracket before it, were taken once more.
    assert_eq!(camera.taken, 16 * exposures + 3);
    let journal = std::fs::read_to_string(dir.path().join("s/journal.jsonl")).unwrap();
    let retakes: Vec<&str> = journal
        .lines()
        .filter(|l| l.contains("bracket-retaken"))
        .collect();
    assert_eq!(retakes.len(), 1, "{retakes:?}");
    assert!(retakes[0].contains("\"light\":3"), "{}", retakes[0]);
    assert!(
        retakes[0].contains("the camera reports a"),
        "{}",
        retakes[0]
    );
    assert_eq!(
        common::assert_same_frames(&clean_dir.path().join("s"), &dir.path().join("s")),
        16
    );
}

/// How a controller gets one bracket's light wrong.
#[derive(Clone, Copy, Debug)]
enum WrongLight {
    /// It lights the next LED instead.
    OtherLed,
    /// It lights the right LED at half the current.
    HalfCurrent,
    /// It lights the right LED, which goes out after this many of the bracket's
    /// exposures: the firmware's watchdog trips (to it the host fell silent too long).
    OutAfter(usize),
}

/// The simulated panel getting its `at`-th `set` wrong as `wrong` says: the firmware
/// really lights what it says, so the camera renders it and the status reports it.
struct Miswired {
    inner: SimLights,
    sets: usize,
    at: usize,
    wrong: WrongLight,
    /// Exposures left before the light goes out, counted down by [`Watching`].
    out_in: Arc<Mutex<Option<usize>>>,
}

#[async_trait]
impl LightSource for Miswired {
    async fn identify(&mut self) -> Result<LightInfo, DeviceError> {
        self.inner.identify().await
    }

    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError> {
        self.sets += 1;
        if self.sets != self.at {
            return self.inner.set(index, current_ma).await;
        }
        match self.wrong {
            WrongLight::OtherLed => self.inner.set((index + 1) % 16, current_ma).await,
            WrongLight::HalfCurrent => self.inner.set(index, current_ma / 2).await,
            WrongLight::OutAfter(exposures) => {
                *self.out_in.lock().unwrap() = Some(exposures);
                self.inner.set(index, current_ma).await
            }
        }
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        self.inner.all_off().await
    }

    async fn status(&mut self) -> Result<LightStatus, DeviceError> {
        self.inner.status().await
    }
}

/// The simulated camera, before the exposure [`Miswired`] chose, letting the rig's
/// clock run past the panel's watchdog with no command, so its LED goes out.
struct Watching {
    inner: SimCamera,
    rig: SimRig,
    watchdog_ms: u64,
    out_in: Arc<Mutex<Option<usize>>>,
    taken: usize,
}

#[async_trait]
impl Camera for Watching {
    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }

    async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        self.taken += 1;
        let out = {
            let mut left = self.out_in.lock().unwrap();
            match *left {
                Some(0) => left.take().is_some(),
                Some(n) => {
                    *left = Some(n - 1);
                    false
                }
                None => false,
            }
        };
        if out {
            self.rig.advance_ms(self.watchdog_ms + 1);
            assert_eq!(self.rig.lit(), None, "the watchdog did not trip");
        }
        self.inner.capture(exposure_s).await
    }
}

/// No frame is kept under a light other than its own: the controller lights another LED
/// for one bracket, or the right one at another current, or the light goes out after
/// two of the bracket's four exposures. Each time the bracket is taken again, the
/// journal says which light and what the controller reported, and the stack is the one
/// a controller that never erred gives, bit for bit.
#[tokio::test]
async fn a_frame_under_the_wrong_light_is_taken_again() {
    let profile = common::small_profile(64);
    let exposures = profile.bracket.exposures.len();
    let reflectd_core::profile::LightDevice::Sim { watchdog_ms, .. } = profile.lights.device else {
        panic!("the small rig's panel is simulated");
    };
    let rig = SimRig::from_profile(&profile).unwrap();
    let (clean_result, _, clean_dir) = capture_with(&rig, &mut rig.camera(), None).await;
    clean_result.unwrap();
    for (wrong, reported) in [
        (
            WrongLight::OtherLed,
            "the controller reports source 5 at 350 mA (set: source 4 at 350 mA)",
        ),
        (
            WrongLight::HalfCurrent,
            "the controller reports source 4 at 175 mA (set: source 4 at 350 mA)",
        ),
        (
            WrongLight::OutAfter(2),
            "the controller reports all off (set: source 4 at 350 mA); its last safety action: watchdog expired",
        ),
    ] {
        let rig = SimRig::from_profile(&profile).unwrap();
        let out_in = Arc::new(Mutex::new(None));
        // The fifth light's (LED 4's) set.
        let mut lights = Miswired {
            inner: rig.lights(),
            sets: 0,
            at: 5,
            wrong,
            out_in: out_in.clone(),
        };
        let mut camera = Watching {
            inner: rig.camera(),
            rig: rig.clone(),
            watchdog_ms: watchdog_ms.into(),
            out_in,
            taken: 0,
        };
        let (result, lit, dir) = capture_lit_by(&rig, &mut lights, &mut camera, None).await;
        assert_eq!(result.unwrap().frames, 16, "{wrong:?}");
        assert_eq!(lit, None, "{wrong:?}");
        // The wrong bracket was taken whole, then again; no other was.
        assert_eq!(
            (lights.sets, camera.taken),
            (17, 17 * exposures),
            "{wrong:?}"
        );
        let journal = std::fs::read_to_string(dir.path().join("s/journal.jsonl")).unwrap();
        let retakes: Vec<&str> = journal
            .lines()
            .filter(|l| l.contains("bracket-retaken"))
            .collect();
        assert_eq!(retakes.len(), 1, "{wrong:?}: {retakes:?}");
        assert!(retakes[0].contains("\"light\":4"), "{}", retakes[0]);
        assert!(retakes[0].contains(reported), "{wrong:?}: {}", retakes[0]);
        assert_eq!(
            common::assert_same_frames(&clean_dir.path().join("s"), &dir.path().join("s")),
            16,
            "{wrong:?}"
        );
    }
}
