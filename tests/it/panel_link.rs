//! The LED panel driver against the firmware's own state machine over a simulated link:
//! what the panel does (which LED is lit) after each command, on a clean line, with 1 %
//! of bytes corrupted, and with the port gone for three seconds (for one command, and in
//! the middle of a capture). Tokio's paused time runs the clocks (the firmware's watchdog
//! included), except in the capture, which renders frames in real time.

use crate::common;

use std::sync::Arc;
use std::time::Duration;

use reflectd_devices::LightSource;
use reflectd_devices::panel::{LinkConfig, WirePanel};
use reflectd_devices::sim_wire::{ClockedPanel, Faults, SimPanelConnector};
use reflectd_firmware::{Panel, PanelLimits};

type SharedPanel = Arc<std::sync::Mutex<ClockedPanel>>;

struct Bench {
    panel: SharedPanel,
    connector: Arc<SimPanelConnector>,
}

impl Bench {
    fn unplug_for(&self, gone: Duration) {
        self.connector.unplug_for(gone)
    }
}

fn rig(faults: Faults) -> (Bench, WirePanel) {
    let panel = ClockedPanel::new(Panel::new(PanelLimits::default()));
    let connector = Arc::new(SimPanelConnector::new(panel.clone(), faults));
    let driver = WirePanel::spawn(connector.clone(), LinkConfig::default());
    (Bench { panel, connector }, driver)
}

fn lit(bench: &Bench) -> Option<(u8, u16)> {
    bench.panel.lock().unwrap().panel.lit()
}

#[tokio::test(start_paused = true)]
async fn the_driver_drives_the_firmware_and_keeps_its_watchdog_fed() {
    let (connector, mut panel) = rig(Faults::default());
    let info = panel.identify().await.unwrap();
    assert_eq!((info.count, info.max_current_ma), (16, 700));
    assert_eq!(info.firmware, "0.1.0");
    panel.set(3, 350).await.unwrap();
    assert_eq!(lit(&connector), Some((3, 350)));
    // Two seconds with no command: the heartbeat keeps the LED on past the 500 ms watchdog.
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(lit(&connector), Some((3, 350)));
    let status = panel.status().await.unwrap();
    assert_eq!(status.lit, Some((3, 350)));
    assert!(status.on_time_ms[3] >= 2000, "{:?}", status.on_time_ms);
    assert_eq!(status.last_fault, None);
    // A refusal from the firmware is a typed error, and changes nothing.
    let refused = panel.set(4, 800).await.unwrap_err();
    assert!(refused.to_string().contains("700 mA"), "{refused}");
    assert_eq!(lit(&connector), Some((3, 350)));
    panel.all_off().await.unwrap();
    assert_eq!(lit(&connector), None);
    let stats = panel.stats();
    assert!(stats.heartbeats >= 10, "{stats:?}");
    assert_eq!(
        (stats.retries, stats.bad_frames, stats.reconnects),
        (0, 0, 1)
    );
}

/// A panel that answers 250 ms late (past the driver's 100 ms per attempt) and one still
/// booting for a second: the driver's retries carry the same sequence number, so the late
/// answer is taken and the firmware carries the command out once.
#[tokio::test(start_paused = true)]
async fn a_slow_or_booting_panel_is_waited_for() {
    for faults in [
        Faults {
            reply_delay: Duration::from_millis(250),
            ..Default::default()
        },
        Faults {
            busy_for: Duration::from_secs(1),
            ..Default::default()
        },
    ] {
        let (bench, mut panel) = rig(faults);
        let started = tokio::time::Instant::now();
        panel.set(5, 300).await.unwrap();
        assert_eq!(lit(&bench), Some((5, 300)), "{faults:?}");
        let waited = started.elapsed();
        assert!(
            waited >= Duration::from_millis(250),
            "{waited:?} with {faults:?}"
        );
        panel.all_off().await.unwrap();
        assert_eq!(lit(&bench), None);
        assert!(panel.stats().retries >= 2, "{:?}", panel.stats());
    }
}

