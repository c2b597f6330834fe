//! The artwork's light dose at its boundaries: a frame's dose is the light's illuminance
//! times the on-time its controller accounts (the simulated firmware's counter), not the
//! computer's clock; a plan over budget is a 400 before any light; a session whose dose
//! runs ahead of its prediction stops dark before the frame that would exceed the budget;
//! and the ledger's totals survive a SIGKILL of the daemon (the real binary).

use crate::common;

use std::path::Path;
use std::time::Duration;

use async_trait::async_trait;
use futures::StreamExt;
use reflectd::capture::{self, Capture, Target};
use reflectd::daemon::{Config, Daemon};
use reflectd::dose::{self, LUX_S_PER_LUX_H};
use reflectd_core::profile::Profile;
use reflectd_devices::sim::SimRig;
use reflectd_devices::{Camera, DeviceError, LightSource, RawFrame};
use serde_json::{Value, json};
use tokio_util::sync::CancellationToken;

/// The default rig at 64 px without the white board: each frame's illuminance at its
/// brightest point is then its metered lux times its geometry's peak (no flat field).
fn no_board_table() -> toml::Table {
    let mut t = common::scaled(common::default_table(), 64);
    t.remove("calibration");
    t
}

fn no_board_profile() -> Profile {
    common::parse(&no_board_table()).unwrap()
}

/// The simulated panel's on-time for a bracket, ms: the firmware's clock runs for each
/// exposure (whole ms, rounded up) and for the two commands while the LED is lit (the
/// status read that checks it, then the switch-off).
fn sim_on_ms(bracket: &[f64]) -> u32 {
    bracket
        .iter()
        .map(|e| (e * 1000.0).ceil() as u32)
        .sum::<u32>()
        + 2
}

/// A camera that takes 60 ms of real time for each exposure, whatever its length.
struct Slow<C> {
    inner: C,
}

#[async_trait]
impl<C: Camera> Camera for Slow<C> {
    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }

    async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        tokio::time::sleep(Duration::from_millis(60)).await;
        self.inner.capture(exposure_s).await
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frames_dose_is_lux_times_the_controllers_on_time_not_the_computers() {
    let profile = no_board_profile();
    let rig = SimRig::from_profile(&profile).unwrap();
    let mut lights = rig.lights();
    let mut camera = Slow {
        inner: rig.camera(),
    };
    let dir = tempfile::tempdir().unwrap();
    let mut session = common::session(&profile, &dir.path().join("s"));
    let taken = [0usize, 5, 10];
    let steps = capture::plan(&profile, Some(&taken));
    let cancel = CancellationToken::new();
    let mut meter = dose::Meter::new(&profile, None, None, 0.05).unwrap();
    capture::run(Capture {
        profile: &profile,
        target: Target::Object,
        steps: &steps,
        lights: &mut lights,
        positioner: None,
        camera: &mut camera,
        session: &mut session,
        frames_out: None,
        on_event: &mut |_| {},
        cancel: &cancel,
        control: None,
        from_light: 0,
        dose: Some(&mut meter),
    })
    .await
    .unwrap();
    // The firmware's own per-LED counters, read back from the panel.
    let counters = lights.status().await.unwrap().on_time_ms;
    let expected_ms = sim_on_ms(&profile.bracket.exposures);
    assert_eq!(expected_ms, 87); // 1 + 4 + 16 + 64 ms of exposure, 2 ms of commands
    let lux = dose::peak_lux(&profile).unwrap();
    let manifest = session.manifest().clone();
    assert_eq!(manifest.frames.len(), 3);
    let mut total = 0.0;
    for (frame, &led) in manifest.frames.iter().zip(&taken) {
        assert_eq!(counters[led], expected_ms, "LED {led}'s counter");
        let on_s = frame.controller_on_s.unwrap();
        assert_eq!(on_s, expected_ms as f64 / 1000.0, "LED {led}");
        assert_eq!(frame.lux, Some(lux[led]));
        let dose_lux_s = frame.dose_lux_s.unwrap();
        assert!((dose_lux_s - lux[led] * 0.087).abs() < 1e-9, "{dose_lux_s}");
        // The computer's clock saw four 60 ms exposures: nearly three times as long.
        let wall = frame.light_on_s.unwrap();
        assert!(wall >= 0.24, "the computer's clock says {wall} s");
        total += dose_lux_s;
    }
    // The metered lux at the centre (LED 0: 792 lx) and the frame's brighter near edge,
    // nearly twice as bright for an LED at 25 degrees (cos / d²).
    assert!(lux[0] > 1.8 * 792.0 && lux[0] < 2.0 * 792.0, "{}", lux[0]);
    assert!((meter.spent_lux_s() - total).abs() < 1e-9);
    eprintln!(
        "LED 0: {:.1} lx at its brightest point x {expected_ms} ms of the firmware's on-time = {:.3} lx·s; the computer's clock said {:.3} s",
        lux[0],
        manifest.frames[0].dose_lux_s.unwrap(),
        manifest.frames[0].light_on_s.unwrap()
    );
    // Not other LEDs' time: the ones the plan left out were never lit.
    assert_eq!(counters[1], 0);
}

