//! The daemon on 127.0.0.1:0 with the simulated rig, driven through its HTTP API as an
//! operator's browser would: a whole session watched over server-sent events until it
//! completes and its report fetched; pause and resume at a light boundary; an abort that
//! leaves every light off; 409 for a second start while the rig is busy; problems that
//! say what to fix.

use crate::common;

use std::time::Duration;

use futures::StreamExt;
use reflectd::daemon::{Config, Daemon};
use serde_json::{Value, json};

struct Api {
    base: String,
    http: reqwest::Client,
    _dir: tempfile::TempDir,
}

async fn start() -> Api {
    start_with(common::small_profile(64)).await
}

async fn start_with(profile: reflectd_core::profile::Profile) -> Api {
    let dir = tempfile::tempdir().unwrap();
    let base = format!("http://{}/api/v1", common::serve(profile, dir.path()).await);
    Api {
        base,
        http: reqwest::Client::new(),
        _dir: dir,
    }
}

impl Api {
    async fn post(&self, path: &str, body: Value) -> (u16, Value) {
        let r = self
            .http
            .post(format!("{}{path}", self.base))
            .json(&body)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    async fn get(&self, path: &str) -> (u16, Value) {
        let r = self
            .http
            .get(format!("{}{path}", self.base))
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    async fn create(&self, accession: &str) -> String {
        let (status, session) = self
            .post(
                "/sessions",
                json!({ "artwork": { "accession_number": accession, "title": "Test panel" } }),
            )
            .await;
        assert_eq!(status, 201, "{session}");
        assert_eq!(session["state"], "idle");
        session["id"].as_str().unwrap().to_string()
    }

    async fn act(&self, id: &str, action: &str) -> (u16, Value) {
        self.post(
            &format!("/sessions/{id}/state"),
            json!({ "action": action }),
        )
        .await
    }

    async fn events(&self, id: &str) -> Events {
        self.stream(&format!("/sessions/{id}/events")).await
    }

    /// A server-sent event stream of the API.
    async fn stream(&self, path: &str) -> Events {
        let r = self
            .http
            .get(format!("{}{path}", self.base))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200);
        Events {
            stream: Box::pin(r.bytes_stream()),
            buffer: String::new(),
        }
    }
}

/// A session's server-sent events, parsed.
struct Events {
    stream: std::pin::Pin<Box<dyn futures::Stream<Item = reqwest::Result<bytes::Bytes>> + Send>>,
    buffer: String,
}

impl Events {
    /// The next (event name, data) pair.
    async fn next(&mut self) -> (String, Value) {
        loop {
            if let Some(end) = self.buffer.find("\n\n") {
                let block: String = self.buffer.drain(..end + 2).collect();
                let (mut name, mut data) = (String::new(), String::new());
                for line in block.lines() {
                    if let Some(v) = line.strip_prefix("event: ") {
                        name = v.to_string();
                    } else if let Some(v) = line.strip_prefix("data: ") {
                        data.push_str(v);
                    }
                }
                if name.is_empty() {
                    continue; // a keep-alive comment
                }
                return (name, serde_json::from_str(&data).unwrap());
            }
            // Long: the suite's other tests share the cores (see common::until_state).
            let chunk = tokio::time::timeout(Duration::from_secs(300), self.stream.next())
                .await
                .expect("an event within five minutes")
                .expect("the stream ended")
                .unwrap();
            self.buffer.push_str(&String::from_utf8_lossy(&chunk));
        }
    }