#[tokio::test(start_paused = true)]
async fn with_one_percent_of_bytes_corrupted_every_command_lands() {
    let (connector, mut panel) = rig(Faults {
        corrupt: 0.01,
        drop: 0.0,
        seed: 7,
        ..Default::default()
    });
    for round in 0..20 {
        for led in 0..16 {
            let current = 100 + 10 * led as u16;
            panel.set(led, current).await.unwrap();
            assert_eq!(lit(&connector), Some((led as u8, current)), "round {round}");
        }
    }
    panel.all_off().await.unwrap();
    assert_eq!(lit(&connector), None);
    let stats = panel.stats();
    println!("{stats:?}");
    assert_eq!(stats.commands, 321);
    assert!(stats.retries > 0 && stats.bad_frames > 0, "{stats:?}");
    assert_eq!(
        connector.panel.lock().unwrap().panel.status(0).last_fault,
        None
    );
}

#[tokio::test(start_paused = true)]
async fn a_port_gone_for_three_seconds_suspends_the_command_and_the_firmware_goes_dark() {
    let (connector, mut panel) = rig(Faults::default());
    panel.set(5, 200).await.unwrap();
    connector.unplug_for(Duration::from_secs(3));
    let started = tokio::time::Instant::now();
    // The command waits for the port, then lands.
    panel.set(6, 250).await.unwrap();
    let waited = started.elapsed();
    assert!(
        waited >= Duration::from_secs(3) && waited < Duration::from_secs(4),
        "{waited:?}"
    );
    assert_eq!(lit(&connector), Some((6, 250)));
    let status = panel.status().await.unwrap();
    // Meanwhile the firmware, hearing nothing, switched LED 5 off after its watchdog.
    assert_eq!(
        status.last_fault.as_deref(),
        Some("watchdog expired: no command from the host, LEDs switched off")
    );
    assert!(
        (500..=520).contains(&status.on_time_ms[5]),
        "{:?}",
        status.on_time_ms
    );
    assert_eq!(panel.stats().reconnects, 2);
}

#[tokio::test(start_paused = true)]
async fn a_port_that_stays_gone_fails_with_what_to_fix() {
    let panel = ClockedPanel::new(Panel::new(PanelLimits::default()));
    let connector = Arc::new(SimPanelConnector::new(panel.clone(), Faults::default()));
    let config = LinkConfig {
        reconnect_for: Duration::from_secs(5),
        ..LinkConfig::default()
    };
    let mut driver = WirePanel::spawn(connector.clone(), config);
    driver.set(1, 100).await.unwrap();
    connector.unplug_for(Duration::from_secs(3600));
    let error = driver.set(2, 100).await.unwrap_err();
    assert!(
        error.to_string().contains("still gone after 5 s"),
        "{error}"
    );
}

/// A camera that pulls the panel's plug for three seconds at its `at`-th exposure.
struct UnpluggingCamera {
    camera: reflectd_devices::sim::SimCamera,
    connector: Arc<SimPanelConnector>,
    at: usize,
    taken: usize,
}

#[async_trait::async_trait]
impl reflectd_devices::Camera for UnpluggingCamera {
    fn resolution(&self) -> (u32, u32) {
        self.camera.resolution()
    }

    async fn capture(
        &mut self,
        exposure_s: f64,
    ) -> Result<reflectd_core::image::RawFrame, reflectd_devices::DeviceError> {
        self.taken += 1;
        if self.taken == self.at {
            self.connector.unplug_for(Duration::from_secs(3));
        }
        self.camera.capture(exposure_s).await
    }
}

