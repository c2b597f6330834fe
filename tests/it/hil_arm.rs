//! The arm rig through its real GRBL driver against the simulated GRBL controller:
//! over a pseudo-terminal, a whole capture makes the same stack as the in-process arm;
//! over an in-memory link (tokio's paused time), the driver's handling of a stalled axis,
//! an alarm, a soft-limit alarm, a busy or slow controller, unsafe poses and an abort
//! mid-move; `reflectd sim` serving the controller; and a 120-light arm stack fitted.

use crate::common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use reflectd::scan::{ArmLink, Links};
use reflectd_devices::grbl_arm::{Controller, GrblConfig};
use reflectd_devices::sim::SimRig;
use reflectd_devices::sim_grbl::{ArmHost, GrblFaults, GrblSimConfig};
use reflectd_devices::{LampPose, LightSource, Positioner};
use tokio_util::sync::CancellationToken;

/// What the simulated controller has done to the arm: where the lamp is, whether lit.
#[derive(Default)]
struct Recorder {
    pose: Mutex<Option<LampPose>>,
    lamp: Mutex<Option<u16>>,
    /// Where the operator has jogged the lamp, for the controller to pick up.
    jogged: Mutex<Option<LampPose>>,
}

impl ArmHost for Recorder {
    fn set_pose(&self, pose: LampPose, _homed: bool) {
        *self.pose.lock().unwrap() = Some(pose);
    }
    fn set_lamp(&self, current_ma: Option<u16>) {
        *self.lamp.lock().unwrap() = current_ma;
    }
    fn operator_jog(&self) -> Option<LampPose> {
        self.jogged.lock().unwrap().take()
    }
}

impl Recorder {
    fn pose(&self) -> LampPose {
        self.pose.lock().unwrap().unwrap()
    }
    fn lamp(&self) -> Option<u16> {
        *self.lamp.lock().unwrap()
    }
    /// The operator jogs the lamp to `pose` (the controller's axes follow on its next
    /// tick).
    fn jog(&self, pose: LampPose) {
        *self.jogged.lock().unwrap() = Some(pose);
    }
}

use reflectd_devices::sim_grbl::SimGrblConnector as SimGrbl;

fn pose(azimuth_deg: f64, zenith_deg: f64) -> LampPose {
    LampPose {
        azimuth_deg,
        zenith_deg,
        distance_m: 0.6,
    }
}

/// The hil-arm rig's driver and controller, with `faults`; the recorder sees the arm.
fn rig(
    faults: GrblFaults,
) -> (
    reflectd_devices::grbl_arm::GrblArm,
    reflectd_devices::grbl_arm::GrblLamp,
    Arc<Recorder>,
) {
    let profile = common::small_arm_profile(32, "pty");
    let recorder = Arc::new(Recorder::default());
    let connector = SimGrbl {
        host: recorder.clone(),
        config: GrblSimConfig::from_profile(&profile).unwrap(),
        faults,
    };
    let (arm, lamp) = Controller::open(
        Arc::new(connector),
        GrblConfig::from_profile(&profile).unwrap(),
    );
    (arm, lamp, recorder)
}

#[tokio::test(start_paused = true)]
async fn moves_end_idle_at_the_target_and_the_lamp_follows_its_relay() {
    let (mut arm, mut lamp, seen) = rig(GrblFaults::default());
    let e = arm.move_to(pose(90.0, 40.0)).await.unwrap_err();
    assert!(e.to_string().contains("not homed"), "{e}");
    arm.home().await.unwrap();
    assert_eq!(seen.pose(), pose(0.0, 0.0));
    let started = tokio::time::Instant::now();
    arm.move_to(pose(90.0, 40.0)).await.unwrap();
    // 90 degrees at 600 deg/s: the driver waited the move out before answering.
    assert!(started.elapsed() >= Duration::from_millis(150));
    assert_eq!(seen.pose(), pose(90.0, 40.0));
    assert_eq!(arm.pose().await.unwrap(), pose(90.0, 40.0));

    assert_eq!(lamp.identify().await.unwrap().firmware, "1.1h");
    lamp.set(0, 350).await.unwrap();
    assert_eq!(seen.lamp(), Some(350));
    assert_eq!(lamp.status().await.unwrap().lit, Some((0, 350)));
    tokio::time::sleep(Duration::from_millis(500)).await;
    lamp.all_off().await.unwrap();
    assert_eq!(seen.lamp(), None);
    let status = lamp.status().await.unwrap();
    assert_eq!(status.lit, None);
    assert!(status.on_time_ms[0] >= 500, "{:?}", status.on_time_ms);
    arm.park().await.unwrap();
    assert_eq!(seen.pose(), pose(0.0, 0.0));
}