    /// Events until the session reaches `state`; the frames seen on the way.
    async fn until_state(&mut self, state: &str) -> usize {
        let mut frames = 0;
        loop {
            let (name, data) = self.next().await;
            match name.as_str() {
                "frame" => frames += 1,
                "state" if data["session"]["state"] == state => return frames,
                "state" => {
                    let s = &data["session"]["state"];
                    assert!(
                        !["failed", "aborted", "completed"].contains(&s.as_str().unwrap()),
                        "ended {s} waiting for {state}: {data}"
                    );
                }
                _ => {}
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_whole_session_runs_through_the_api_and_a_second_start_is_refused() {
    let api = start().await;
    let id = api.create("2026.14.1").await;
    let mut events = api.events(&id).await;
    // A late client first gets the state.
    let (name, first) = events.next().await;
    assert_eq!(
        (name.as_str(), &first["session"]["state"]),
        ("state", &json!("idle"))
    );

    let (status, session) = api.act(&id, "start").await;
    assert_eq!(status, 202, "{session}");
    let other = api.create("2026.14.2").await;
    let (status, problem) = api.act(&other, "start").await;
    assert_eq!(status, 409);
    assert!(
        problem["detail"]
            .as_str()
            .unwrap()
            .contains(&format!("the rig is busy with session {id}")),
        "{problem}"
    );

    let frames = events.until_state("completed").await;
    assert_eq!(frames, 32, "16 white-board frames and 16 of the painting");
    let (status, report) = api.get(&format!("/sessions/{id}/report")).await;
    assert_eq!(status, 200);
    assert_eq!(report["lights"], 16);
    // The daemon's fit leaves a core to the queue's next capture (where there are two).
    let cores = std::thread::available_parallelism().unwrap().get();
    assert_eq!(
        report["threads"],
        cores.saturating_sub(1).max(1),
        "{cores} cores"
    );
    let mean = report["ground_truth"]["all"]["normal"]["mean_deg"]
        .as_f64()
        .unwrap();
    assert!(mean < 3.0, "{mean}");
    let (_, session) = api.get(&format!("/sessions/{id}")).await;
    assert_eq!(session["progress"]["frames_done"], 32);
    assert_eq!(session["allowed"], json!([]));

    // The data: the manifest, frame previews, maps, and renders under a new light.
    let (_, stack) = api.get(&format!("/sessions/{id}/stack")).await;
    assert_eq!(stack["frames"].as_array().unwrap().len(), 16);
    // The plan's artwork is in the manifest, so every result file names it too.
    assert_eq!(stack["capture"]["artwork"]["accession_number"], "2026.14.1");
    let bytes = |path: String| {
        let http = api.http.clone();
        let url = format!("{}{path}", api.base);
        async move {
            let r = http.get(url).send().await.unwrap();
            (r.status().as_u16(), r.bytes().await.unwrap().to_vec())
        }
    };
    const PNG: &[u8] = b"\x89PNG";
    let (status, frame) = bytes(format!("/sessions/{id}/frames/3")).await;
    assert_eq!((status, &frame[..4]), (200, PNG));
    assert_eq!(bytes(format!("/sessions/{id}/frames/16")).await.0, 404);
    let (status, normal) = bytes(format!("/sessions/{id}/maps/normal.exr")).await;
    assert_eq!((status, &normal[..4]), (200, &[0x76, 0x2f, 0x31, 0x01][..]));
    // A name that would climb out of results/ (sent encoded, past URL normalisation).
    assert_eq!(
        bytes(format!("/sessions/{id}/maps/%2E%2E%2Fstack.json"))
            .await
            .0,
        400
    );
    assert_eq!(
        bytes(format!("/sessions/{id}/maps/nothing.png")).await.0,
        404
    );
    // The exports for the tools labs already use, each a download starting as its format
    // does (the formats' own tests read them whole: tests/it/export.rs, mesh.rs).
    for (file, magic) in [
        ("surface.ply", &b"ply\nformat binary_little_endian"[..]),
        ("surface.obj", b"# reflectd"),
        ("surface.ptm", b"PTM_1.2"),
        ("surface-hsh2.rti", b"#HSH1.2"),
        ("surface-hsh3.rti", b"#HSH1.2"),
        ("lights.lp", b"16\n"),
        ("lights.dome", b"{"),
    ] {
        let url = format!("{}/sessions/{id}/exports/{file}", api.base);
        let response = api.http.get(url).send().await.unwrap();
        assert_eq!(response.status().as_u16(), 200, "{file}");
        let disposition = response.headers()["content-disposition"].to_str().unwrap();
        assert_eq!(disposition, format!("attachment; filename=\"{id}-{file}\""));
        let body = response.bytes().await.unwrap();
        assert!(
            body.starts_with(magic),
            "{file}: {:?}",
            &body[..16.min(body.len())]
        );
        // Kept: asked again, the same bytes.
        assert_eq!(
            bytes(format!("/sessions/{id}/exports/{file}")).await.1,
            body
        );
    }
    assert_eq!(
        bytes(format!("/sessions/{id}/exports/surface.stl")).await.0,
        400
    );
    let (status, east) = bytes(format!("/sessions/{id}/relight?x=0.4&y=0&z=0.2")).await;
    assert_eq!((status, &east[..4]), (200, PNG));
    let (_, west) = bytes(format!("/sessions/{id}/relight?x=-0.4&y=0&z=0.2")).await;
    assert_ne!(
        east, west,
        "a light from the other side renders another image"
    );
    let (status, problem) = api
        .get(&format!("/sessions/{id}/relight?x=0&y=0&z=-1"))
        .await;
    assert_eq!(status, 400);
    assert!(
        problem["detail"]
            .as_str()
            .unwrap()
            .contains("behind the surface"),
        "{problem}"
    );
    assert_eq!(api.get(&format!("/sessions/{id}/relight?x=0")).await.0, 400);
    // The enhancement modes: each renders another image than the plain one under the
    // same light; raking places its own light; a bad mode or parameter is a 400 that
    // names what to fix.
    for mode in [
        "mode=specular",
        "mode=specular&kd=0.5&ks=1&exponent=20",
        "mode=diffuse-gain&gain=4",
        "mode=unsharp&gain=3&radius=1.5",
    ] {
        let (status, png) = bytes(format!(
            "/sessions/{id}/relight?x=0.4&y=0&z=0.2&white=0.1&{mode}"
        ))
        .await;
        assert_eq!((status, &png[..4]), (200, PNG), "{mode}");
        let (_, plain) = bytes(format!("/sessions/{id}/relight?x=0.4&y=0&z=0.2&white=0.1")).await;
        assert_ne!(png, plain, "{mode} renders the plain image");
    }
    let (status, raking) = bytes(format!(
        "/sessions/{id}/relight?mode=raking&elevation=8&azimuth=180"
    ))
    .await;
    assert_eq!((status, &raking[..4]), (200, PNG));
    for (query, says) in [
        ("mode=emboss&x=0&y=0&z=1", "unknown variant `emboss`"),
        (
            "mode=specular&gain=2&x=0&y=0&z=1",
            "gain is not a parameter of mode=specular: it takes kd, ks, exponent",
        ),
        (
            "mode=raking&elevation=0.5",
            "elevation = 0.5 is outside 1..=45",
        ),
        (
            "mode=raking&x=0&y=0&z=1",
            "mode=raking places its own light",
        ),
        (
            "mode=unsharp&radius=40&x=0&y=0&z=1",
            "radius = 40 is outside 0.5..=16",
        ),
        (
            "mode=diffuse-gain",
            "renders under a light: give ?x=..&y=..&z=..",
        ),
    ] {
        let (status, problem) = api.get(&format!("/sessions/{id}/relight?{query}")).await;
        assert_eq!(status, 400, "{query}: {problem}");
        let detail = problem["detail"].as_str().unwrap();
        assert!(detail.contains(says), "{query}: {detail}");
    }

    // What Prometheus scrapes.
    let metrics = api
        .http
        .get(api.base.replace("/api/v1", "/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("\nreflectd_frames_captured_total 32\n"),
        "{metrics}"
    );
    assert!(metrics.contains("reflectd_sessions_total{outcome=\"completed\"} 1\n"));
    let dose: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("reflectd_light_dose_seconds_total "))
        .unwrap()
        .parse()
        .unwrap();
    // Wall-clock on-time: the simulated camera takes no real exposure time, so the
    // dose is the computer's seconds, not the bracket's (a real camera's would be).
    assert!(dose > 0.0, "{dose}");

    // Now the rig is free.
    let (status, _) = api.act(&other, "start").await;
    assert_eq!(status, 202);
    api.events(&other).await.until_state("completed").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pause_waits_dark_at_a_light_boundary_and_resume_carries_on() {
    let api = start().await;
    let id = api.create("2026.15").await;
    let mut events = api.events(&id).await;
    api.act(&id, "start").await;
    loop {
        if events.next().await.0 == "frame" {
            break;
        }
    }
    let (status, session) = api.act(&id, "pause").await;
    assert_eq!(status, 202, "{session}");
    events.until_state("paused").await;
    let (_, rig) = api.get("/rig").await;
    assert_eq!(rig["lit"], Value::Null, "a light is on while paused: {rig}");
    let (status, problem) = api.act(&id, "pause").await;
    assert_eq!(status, 409);
    assert!(
        problem["detail"].as_str().unwrap().contains("Paused"),
        "{problem}"
    );
    // Paused means stopped: no frame comes while it is.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (_, before) = api.get(&format!("/sessions/{id}")).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (_, after) = api.get(&format!("/sessions/{id}")).await;
    assert_eq!(
        before["progress"]["frames_done"],
        after["progress"]["frames_done"]
    );

    let (status, _) = api.act(&id, "resume").await;
    assert_eq!(status, 202);
    events.until_state("completed").await;
    let (_, session) = api.get(&format!("/sessions/{id}")).await;
    assert_eq!(session["progress"]["frames_done"], 32);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_mid_capture_leaves_every_light_off() {
    let api = start().await;
    let id = api.create("2026.16").await;
    let mut events = api.events(&id).await;
    api.act(&id, "start").await;
    for _ in 0..3 {
        while events.next().await.0 != "frame" {}
    }
    let (status, session) = api.act(&id, "abort").await;
    assert_eq!(status, 202, "{session}");
    events.until_state("aborted").await;
    let (_, rig) = api.get("/rig").await;
    assert_eq!(rig["lit"], Value::Null, "{rig}");
    assert_eq!(rig["session"], Value::Null);
    let (status, _) = api.act(&id, "resume").await;
    assert_eq!(status, 409);
    // The emergency stop with nothing running is harmless.
    let (status, body) = api.post("/rig/emergency-stop", json!({})).await;
    assert_eq!((status, &body["stopping"]), (202, &Value::Null));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_are_problems_that_say_what_to_fix() {
    let api = start().await;
    let check = |(status, problem): (u16, Value), want: u16, says: &str| {
        assert_eq!(status, want, "{problem}");
        assert!(
            problem["detail"].as_str().unwrap().contains(says),
            "{problem} should say {says:?}"
        );
        assert_eq!(problem["status"], want);
    };
    check(
        api.post(
            "/sessions",
            json!({ "artwork": { "accession_number": " " } }),
        )
        .await,
        400,
        "accession_number is required",
    );
    check(
        api.post(
            "/sessions",
            json!({ "artwork": { "accession_number": "1" }, "lamp": 3 }),
        )
        .await,
        400,
        "unknown field `lamp`",
    );
    check(api.get("/sessions/nope").await, 404, "no session nope");
    let id = api.create("2026.17").await;
    check(api.act(&id, "dance").await, 400, "not one of");
    check(api.act(&id, "pause").await, 409, "allows [Start, Abort]");
    let delete = |confirm: bool| {
        let url = format!(
            "{}/sessions/{id}{}",
            api.base,
            if confirm { "?confirm=true" } else { "" }
        );
        let http = api.http.clone();
        async move {
            let r = http.delete(url).send().await.unwrap();
            let status = r.status().as_u16();
            (status, r.json().await.unwrap_or(Value::Null))
        }
    };
    check(delete(false).await, 400, "?confirm=true");
    check(delete(true).await, 409, "is not finished");
    api.act(&id, "abort").await;
    assert_eq!(delete(true).await.0, 204);
    check(api.get(&format!("/sessions/{id}")).await, 404, "no session");
}

async fn start_on(dir: &std::path::Path) -> (String, reqwest::Client) {
    let addr = common::serve(common::small_profile(64), dir).await;
    (format!("http://{addr}/api/v1"), reqwest::Client::new())
}

/// Queued scans run one after another, unattended; the queue survives a restart (here:
/// a second daemon on a copy of the records and folders taken while the first was
/// mid-session), and the session that was running when the daemon went is interrupted,
/// saying so; resumed, it ends with the frames an uninterrupted session takes, bit for
/// bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_queue_runs_unattended_and_survives_a_restart() {
    let api = start().await;
    let plan = |n: &str| json!({ "artwork": { "accession_number": n }, "method": "ps" });
    let (status, first) = api.post("/queue", plan("Q1")).await;
    assert_eq!(status, 201, "{first}");
    assert_eq!(first["state"], "running", "the rig was free");
    let (_, second) = api.post("/queue", plan("Q2")).await;
    assert_eq!(second["state"], "idle");
    let (_, queue) = api.get("/queue").await;
    assert_eq!(queue.as_array().unwrap().len(), 1);
    let second_id = second["id"].as_str().unwrap();
    // The first session's end starts the second.
    api.events(second_id).await.until_state("completed").await;
    let (_, first) = api
        .get(&format!("/sessions/{}", first["id"].as_str().unwrap()))
        .await;
    assert_eq!(first["state"], "completed");
    assert_eq!(api.get("/queue").await.1, json!([]));

    // A crash mid-session, as the records and folders on disk would show it. The session
    // is paused after its first frame so that the copy below is taken mid-session: the
    // capture runs on threads of its own and could otherwise finish, reconstruction
    // and all, while a busy machine keeps this test from copying. (A restart finds a
    // paused session interrupted, as it does a capturing one.)
    let running = api.create("R1").await;
    api.act(&running, "start").await;
    let mut events = api.events(&running).await;
    while events.next().await.0 != "frame" {}
    let (status, paused) = api.act(&running, "pause").await;
    assert_eq!(status, 202, "{paused}");
    events.until_state("paused").await;
    let (_, waiting) = api.post("/queue", plan("Q3")).await;
    let snapshot = tempfile::tempdir().unwrap();
    let records = snapshot.path().join(".reflectd-daemon/sessions");
    std::fs::create_dir_all(&records).unwrap();
    for entry in std::fs::read_dir(api._dir.path().join(".reflectd-daemon/sessions")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), records.join(entry.file_name())).unwrap();
    }
    // The folder as it was at that moment (a file may be caught half-written: resuming
    // does not trust it).
    let folder = snapshot.path().join(&running);
    for sub in ["", "frames", "flat", "truth"] {
        let from = api._dir.path().join(&running).join(sub);
        std::fs::create_dir_all(folder.join(sub)).unwrap();
        for entry in std::fs::read_dir(&from).into_iter().flatten().flatten() {
            if entry.file_type().unwrap().is_file() {
                std::fs::copy(entry.path(), folder.join(sub).join(entry.file_name())).unwrap();
            }
        }
    }
    let (base, http) = start_on(snapshot.path()).await;
    let get = |path: String| {
        let http = http.clone();
        async move {
            http.get(path)
                .send()
                .await
                .unwrap()
                .json::<Value>()
                .await
                .unwrap()
        }
    };
    let crashed = get(format!("{base}/sessions/{running}")).await;
    assert_eq!(crashed["state"], "interrupted", "{crashed}");
    assert_eq!(crashed["allowed"], json!(["resume", "abort"]), "{crashed}");
    let message = crashed["message"].as_str().unwrap();
    assert!(message.contains("the daemon stopped"), "{message}");
    let waiting = waiting["id"].as_str().unwrap();
    let ended = &["completed", "failed", "aborted"];
    let queued = common::until_state(&http, &base, waiting, ended).await;
    assert_eq!(queued["state"], "completed", "{queued}");
    let all = get(format!("{base}/sessions")).await;
    assert_eq!(all.as_array().unwrap().len(), 4, "{all}");

    // Resumed once the rig is free: the frames of an uninterrupted run of the same plan
    // (the first session's).
    let r = http
        .post(format!("{base}/sessions/{running}/state"))
        .json(&json!({ "action": "resume" }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 202, "{}", r.text().await.unwrap());
    let resumed = common::until_state(&http, &base, &running, ended).await;
    assert_eq!(resumed["state"], "completed", "{resumed}");
    let q1 = api._dir.path().join(first["id"].as_str().unwrap());
    assert_eq!(common::assert_same_frames(&q1, &folder), 32);
}

/// A session gives the rig back when its capture ends, and its reconstruction runs in
/// the daemon's pool: in a queue of two scans, the rig's stream shows the rig free once
/// the first is `reconstructing`, then the second taking it and capturing while the
/// first is still reconstructing (its stages come after the second starts).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_queue_captures_the_next_scan_while_the_last_one_reconstructs() {
    let api = start().await;
    let mut rig = api.stream("/rig/events").await;
    let (name, _) = rig.next().await;
    assert_eq!(name, "rig");
    let plan = |n: &str| json!({ "artwork": { "accession_number": n } });
    let (_, first) = api.post("/queue", plan("P1")).await;
    let (_, second) = api.post("/queue", plan("P2")).await;
    let (first, second) = (first["id"].clone(), second["id"].clone());
    // (what, whose) in the order the rig's stream told it.
    let mut seen: Vec<(String, Value)> = Vec::new();
    loop {
        let (name, data) = rig.next().await;
        let what = match name.as_str() {
            "rig" => format!("rig held by {}", data["session"]),
            "state" => format!("state {}", data["session"]["state"].as_str().unwrap()),
            "frame" | "reconstruction" => name.clone(),
            _ => continue,
        };
        let whose = data.get("session_id").cloned().unwrap_or(Value::Null);
        let done = what == "state completed" && whose == second;
        seen.push((what, whose));
        if done {
            break;
        }
    }
    let at = |what: &str, whose: &Value| {
        seen.iter()
            .position(|(w, s)| w == what && s == whose)
            .unwrap_or_else(|| panic!("no {what} of {whose} in {seen:?}"))
    };
    let first_reconstructing = at("state reconstructing", &first);
    let second_running = at("state running", &second);
    let first_completed = at("state completed", &first);
    assert!(at("state running", &first) < first_reconstructing);
    // Every frame of the first was taken before it let the rig go.
    let first_frames: Vec<usize> = (0..seen.len())
        .filter(|i| seen[*i] == ("frame".to_string(), first.clone()))
        .collect();
    assert_eq!(first_frames.len(), 32);
    assert!(first_frames.iter().all(|i| *i < first_reconstructing));
    // The rig free between the two captures, then the second's.
    let free = (first_reconstructing..second_running)
        .find(|i| seen[*i].0 == "rig held by null")
        .unwrap_or_else(|| panic!("the rig was not shown free: {seen:?}"));
    assert!(free < second_running && second_running < first_completed);
    let held_by_second = format!("rig held by {second}");
    assert!(
        seen[second_running..]
            .iter()
            .any(|(w, _)| *w == held_by_second)
    );
    // The first's fit ran after the second had started capturing.
    let first_fit = (0..seen.len())
        .find(|i| seen[*i] == ("reconstruction".to_string(), first.clone()))
        .unwrap();
    assert!(first_fit > second_running, "{seen:?}");
    let second_frames = seen[second_running..]
        .iter()
        .filter(|e| **e == ("frame".to_string(), second.clone()))
        .count();
    assert_eq!(second_frames, 32);
    let (_, now) = api.get("/rig").await;
    assert_eq!(now["session"], Value::Null);
}

/// Bound beyond this machine, the daemon wants a token on every request: none or an
/// unknown one is 401, a viewer's may read but not change (403); it will not start on
/// such a bind with no tokens at all; and a client past its request rate gets 429.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_non_local_bind_needs_tokens_and_viewers_only_read() {
    use reflectd::daemon::access::{Role, TokenEntry, hash};
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::local(
        "0.0.0.0:0".parse().unwrap(),
        common::small_profile(64),
        dir.path().to_owned(),
    );
    let e = Daemon::bind(config.clone())
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("needs access tokens"), "{e}");
    config.tokens = vec![
        TokenEntry {
            name: "conservator".into(),
            role: Role::Viewer,
            sha256: hash("viewer-token"),
        },
        TokenEntry {
            name: "photographer".into(),
            role: Role::Operator,
            sha256: hash("operator-token"),
        },
    ];
    config.requests_per_10s = 12;
    let daemon = Daemon::bind(config).await.unwrap();
    let base = format!("http://127.0.0.1:{}/api/v1", daemon.addr.port());
    tokio::spawn(daemon.serve(std::future::pending()));
    let http = reqwest::Client::new();
    let plan = json!({ "artwork": { "accession_number": "T1" } });
    let send = |token: Option<&'static str>, post: bool| {
        let mut request = if post {
            http.post(format!("{base}/sessions")).json(&plan)
        } else {
            http.get(format!("{base}/sessions"))
        };
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        async move {
            let r = request.send().await.unwrap();
            let status = r.status().as_u16();
            let kind = r
                .headers()
                .get("content-type")
                .map(|v| v.to_str().unwrap().to_string());
            (status, kind)
        }
    };
    assert_eq!(send(None, false).await.0, 401);
    assert_eq!(
        send(Some("guess"), false).await,
        (401, Some("application/problem+json".into()))
    );
    assert_eq!(send(Some("viewer-token"), false).await.0, 200);
    assert_eq!(send(Some("viewer-token"), true).await.0, 403);
    assert_eq!(send(Some("operator-token"), true).await.0, 201);
    // 5 requests so far in this window; the 13th is one too many.
    for _ in 0..7 {
        assert_eq!(send(Some("viewer-token"), false).await.0, 200);
    }
    assert_eq!(send(Some("viewer-token"), false).await.0, 429);
}

/// A plan's subset of LEDs and its own bracket are what the capture takes and the stack
/// records; plans the rig cannot run are refused before anything is made.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_takes_its_subset_of_lights_with_its_own_bracket() {
    let api = start().await;
    let plan = json!({
        "artwork": { "accession_number": "2026.30" },
        "profile": "sim-led16",
        "lights": { "kind": "subset", "lights": [15, 0, 5, 10, 3, 12] },
        "bracket_s": [0.004, 0.016, 0.064],
    });
    let (status, session) = api.post("/queue", plan).await;
    assert_eq!(status, 201, "{session}");
    // White board and artwork, six lights each.
    assert_eq!(session["progress"]["frames_total"], 12);
    let id = session["id"].as_str().unwrap().to_string();
    let mut events = api.events(&id).await;
    events.until_state("completed").await;
    let (_, stack) = api.get(&format!("/sessions/{id}/stack")).await;
    let frames = stack["frames"].as_array().unwrap();
    let leds: Vec<u64> = frames.iter().map(|f| f["led"].as_u64().unwrap()).collect();
    assert_eq!(leds, [15, 0, 5, 10, 3, 12]);
    for f in frames {
        assert_eq!(f["exposures_s"], json!([0.004, 0.016, 0.064]), "{f}");
        assert!(f["flat_field"].is_string(), "{f}");
    }