/// The panel's port vanishes for three seconds in the middle of LED 5's bracket: the
/// capture waits for it, finds the firmware's watchdog switched the LED off meanwhile,
/// takes that bracket again, and ends with every frame, each the same as a capture with
/// no outage.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_port_gone_for_three_seconds_mid_capture_loses_no_frame() {
    use reflectd::capture::{self, Capture, CaptureEvent, Target};
    use reflectd_devices::sim::SimRig;
    let profile = common::small_profile(120);
    let dir = tempfile::tempdir().unwrap();
    let capture_into = async |name: &str, outage: bool| {
        let rig = SimRig::from_profile(&profile).unwrap();
        let connector = Arc::new(SimPanelConnector::new(
            Arc::new(rig.clone()),
            Faults::default(),
        ));
        let mut lights = WirePanel::spawn(connector.clone(), LinkConfig::default());
        let exposures = profile.bracket.exposures.len();
        let mut camera = UnpluggingCamera {
            camera: rig.camera(),
            connector,
            // The second exposure of the sixth light (LED 5).
            at: if outage { 5 * exposures + 2 } else { 0 },
            taken: 0,
        };
        let mut session = common::session(&profile, &dir.path().join(name));
        let mut events = Vec::new();
        let steps = capture::plan(&profile, None);
        let started = std::time::Instant::now();
        let summary = capture::run(Capture {
            profile: &profile,
            target: Target::Object,
            steps: &steps,
            lights: &mut lights,
            positioner: None,
            camera: &mut camera,
            session: &mut session,
            frames_out: None,
            on_event: &mut |e| events.push(e),
            cancel: &tokio_util::sync::CancellationToken::new(),
            control: None,
            from_light: 0,
            dose: None,
        })
        .await
        .unwrap();
        assert_eq!(rig.lit(), None);
        (summary, events, started.elapsed())
    };
    let (clean, clean_events, _) = capture_into("clean", false).await;
    let (summary, events, took) = capture_into("outage", true).await;
    assert_eq!(summary.frames, 16);
    assert_eq!(clean.frames, 16);
    assert!(took >= Duration::from_secs(3), "{took:?}");
    assert!(
        !clean_events
            .iter()
            .any(|e| matches!(e, CaptureEvent::BracketRetaken { .. }))
    );
    let retaken: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            CaptureEvent::BracketRetaken { light, reason } => Some((*light, reason.clone())),
            _ => None,
        })
        .collect();
    // The outage's light, taken again for the watchdog (how many times, the outage's
    // timing decides; no other light is).
    assert!(!retaken.is_empty());
    assert!(retaken.iter().all(|(light, _)| *light == 5), "{retaken:?}");
    assert!(retaken[0].1.contains("watchdog"), "{}", retaken[0].1);
    assert_eq!(
        summary.exposures,
        clean.exposures + retaken.len() * profile.bracket.exposures.len()
    );
    for led in 0..16 {
        let read = |name: &str| {
            reflectd_core::store::exr_io::read_rgb(
                &dir.path()
                    .join(name)
                    .join(format!("frames/light_{led:02}.exr")),
            )
            .unwrap()
            .data
        };
        // The sensor's noise comes from the light and the exposure, so the retaken
        // bracket gives the frame the clean run took, bit for bit.
        assert!(read("clean") == read("outage"), "LED {led} differs");
    }
}

/// Every core busy (a spinning thread per core) through a whole capture over the wire
/// link: the link's own thread keeps the firmware's watchdog fed, so no light goes out and
/// no bracket is taken again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_capture_with_every_core_busy_trips_no_watchdog() {
    use reflectd::capture::{self, Capture, CaptureEvent, Target};
    use reflectd_devices::sim::SimRig;
    use std::sync::atomic::{AtomicBool, Ordering};
    let profile = common::small_profile(120);
    let dir = tempfile::tempdir().unwrap();
    let rig = SimRig::from_profile(&profile).unwrap();
    let connector = Arc::new(SimPanelConnector::new(
        Arc::new(rig.clone()),
        Faults::default(),
    ));
    let mut lights = WirePanel::spawn(connector, LinkConfig::default());
    let mut camera = rig.camera();
    let mut session = common::session(&profile, &dir.path().join("busy"));
    let steps = capture::plan(&profile, None);
    let busy = Arc::new(AtomicBool::new(true));
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let spinners: Vec<_> = (0..cores)
        .map(|_| {
            let busy = busy.clone();
            std::thread::spawn(move || {
                let mut x = 1u64;
                while busy.load(Ordering::Relaxed) {
                    x = std::hint::black_box(
                        x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1),
                    );
                }
            })
        })
        .collect();
    let mut events = Vec::new();
    let summary = capture::run(Capture {
        profile: &profile,
        target: Target::Object,
        steps: &steps,
        lights: &mut lights,
        positioner: None,
        camera: &mut camera,
        session: &mut session,
        frames_out: None,
        on_event: &mut |e| events.push(e),
        cancel: &tokio_util::sync::CancellationToken::new(),
        control: None,
        from_light: 0,
        dose: None,
    })
    .await;
    busy.store(false, Ordering::Relaxed);
    for s in spinners {
        s.join().unwrap();
    }
    let summary = summary.unwrap();
    assert_eq!(summary.frames, 16);
    let retaken: Vec<_> = events
        .iter()
        .filter(|e| matches!(e, CaptureEvent::BracketRetaken { .. }))
        .collect();
    assert!(retaken.is_empty(), "{cores} cores busy: {retaken:?}");
    assert_eq!(rig.lit(), None);
}