#[tokio::test(start_paused = true)]
async fn unsafe_poses_are_refused_before_the_arm_moves() {
    let profile = common::small_arm_profile(32, "pty");
    let recorder = Arc::new(Recorder::default());
    let mut config = GrblConfig::from_profile(&profile).unwrap();
    config.limits.min_clearance_m = 0.2;
    let (mut arm, _lamp) = Controller::open(
        Arc::new(SimGrbl {
            host: recorder.clone(),
            config: GrblSimConfig::from_profile(&profile).unwrap(),
            faults: GrblFaults::default(),
        }),
        config,
    );
    arm.home().await.unwrap();
    let e = arm.move_to(pose(30.0, 85.0)).await.unwrap_err();
    assert!(
        e.to_string()
            .contains("zenith 85.000 deg is outside the soft limits 0 to 80 deg"),
        "{e}"
    );
    // 0.6 m at 75 deg is 0.155 m above the painting: inside the 0.2 m keep-out.
    let e = arm.move_to(pose(30.0, 75.0)).await.unwrap_err();
    assert!(
        e.to_string().contains("keep-out") && e.to_string().contains("0.155 m"),
        "{e}"
    );
    let e = arm
        .move_to(LampPose {
            distance_m: 0.3,
            ..pose(30.0, 30.0)
        })
        .await
        .unwrap_err();
    assert!(e.to_string().contains("0.600 m from the centre"), "{e}");
    assert_eq!(
        recorder.pose(),
        pose(0.0, 0.0),
        "a refused pose moved the arm"
    );
}

#[tokio::test(start_paused = true)]
async fn a_stalled_axis_is_caught_halted_and_homed_away() {
    let (mut arm, _lamp, seen) = rig(GrblFaults {
        stuck_axis: Some('Y'),
        ..GrblFaults::default()
    });
    arm.home().await.unwrap();
    let e = arm.move_to(pose(60.0, 40.0)).await.unwrap_err().to_string();
    assert!(e.contains("did not reach") && e.contains("stalled"), "{e}");
    // The azimuth axis moved, the zenith axis did not: the camera would see it.
    assert_eq!(seen.pose().zenith_deg, 0.0);
    let e = arm.move_to(pose(0.0, 20.0)).await.unwrap_err();
    assert!(e.to_string().contains("home the arm"), "{e}");
    arm.park().await.unwrap();
    assert_eq!(seen.pose(), pose(0.0, 0.0));
}

#[tokio::test(start_paused = true)]
async fn an_alarm_mid_move_is_reported_and_the_arm_must_home_again() {
    let (mut arm, mut lamp, seen) = rig(GrblFaults {
        alarm_at_move: Some(2),
        ..GrblFaults::default()
    });
    arm.home().await.unwrap();
    arm.move_to(pose(30.0, 20.0)).await.unwrap();
    lamp.set(0, 350).await.unwrap();
    lamp.all_off().await.unwrap();
    let e = arm.move_to(pose(60.0, 20.0)).await.unwrap_err().to_string();
    assert!(e.contains("ALARM:1") && e.contains("hard limit"), "{e}");
    let e = arm.move_to(pose(90.0, 20.0)).await.unwrap_err().to_string();
    assert!(e.contains("position unknown after ALARM:1"), "{e}");
    let status = lamp.status().await.unwrap();
    assert_eq!(status.lit, None);
    assert!(status.last_fault.unwrap().contains("ALARM:1"));
    // Switching off in an alarm is not an error: the alarm switched the outputs off.
    lamp.all_off().await.unwrap();
    arm.park().await.unwrap();
    assert_eq!(seen.pose(), pose(0.0, 0.0));
    arm.move_to(pose(90.0, 20.0)).await.unwrap();
    assert_eq!(seen.pose(), pose(90.0, 20.0));
}

