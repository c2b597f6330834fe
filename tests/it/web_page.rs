//! The operator's web page, served by the daemon on 127.0.0.1:0 with the simulated rig:
//! its files and their security headers, the viewer's model format against the maps on
//! disk, and the whole page in real headless Chromium (`tests/browser/page.test.mjs`,
//! driven by playwright-core): a scan queued from the form, watched to completion,
//! with the white board laid by the operator at the page's asking, relit in the WebGL
//! viewer (the canvas checked against the daemon's own render under
//! the same light, before and after dragging the light, and in each enhancement mode:
//! specular enhancement, diffuse gain, normal unsharp masking, raking light), and an
//! emergency stop.
//!
//! Needs Debian's `chromium` and `npm ci --prefix tests/browser` (the README's test
//! line and `.ci/run` install both).

use crate::common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::{Value, json};

async fn start(data: &Path) -> String {
    start_with(data, common::small_profile(64)).await
}

async fn start_with(data: &Path, profile: reflectd_core::profile::Profile) -> String {
    format!("http://{}", common::serve(profile, data).await)
}

/// A GET's answer.
async fn get(url: String) -> reqwest::Response {
    reqwest::get(url).await.unwrap()
}

fn chromium() -> PathBuf {
    std::env::var_os("CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| "/usr/bin/chromium".into())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_is_served_offline_with_a_strict_policy() {
    let dir = tempfile::tempdir().unwrap();
    let base = start(dir.path()).await;
    let page = get(format!("{base}/")).await;
    assert_eq!(page.status(), 200);
    let policy = page.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(policy.starts_with("default-src 'self'"), "{policy}");
    let html = page.text().await.unwrap();
    // Everything the page loads is the daemon's own.
    for needed in ["/web/app.js", "/web/style.css"] {
        assert!(html.contains(needed), "{needed}");
    }
    assert!(!html.contains("http://") && !html.contains("https://"));
    for (file, kind) in [
        ("app.js", "text/javascript"),
        ("viewer.js", "text/javascript"),
        ("style.css", "text/css"),
    ] {
        let r = get(format!("{base}/web/{file}")).await;
        assert_eq!(r.status(), 200, "{file}");
        assert!(
            r.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with(kind)
        );
        let text = r.text().await.unwrap();
        assert!(
            !text.contains("https://"),
            "{file} loads something from outside"
        );
    }
    assert_eq!(get(format!("{base}/web/../Cargo.toml")).await.status(), 404);
}

/// The viewer's textures are the maps on disk, texel for pixel, with the surface point
/// each pixel sees; a smaller `max_side` samples every `step`-th pixel.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_model_is_the_fitted_maps() {
    let dir = tempfile::tempdir().unwrap();
    let base = start(dir.path()).await;
    let api = format!("{base}/api/v1");
    let http = reqwest::Client::new();
    let session: Value = http
        .post(format!("{api}/queue"))
        .json(&json!({ "artwork": { "accession_number": "VIEW-1" } }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let id = session["id"].as_str().unwrap();
    // Before it completes there is no model.
    assert_eq!(
        get(format!("{api}/sessions/{id}/model")).await.status(),
        409
    );
    for _ in 0..600 {
        let s: Value = get(format!("{api}/sessions/{id}"))
            .await
            .json()
            .await
            .unwrap();
        if s["state"] == "completed" {
            break;
        }
        assert!(s["state"] != "failed", "{s}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let model = |max_side: u32| {
        let url = format!("{api}/sessions/{id}/model?max_side={max_side}");
        async move {
            let bytes = get(url).await.bytes().await.unwrap();
            let length = u32::from_le_bytes(bytes[..4].try_into().unwrap()) as usize;
            let header: Value = serde_json::from_slice(&bytes[4..4 + length]).unwrap();
            let floats: Vec<f32> = bytes[4 + length..]
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            (header, floats)
        }
    };
    let (header, floats) = model(1024).await;
    let (width, height) = (
        header["width"].as_u64().unwrap(),
        header["height"].as_u64().unwrap(),
    );
    assert_eq!((width, height, header["step"].as_u64()), (64, 48, Some(1)));
    assert_eq!(floats.len() as u64, width * height * 12);
    let report: Value = serde_json::from_slice(
        &std::fs::read(dir.path().join(id).join("results/report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(header["model"], report["model"]);
    assert_eq!(header["specular"], true);
    assert_eq!(header["lights"].as_array().unwrap().len(), 16);
    // The rendering modes the page builds its controls from, with their parameters'
    // ranges and defaults.
    let modes: Vec<&str> = header["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        modes,
        ["plain", "specular", "diffuse-gain", "unsharp", "raking"]
    );
    let elevation = &header["modes"][4]["params"][0];
    assert_eq!(
        (
            &elevation["name"],
            &elevation["min"],
            &elevation["max"],
            &elevation["default"]
        ),
        (&json!("elevation"), &json!(1.0), &json!(45.0), &json!(12.0))
    );

    let maps =
        reflectd_reconstruct::results::read_maps(&dir.path().join(id).join("results")).unwrap();
    let texels = (width * height) as usize;
    let mut valid = 0;
    for pixel in 0..texels {
        let point = &floats[pixel * 4..pixel * 4 + 4];
        let normal = &floats[(texels + pixel) * 4..(texels + pixel) * 4 + 4];
        let albedo = &floats[(2 * texels + pixel) * 4..(2 * texels + pixel) * 4 + 4];
        assert_eq!(point[3] == 1.0, maps.valid[pixel], "pixel {pixel}");
        if !maps.valid[pixel] {
            continue;
        }
        valid += 1;
        // The painting's plane is z = 0 in the world frame.
        assert!(point[2].abs() < 1e-6, "{point:?}");
        assert_eq!(&normal[..3], &maps.normal[pixel]);
        assert_eq!(
            normal[3],
            maps.channel(reflectd_reconstruct::F0).unwrap()[pixel]
        );
        assert_eq!(&albedo[..3], &maps.albedo[pixel]);
        assert_eq!(
            albedo[3],
            maps.channel(reflectd_reconstruct::ROUGHNESS).unwrap()[pixel]
        );
    }
    assert!(valid > texels * 9 / 10, "{valid} of {texels}");

    let (small, floats) = model(16).await;
    assert_eq!(
        (
            small["width"].as_u64(),
            small["height"].as_u64(),
            small["step"].as_u64()
        ),
        (Some(16), Some(12), Some(4))
    );
    assert_eq!(floats.len(), 16 * 12 * 12);
    // Texel (row 1, col 2) is pixel (row 4, col 8).
    let pixel = 4 * 64 + 8;
    let texel = 16 + 2;
    assert_eq!(
        &floats[(192 + texel) * 4..(192 + texel) * 4 + 3],
        &maps.normal[pixel]
    );

    let r = get(format!("{api}/sessions/{id}/model?max_side=4")).await;
    assert_eq!(r.status(), 400);
}

/// Run a script of `tests/browser` against the daemon at `base`; what it measured (its
/// last line of output, JSON).
async fn in_chromium(script: &str, base: &str) -> Value {
    let browser = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/browser");
    assert!(
        browser.join("node_modules/playwright-core").is_dir(),
        "playwright-core is not installed: run `npm ci --prefix tests/browser` (the README's test line does)"
    );
    assert!(
        chromium().exists(),
        "no Chromium at {}: `apt-get install chromium` (Debian), or set CHROMIUM to one",
        chromium().display()
    );
    let run = tokio::process::Command::new("node")
        .arg(script)
        .arg(base)
        .current_dir(&browser)
        .env("CHROMIUM", chromium())
        .kill_on_drop(true)
        .output();
    let output = tokio::time::timeout(Duration::from_secs(300), run)
        .await
        .expect("the browser test took over 5 minutes")
        .expect("cannot run node: install Node.js (apt-get install nodejs npm)");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{script}: {stdout}\n{stderr}");
    eprintln!("{stdout}");
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_chromium_the_page_queues_a_scan_watches_it_and_relights_it() {
    let dir = tempfile::tempdir().unwrap();
    // The operator lays the white board, as on a real rig: the page asks, and confirms.
    let mut t = common::scaled(common::default_table(), 64);
    common::set(&mut t, "calibration.white_board_by", "operator".into());
    let base = start_with(dir.path(), common::parse(&t).unwrap()).await;
    let measured = in_chromium("page.test.mjs", &base).await;
    // What the script checked, read back: the render matched the daemon's under both
    // lights, and the drag changed it.
    assert!(measured["default_light"]["mean"].as_f64().unwrap() < 1.0);
    assert!(measured["dragged_light"]["mean"].as_f64().unwrap() < 1.0);
    assert!(measured["drag"]["changed"]["mean"].as_f64().unwrap() > 3.0);
    // Each enhancement mode matched the daemon's render of it (mean under a level of
    // 255, under 1 % of pixels more than 3 levels off), changed the canvas (a mean of
    // over 2 levels from the plain render under the same light) and lit most of it.
    for mode in ["specular", "diffuse-gain", "unsharp", "raking"] {
        let m = &measured["modes"][mode];
        assert!(m["mean"].as_f64().unwrap() < 1.0, "{mode}: {m}");
        assert!(m["off"].as_f64().unwrap() < 0.01, "{mode}: {m}");
        assert!(m["changed"].as_f64().unwrap() > 2.0, "{mode}: {m}");
        assert!(m["lit"].as_f64().unwrap() > 0.5, "{mode}: {m}");
    }
    assert_eq!(measured["modes"]["specular"]["coloured"], 0);
    assert_eq!(measured["frames"], 16);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_chromium_a_sampling_session_s_card_shows_its_figures() {
    let dir = tempfile::tempdir().unwrap();
    let base = start_with(dir.path(), common::small_arm_profile(64, "in-process")).await;
    let measured = in_chromium("gallery.test.mjs", &base).await;
    let figures = measured["figures"].as_array().unwrap();
    let size = |title: &str| {
        let f = figures.iter().find(|f| f["title"] == title).unwrap();
        (f["width"].as_u64().unwrap(), f["height"].as_u64().unwrap())
    };
    // σ1 at the frames' size (64 x 48); the sphere's sheet six azimuths across and three zeniths
    // down at 150 px.
    assert_eq!(size("σ1"), (64, 48));
    assert_eq!(size("on the sphere"), (6 * 150, 3 * 150));
    assert!(size("retained variability").0 > 0);
}

/// A ward-bump session from the page on the roughness paper's rig: its card's figures,
/// and the viewer relighting with the Ward lobe as the daemon does.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_chromium_a_ward_bump_session_relights_with_its_lobe() {
    let dir = tempfile::tempdir().unwrap();
    let t: toml::Table = include_str!("../../rig-profiles/sim-led5-sheet.toml")
        .parse()
        .unwrap();
    let base = start_with(dir.path(), common::parse(&common::scaled(t, 128)).unwrap()).await;
    let measured = in_chromium("ward.test.mjs", &base).await;
    let titles: Vec<&str> = measured["figures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["title"].as_str().unwrap())
        .collect();
    assert_eq!(
        titles,
        [
            "texture variance",
            "displacement candidates",
            "texture before the bumps"
        ]
    );
    assert_eq!(measured["model"], "ward");
    for light in ["default_light", "near_camera"] {
        let m = &measured[light];
        assert!(m["mean"].as_f64().unwrap() < 1.0, "{light}: {m}");
        assert!(m["off"].as_f64().unwrap() < 0.01, "{light}: {m}");
    }
}