/// An operator steering the capture: it pauses at one light boundary, and resumes a
/// suspended capture after `resume_after`; it notes whether the rig was dark each time.
struct Operator {
    rig: reflectd_devices::sim::SimRig,
    boundaries: std::sync::atomic::AtomicUsize,
    pause_at: usize,
    dark_when_asked: std::sync::Mutex<Vec<bool>>,
    suspensions: std::sync::Mutex<Vec<String>>,
    resume_after: Duration,
}

#[async_trait::async_trait]
impl reflectd::capture::Control for Operator {
    async fn boundary(&self) {
        let n = self
            .boundaries
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        if n == self.pause_at {
            self.dark_when_asked
                .lock()
                .unwrap()
                .push(self.rig.lit().is_none());
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
    }

    async fn suspended(&self, reason: &str) -> bool {
        self.suspensions.lock().unwrap().push(reason.to_string());
        self.dark_when_asked
            .lock()
            .unwrap()
            .push(self.rig.lit().is_none());
        tokio::time::sleep(self.resume_after).await;
        true
    }
}

/// The port stays gone longer than the driver waits for it (1 s here): without an
/// operator the capture fails; with one it suspends, dark, and when the operator resumes
/// it takes that light again from its start and ends with every frame. A pause waits at
/// a light boundary with every light off.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_port_gone_past_the_drivers_patience_suspends_the_capture_until_resumed() {
    use reflectd::capture::{self, Capture, CaptureError, CaptureEvent, Control, Target};
    use reflectd_devices::sim::SimRig;
    let profile = common::small_profile(64);
    let dir = tempfile::tempdir().unwrap();
    let capture_with = async |name: &str, control: Option<&Operator>, rig: &SimRig| {
        let connector = Arc::new(SimPanelConnector::new(
            Arc::new(rig.clone()),
            Faults::default(),
        ));
        let config = LinkConfig {
            reconnect_for: Duration::from_secs(1),
            ..LinkConfig::default()
        };
        let mut lights = WirePanel::spawn(connector.clone(), config);
        let mut camera = UnpluggingCamera {
            camera: rig.camera(),
            connector,
            at: 5 * profile.bracket.exposures.len() + 2,
            taken: 0,
        };
        let mut session = common::session(&profile, &dir.path().join(name));
        let steps = capture::plan(&profile, None);
        let mut events = Vec::new();
        let result = capture::run(Capture {
            profile: &profile,
            target: Target::Object,
            steps: &steps,
            lights: &mut lights,
            positioner: None,
            camera: &mut camera,
            session: &mut session,
            frames_out: None,
            on_event: &mut |e| events.push(e),
            cancel: &tokio_util::sync::CancellationToken::new(),
            control: control.map(|c| c as &dyn Control),
            from_light: 0,
            dose: None,
        })
        .await;
        assert_eq!(rig.lit(), None);
        (result, events, session.manifest().frames.len())
    };

    let rig = SimRig::from_profile(&profile).unwrap();
    let (alone, _, frames) = capture_with("alone", None, &rig).await;
    assert!(
        matches!(&alone, Err(CaptureError::Device { error, .. }) if error.to_string().contains("still gone after 1 s")),
        "{alone:?}"
    );
    assert_eq!(frames, 5);

    let rig = SimRig::from_profile(&profile).unwrap();
    let operator = Operator {
        rig: rig.clone(),
        boundaries: Default::default(),
        pause_at: 9,
        dark_when_asked: Default::default(),
        suspensions: Default::default(),
        resume_after: Duration::from_secs(3),
    };
    let (steered, events, frames) = capture_with("steered", Some(&operator), &rig).await;
    assert_eq!(steered.unwrap().frames, 16);
    assert_eq!(frames, 16);
    let suspended: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            CaptureEvent::Suspended { light, reason } => Some((*light, reason.clone())),
            _ => None,
        })
        .collect();
    assert_eq!(suspended.len(), 1, "{suspended:?}");
    assert_eq!(suspended[0].0, Some(5));
    assert_eq!(operator.suspensions.lock().unwrap().len(), 1);
    // Dark when suspended, and dark at the pause.
    assert_eq!(*operator.dark_when_asked.lock().unwrap(), [true, true]);
    let journal =
        std::fs::read_to_string(dir.path().join("steered").join("journal.jsonl")).unwrap();
    assert!(journal.contains("\"suspended\"") && journal.contains("\"resumed\""));
}