#[tokio::test(start_paused = true)]
async fn a_controller_still_booting_or_slow_to_answer_is_waited_for() {
    let (mut arm, _lamp, seen) = rig(GrblFaults {
        busy_for: Duration::from_secs(2),
        reply_delay: Duration::from_millis(150),
        ..GrblFaults::default()
    });
    arm.home().await.unwrap();
    arm.move_to(pose(120.0, 60.0)).await.unwrap();
    assert_eq!(seen.pose(), pose(120.0, 60.0));

    let (mut arm, _lamp, _) = rig(GrblFaults {
        busy_for: Duration::from_secs(60),
        ..GrblFaults::default()
    });
    let e = arm.home().await.unwrap_err().to_string();
    assert!(e.contains("no GRBL banner after 3 soft resets"), "{e}");
}

/// The whole arm capture (3 zenith circles x 12 azimuths, white board and painting)
/// with the controller behind a pseudo-terminal makes the same stack as the in-process
/// arm: the camera renders the lamp where the GRBL controller's axes put it, so every
/// frame matching means every move and relay command landed as meant.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_arm_capture_through_the_grbl_driver_makes_the_in_process_stack() {
    let dir = tempfile::tempdir().unwrap();
    let ps = reflectd_reconstruct::pipeline::Recipe {
        method: &reflectd_reconstruct::methods::PhotometricStereo,
        ..Default::default()
    };
    let profile = common::small_arm_profile(160, "pty");
    let run = async |name: &str, arm: ArmLink| {
        let session = dir.path().join(name);
        let outcome = reflectd::scan::scan_simulated_over(
            &profile,
            &session,
            &ps,
            Links {
                arm,
                ..Links::default()
            },
            &mut |_| {},
            &CancellationToken::new(),
        )
        .await
        .unwrap();
        (session, outcome)
    };
    let (in_process, _) = run("in-process", ArmLink::InProcess).await;
    let (over_tty, outcome) = run("over-tty", ArmLink::Pty(GrblFaults::default())).await;
    assert_eq!(outcome.capture.frames, 36);
    assert_eq!(common::assert_same_frames(&in_process, &over_tty), 72);
    // The manifest says where the lamp was for each frame: circle by circle, one way
    // round and back.
    let stack = reflectd_core::store::manifest::Stack::open(&over_tty).unwrap();
    let poses: Vec<(f64, f64)> = stack
        .manifest
        .frames
        .iter()
        .map(|f| (f.zenith_deg.unwrap(), f.azimuth_deg.unwrap()))
        .collect();
    assert_eq!(poses[0], (20.0, 0.0));
    assert_eq!(poses[11], (20.0, 330.0));
    assert_eq!(poses[12], (40.0, 330.0));
    assert_eq!(poses[23], (40.0, 0.0));
    assert_eq!(poses[24], (60.0, 0.0));
    assert_eq!(poses[35], (60.0, 330.0));
    let error = outcome.report.ground_truth.as_ref().unwrap();
    let mean = error.all.normal.mean_deg;
    println!("mean normal error {mean:.2} deg");
    assert!(mean < 3.0, "{mean}");
}

