//! Shared helpers for the integration tests.
#![allow(dead_code)]

use std::path::Path;

use reflectd_core::profile::Profile;

pub const DEFAULT_PROFILE: &str = include_str!("../../rig-profiles/sim-led16.toml");

/// The default profile as a TOML table, to edit before parsing.
pub fn default_table() -> toml::Table {
    DEFAULT_PROFILE.parse().unwrap()
}

pub fn parse(table: &toml::Table) -> Result<Profile, reflectd_core::profile::ProfileError> {
    Profile::from_toml(&toml::to_string(table).unwrap(), Path::new("test.toml"))
}

/// The default rig with the camera scaled down to `width` pixels (same field of view), so
/// tests stay quick; everything else is the embedded default.
pub fn small_profile(width: u32) -> Profile {
    parse(&scaled(default_table(), width)).unwrap()
}

/// The arm rig of `rig-profiles/hil-arm.toml` (3 zenith circles x 12 azimuths, reached
/// as `link` says: "pty" or "in-process"), with the camera scaled down to `width` pixels.
pub fn small_arm_profile(width: u32, link: &str) -> Profile {
    let mut t: toml::Table = include_str!("../../rig-profiles/hil-arm.toml")
        .parse()
        .unwrap();
    set(&mut t, "arm.device.link", link.into());
    parse(&scaled(t, width)).unwrap()
}

/// A profile table whose 800 x 600 camera is scaled down to `width` pixels (same field
/// of view).
pub fn scaled(mut t: toml::Table, width: u32) -> toml::Table {
    let scale = width as f64 / 800.0;
    let cam = t["camera"].as_table_mut().unwrap();
    cam.insert("width".into(), (width as i64).into());
    cam.insert("height".into(), ((600.0 * scale).round() as i64).into());
    let k = cam["intrinsics"].as_table_mut().unwrap();
    for (key, base) in [("fx", 3600.0), ("fy", 3600.0), ("cx", 400.0), ("cy", 300.0)] {
        k.insert(key.into(), (base * scale).into());
    }
    t
}

/// Set `key` (dotted path of tables) in a table to `value`.
pub fn set(table: &mut toml::Table, path: &str, value: toml::Value) {
    let mut keys: Vec<&str> = path.split('.').collect();
    let last = keys.pop().unwrap();
    let mut t = table;
    for k in keys {
        t = t.get_mut(k).unwrap().as_table_mut().unwrap();
    }
    t.insert(last.into(), value);
}

/// A fresh session folder at `dir` for `profile`'s camera and surface.
pub fn session(profile: &Profile, dir: &Path) -> reflectd::store::session::SessionWriter {
    reflectd::store::session::SessionWriter::create(
        dir,
        profile.camera_model(),
        profile.surface,
        serde_json::json!({}),
    )
    .unwrap()
}

/// Assert that two session folders hold the same frames and flat fields, bit for bit;
/// the number of files compared (those of `a`: call it both ways to compare the sets).
pub fn assert_same_frames(a: &Path, b: &Path) -> usize {
    let mut frames = 0;
    for sub in ["frames", "flat"] {
        // A capture of the artwork alone has no flat fields.
        let Ok(entries) = std::fs::read_dir(a.join(sub)) else {
            continue;
        };
        for entry in entries {
            let name = entry.unwrap().file_name();
            let read = |s: &Path| {
                reflectd_core::store::exr_io::read_rgb(&s.join(sub).join(&name))
                    .unwrap()
                    .data
            };
            assert!(read(a) == read(b), "{sub}/{name:?} differs");
            frames += 1;
        }
    }
    frames
}

pub type SharedPanel = std::sync::Arc<std::sync::Mutex<reflectd_devices::sim_wire::ClockedPanel>>;