    for (plan, says) in [
        (
            json!({ "artwork": { "accession_number": "X" }, "profile": "museum-led16" }),
            "this daemon's rig is",
        ),
        (
            json!({ "artwork": { "accession_number": "X" }, "lights": { "kind": "subset", "lights": [0, 1, 99] } }),
            "no light position 99",
        ),
        (
            json!({ "artwork": { "accession_number": "X" }, "lights": { "kind": "grid", "zenith_deg": [30], "azimuth_steps": 8 } }),
            "needs an arm rig",
        ),
        (
            json!({ "artwork": { "accession_number": "X" }, "bracket_s": [] }),
            "bracket.exposures",
        ),
    ] {
        let (status, problem) = api.post("/queue", plan).await;
        assert_eq!(status, 400, "{problem}");
        let detail = problem["detail"].as_str().unwrap();
        assert!(detail.contains(says), "{detail}");
    }
    // Nothing was made for the refused plans.
    assert_eq!(api.get("/sessions").await.1.as_array().unwrap().len(), 1);
}

/// On an arm rig a plan's own azimuth x zenith grid is what the lamp visits, and a grid
/// beyond the arm's soft limits is refused with the numbers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_arm_plan_takes_its_own_grid() {
    let api = start_with(common::small_arm_profile(64, "in-process")).await;
    let plan = json!({
        "artwork": { "accession_number": "2026.31" },
        "lights": { "kind": "grid", "zenith_deg": [25, 50], "azimuth_steps": 6, "azimuth_start_deg": 15 },
    });
    let (status, session) = api.post("/queue", plan).await;
    assert_eq!(status, 201, "{session}");
    let id = session["id"].as_str().unwrap().to_string();
    let mut events = api.events(&id).await;
    events.until_state("completed").await;
    let (_, stack) = api.get(&format!("/sessions/{id}/stack")).await;
    let poses: Vec<(f64, f64)> = stack["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            (
                f["zenith_deg"].as_f64().unwrap(),
                f["azimuth_deg"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(poses.len(), 12);
    // The first circle one way round, the second back.
    assert_eq!(poses[0], (25.0, 15.0));
    assert_eq!(poses[5], (25.0, 315.0));
    assert_eq!(poses[6], (50.0, 315.0));
    assert_eq!(poses[11], (50.0, 15.0));

    let (status, problem) = api
        .post(
            "/queue",
            json!({
                "artwork": { "accession_number": "X" },
                "lights": { "kind": "grid", "zenith_deg": [25, 88], "azimuth_steps": 6 },
            }),
        )
        .await;
    assert_eq!(status, 400, "{problem}");
    let detail = problem["detail"].as_str().unwrap();
    assert!(
        detail.contains("zenith 88.000 deg is outside the soft limits 0 to 80 deg"),
        "{detail}"
    );
}

/// The rig's own stream: the rig first, then each session's events with its id: every
/// light on and then off in turn, the frames, and the reconstruction's stages in order
/// with the fit's pixels counted up to all of them; the rig seen dark at the end.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rig_stream_shows_every_light_and_the_reconstructions_stages() {
    let api = start().await;
    let mut rig = api.stream("/rig/events").await;
    let (name, first) = rig.next().await;
    assert_eq!(name, "rig");
    assert_eq!(first["lit"], Value::Null, "{first}");
    assert_eq!(first["devices"]["lights"]["kind"], "simulated LED panel");
    assert_eq!(first["devices"]["camera"]["width"], 64);
    assert_eq!(first["bracket_s"].as_array().unwrap().len(), 4);
    let (_, session) = api
        .post(
            "/queue",
            json!({ "artwork": { "accession_number": "2026.40" } }),
        )
        .await;
    let id = session["id"].as_str().unwrap();
    let (mut lit, mut lights, mut frames, mut stages) = (None, Vec::new(), 0, Vec::<String>::new());
    let mut fitted = Vec::new();
    let mut rig_snapshots = 1;
    loop {
        let (name, data) = rig.next().await;
        if name == "rig" {
            rig_snapshots += 1;
            continue;
        }
        assert_eq!(data["session_id"], id, "{data}");
        match name.as_str() {
            "light" => {
                let on = data["current_ma"].as_u64();
                // Off, then on, then off: never two on at once.
                assert_eq!(lit.is_some(), on.is_none(), "{data}");
                lit = on;
                if on.is_some() {
                    lights.push(data["light"].as_u64().unwrap());
                }
            }
            "frame" => frames += 1,
            "reconstruction" => {
                let stage = data["stage"].as_str().unwrap().to_string();
                if stage == "fit" {
                    fitted.push((
                        data["done"].as_u64().unwrap(),
                        data["total"].as_u64().unwrap(),
                    ));
                }
                if stages.last() != Some(&stage) {
                    stages.push(stage);
                }
            }
            "state" if data["session"]["state"] == "completed" => break,
            _ => {}
        }
    }
    assert_eq!(lit, None);
    // The white board's 16 lights, then the painting's.
    let one_pass: Vec<u64> = (0..16).collect();
    assert_eq!(lights, [one_pass.clone(), one_pass].concat());
    assert_eq!(frames, 32);
    // At 64 x 48 no varnished region is found, so there is no correction stage.
    assert_eq!(
        stages,
        [
            "model-selection",
            "fit",
            "glossy-detection",
            "height",
            "writing"
        ]
    );
    // Counted up to all of them, at least once a run of pixels (a pool task's 256, fitted
    // together in SIMD lanes; on larger frames, every hundredth of them).
    assert!(fitted.len() >= 3072 / 256, "{fitted:?}");
    assert!(fitted.windows(2).all(|w| w[0].0 <= w[1].0), "{fitted:?}");
    assert!(
        fitted.windows(2).all(|w| w[1].0 - w[0].0 <= 256),
        "{fitted:?}"
    );
    assert_eq!(fitted.last(), Some(&(3072, 3072)));
    assert!(
        rig_snapshots >= 2,
        "the rig stream showed no change of the rig"
    );
    let (_, now) = api.get("/rig").await;
    assert_eq!((&now["lit"], &now["session"]), (&Value::Null, &Value::Null));
}

/// Where the operator lays the white board, the session waits for them, dark, with a
/// message that says what to do, and goes on when they confirm: board down, the flat
/// fields, board away, the painting.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_operator_lays_the_white_board_and_confirms() {
    let mut t = common::scaled(common::default_table(), 64);
    common::set(&mut t, "calibration.white_board_by", "operator".into());
    let api = start_with(common::parse(&t).unwrap()).await;
    let (_, session) = api
        .post(
            "/queue",
            json!({ "artwork": { "accession_number": "2026.50" } }),
        )
        .await;
    let id = session["id"].as_str().unwrap().to_string();
    let mut events = api.events(&id).await;
    let mut frames = 0;
    for (asked, frames_before) in [
        ("lay the white board (reflectance 0.95)", 0),
        ("take the white board away", 16),
    ] {
        frames += events.until_state("waiting").await;
        assert_eq!(frames, frames_before);
        let (_, now) = api.get(&format!("/sessions/{id}")).await;
        let message = now["message"].as_str().unwrap();
        assert!(message.contains(asked), "{message}");
        assert!(
            now["allowed"]
                .as_array()
                .unwrap()
                .contains(&json!("confirm")),
            "{now}"
        );
        let (_, rig) = api.get("/rig").await;
        assert_eq!(
            rig["lit"],
            Value::Null,
            "lit while waiting for the operator: {rig}"
        );
        // Resume is not what a waiting session takes.
        assert_eq!(api.act(&id, "resume").await.0, 409);
        let (status, now) = api.act(&id, "confirm").await;
        assert_eq!((status, &now["state"]), (202, &json!("running")), "{now}");
        assert!(now.get("message").is_none(), "{now}");
    }
    frames += events.until_state("completed").await;
    assert_eq!(frames, 32);
    // The flat fields were of the board (laid when the operator confirmed): the normals
    // come out as well as with the simulator laying it (a_whole_session_...).
    let (_, stack) = api.get(&format!("/sessions/{id}/stack")).await;
    assert!(
        stack["frames"]
            .as_array()
            .unwrap()
            .iter()
            .all(|f| f["flat_field"].is_string())
    );
    let (_, report) = api.get(&format!("/sessions/{id}/report")).await;
    let mean = report["ground_truth"]["all"]["normal"]["mean_deg"]
        .as_f64()
        .unwrap();
    assert!(mean < 3.0, "mean normal error {mean} deg");
}