/// An abort while the arm is moving halts it (feed hold, soft reset: position lost),
/// leaves the lamp off, and parks it by homing again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_mid_move_halts_the_arm_and_parks_it_dark() {
    use reflectd::capture::{self, Capture, CaptureError, CaptureEvent, Target};
    let mut t: toml::Table = include_str!("../../rig-profiles/hil-arm.toml")
        .parse()
        .unwrap();
    // A slow arm: each 30 degree step takes a second.
    common::set(&mut t, "arm.device.speed_deg_per_s", 30.0.into());
    common::set(&mut t, "arm.axes.feed_deg_per_min", 1800.0.into());
    let profile = common::parse(&common::scaled(t, 32)).unwrap();
    let sim = SimRig::from_profile(&profile).unwrap();
    let connector = SimGrbl {
        host: Arc::new(sim.clone()),
        config: GrblSimConfig::from_profile(&profile).unwrap(),
        faults: GrblFaults::default(),
    };
    let (mut arm, mut lamp) = Controller::open(
        Arc::new(connector),
        GrblConfig::from_profile(&profile).unwrap(),
    );
    let dir = tempfile::tempdir().unwrap();
    let mut session = common::session(&profile, dir.path());
    let steps = capture::plan(&profile, None);
    let cancel = CancellationToken::new();
    let mut on_event = {
        let cancel = cancel.clone();
        move |e: CaptureEvent| {
            if let CaptureEvent::FrameWritten { frame: 0, .. } = e {
                let cancel = cancel.clone();
                // Mid-way through the one-second move to the second light.
                tokio::spawn(async move {
                    tokio::time::sleep(Duration::from_millis(400)).await;
                    cancel.cancel();
                });
            }
        }
    };
    let mut camera = sim.camera();
    let result = capture::run(Capture {
        profile: &profile,
        target: Target::Object,
        steps: &steps,
        lights: &mut lamp,
        positioner: Some(&mut arm),
        camera: &mut camera,
        session: &mut session,
        frames_out: None,
        on_event: &mut on_event,
        cancel: &cancel,
        control: None,
        from_light: 0,
        dose: None,
    })
    .await;
    assert!(matches!(result, Err(CaptureError::Cancelled)), "{result:?}");
    assert_eq!(session.manifest().frames.len(), 1);
    assert_eq!(sim.lamp().status().await.unwrap().lit, None);
    assert_eq!(sim.positioner().pose().await.unwrap(), pose(0.0, 0.0));
    let journal = std::fs::read_to_string(dir.path().join("journal.jsonl")).unwrap();
    assert!(journal.contains("capture-failed"), "{journal}");
}

/// `reflectd sim --profile rig-profiles/hil-arm.toml` serves the arm's GRBL controller on
/// a pseudo-terminal; the real driver homes it, moves it and switches its lamp through
/// the kernel's tty, and the simulator says where the lamp was lit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflectd_sim_serves_an_arm_controller_that_the_grbl_driver_drives() {
    use std::io::BufRead;
    use std::process::{Command, Stdio};
    let profile_file = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-profiles/hil-arm.toml");
    let mut sim = Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .args(["sim", "--profile", profile_file])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(sim.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let path = line.trim().strip_prefix("arm: ").expect(&line).to_string();

    let profile = common::small_arm_profile(32, "pty");
    let connector = reflectd_devices::transport::SerialConnector {
        path: path.into(),
        baud: 115_200,
    };
    let (mut arm, mut lamp) = Controller::open(
        Arc::new(connector),
        GrblConfig::from_profile(&profile).unwrap(),
    );
    arm.home().await.unwrap();
    arm.move_to(pose(150.0, 40.0)).await.unwrap();
    lamp.set(0, 350).await.unwrap();
    assert_eq!(lamp.status().await.unwrap().lit, Some((0, 350)));
    lamp.all_off().await.unwrap();
    arm.park().await.unwrap();
    assert_eq!(arm.pose().await.unwrap(), pose(0.0, 0.0));

    let mut printed = Vec::new();
    for _ in 0..2 {
        line.clear();
        out.read_line(&mut line).unwrap();
        printed.push(line.trim().to_string());
    }
    sim.kill().unwrap();
    let _ = sim.wait();
    assert_eq!(
        printed,
        [
            "lamp on (350 mA) at azimuth 150.0, zenith 40.0 deg",
            "lamp off at azimuth 150.0, zenith 40.0 deg"
        ]
    );
}

/// The photometric-sampling setting, ten zenith circles x 12 azimuths: 120 lights reach
/// the per-pixel fit (its light masks are 128 bits), and a rig with more than it takes is
/// refused before a session folder is made or a light goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_120_light_arm_stack_is_fitted_and_a_larger_one_refused_up_front() {
    let t: toml::Table = include_str!("../../rig-profiles/sim-arm-halogen.toml")
        .parse()
        .unwrap();
    let profile = common::parse(&common::scaled(t.clone(), 48)).unwrap();
    assert_eq!(profile.light_count(), 120);
    let dir = tempfile::tempdir().unwrap();
    let outcome = reflectd::scan::scan_simulated(
        &profile,
        &dir.path().join("120"),
        &reflectd_reconstruct::pipeline::Recipe::default(),
        &mut |_| {},
        &CancellationToken::new(),
    )
    .await
    .unwrap();
    assert_eq!(outcome.report.lights, 120);
    let mean = outcome.report.ground_truth.unwrap().all.normal.mean_deg;
    assert!(mean < 0.5, "mean normal error {mean} deg");

    let mut t = t;
    common::set(&mut t, "arm.azimuth_steps", 13.into());
    let profile = common::parse(&common::scaled(t, 48)).unwrap();
    let e = reflectd::scan::scan_simulated(
        &profile,
        &dir.path().join("130"),
        &reflectd_reconstruct::pipeline::Recipe::default(),
        &mut |_| {},
        &CancellationToken::new(),
    )
    .await
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("takes at most 128 lights and this rig has 130"),
        "{e}"
    );
    assert!(!dir.path().join("130").exists());
}