/// A firmware panel served on a fresh pseudo-terminal, and the terminal's path (a real
/// profile's `lights.device.port`).
#[cfg(unix)]
pub fn serve_on_a_pty(
    faults: reflectd_devices::sim_wire::Faults,
) -> (SharedPanel, std::path::PathBuf) {
    use reflectd_devices::sim_wire;
    let pty = reflectd_devices::transport::Pty::open().unwrap();
    let panel = sim_wire::ClockedPanel::new(reflectd_firmware::Panel::new(
        reflectd_firmware::PanelLimits::default(),
    ));
    let served = pty.transport().unwrap();
    let host: std::sync::Arc<dyn sim_wire::PanelHost> = panel.clone();
    let path = pty.path.clone();
    tokio::spawn(async move {
        let _pty = pty;
        sim_wire::serve(served, host, faults).await;
    });
    (panel, path)
}

/// A panel on a pseudo-terminal with LED 4 left lit (as a host that crashed might leave
/// it), and `rig-profiles/museum-led16.toml` pointed at its port.
#[cfg(unix)]
pub fn museum_led16_on_a_lit_pty() -> (SharedPanel, toml::Table) {
    let (panel, path) = serve_on_a_pty(Default::default());
    panel.lock().unwrap().panel.handle(
        reflectd_firmware::Command::SetLed {
            index: 4,
            current_ma: 200,
        },
        0,
    );
    let mut t: toml::Table = include_str!("../../rig-profiles/museum-led16.toml")
        .parse()
        .unwrap();
    set(
        &mut t,
        "lights.device.port",
        path.display().to_string().into(),
    );
    (panel, t)
}

/// `reflectd serve` on 127.0.0.1 (a free port) with `profile`, sessions in `data`, no
/// tokens; its address. It serves until the test's runtime ends.
pub async fn serve(profile: Profile, data: &Path) -> std::net::SocketAddr {
    use reflectd::daemon::{Config, Daemon};
    let daemon = Daemon::bind(Config::local(
        "127.0.0.1:0".parse().unwrap(),
        profile,
        data.to_owned(),
    ))
    .await
    .unwrap();
    let addr = daemon.addr;
    tokio::spawn(daemon.serve(std::future::pending()));
    addr
}

/// A copy of the stack in `from` (its manifest, frames, flat fields and ground truth, no
/// results) in a fresh folder, so a test writes its own results.
pub fn copy_of_stack(from: &Path) -> tempfile::TempDir {
    let to = tempfile::tempdir().unwrap();
    for sub in ["", "frames", "flat", "truth"] {
        std::fs::create_dir_all(to.path().join(sub)).unwrap();
        let Ok(entries) = std::fs::read_dir(from.join(sub)) else {
            continue;
        };
        for entry in entries {
            let entry = entry.unwrap();
            if entry.file_type().unwrap().is_file() {
                std::fs::copy(entry.path(), to.path().join(sub).join(entry.file_name())).unwrap();
            }
        }
    }
    to
}

/// Every map of two reconstructions (`results/` of two stack folders) the same, bit for
/// bit, and the glossy region's mask where there is one.
pub fn assert_same_maps(a: &Path, b: &Path) {
    for map in ["normal", "albedo", "f0", "roughness", "residual", "height"] {
        let read = |dir: &Path| {
            let image =
                reflectd_core::store::exr_io::read_rgb(&dir.join(format!("results/{map}.exr")))
                    .unwrap();
            image.data.iter().map(|v| v.to_bits()).collect::<Vec<u32>>()
        };
        assert!(read(a) == read(b), "{map}.exr differs");
    }
    let mask = |dir: &Path| std::fs::read(dir.join("results/glossy_region.png")).ok();
    assert_eq!(mask(a), mask(b), "glossy_region.png differs");
}

/// Poll session `id` of the API at `base` until its state is one of `states`; the
/// session as it then is. Five minutes at most: the whole suite shares this machine's
/// cores (and rayon's global pool, where the simulated camera renders), so a capture
/// can wait a long while behind another test's fit.
pub async fn until_state(
    http: &reqwest::Client,
    base: &str,
    id: &str,
    states: &[&str],
) -> serde_json::Value {
    for _ in 0..6000 {
        let s: serde_json::Value = http
            .get(format!("{base}/sessions/{id}"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if states.contains(&s["state"].as_str().unwrap_or("")) {
            return s;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    panic!("session {id} never reached {states:?}");
}