/// A panel whose controller reports `led` at half the current it was set to (as one that
/// derated it on its own would), while the LED stays lit and its on-time counter runs.
struct Derating<L> {
    inner: L,
    led: usize,
}

#[async_trait]
impl<L: LightSource> LightSource for Derating<L> {
    async fn identify(&mut self) -> Result<reflectd_devices::LightInfo, DeviceError> {
        self.inner.identify().await
    }

    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError> {
        self.inner.set(index, current_ma).await
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        self.inner.all_off().await
    }

    async fn status(&mut self) -> Result<reflectd_devices::LightStatus, DeviceError> {
        let mut status = self.inner.status().await?;
        if let Some((source, ma)) = status.lit
            && source == self.led
        {
            status.lit = Some((source, ma / 2));
        }
        Ok(status)
    }
}

/// A light the controller changed is switched off before its bracket is taken again;
/// when the budget then refuses the retake, every millisecond the firmware counted for
/// it is in the dose, and the rig is dark.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retake_refused_for_the_budget_counts_all_the_changed_lights_on_time() {
    let profile = no_board_profile();
    let rig = SimRig::from_profile(&profile).unwrap();
    let led = 3;
    let mut lights = Derating {
        inner: rig.lights(),
        led,
    };
    let mut camera = rig.camera();
    let dir = tempfile::tempdir().unwrap();
    let mut session = common::session(&profile, &dir.path().join("s"));
    let steps = capture::plan(&profile, Some(&[led]));
    let lux = dose::peak_lux(&profile).unwrap()[led];
    // Room for the first bracket as predicted before any is taken (85 ms of exposure and
    // 4 x 50 ms of allowance) and a little more: from then on a bracket is predicted as
    // the first was taken (87 ms), so two retakes fit and the third is refused.
    let predicted_s = 0.085 + 4.0 * 0.05;
    let left_lux_s = lux * (predicted_s + 0.5 * 0.087);
    let mut meter = dose::Meter::new(&profile, Some(left_lux_s), None, 0.05).unwrap();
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
        cancel: &CancellationToken::new(),
        control: None,
        from_light: 0,
        dose: Some(&mut meter),
    })
    .await;
    let Err(capture::CaptureError::OverBudget(over)) = result else {
        panic!("{result:?}");
    };
    assert_eq!(over.light, led);
    let retakes = events
        .iter()
        .filter(
            |e| matches!(e, capture::CaptureEvent::BracketRetaken { light, .. } if *light == led),
        )
        .count();
    assert_eq!(retakes, 3, "three retakes asked, the third refused");
    assert_eq!(rig.lit(), None, "the rig is dark");
    // The firmware's own count of the LED's on-time, all of it in the dose.
    let on_ms = lights.status().await.unwrap().on_time_ms[led];
    assert_eq!(on_ms, 3 * sim_on_ms(&profile.bracket.exposures));
    let counted = meter.spent_lux_s();
    eprintln!(
        "changed light, retake refused: the firmware counted {on_ms} ms; the dose {counted:.3} lx·s = {:.3} lx x {:.3} s",
        lux,
        counted / lux
    );
    assert!(
        (counted - lux * on_ms as f64 / 1000.0).abs() < 1e-9,
        "{counted} lx·s counted for {on_ms} ms at {lux} lx"
    );
}

