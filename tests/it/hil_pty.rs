//! Hardware in the loop over pseudo-terminals: the daemon's real serial driver (the
//! `serialport` crate opening a tty path, the wire protocol, retries) against the
//! firmware's own state machine served on the master end of a pseudo-terminal, through
//! the kernel's tty layer. Real time, not paused: these bytes really travel.

#![cfg(unix)]

use crate::common;

use std::sync::Arc;
use std::time::Duration;

use reflectd::scan::{Links, PanelLink};
use reflectd_devices::LightSource;
use reflectd_devices::panel::{LinkConfig, WirePanel};
use reflectd_devices::sim_wire::Faults;
use reflectd_devices::transport::SerialConnector;
use tokio_util::sync::CancellationToken;

use common::{SharedPanel, serve_on_a_pty};

/// [`serve_on_a_pty`](common::serve_on_a_pty), and the driver on the terminal's path.
fn panel_on_a_pty(faults: Faults) -> (SharedPanel, WirePanel) {
    let (panel, path) = serve_on_a_pty(faults);
    let driver = WirePanel::spawn(
        Arc::new(SerialConnector {
            path,
            baud: 115_200,
        }),
        LinkConfig::default(),
    );
    (panel, driver)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_serial_driver_drives_the_firmware_through_a_pseudo_terminal() {
    let (panel, mut driver) = panel_on_a_pty(Faults::default());
    let info = driver.identify().await.unwrap();
    assert_eq!((info.count, info.max_current_ma), (16, 700));
    for led in 0..16 {
        driver.set(led, 300).await.unwrap();
        assert_eq!(panel.lock().unwrap().panel.lit(), Some((led as u8, 300)));
    }
    // Longer than the 500 ms watchdog with no command: the heartbeat keeps it lit.
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert_eq!(panel.lock().unwrap().panel.lit(), Some((15, 300)));
    driver.all_off().await.unwrap();
    let status = driver.status().await.unwrap();
    assert_eq!((status.lit, status.last_fault), (None, None));
    assert_eq!(driver.stats().retries, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_percent_of_bytes_corrupted_on_the_tty_loses_no_command() {
    let (panel, mut driver) = panel_on_a_pty(Faults {
        corrupt: 0.01,
        drop: 0.0,
        seed: 11,
        ..Default::default()
    });
    for round in 0..10 {
        for led in 0..16 {
            driver.set(led, 100 + round).await.unwrap();
            assert_eq!(
                panel.lock().unwrap().panel.lit(),
                Some((led as u8, 100 + round))
            );
        }
    }
    driver.all_off().await.unwrap();
    let stats = driver.stats();
    assert!(stats.retries > 0 && stats.bad_frames > 0, "{stats:?}");
}

/// `reflectd light ... on 3 --hold` in its own process holds the LED lit (heartbeats);
/// killed with SIGKILL it can say nothing more, and the firmware's watchdog (500 ms)
/// switches the LED off by itself.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_daemon_killed_with_an_led_on_leaves_it_dark_within_the_watchdog_time() {
    let (panel, path) = serve_on_a_pty(Faults::default());
    let lit = || panel.lock().unwrap().panel.lit();
    let mut daemon = std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .arg("light")
        .arg("--port")
        .arg(&path)
        .args(["on", "3", "--current", "200", "--hold"])
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let waiting = std::time::Instant::now();
    while lit() != Some((3, 200)) {
        assert!(waiting.elapsed() < Duration::from_secs(20), "never lit");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // Held past the watchdog time: the daemon's heartbeat is feeding it.
    tokio::time::sleep(Duration::from_millis(1200)).await;
    assert_eq!(lit(), Some((3, 200)));
    daemon.kill().unwrap(); // SIGKILL
    let killed = std::time::Instant::now();
    daemon.wait().unwrap();
    while lit().is_some() {
        assert!(killed.elapsed() < Duration::from_secs(2), "still lit");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    let dark_after = killed.elapsed();
    // The last heartbeat came at most 150 ms before the kill; the panel's timer ticks
    // every 10 ms.
    assert!(
        dark_after <= Duration::from_millis(520),
        "dark {dark_after:?} after the kill"
    );
    let status = panel.lock().unwrap().panel.status(0);
    assert_eq!(
        status.last_fault,
        Some(reflectd_firmware::PanelError::WatchdogExpired)
    );
    println!("dark {} ms after SIGKILL", dark_after.as_millis());
}

/// The whole 16-LED capture with the panel over the pseudo-terminal makes the same stack
/// as with the panel in process: the camera renders what the firmware behind the tty
/// actually lit, so every frame matching means every command landed as meant.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_capture_through_the_serial_driver_makes_the_in_process_stack() {
    let profile = common::small_profile(160);
    let dir = tempfile::tempdir().unwrap();
    let ps = reflectd_reconstruct::pipeline::Recipe {
        method: &reflectd_reconstruct::methods::PhotometricStereo,
        ..Default::default()
    };
    let run = async |name: &str, link: PanelLink| {
        let session = dir.path().join(name);
        reflectd::scan::scan_simulated_over(
            &profile,
            &session,
            &ps,
            Links {
                panel: link,
                ..Links::default()
            },
            &mut |_| {},
            &CancellationToken::new(),
        )
        .await
        .unwrap();
        session
    };
    let in_process = run("in-process", PanelLink::InProcess).await;
    let over_tty = run(
        "over-tty",
        PanelLink::Pty(Faults {
            corrupt: 0.01,
            drop: 0.0,
            seed: 3,
            ..Default::default()
        }),
    )
    .await;
    assert_eq!(common::assert_same_frames(&in_process, &over_tty), 32);
}

/// The two commands an operator would use on the bench: `reflectd sim` serves a panel on
/// a pseudo-terminal; `reflectd light on --hold` lights one through it until SIGTERM and
/// then switches it off, as `reflectd light status` then reports. (The test asks the
/// panel, not the simulator's printout, which polls.)
#[test]
fn reflectd_sim_serves_a_panel_that_reflectd_light_drives() {
    use std::io::BufRead;
    use std::process::{Command, Stdio};
    let exe = env!("CARGO_BIN_EXE_reflectd");
    let mut sim = Command::new(exe)
        .arg("sim")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(sim.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let path = first.strip_prefix("panel: ").expect(&first).to_string();
    let light = |args: &[&str]| {
        Command::new(exe)
            .args(["light", "--port", &path])
            .args(args)
            .output()
            .unwrap()
    };
    let mut held = Command::new(exe)
        .args([
            "light",
            "--port",
            &path,
            "on",
            "2",
            "--current",
            "150",
            "--hold",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut said = std::io::BufReader::new(held.stdout.take().unwrap()).lines();
    assert_eq!(said.next().unwrap().unwrap(), "LED 2 on at 150 mA");
    std::thread::sleep(Duration::from_millis(700));
    let term = Command::new("kill")
        .args(["-TERM", &held.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    assert_eq!(said.next().unwrap().unwrap(), "all off");
    assert!(held.wait().unwrap().success());
    let status = light(&["status"]);
    assert!(status.status.success(), "{status:?}");
    let report = String::from_utf8_lossy(&status.stdout).to_string();
    assert!(report.starts_with("all off\n"), "{report}");
    // Held past the 500 ms watchdog by the heartbeat, and switched off by the command.
    assert!(!report.contains("last fault"), "{report}");
    let on_time: Vec<u32> = report
        .lines()
        .find_map(|l| l.strip_prefix("on-time per LED (ms): ["))
        .and_then(|l| l.strip_suffix(']'))
        .expect(&report)
        .split(", ")
        .map(|v| v.parse().unwrap())
        .collect();
    assert!(on_time[2] >= 650, "{on_time:?}");
    assert_eq!(on_time.iter().filter(|t| **t > 0).count(), 1, "{on_time:?}");
    let refused = light(&["on", "2", "--current", "900"]);
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("900 mA requested, the limit is 700 mA"),
        "{refused:?}"
    );
    sim.kill().unwrap();
    sim.wait().unwrap();
}

/// `rig-profiles/museum-led16.toml` pointed at a panel on a pseudo-terminal: opening the
/// real rig finds the panel on its port, checks it against the profile and switches it
/// off before anything else, and says what is missing where the camera cannot be opened.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_rig_opens_its_panel_by_port_and_checks_it_against_the_profile() {
    let (panel, mut t) = common::museum_led16_on_a_lit_pty();
    let profile = common::parse(&t).unwrap();
    let e = reflectd_devices::real::open(&profile)
        .await
        .err()
        .expect("no camera here")
        .to_string();
    // The default build has no UVC backend; with it, this machine has no camera.
    assert!(
        e.contains("without the `uvc` feature") || e.contains("UVC camera 0"),
        "{e}"
    );
    assert_eq!(panel.lock().unwrap().panel.lit(), None, "left lit");

    // A panel whose firmware allows less than the profile drives is refused.
    let (_panel, path) = serve_on_a_pty(Faults::default());
    common::set(
        &mut t,
        "lights.device.port",
        path.display().to_string().into(),
    );
    common::set(&mut t, "lights.drive_current_ma", 900.into());
    common::set(&mut t, "lights.device.max_current_ma", 1000.into());
    let profile = common::parse(&t).unwrap();
    let e = reflectd_devices::real::open(&profile)
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("allows at most 700 mA, below the profile's lights.drive_current_ma of 900 mA"),
        "{e}"
    );
}