/// A rig of real devices in the daemon: `museum-led16` with its panel on a
/// pseudo-terminal. Each session opens the devices: the panel is found on its port and
/// switched off first; this machine has no camera, so the session fails saying so, and
/// the panel is dark.
#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_rig_is_opened_for_each_session_and_left_dark() {
    let (panel, t) = common::museum_led16_on_a_lit_pty();
    let api = start_with(common::parse(&t).unwrap()).await;
    let (_, rig) = api.get("/rig").await;
    assert_eq!(rig["simulated"], false);
    assert_eq!(
        rig["devices"]["lights"]["link"],
        format!("serial {}", t["lights"]["device"]["port"].as_str().unwrap())
    );
    assert_eq!(rig["devices"]["lights"]["connected"], false, "{rig}");
    assert_eq!(rig["devices"]["camera"]["link"], "/dev/video0");
    let (status, session) = api
        .post(
            "/queue",
            json!({ "artwork": { "accession_number": "2026.51" } }),
        )
        .await;
    assert_eq!(status, 201, "{session}");
    let id = session["id"].as_str().unwrap().to_string();
    let mut events = api.events(&id).await;
    loop {
        let (name, data) = events.next().await;
        if name == "state" && data["session"]["state"] == "failed" {
            let message = data["session"]["message"].as_str().unwrap();
            assert!(
                message.contains("without the `uvc` feature") || message.contains("UVC camera 0"),
                "{message}"
            );
            break;
        }
        assert!(name != "frame", "a frame without a camera: {data}");
    }
    assert_eq!(
        panel.lock().unwrap().panel.lit(),
        None,
        "the panel was left lit"
    );
    let (_, rig) = api.get("/rig").await;
    assert_eq!(
        (&rig["lit"], &rig["session"]),
        (&Value::Null, &Value::Null),
        "{rig}"
    );
}