/// Where the controller's travel is as long as the profile's (`$130` agrees) but lies
/// elsewhere (its machine origin is off by 100 degrees), GRBL's own soft limit stops the
/// move (`ALARM:2`, position kept): the move fails saying so, and the next one unlocks
/// the controller with `$X` and goes, with no homing.
#[tokio::test(start_paused = true)]
async fn a_soft_limit_alarm_keeps_the_position_and_is_unlocked() {
    let profile = common::small_arm_profile(32, "pty");
    let recorder = Arc::new(Recorder::default());
    let mut controller = GrblSimConfig::from_profile(&profile).unwrap();
    controller.azimuth_travel_deg = [95.0, 465.0];
    let (mut arm, _lamp) = Controller::open(
        Arc::new(SimGrbl {
            host: recorder.clone(),
            config: controller,
            faults: GrblFaults::default(),
        }),
        GrblConfig::from_profile(&profile).unwrap(),
    );
    arm.home().await.unwrap();
    arm.move_to(pose(120.0, 40.0)).await.unwrap();
    let e = arm.move_to(pose(60.0, 40.0)).await.unwrap_err().to_string();
    assert!(e.contains("ALARM:2") && e.contains("soft limit"), "{e}");
    assert_eq!(recorder.pose(), pose(120.0, 40.0));
    arm.move_to(pose(150.0, 20.0)).await.unwrap();
    assert_eq!(recorder.pose(), pose(150.0, 20.0));
}

/// Resumes a suspended capture at once; asked to bring the lamp to its park pose, jogs
/// the simulated lamp there and confirms. Counts both.
struct OperatorAtTheRing {
    sim: SimRig,
    resumes: std::sync::atomic::AtomicUsize,
    confirms: Mutex<Vec<String>>,
}

#[async_trait::async_trait]
impl reflectd::capture::Control for OperatorAtTheRing {
    async fn boundary(&self) {}
    async fn suspended(&self, _reason: &str) -> bool {
        self.resumes
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        true
    }
    async fn confirm(&self, instruction: &str) -> bool {
        self.confirms.lock().unwrap().push(instruction.to_string());
        self.sim.jog_lamp_to_park();
        true
    }
}