/// The daemon on a free port with `profile` and `dose`, sessions and ledger in `dir`.
async fn daemon_with(profile: Profile, dir: &Path, dose: reflectd::dose::DoseConfig) -> String {
    let mut config = Config::local("127.0.0.1:0".parse().unwrap(), profile, dir.to_owned());
    config.dose = dose;
    let daemon = Daemon::bind(config).await.unwrap();
    let base = format!("http://{}/api/v1", daemon.addr);
    tokio::spawn(daemon.serve(std::future::pending()));
    base
}

async fn post(base: &str, path: &str, body: Value) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(format!("{base}{path}"))
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn get(base: &str, path: &str) -> (u16, Value) {
    let r = reqwest::get(format!("{base}{path}")).await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_over_its_budget_is_refused_before_any_light_and_says_what_fits() {
    let profile = common::small_profile(64);
    let dir = tempfile::tempdir().unwrap();
    let base = daemon_with(profile.clone(), dir.path(), Default::default()).await;
    let mut rig_events = reqwest::get(format!("{base}/rig/events"))
        .await
        .unwrap()
        .bytes_stream();
    // Predicted: every LED's lux at its brightest point x (85 ms + 4 x 50 ms allowance).
    let lux = dose::peak_lux(&profile).unwrap();
    let needed_lx_h: f64 = lux.iter().map(|l| l * 0.285).sum::<f64>() / LUX_S_PER_LUX_H;
    assert!((2.0..3.0).contains(&needed_lx_h), "{needed_lx_h}");
    let plan = |budget: f64| json!({ "artwork": { "accession_number": "1890.4", "light_budget_lx_h": budget } });
    let (status, problem) = post(&base, "/sessions", plan(0.5)).await;
    // Well-formed, but more than the artwork's account has left: a conflict with the
    // ledger's state (as the API's other state-dependent refusals are), problem+json.
    assert_eq!(status, 409, "{problem}");
    assert_eq!(
        problem["title"],
        "the artwork's light budget would be exceeded"
    );
    let detail = problem["detail"].as_str().unwrap();
    assert!(
        detail.contains(&format!(
            "{needed_lx_h:.4} lx·h of light and 0.5000 lx·h is left"
        )),
        "{detail}"
    );
    // Which plan would fit: the first lights whose doses add up to no more than 0.5 lx·h.
    let mut sum = 0.0;
    let fit: Vec<usize> = (0..16)
        .take_while(|&i| {
            sum += lux[i] * 0.285;
            sum <= 0.5 * LUX_S_PER_LUX_H
        })
        .collect();
    assert!(fit.len() >= 3, "{fit:?}");
    eprintln!(
        "refused: needs {needed_lx_h:.4} lx·h, 0.5 left; the first {} lights fit",
        fit.len()
    );
    assert!(
        detail.contains(&format!(
            "\"lights\": [{}]",
            fit.iter()
                .map(|i| i.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )) || detail.contains(&format!("\"lights\": {fit:?}")),
        "{detail}"
    );
    assert!(detail.contains("a shorter bracket"), "{detail}");
    // Nothing was made, and no light went on: the rig stream's first view is dark.
    let (_, sessions) = get(&base, "/sessions").await;
    assert_eq!(sessions, json!([]));
    let (_, rig) = get(&base, "/rig").await;
    assert_eq!(rig["lit"], Value::Null, "{rig}");
    let first = tokio::time::timeout(Duration::from_secs(10), rig_events.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let first = String::from_utf8_lossy(&first);
    assert!(first.contains("\"lit\":null"), "{first}");
    // The plan it suggests fits, and is taken.
    let (status, view) = post(
        &base,
        "/sessions",
        json!({ "artwork": { "accession_number": "1890.4", "light_budget_lx_h": 0.5 },
                "lights": { "kind": "subset", "lights": fit } }),
    )
    .await;
    assert_eq!(status, 201, "{view}");
    let predicted = view["dose"]["predicted_lx_h"].as_f64().unwrap();
    assert!(predicted <= 0.5 && predicted > 0.0, "{view}");
    assert_eq!(view["dose"]["left_lx_h"], 0.5);
    // The same plan again, while the first is not yet run: the budget is promised to the
    // first, so the second is refused, naming the session that holds it.
    let first_id = view["id"].as_str().unwrap().to_string();
    let again = json!({ "artwork": { "accession_number": "1890.4", "light_budget_lx_h": 0.5 },
                        "lights": { "kind": "subset", "lights": fit } });
    let (status, problem) = post(&base, "/queue", again.clone()).await;
    assert_eq!(status, 409, "{problem}");
    let detail = problem["detail"].as_str().unwrap();
    assert!(
        detail.contains(&format!(
            "{:.4} lx·h is left of its budget (0.5 lx·h per twelve months, 0.0000 lx·h used in the last twelve months, {predicted:.4} lx·h held for its 1 other session not yet ended: {first_id})",
            0.5 - predicted
        )),
        "{detail}"
    );
    eprintln!("a second plan for the artwork, refused: {detail}");
    // Aborted before it ran, the first holds nothing: the second is taken.
    let (status, _) = post(
        &base,
        &format!("/sessions/{first_id}/state"),
        json!({ "action": "abort" }),
    )
    .await;
    assert_eq!(status, 202);
    let (status, view) = post(&base, "/sessions", again).await;
    assert_eq!(status, 201, "{view}");
    // A budget that is not a number of lx·h is refused, saying so.
    let (status, problem) = post(&base, "/sessions", plan(-1.0)).await;
    assert_eq!(status, 400);
    assert!(
        problem["detail"]
            .as_str()
            .unwrap()
            .contains("light_budget_lx_h is -1")
    );
    // A category's budget: high responsivity, 15,000 lx·h a year, takes the whole plan.
    let (status, view) = post(
        &base,
        "/sessions",
        json!({ "artwork": { "accession_number": "1890.5", "sensitivity": "high" } }),
    )
    .await;
    assert_eq!(status, 201, "{view}");
    assert_eq!(view["dose"]["budget_lx_h"], 15000.0);
    assert_eq!(view["dose"]["budget_from"], "sensitivity high");
}

fn manifest(dir: &Path) -> reflectd_core::store::manifest::StackManifest {
    serde_json::from_str(&std::fs::read_to_string(dir.join("stack.json")).unwrap()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_whose_dose_outruns_its_prediction_stops_dark_before_the_frame_that_would_exceed()
{
    // No allowance: the plan is predicted at its bare 1 ms exposure, while the panel's
    // firmware accounts 3 ms a frame (the commands while lit). The budget is between the
    // two, so the plan is taken and the session must stop on its way.
    let profile = no_board_profile();
    let dir = tempfile::tempdir().unwrap();
    let config = reflectd::dose::DoseConfig {
        allowance_s_per_exposure: 0.0,
        ..Default::default()
    };
    let base = daemon_with(profile.clone(), dir.path(), config).await;
    let lux = dose::peak_lux(&profile).unwrap();
    let on_s = sim_on_ms(&[0.001]) as f64 / 1000.0;
    assert_eq!(on_s, 0.003);
    let predicted_lux_s: f64 = lux.iter().map(|l| l * 0.001).sum();
    let actual_lux_s: f64 = lux.iter().map(|l| l * on_s).sum();
    let budget_lux_s = 0.5 * actual_lux_s;
    assert!(predicted_lux_s < budget_lux_s);
    // The frame it stops before: the first whose dose would take the account past the
    // budget (the first frame is predicted at 1 ms; every later one at the 3 ms the
    // frames before it measured).
    let mut spent = 0.0;
    let mut stop = None;
    for (k, l) in lux.iter().enumerate() {
        let predicted = if k == 0 { l * 0.001 } else { l * on_s };
        if spent + predicted > budget_lux_s {
            stop = Some(k);
            break;
        }
        spent += l * on_s;
    }
    let stop = stop.unwrap();
    eprintln!(
        "budget {budget_lux_s:.3} lx·s (predicted plan {predicted_lux_s:.3}, actual {actual_lux_s:.3}): stops before light {stop}, {spent:.3} lx·s spent"
    );
    assert!((4..12).contains(&stop), "stops at {stop}");
    let budget_lx_h = budget_lux_s / LUX_S_PER_LUX_H;
    let (status, view) = post(
        &base,
        "/sessions",
        json!({ "artwork": { "accession_number": "1911.7", "light_budget_lx_h": budget_lx_h },
                "bracket_s": [0.001] }),
    )
    .await;
    assert_eq!(status, 201, "{view}");
    let id = view["id"].as_str().unwrap().to_string();
    let (status, _) = post(
        &base,
        &format!("/sessions/{id}/state"),
        json!({"action": "start"}),
    )
    .await;
    assert_eq!(status, 202);
    let ended = common::until_state(&reqwest::Client::new(), &base, &id, &["failed"]).await;
    let message = ended["message"].as_str().unwrap();
    assert!(
        message.contains(&format!(
            "stopped dark at the artwork's light budget: light {stop}'s frame"
        )),
        "{message}"
    );
    let (_, rig) = get(&base, "/rig").await;
    assert_eq!(rig["lit"], Value::Null, "{rig}");
    // The frames before it are kept, each at 3 ms of the firmware's on-time.
    let frames = manifest(&dir.path().join(&id)).frames;
    assert_eq!(frames.len(), stop);
    let kept: f64 = frames.iter().map(|f| f.dose_lux_s.unwrap()).sum();
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.controller_on_s, Some(on_s), "frame {i}");
    }
    assert!((kept - spent).abs() < 1e-9, "{kept} vs {spent}");
    assert!(kept <= budget_lux_s);
    // The API's account and the ledger's agree: used, and what is left.
    let (_, view) = get(&base, &format!("/sessions/{id}")).await;
    let account = &view["dose"];
    assert_eq!(account["frames"], stop as u64);
    assert!((account["session_lx_h"].as_f64().unwrap() - kept / LUX_S_PER_LUX_H).abs() < 1e-12);
    let left = account["left_lx_h"].as_f64().unwrap();
    assert!(
        (left - (budget_lux_s - kept) / LUX_S_PER_LUX_H).abs() < 1e-12,
        "{account}"
    );
    let (_, artwork) = get(&base, "/artworks/1911.7/dose").await;
    assert!(
        (artwork["last_12_months_lx_h"].as_f64().unwrap() - kept / LUX_S_PER_LUX_H).abs() < 1e-12
    );
    // The counters: lux-hours on /metrics.
    let metrics = reqwest::get(format!("{}/metrics", base.trim_end_matches("/api/v1")))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let line = metrics
        .lines()
        .find(|l| l.starts_with("reflectd_light_dose_lux_hours_total "))
        .unwrap();
    let value: f64 = line.split(' ').nth(1).unwrap().parse().unwrap();
    assert!((value - kept / LUX_S_PER_LUX_H).abs() < 1e-9, "{line}");
}

/// `reflectd serve --config FILE`, the real binary; its API's base URL once it listens.
/// The child is killed (SIGKILL) when the guard drops.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

async fn spawn_daemon(config: &Path) -> (Child, String) {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .args(["serve", "--config"])
        .arg(config)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let child = Child(child);
    let (tx, rx) = tokio::sync::oneshot::channel();
    // Its output read on a thread of its own, to the end, so it never blocks on a pipe.
    std::thread::spawn(move || {
        let mut lines = std::io::BufReader::new(stdout).lines();
        let _ = tx.send(lines.next());
        for _ in lines {}
    });
    let line = tokio::time::timeout(Duration::from_secs(60), rx)
        .await
        .expect("the daemon listens within a minute")
        .unwrap()
        .expect("the daemon says where it listens")
        .unwrap();
    let url = line
        .strip_prefix("serving on ")
        .unwrap()
        .trim_end_matches('/')
        .to_string();
    (child, url)
}

/// The ledger's rows for an artwork, read with SQLite directly: (count, lx·s each).
fn ledger_rows(db: &Path, accession: &str) -> Vec<f64> {
    let conn = rusqlite::Connection::open(db).unwrap();
    let mut q = conn
        .prepare("SELECT lux_s FROM frames WHERE accession_number = ?1 ORDER BY id")
        .unwrap();
    q.query_map([accession], |r| r.get::<_, f64>(0))
        .unwrap()
        .map(Result::unwrap)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_ledgers_totals_survive_a_sigkill_of_the_daemon() {
    let dir = tempfile::tempdir().unwrap();
    let rig = dir.path().join("rig.toml");
    std::fs::write(
        &rig,
        toml::to_string(&common::scaled(common::default_table(), 64)).unwrap(),
    )
    .unwrap();
    let db = dir.path().join("ledger").join("dose.sqlite");
    let data = dir.path().join("data");
    let config = dir.path().join("reflectd.toml");
    std::fs::write(
        &config,
        format!(
            "bind = \"127.0.0.1:0\"\nprofile = {:?}\ndata = {:?}\n\n[dose]\ndatabase = {:?}\n",
            rig.display().to_string(),
            data.display().to_string(),
            db.display().to_string()
        ),
    )
    .unwrap();
    let (mut daemon, base) = spawn_daemon(&config).await;
    let (status, view) = post(
        &base,
        "/sessions",
        json!({ "artwork": { "accession_number": "1850.3", "sensitivity": "low" } }),
    )
    .await;
    assert_eq!(status, 201, "{view}");
    let id = view["id"].as_str().unwrap().to_string();
    let mut stream = reqwest::get(format!("{base}/sessions/{id}/events"))
        .await
        .unwrap()
        .bytes_stream();
    post(
        &base,
        &format!("/sessions/{id}/state"),
        json!({"action": "start"}),
    )
    .await;
    // Five frames' doses committed (the white board's pass first, which lights no
    // artwork), then SIGKILL, mid-session.
    let mut doses = 0;
    let mut buffer = String::new();
    while doses < 5 {
        let chunk = tokio::time::timeout(Duration::from_secs(120), stream.next())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        buffer.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(end) = buffer.find("\n\n") {
            let block: String = buffer.drain(..end + 2).collect();
            doses += block.lines().filter(|l| *l == "event: dose").count();
        }
    }
    daemon.0.kill().unwrap(); // SIGKILL
    let status = daemon.0.wait().unwrap();
    assert!(!status.success());
    drop(stream);

    let (_daemon, base) = spawn_daemon(&config).await;
    let rows = ledger_rows(&db, "1850.3");
    let committed: f64 = rows.iter().sum();
    let (status, artwork) = get(&base, "/artworks/1850.3/dose").await;
    assert_eq!(status, 200, "{artwork}");
    assert_eq!(artwork["frames"], rows.len() as u64);
    let api = artwork["last_12_months_lx_h"].as_f64().unwrap() * LUX_S_PER_LUX_H;
    assert!(
        (api - committed).abs() < 1e-9,
        "API {api} lx·s, ledger {committed}"
    );
    assert!(rows.len() >= 5, "{rows:?}");
    // Every frame durable on disk has its dose in the ledger, in order; at most the one
    // bracket the kill cut off before its frame was written is in the ledger alone.
    let frames = manifest(&data.join(&id)).frames;
    let (committed_rows, durable_frames) = (rows.len(), frames.len());
    assert!(
        rows.len() == frames.len() || rows.len() == frames.len() + 1,
        "{} rows, {} frames",
        rows.len(),
        frames.len()
    );
    for (i, f) in frames.iter().enumerate() {
        // stack.json's decimal, read back, to the last bit or so.
        let manifest = f.dose_lux_s.unwrap();
        assert!((rows[i] - manifest).abs() <= 1e-12 * manifest, "frame {i}");
    }
    let (_, view) = get(&base, &format!("/sessions/{id}")).await;
    assert_eq!(view["state"], "interrupted", "{view}");
    // Resumed, it goes on from its first frame not on disk, into the same account; its
    // report carries the session's whole dose, every bracket the ledger holds.
    let (status, _) = post(
        &base,
        &format!("/sessions/{id}/state"),
        json!({"action": "resume"}),
    )
    .await;
    assert_eq!(status, 202);
    common::until_state(&reqwest::Client::new(), &base, &id, &["completed"]).await;
    let rows = ledger_rows(&db, "1850.3");
    assert!(rows.len() >= 16, "{}", rows.len());
    let (_, report) = get(&base, &format!("/sessions/{id}/report")).await;
    let dose = &report["light_dose"];
    assert_eq!(dose["frames"], rows.len() as u64, "{dose}");
    let session_lux_s = dose["session_lx_h"].as_f64().unwrap() * LUX_S_PER_LUX_H;
    let all: f64 = rows.iter().sum();
    assert!(
        (session_lux_s - all).abs() < 1e-9 * all,
        "{session_lux_s} vs {all}"
    );
    assert_eq!(dose["budget_lx_h"], 600000.0);
    let (_, artwork) = get(&base, "/artworks/1850.3/dose").await;
    let api = artwork["last_12_months_lx_h"].as_f64().unwrap() * LUX_S_PER_LUX_H;
    assert!((api - all).abs() < 1e-9 * all);
    eprintln!(
        "SIGKILL after {} brackets committed ({} frames durable); resumed to {} brackets, {all:.3} lx·s = {:.6} lx·h",
        committed_rows,
        durable_frames,
        rows.len(),
        all / LUX_S_PER_LUX_H
    );
}

#[test]
fn the_profiles_illuminance_is_checked_key_by_key() {
    let mut t = common::default_table();
    let leds = t["lights"]["leds"].as_array().unwrap().len();
    {
        let led = t["lights"].as_table_mut().unwrap()["leds"]
            .as_array_mut()
            .unwrap()[3]
            .as_table_mut()
            .unwrap();
        led.insert("lux".into(), 1e7.into());
    }
    let e = common::parse(&t).unwrap_err().to_string();
    assert!(
        e.contains("lights.leds[3].lux: is 10000000 lx; allowed range is 0.1 lx to 200000 lx"),
        "{e}"
    );
    t["lights"].as_table_mut().unwrap()["leds"]
        .as_array_mut()
        .unwrap()[3]
        .as_table_mut()
        .unwrap()
        .remove("lux");
    let e = common::parse(&t).unwrap_err().to_string();
    assert!(
        e.contains(&format!(
            "{} of {leds} LEDs give their illuminance",
            leds - 1
        )),
        "{e}"
    );
    assert!(e.contains("missing: LEDs 3"), "{e}");
    let mut t = common::default_table();
    common::set(&mut t, "lights.lamp_lux", 1000.0.into());
    let e = common::parse(&t).unwrap_err().to_string();
    assert!(
        e.contains("lights.lamp_lux: is for an arm rig's lamp"),
        "{e}"
    );
    // Every rig profile shipped gives its lights' illuminance.
    for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-profiles")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let p = Profile::load(&path).unwrap();
            assert!(p.has_lux(), "{} gives no lux", path.display());
        }
    }
}

#[test]
fn the_dose_configuration_is_checked() {
    use reflectd::daemon::ConfigFile;
    use reflectd::dose::Sensitivity;
    let c = ConfigFile::from_toml(include_str!("../../deploy/reflectd.toml")).unwrap();
    let budgets = &c.dose.budgets_lx_h;
    assert_eq!(budgets.of(Sensitivity::High), Some(15_000.0));
    assert_eq!(budgets.of(Sensitivity::Medium), Some(150_000.0));
    assert_eq!(budgets.of(Sensitivity::Low), Some(600_000.0));
    assert_eq!(budgets.of(Sensitivity::Irresponsive), None);
    // With no [dose] at all: the same CIE 157 table.
    let defaults = ConfigFile::from_toml("").unwrap().dose;
    assert_eq!(defaults.budgets_lx_h, *budgets);
    assert_eq!(defaults.database, None);
    let e = ConfigFile::from_toml("[dose.budgets_lx_h]\nhigh = -3.0\n").unwrap_err();
    assert!(e.contains("dose.budgets_lx_h.high is -3"), "{e}");
    let e = ConfigFile::from_toml("[dose]\nallowance_s_per_exposure = 99.0\n").unwrap_err();
    assert!(e.contains("allowance_s_per_exposure is 99"), "{e}");
}

#[test]
fn reflectd_scan_records_its_dose_in_the_ledger_and_is_refused_over_budget() {
    let dir = tempfile::tempdir().unwrap();
    let rig = dir.path().join("rig.toml");
    std::fs::write(&rig, toml::to_string(&no_board_table()).unwrap()).unwrap();
    let db = dir.path().join("dose.sqlite");
    let scan = |out: &str, budget: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
            .args(["scan", "--method", "ps", "--profile"])
            .arg(&rig)
            .arg("--out")
            .arg(dir.path().join(out))
            .args(["--accession", "1776.2", "--ledger"])
            .arg(&db)
            .args(budget)
            .output()
            .unwrap()
    };
    // Over budget: refused before any folder is made or light goes on.
    let refused = scan("over", &["--light-budget-lx-h", "0.5"]);
    assert!(!refused.status.success());
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(said.contains("0.5000 lx·h is left of its budget"), "{said}");
    assert!(
        said.contains("a shorter bracket: the profile's bracket.exposures = [0.001]"),
        "{said}"
    );
    assert!(!dir.path().join("over").exists());
    assert!(ledger_rows(&db, "1776.2").is_empty());
    // Within its category's budget: every frame in the ledger, the total in the report.
    let done = scan("ok", &["--sensitivity", "medium"]);
    let said = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{said}");
    let rows = ledger_rows(&db, "1776.2");
    assert_eq!(rows.len(), 16);
    let frames = manifest(&dir.path().join("ok")).frames;
    let total: f64 = frames.iter().map(|f| f.dose_lux_s.unwrap()).sum();
    let ledger: f64 = rows.iter().sum();
    assert!((total - ledger).abs() < 1e-9 * ledger);
    let report: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("ok/results/report.json")).unwrap(),
    )
    .unwrap();
    let dose = &report["light_dose"];
    assert!((dose["session_lx_h"].as_f64().unwrap() * LUX_S_PER_LUX_H - ledger).abs() < 1e-9);
    assert_eq!(dose["budget_lx_h"], 150000.0);
    assert!(said.contains("light dose: "), "{said}");
    // The session's row says when it ended and how.
    let conn = rusqlite::Connection::open(&db).unwrap();
    let (started, ended, outcome): (f64, Option<f64>, Option<String>) = conn
        .query_row(
            "SELECT started_unix_s, ended_unix_s, outcome FROM sessions WHERE accession_number = '1776.2'",
            [],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
        )
        .unwrap();
    assert_eq!(outcome.as_deref(), Some("completed"));
    assert!(ended.is_some_and(|e| e >= started), "{started} {ended:?}");
}