/// The profile the daemon serves is the one it runs: written back as TOML, it loads as
/// the same rig.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rig_profile_is_served_whole() {
    let api = start_with(common::small_arm_profile(64, "pty")).await;
    let (status, profile) = api.get("/rig/profile").await;
    assert_eq!(status, 200);
    let table: toml::Table = serde_json::from_value(profile).unwrap();
    let again = common::parse(&table).unwrap();
    assert_eq!(again.name, "hil-arm");
    assert_eq!(again.camera.width, 64);
    let arm = again.arm.unwrap();
    assert_eq!(arm.zenith_deg, [20.0, 40.0, 60.0]);
    assert_eq!(arm.min_clearance_m, 0.1);
}

/// The example configuration in deploy/ is what the daemon reads.
#[test]
fn the_example_configuration_parses_as_the_daemons_config() {
    let text = include_str!("../../deploy/reflectd.toml");
    let config = reflectd::daemon::ConfigFile::from_toml(text).unwrap();
    assert_eq!(config.bind.port(), 8080);
    assert!(!config.bind.ip().is_loopback());
    assert!(!config.tokens.is_empty());
    assert!(config.tokens.iter().all(|t| t.sha256.len() == 64));
    let e = reflectd::daemon::ConfigFile::from_toml(&format!("{text}\nport = 9\n")).unwrap_err();
    assert!(e.contains("unknown field `port`"), "{e}");
}