/// A hard-limit alarm on the fifth move of an arm capture: with an operator, the capture
/// suspends (position lost), and on resume homes the arm and takes that light again, so
/// every frame is there, and the same as an undisturbed capture's. On a ring without
/// homing switches the operator is asked to bring the lamp to its park pose, before the
/// first move and again after the alarm, and the frames are the same again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_alarm_mid_capture_suspends_it_and_resuming_homes_and_goes_on() {
    use reflectd::capture::{self, Capture, CaptureEvent, Target};
    let homing = common::small_arm_profile(32, "pty");
    let mut t: toml::Table = include_str!("../../rig-profiles/hil-arm.toml")
        .parse()
        .unwrap();
    common::set(&mut t, "arm.origin", "operator".into());
    let no_switches = common::parse(&common::scaled(t, 32)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let capture_into = async |name: &str, profile: &reflectd_core::profile::Profile, faults| {
        let sim = SimRig::from_profile(profile).unwrap();
        let (mut arm, mut lamp) = Controller::open(
            Arc::new(SimGrbl {
                host: Arc::new(sim.clone()),
                config: GrblSimConfig::from_profile(profile).unwrap(),
                faults,
            }),
            GrblConfig::from_profile(profile).unwrap(),
        );
        let mut session = common::session(profile, &dir.path().join(name));
        let steps = capture::plan(profile, None);
        let operator = OperatorAtTheRing {
            sim: sim.clone(),
            resumes: Default::default(),
            confirms: Default::default(),
        };
        let mut suspended = Vec::new();
        let summary = capture::run(Capture {
            profile,
            target: Target::Object,
            steps: &steps,
            lights: &mut lamp,
            positioner: Some(&mut arm),
            camera: &mut sim.camera(),
            session: &mut session,
            frames_out: None,
            on_event: &mut |e| {
                if let CaptureEvent::Suspended { light, reason } = e {
                    suspended.push((light, reason));
                }
            },
            cancel: &CancellationToken::new(),
            control: Some(&operator),
            from_light: 0,
            dose: None,
        })
        .await
        .unwrap();
        assert_eq!(sim.lamp().status().await.unwrap().lit, None);
        let confirms = operator.confirms.lock().unwrap().clone();
        (summary.frames, suspended, confirms, dir.path().join(name))
    };
    let (frames, suspended, confirms, clean) =
        capture_into("clean", &homing, GrblFaults::default()).await;
    assert_eq!((frames, suspended.len(), confirms.len()), (36, 0, 0));
    // Without switches, "homing" is a move to the park pose from the declared origin.
    for (name, profile, alarm_at_move, asked) in [
        ("alarm", &homing, 5, 0),
        ("no-switches", &no_switches, 6, 2),
    ] {
        let alarm = GrblFaults {
            alarm_at_move: Some(alarm_at_move),
            ..GrblFaults::default()
        };
        let (frames, suspended, confirms, alarmed) = capture_into(name, profile, alarm).await;
        assert_eq!(frames, 36);
        assert_eq!(suspended.len(), 1, "{suspended:?}");
        // The alarmed move goes to the fifth light (light 4).
        assert_eq!(suspended[0].0, Some(4));
        assert!(suspended[0].1.contains("ALARM:1"), "{}", suspended[0].1);
        // Before the first move, and after the alarm lost the position.
        assert_eq!(confirms.len(), asked, "{confirms:?}");
        assert!(
            confirms
                .iter()
                .all(|c| c.contains("bring the lamp to its park pose")),
            "{confirms:?}"
        );
        // The noise is drawn per exposure and the alarm cost none: the frames match
        // exactly.
        assert_eq!(common::assert_same_frames(&clean, &alarmed), 36, "{name}");
    }
}

/// The hil-arm rig's driver and controller with the controller's set-up changed by
/// `controller` and the profile by `profile` (a table edit); the recorder sees the arm
/// and can jog it as an operator would.
fn field_rig(
    profile: impl FnOnce(&mut toml::Table),
    controller: impl FnOnce(&mut GrblSimConfig),
    faults: GrblFaults,
) -> (
    reflectd_devices::grbl_arm::GrblArm,
    reflectd_devices::grbl_arm::GrblLamp,
    Arc<Recorder>,
) {
    let mut t: toml::Table = include_str!("../../rig-profiles/hil-arm.toml")
        .parse()
        .unwrap();
    profile(&mut t);
    let profile = common::parse(&common::scaled(t, 32)).unwrap();
    let mut config = GrblSimConfig::from_profile(&profile).unwrap();
    controller(&mut config);
    let recorder = Arc::new(Recorder::default());
    let connector = SimGrbl {
        host: recorder.clone(),
        config,
        faults,
    };
    let (arm, lamp) = Controller::open(
        Arc::new(connector),
        GrblConfig::from_profile(&profile).unwrap(),
    );
    (arm, lamp, recorder)
}

fn operator_origin(t: &mut toml::Table) {
    common::set(t, "arm.origin", "operator".into());
}

