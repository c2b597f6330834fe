//! The LED panel driver against the firmware's own state machine over a simulated link:
//! what the panel does (which LED is lit) after each command, on a clean line, with 1 %
//! of bytes corrupted, and with the port gone for three seconds. Tokio's paused time
//! runs the clocks (the firmware's watchdog included).

use std::sync::Arc;
use std::time::Duration;

use reflectd::device::LightSource;
use reflectd::device::panel::{LinkConfig, WirePanel};
use reflectd::device::sim_wire::{ClockedPanel, Faults, SimPanelConnector};
use reflectd_firmware::{Panel, PanelLimits};

fn rig(faults: Faults) -> (Arc<SimPanelConnector>, WirePanel) {
    let panel = ClockedPanel::new(Panel::new(PanelLimits::default()));
    let connector = Arc::new(SimPanelConnector::new(panel, faults));
    let driver = WirePanel::spawn(connector.clone(), LinkConfig::default());
    (connector, driver)
}

fn lit(connector: &SimPanelConnector) -> Option<(u8, u16)> {
    connector.panel.lock().unwrap().panel.lit()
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

#[tokio::test(start_paused = true)]
async fn with_one_percent_of_bytes_corrupted_every_command_lands() {
    let (connector, mut panel) = rig(Faults {
        corrupt: 0.01,
        drop: 0.0,
        seed: 7,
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
    let connector = Arc::new(SimPanelConnector::new(panel, Faults::default()));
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