/// The OpenAPI document is generated from the handlers' annotations: it parses as an
/// OpenAPI 3.1 document, every schema it refers to is in it, and every operation it
/// lists answers (with its own answer, not the unknown-route 404 or a 405).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openapi_document_is_valid_and_every_route_in_it_answers() {
    let api = start().await;
    let (status, doc) = api.get("/openapi.json").await;
    assert_eq!(status, 200);
    assert_eq!(doc["openapi"], "3.1.0");
    // Checked by an independent validator against the OpenAPI 3.1 schema
    // (`python3 -m pip install openapi-spec-validator`; .ci/run installs it).
    let file = api._dir.path().join("openapi.json");
    std::fs::write(&file, doc.to_string()).unwrap();
    let validated = std::process::Command::new("python3")
        .args(["-m", "openapi_spec_validator"])
        .arg(&file)
        .output()
        .expect("python3 runs the OpenAPI validator");
    assert!(
        validated.status.success(),
        "the OpenAPI document does not validate (is openapi-spec-validator installed?): {}{}",
        String::from_utf8_lossy(&validated.stdout),
        String::from_utf8_lossy(&validated.stderr)
    );
    // Every $ref resolves.
    fn refs(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => {
                for (k, v) in m {
                    match (k.as_str(), v) {
                        ("$ref", Value::String(r)) => out.push(r.clone()),
                        _ => refs(v, out),
                    }
                }
            }
            Value::Array(a) => a.iter().for_each(|v| refs(v, out)),
            _ => {}
        }
    }
    // `/relight`'s modes and their parameters' ranges are in the document: its query is
    // one object per mode (form, exploded), each with its own parameters.
    let relight = doc["paths"]["/api/v1/sessions/{id}/relight"]["get"]["parameters"]
        .as_array()
        .unwrap();
    let light = relight.iter().find(|p| p["name"] == "light").unwrap();
    assert_eq!(
        (&light["style"], &light["explode"]),
        (&json!("form"), &json!(true))
    );
    let modes = light["schema"]["oneOf"].as_array().unwrap();
    let mode = |name: &str| {
        modes
            .iter()
            .find(|m| m["properties"]["mode"]["enum"] == json!([name]))
            .unwrap_or_else(|| panic!("mode {name}"))
    };
    for (name, param, min, max) in [
        ("specular", "kd", 0.0, 1.0),
        ("specular", "ks", 0.0, 1.0),
        ("specular", "exponent", 1.0, 500.0),
        ("diffuse-gain", "gain", 1.0, 10.0),
        ("unsharp", "gain", 0.0, 10.0),
        ("unsharp", "radius", 0.5, 16.0),
        ("raking", "elevation", 1.0, 45.0),
        ("raking", "azimuth", -360.0, 360.0),
    ] {
        let schema = &mode(name)["properties"][param];
        assert_eq!(
            (schema["minimum"].as_f64(), schema["maximum"].as_f64()),
            (Some(min), Some(max)),
            "{name} {param}: {schema}"
        );
    }
    // Each takes only its own parameters, and a light but for raking.
    assert_eq!(mode("plain")["additionalProperties"], false);
    assert_eq!(mode("plain")["required"], json!(["x", "y", "z"]));
    assert!(mode("raking")["properties"]["x"].is_null());
    let mut all = Vec::new();
    refs(&doc, &mut all);
    assert!(!all.is_empty());
    for r in &all {
        let name = r.strip_prefix("#/components/schemas/").expect(r);
        assert!(
            doc["components"]["schemas"][name].is_object(),
            "{r} is not in the document"
        );
    }
    let id = api.create("2026.18").await;
    let root = api.base.replace("/api/v1", "");
    let mut operations = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        let url = format!(
            "{root}{}",
            path.replace("{id}", &id)
                .replace("{file}", "normal.png")
                .replace("{index}", "0")
        );
        for method in item.as_object().unwrap().keys() {
            let request = match method.as_str() {
                "get" => api.http.get(&url),
                "post" => api.http.post(&url).json(&json!({})),
                "delete" => api.http.delete(&url),
                other => panic!("{other} {path}"),
            };
            let r = request
                .timeout(Duration::from_secs(10))
                .send()
                .await
                .unwrap();
            let status = r.status().as_u16();
            let body = if path.ends_with("/events") {
                String::new()
            } else {
                r.text().await.unwrap()
            };
            assert_ne!(status, 405, "{method} {path}");
            assert!(!body.contains("no such route"), "{method} {path}: {body}");
            operations += 1;
        }
    }
    assert!(operations >= 16, "{operations}");
}