/// A ring without homing switches (`$22=0`: `$H` would be `error:5`): the driver asks
/// for the operator instead of homing, and once they have jogged the lamp to the park
/// pose and confirmed, it declares that pose (G92) and every move lands where it should,
/// in either position mode, with the profile's limits still in force.
#[tokio::test(start_paused = true)]
async fn a_controller_without_homing_switches_scans_after_the_operators_word() {
    for work_positions in [false, true] {
        let (mut arm, mut lamp, seen) = field_rig(
            operator_origin,
            |c| c.reports_work_position = work_positions,
            GrblFaults::default(),
        );
        // Powered up off the park pose; the machine position reads zero there, which
        // is all the driver can know.
        assert_eq!(arm.pose().await.unwrap(), pose(0.0, 0.0));
        assert_eq!(seen.pose(), pose(25.0, 20.0));
        let asked = arm.origin_needed().await.unwrap().expect("an instruction");
        assert!(asked.contains("bring the lamp to its park pose"), "{asked}");
        let e = arm.home().await.unwrap_err().to_string();
        assert!(
            e.contains("no homing switches") && e.contains("confirm"),
            "{e}"
        );
        let e = arm.move_to(pose(30.0, 20.0)).await.unwrap_err().to_string();
        assert!(e.contains("position unknown"), "{e}");
        assert_eq!(seen.pose(), pose(25.0, 20.0), "it moved before the origin");
        // The operator jogs the lamp to park: the machine position is now (-25, -20).
        seen.jog(pose(0.0, 0.0));
        arm.declare_origin().await.unwrap();
        assert_eq!(arm.origin_needed().await.unwrap(), None);
        assert_eq!(arm.pose().await.unwrap(), pose(0.0, 0.0));
        arm.home().await.unwrap();
        for (azimuth, zenith) in [(30.0, 20.0), (330.0, 60.0), (90.0, 40.0)] {
            arm.move_to(pose(azimuth, zenith)).await.unwrap();
            assert_eq!(
                seen.pose(),
                pose(azimuth, zenith),
                "$10 work: {work_positions}"
            );
        }
        lamp.set(0, 350).await.unwrap();
        assert_eq!(lamp.status().await.unwrap().lit, Some((0, 350)));
        lamp.all_off().await.unwrap();
        assert_eq!(lamp.status().await.unwrap().lit, None);
        // The profile's soft limits hold from the declared origin (zenith travel 0..80).
        let e = arm.move_to(pose(90.0, 85.0)).await.unwrap_err().to_string();
        assert!(e.contains("zenith"), "{e}");
        arm.park().await.unwrap();
        assert_eq!(seen.pose(), pose(0.0, 0.0));
    }
}

/// A `$H` lost on the line: the controller's reports show it never started, and the
/// driver says so within about a second, not at the 120 s homing timeout. A controller
/// that reports while homing and then dies is found as fast.
#[tokio::test(start_paused = true)]
async fn a_lost_line_or_a_dead_controller_is_known_within_a_second() {
    let (mut arm, _lamp, _) = field_rig(
        |_| {},
        |_| {},
        GrblFaults {
            lose_line: Some("$H"),
            ..GrblFaults::default()
        },
    );
    arm.pose().await.unwrap(); // connected
    let started = tokio::time::Instant::now();
    let e = arm.home().await.unwrap_err().to_string();
    let took = started.elapsed();
    assert!(e.contains("never started `$H`"), "{e}");
    assert!(took <= Duration::from_millis(1000), "{took:?}");
    // Asked again, it homes.
    arm.home().await.unwrap();

    // Homing from where the lamp powered up takes most of a second at 30 deg/s.
    let (mut arm, _lamp, _) = field_rig(
        |t| common::set(t, "arm.axes.feed_deg_per_min", 1800.0.into()),
        |c| {
            c.reports_while_homing = true;
            c.speed_deg_per_s = 30.0;
        },
        GrblFaults {
            dies_after_line: Some("$H"),
            ..GrblFaults::default()
        },
    );
    arm.pose().await.unwrap();
    let started = tokio::time::Instant::now();
    let e = arm.home().await.unwrap_err().to_string();
    // It dies half a second into the cycle.
    let took = started.elapsed() - Duration::from_millis(500);
    assert!(e.contains("reports stopped while homing"), "{e}");
    assert!(took <= Duration::from_millis(1300), "{took:?}");

    // Dead mid-move (half a second in): three unanswered `?`, about a second.
    let (mut arm, _lamp, _) = field_rig(
        |_| {},
        |_| {},
        GrblFaults {
            dies_after_line: Some("G90"),
            ..GrblFaults::default()
        },
    );
    arm.home().await.unwrap();
    let started = tokio::time::Instant::now();
    let e = arm
        .move_to(pose(300.0, 60.0))
        .await
        .unwrap_err()
        .to_string();
    let took = started.elapsed() - Duration::from_millis(500);
    assert!(e.contains("no status report"), "{e}");
    assert!(took <= Duration::from_millis(1200), "{took:?}");
}

