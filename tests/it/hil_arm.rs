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
use reflectd_devices::sim_grbl::{self, ArmHost, GrblFaults, GrblSimConfig};
use reflectd_devices::transport::{Connector, PipeTransport, Transport};
use reflectd_devices::{LampPose, LightSource, Positioner};
use tokio_util::sync::CancellationToken;

/// What the simulated controller has done to the arm: where the lamp is, whether lit.
#[derive(Default)]
struct Recorder {
    pose: Mutex<Option<LampPose>>,
    lamp: Mutex<Option<u16>>,
}

impl ArmHost for Recorder {
    fn set_pose(&self, pose: LampPose, _homed: bool) {
        *self.pose.lock().unwrap() = Some(pose);
    }
    fn set_lamp(&self, current_ma: Option<u16>) {
        *self.lamp.lock().unwrap() = current_ma;
    }
}

impl Recorder {
    fn pose(&self) -> LampPose {
        self.pose.lock().unwrap().unwrap()
    }
    fn lamp(&self) -> Option<u16> {
        *self.lamp.lock().unwrap()
    }
}

/// In-memory links to a simulated GRBL controller.
struct SimGrbl {
    host: Arc<dyn ArmHost>,
    config: GrblSimConfig,
    faults: GrblFaults,
}

#[async_trait::async_trait]
impl Connector for SimGrbl {
    fn name(&self) -> String {
        "simulated GRBL".into()
    }
    async fn connect(&self) -> std::io::Result<Box<dyn Transport>> {
        let (host, device) = PipeTransport::pair();
        tokio::spawn(sim_grbl::serve(
            device,
            self.host.clone(),
            self.config,
            self.faults,
        ));
        Ok(Box::new(host))
    }
}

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

/// Where the controller's travel is shorter than the profile says, GRBL's own soft limit
/// stops the move (`ALARM:2`, position kept): the move fails saying so, and the next one
/// unlocks the controller with `$X` and goes, with no homing.
#[tokio::test(start_paused = true)]
async fn a_soft_limit_alarm_keeps_the_position_and_is_unlocked() {
    let profile = common::small_arm_profile(32, "pty");
    let recorder = Arc::new(Recorder::default());
    let mut controller = GrblSimConfig::from_profile(&profile).unwrap();
    controller.azimuth_travel_deg = [0.0, 180.0];
    let (mut arm, _lamp) = Controller::open(
        Arc::new(SimGrbl {
            host: recorder.clone(),
            config: controller,
            faults: GrblFaults::default(),
        }),
        GrblConfig::from_profile(&profile).unwrap(),
    );
    arm.home().await.unwrap();
    arm.move_to(pose(90.0, 40.0)).await.unwrap();
    let e = arm
        .move_to(pose(270.0, 40.0))
        .await
        .unwrap_err()
        .to_string();
    assert!(e.contains("ALARM:2") && e.contains("soft limit"), "{e}");
    assert_eq!(recorder.pose(), pose(90.0, 40.0));
    arm.move_to(pose(120.0, 20.0)).await.unwrap();
    assert_eq!(recorder.pose(), pose(120.0, 20.0));
}

/// Resumes a suspended capture at once, and counts how often it was asked.
#[derive(Default)]
struct ResumeAtOnce(std::sync::atomic::AtomicUsize);

#[async_trait::async_trait]
impl reflectd::capture::Control for ResumeAtOnce {
    async fn boundary(&self) {}
    async fn suspended(&self, _reason: &str) -> bool {
        self.0.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        true
    }
}

/// A hard-limit alarm on the fifth move of an arm capture: with an operator, the capture
/// suspends (position lost), and on resume homes the arm and takes that light again, so
/// every frame is there, and the same as an undisturbed capture's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_alarm_mid_capture_suspends_it_and_resuming_homes_and_goes_on() {
    use reflectd::capture::{self, Capture, CaptureEvent, Target};
    let profile = common::small_arm_profile(32, "pty");
    let dir = tempfile::tempdir().unwrap();
    let capture_into = async |name: &str, faults: GrblFaults| {
        let sim = SimRig::from_profile(&profile).unwrap();
        let (mut arm, mut lamp) = Controller::open(
            Arc::new(SimGrbl {
                host: Arc::new(sim.clone()),
                config: GrblSimConfig::from_profile(&profile).unwrap(),
                faults,
            }),
            GrblConfig::from_profile(&profile).unwrap(),
        );
        let mut session = common::session(&profile, &dir.path().join(name));
        let steps = capture::plan(&profile, None);
        let operator = ResumeAtOnce::default();
        let mut suspended = Vec::new();
        let summary = capture::run(Capture {
            profile: &profile,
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
        })
        .await
        .unwrap();
        assert_eq!(sim.lamp().status().await.unwrap().lit, None);
        (summary.frames, suspended, dir.path().join(name))
    };
    let (frames, suspended, clean) = capture_into("clean", GrblFaults::default()).await;
    assert_eq!((frames, suspended.len()), (36, 0));
    let (frames, suspended, alarmed) = capture_into(
        "alarm",
        GrblFaults {
            alarm_at_move: Some(5),
            ..GrblFaults::default()
        },
    )
    .await;
    assert_eq!(frames, 36);
    assert_eq!(suspended.len(), 1, "{suspended:?}");
    // The fifth move goes to the fifth light (light 4).
    assert_eq!(suspended[0].0, Some(4));
    assert!(suspended[0].1.contains("ALARM:1"), "{}", suspended[0].1);
    // The noise is drawn per exposure and the alarm cost none: the frames match exactly.
    for light in 0..36 {
        let read = |d: &std::path::Path| {
            reflectd_core::store::exr_io::read_rgb(&d.join(format!("frames/light_{light:02}.exr")))
                .unwrap()
                .data
        };
        assert!(read(&clean) == read(&alarmed), "light {light} differs");
    }
}