/// An arm session that asks for the photometric-sampling method: its figures (Fig. 4's
/// σ1, the sphere of Fig. 7, Fig. 11's plot) are served from the routes the page's
/// gallery shows them from; names outside a results folder are refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sampling_session_serves_its_figures_and_the_sphere() {
    let api = start_with(common::small_arm_profile(64, "in-process")).await;
    let plan = json!({
        "artwork": { "accession_number": "2026.40" },
        "method": "sampling",
        "lights": { "kind": "grid", "zenith_deg": [20, 40, 60], "azimuth_steps": 6 },
    });
    let (status, session) = api.post("/queue", plan).await;
    assert_eq!(status, 201, "{session}");
    let id = session["id"].as_str().unwrap().to_string();
    let mut events = api.events(&id).await;
    events.until_state("completed").await;
    let (_, report) = api.get(&format!("/sessions/{id}/report")).await;
    assert_eq!(report["method"], "sampling", "{report}");
    assert_eq!(report["sampling"]["zeniths_deg"], json!([20.0, 40.0, 60.0]));
    let files: Vec<&str> = report["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect();
    // Each file is listed in the report under the path the API serves it from.
    for (path, kind) in [
        ("sampling/sigma1.png", "image/png"),
        ("sampling/triplets.bin", "application/octet-stream"),
        ("sampling/retained_variability.svg", "image/svg+xml"),
        ("sampling/eigenspace.csv", "text/csv"),
        ("sampling/sphere/sheet.png", "image/png"),
    ] {
        assert!(files.contains(&path), "{path} not in {files:?}");
        let r = api
            .http
            .get(format!("{}/sessions/{id}/{path}", api.base))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "{path}");
        assert_eq!(r.headers()["content-type"], kind, "{path}");
        assert!(!r.bytes().await.unwrap().is_empty(), "{path}");
    }
    // The sphere's database is a stack: 18 frames, 150 px across.
    let (status, sphere) = api
        .get(&format!("/sessions/{id}/sampling/sphere/stack.json"))
        .await;
    assert_eq!(status, 200);
    assert_eq!(sphere["frames"].as_array().unwrap().len(), 18);
    assert_eq!(sphere["camera"]["width"], 150);
    for bad in ["..%2Freport.json", "sigma1.exe", "Sigma1.png", ".png"] {
        let (status, problem) = api.get(&format!("/sessions/{id}/sampling/{bad}")).await;
        assert_eq!(status, 400, "{bad}: {problem}");
    }
    let (status, _) = api
        .get(&format!("/sessions/{id}/sampling/nothing.png"))
        .await;
    assert_eq!(status, 404);
}