/// On connecting: the banner already in the line is not the reset's (the controller
/// takes a moment to restart, and a line sent then would be lost), and a board that
/// resets when its port opens is waited for.
#[tokio::test(start_paused = true)]
async fn the_driver_waits_out_the_reset_and_a_board_that_boots_on_open() {
    for busy in [Duration::ZERO, Duration::from_millis(1500)] {
        let (mut arm, _lamp, seen) = field_rig(
            |_| {},
            |_| {},
            GrblFaults {
                busy_for: busy,
                ..GrblFaults::default()
            },
        );
        let started = tokio::time::Instant::now();
        arm.home().await.unwrap();
        arm.move_to(pose(30.0, 20.0)).await.unwrap();
        assert_eq!(seen.pose(), pose(30.0, 20.0));
        // Connected without a reset tried twice: well under the banner's timeout each.
        assert!(
            started.elapsed() < busy + Duration::from_secs(3),
            "{busy:?}"
        );
    }
}

/// The controller's own settings are read (`$$`) and a rig whose controller disagrees
/// with its profile is refused, saying what to change.
#[tokio::test(start_paused = true)]
async fn a_controller_set_up_unlike_the_profile_is_refused_in_words() {
    let refused = async |profile: fn(&mut toml::Table), controller: fn(&mut GrblSimConfig)| {
        let (mut arm, _lamp, seen) = field_rig(profile, controller, GrblFaults::default());
        let e = arm.home().await.unwrap_err().to_string();
        let at = seen.pose();
        assert!(arm.move_to(pose(30.0, 20.0)).await.is_err());
        assert_eq!(seen.pose(), at, "it moved");
        e
    };
    // Maximum rates below the feed (hil-arm's is 36000 deg/min).
    let e = refused(|_| {}, |c| c.speed_deg_per_s = 30.0).await;
    assert!(
        e.contains("$110=1800")
            && e.contains("$111=1800")
            && e.contains("below the profile's feed"),
        "{e}"
    );
    // Homing switches on the profile's word, none on the controller's.
    let e = refused(
        |_| {},
        |c| c.origin = reflectd_core::profile::ArmOrigin::Operator,
    )
    .await;
    assert!(e.contains("$22=0") && e.contains("arm.origin"), "{e}");
    assert!(e.contains("$20=0"), "{e}");
    // Travel.
    let e = refused(|_| {}, |c| c.zenith_travel_deg = [0.0, 90.0]).await;
    assert!(
        e.contains("$131=90") && e.contains("zenith_travel_deg"),
        "{e}"
    );
}

/// The first move of a controller at GRBL's default acceleration (10 deg/s²): 10
/// degrees take 2 s, not the 0.33 s the feed alone gives, and the driver, timing it from
/// the controller's settings, does not call it stalled. A stalled axis still is.
#[tokio::test(start_paused = true)]
async fn moves_are_timed_from_the_controllers_rates_and_accelerations() {
    let (mut arm, _lamp, seen) = field_rig(
        |t| common::set(t, "arm.axes.feed_deg_per_min", 1800.0.into()),
        |c| {
            c.speed_deg_per_s = 30.0;
            c.accel_deg_per_s2 = 10.0;
        },
        GrblFaults::default(),
    );
    arm.home().await.unwrap();
    let started = tokio::time::Instant::now();
    arm.move_to(pose(0.0, 10.0)).await.unwrap();
    let took = started.elapsed();
    assert!(took >= Duration::from_secs(2), "{took:?}");
    assert_eq!(seen.pose(), pose(0.0, 10.0));

    let (mut arm, _lamp, _) = field_rig(
        |t| common::set(t, "arm.axes.feed_deg_per_min", 1800.0.into()),
        |c| {
            c.speed_deg_per_s = 30.0;
            c.accel_deg_per_s2 = 10.0;
        },
        GrblFaults {
            stuck_axis: Some('Y'),
            ..GrblFaults::default()
        },
    );
    arm.home().await.unwrap();
    let e = arm.move_to(pose(0.0, 10.0)).await.unwrap_err().to_string();
    assert!(e.contains("stalled") && e.contains("within 5.0 s"), "{e}");
}