/// The output drive fills up mid-capture (a real small filesystem: a 300 KiB tmpfs, where
/// the test may mount one): the session suspends, dark, saying what happened and what to
/// do; nothing durable is lost; once there is room, resume takes the rest, and the stack
/// is an uninterrupted run's, frame for frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_output_drive_suspends_the_session_dark_until_there_is_room() {
    let drive = tempfile::tempdir().unwrap();
    let mount = |options: &str| {
        std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", options, "tmpfs"])
            .arg(drive.path())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !mount("size=300k") {
        eprintln!("skipped: cannot mount a tmpfs here (it needs root or CAP_SYS_ADMIN)");
        return;
    }
    struct Unmount(std::path::PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount")
                .arg("-l")
                .arg(&self.0)
                .status();
        }
    }
    let _unmount = Unmount(drive.path().to_owned());
    let addr = common::serve(common::small_profile(32), drive.path()).await;
    let api = Api {
        base: format!("http://{addr}/api/v1"),
        http: reqwest::Client::new(),
        _dir: tempfile::tempdir().unwrap(),
    };
    let id = api.create("FULL-1").await;
    let mut events = api.events(&id).await;
    api.act(&id, "start").await;
    events.until_state("suspended").await;
    let (_, session) = api.get(&format!("/sessions/{id}")).await;
    let message = session["message"].as_str().unwrap();
    assert!(message.contains("No space left on device"), "{message}");
    assert!(message.contains("make room"), "{message}");
    let (_, rig) = api.get("/rig").await;
    assert_eq!(
        rig["lit"],
        Value::Null,
        "a light is on while suspended: {rig}"
    );
    let durable = reflectd::store::session::SessionWriter::reopen(&drive.path().join(&id))
        .unwrap()
        .1
        .frames;

    // Room again: the session resumes and completes.
    assert!(mount("remount,size=16m"));
    let (status, _) = api.act(&id, "resume").await;
    assert_eq!(status, 202);
    events.until_state("completed").await;
    let folder = drive.path().join(&id);
    let reference = tempfile::tempdir().unwrap();
    reflectd::scan::scan_simulated(
        &common::small_profile(32),
        reference.path(),
        &reflectd_reconstruct::pipeline::Recipe::default(),
        &mut |_| {},
        &tokio_util::sync::CancellationToken::new(),
    )
    .await
    .unwrap();
    assert_eq!(common::assert_same_frames(reference.path(), &folder), 32);
    eprintln!("the drive filled with {durable} frames of the painting durable; resumed to all 16");
}

/// A ring without homing switches (`arm.origin = "operator"`, the simulated GRBL
/// controller at `$22=0`) through the real GRBL driver over a pseudo-terminal: before
/// the arm first moves, the session waits, dark, for the operator to bring the lamp to
/// its park pose; once they confirm, the driver declares that pose and the whole session
/// runs on the lamp where it should be (the normals say so).
#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ring_without_homing_switches_waits_for_the_operator_then_scans() {
    let mut t: toml::Table = include_str!("../../rig-profiles/hil-arm.toml")
        .parse()
        .unwrap();
    common::set(&mut t, "arm.origin", "operator".into());
    let api = start_with(common::parse(&common::scaled(t, 96)).unwrap()).await;
    let (_, session) = api
        .post(
            "/queue",
            json!({ "artwork": { "accession_number": "2026.51" } }),
        )
        .await;
    let id = session["id"].as_str().unwrap().to_string();
    let mut events = api.events(&id).await;
    assert_eq!(events.until_state("waiting").await, 0);
    let (_, now) = api.get(&format!("/sessions/{id}")).await;
    let message = now["message"].as_str().unwrap();
    assert!(
        message.contains("no homing switches")
            && message.contains("bring the lamp to its park pose"),
        "{message}"
    );
    let (_, rig) = api.get("/rig").await;
    assert_eq!(rig["lit"], Value::Null, "lit while waiting: {rig}");
    let (status, now) = api.act(&id, "confirm").await;
    assert_eq!((status, &now["state"]), (202, &json!("running")), "{now}");
    // The white board's 36 flat fields, then the painting's 36 frames.
    assert_eq!(events.until_state("completed").await, 72);
    let (_, report) = api.get(&format!("/sessions/{id}/report")).await;
    let mean = report["ground_truth"]["all"]["normal"]["mean_deg"]
        .as_f64()
        .unwrap();
    // Off by the power-up offset (25 and 20 degrees), the normals would be far out.
    assert!(mean < 3.0, "mean normal error {mean} deg");
}

/// A ward-bump session on the roughness paper's sample (five lights over the glossy
/// printed sheet): the method's report, its bump normals against the truth, and its
/// figures (Fig. 4's variance, the candidates, Fig. 5(a)'s texture) served as maps.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ward_bump_session_on_the_sheet_serves_its_maps() {
    let t: toml::Table = include_str!("../../rig-profiles/sim-led5-sheet.toml")
        .parse()
        .unwrap();
    let api = start_with(common::parse(&common::scaled(t, 200)).unwrap()).await;
    let plan = json!({
        "artwork": { "accession_number": "2026.77", "title": "Embossed letter" },
        "method": "ward-bump",
    });
    let (status, session) = api.post("/queue", plan).await;
    assert_eq!(status, 201, "{session}");
    let id = session["id"].as_str().unwrap().to_string();
    let mut events = api.events(&id).await;
    // The white board's five flat fields, then the sheet's five frames.
    assert_eq!(events.until_state("completed").await, 10);
    let (_, report) = api.get(&format!("/sessions/{id}/report")).await;
    assert_eq!(report["method"], "ward-bump", "{report}");
    let ward = &report["ward"];
    assert!(ward["candidates"].as_u64().unwrap() > 0, "{ward}");
    let rho_s = ward["lobe"]["rho_s"].as_f64().unwrap();
    assert!((0.04..0.07).contains(&rho_s), "{ward}");
    let mean = report["ground_truth"]["all"]["normal"]["mean_deg"]
        .as_f64()
        .unwrap();
    assert!(mean < 0.3, "mean normal error {mean} deg");
    for map in [
        "texture_variance.png",
        "displacement_candidates.png",
        "texture_uncorrected.png",
        "texture_uncorrected.exr",
    ] {
        let r = api
            .http
            .get(format!("{}/sessions/{id}/maps/{map}", api.base))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "{map}");
        assert!(!r.bytes().await.unwrap().is_empty(), "{map}");
    }
    // The page's viewer relights it with the Ward lobe: ρs and α in every texel's F0
    // and roughness, and no F0 or roughness maps to show.
    let bytes = api
        .http
        .get(format!("{}/sessions/{id}/model?max_side=64", api.base))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let length = u32::from_le_bytes(bytes[..4].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[4..4 + length]).unwrap();
    assert_eq!(
        (&header["model"], &header["specular"]),
        (&json!("ward"), &json!(false))
    );
    let floats: Vec<f32> = bytes[4 + length..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let texels = floats.len() / 12;
    // The middle texel's (normal, F0) and (albedo, roughness).
    let k = texels / 2 + header["width"].as_u64().unwrap() as usize / 2;
    assert!((floats[texels * 4 + k * 4 + 3] as f64 - rho_s).abs() < 1e-6);
    let alpha = ward["lobe"]["alpha"].as_f64().unwrap();
    assert!((floats[texels * 8 + k * 4 + 3] as f64 - alpha).abs() < 1e-6);
}
