//! The daemon keeps its OpenAPI document's promises, as a new user's tool would test
//! them: schemathesis (`bash tests/setup` installs it) generates requests from
//! `/api/v1/openapi.json`, schema-valid and not, and checks every answer against the
//! document with all of its checks (no 5xx; every status, content type, header and body
//! documented; a valid request taken and an invalid one refused; a new session found
//! by the routes its links lead to, gone after its deletion). Stateful sequences follow
//! the document's links from `POST /sessions` and `POST /queue` to the routes that take
//! a session's id.
//!
//! The daemon runs the simulated rig at 64 x 48 pixels, so the scans the generated
//! requests start and queue take a few seconds each, with its rate limit raised for the
//! run. The two event streams are left out: they do not end, and `daemon_api` reads
//! them. Bounded: a fixed seed, a fixed number of examples per operation, and a time
//! limit on the whole run.

use crate::common;

use std::process::{Command, Stdio};
use std::time::Duration;

use reflectd::daemon::{Config, Daemon};

/// Test cases per operation and phase (schemathesis's `--max-examples`): about 2,300
/// requests in all, some 30 s on a 2-core machine.
const EXAMPLES: u32 = 50;
/// The most the schemathesis run may take, seconds, before the test fails.
const LIMIT_S: u64 = 180;

/// schemathesis's command line, as the interpreter `tests/setup` installs it into runs
/// it (whatever is on PATH).
fn schemathesis() -> Command {
    let mut command = Command::new("python3");
    command.args(["-m", "schemathesis.cli"]);
    command
}

/// schemathesis's version, or a failure that says how to install it.
fn schemathesis_version() -> String {
    match schemathesis().arg("--version").output() {
        Ok(out) if out.status.success() => String::from_utf8_lossy(&out.stdout).trim().to_string(),
        _ => panic!(
            "schemathesis is not installed for python3: run `bash tests/setup`, which \
             pip-installs it (schemathesis 4), then run this test again"
        ),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn schemathesis_finds_the_daemon_as_its_openapi_document_says() {
    let version = schemathesis_version();
    assert!(
        version.contains(" 4."),
        "{version}: this test runs schemathesis 4's command line (`bash tests/setup`)"
    );
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::local(
        "127.0.0.1:0".parse().unwrap(),
        common::small_profile(64),
        dir.path().join("sessions"),
    );
    // schemathesis sends hundreds of requests a second; the limit itself is tested in
    // `daemon_api` and `access`.
    config.requests_per_10s = 1_000_000;
    let daemon = Daemon::bind(config).await.unwrap();
    let addr = daemon.addr;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let served = tokio::spawn(daemon.serve(async move {
        let _ = stopped.await;
    }));

    let work = dir.path().to_owned();
    let run = tokio::task::spawn_blocking(move || {
        let mut child = schemathesis()
            .arg("run")
            .arg(format!("http://{addr}/api/v1/openapi.json"))
            .args(["--checks", "all"])
            // Server-sent event streams never end.
            .args(["--exclude-path-regex", "/events$"])
            .args(["--max-examples", &EXAMPLES.to_string()])
            .args(["--seed", "16"])
            // One worker: with two, CPython 3.11's `ast.parse` (hypothesis describes its
            // strategies with it) fails now and then across threads ("AST constructor
            // recursion depth mismatch"), an error of the tool, not of the daemon.
            .args(["--workers", "1"])
            .args(["--request-timeout", "30"])
            .args(["--generation-database", "none"])
            .arg("--no-color")
            // Reports and caches go to the test's folder.
            .current_dir(&work)
            .env("NO_COLOR", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("schemathesis starts");
        let start = std::time::Instant::now();
        loop {
            if child.try_wait().expect("schemathesis runs").is_some() {
                break;
            }
            if start.elapsed() > Duration::from_secs(LIMIT_S) {
                let _ = child.kill();
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        let out = child.wait_with_output().expect("schemathesis's output");
        (out, start.elapsed())
    });
    let (out, took) = run.await.unwrap();
    let _ = stop.send(());
    tokio::time::timeout(Duration::from_secs(60), served)
        .await
        .expect("the daemon stops within a minute, lights off")
        .unwrap()
        .unwrap();

    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let summary = text.find("SUMMARY").map_or(text.as_str(), |at| &text[at..]);
    println!("{version}, {:.0} s:\n{summary}", took.as_secs_f64());
    assert!(
        took < Duration::from_secs(LIMIT_S),
        "schemathesis ran past {LIMIT_S} s:\n{text}"
    );
    assert!(
        out.status.success(),
        "schemathesis found the daemon and its document disagree:\n{text}"
    );
    // It ran what it should: every operation but the two streams, each tested, and the
    // stateful sequences over the links.
    let count = |after: &str| -> Vec<usize> {
        let at = text
            .find(after)
            .unwrap_or_else(|| panic!("{after:?} in {summary}"));
        text[at + after.len()..]
            .split(|c: char| !c.is_ascii_digit())
            .filter(|n| !n.is_empty())
            .take(2)
            .map(|n| n.parse().unwrap())
            .collect()
    };
    let selected = count("Selected: ");
    assert_eq!(
        selected[0] + 2,
        selected[1],
        "all but the two event streams: {summary}"
    );
    assert_eq!(count("Tested: ")[0], selected[0], "{summary}");
    assert!(
        text.contains("✅ Stateful") && text.contains("API Links:"),
        "{summary}"
    );
    // "N generated, N passed" (a failure adds "found M unique failures").
    let cases = count("Test cases:");
    assert!(cases[0] >= 1000, "{summary}");
    let line = text[text.find("Test cases:").unwrap()..]
        .lines()
        .nth(1)
        .unwrap_or_default();
    assert!(
        !line.contains("found") && !line.contains("error"),
        "{summary}"
    );
}

/// Each promise on its own, as a client meets it: axum's own rejections are problems
/// (a method a route does not take, with its `Allow`; a malformed path or query), a
/// schema-valid plan is taken (a bracket in any order, taken shortest first; a subset
/// as JSON Schema's integers), a file a session has not made yet is a 409, numbers that
/// are not numbers are refused, and past the rate limit a 429 says when to come back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_error_is_a_problem_and_every_valid_request_is_taken() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::local(
        "127.0.0.1:0".parse().unwrap(),
        common::small_profile(64),
        dir.path().to_owned(),
    );
    config.requests_per_10s = 40;
    let daemon = Daemon::bind(config).await.unwrap();
    let base = format!("http://{}/api/v1", daemon.addr);
    tokio::spawn(daemon.serve(std::future::pending()));
    let http = reqwest::Client::new();
    let problem = |r: reqwest::Response| async move {
        let status = r.status().as_u16();
        let headers = r.headers().clone();
        assert_eq!(
            headers[reqwest::header::CONTENT_TYPE],
            "application/problem+json",
            "{status}"
        );
        let body: serde_json::Value = r.json().await.unwrap();
        assert_eq!(body["status"], status, "{body}");
        (
            status,
            headers,
            body["detail"].as_str().unwrap().to_string(),
        )
    };

    let r = http.patch(format!("{base}/sessions")).send().await.unwrap();
    let (status, headers, detail) = problem(r).await;
    assert_eq!(status, 405);
    assert_eq!(headers[reqwest::header::ALLOW], "GET,HEAD,POST");
    assert!(detail.contains("does not take PATCH"), "{detail}");
    let r = http
        .get(format!("{base}/sessions/x/frames/-1"))
        .send()
        .await
        .unwrap();
    let (status, _, detail) = problem(r).await;
    assert_eq!(status, 400);
    assert!(detail.contains("`-1`"), "{detail}");
    let r = http
        .delete(format!("{base}/sessions/x?confirm=maybe"))
        .send()
        .await
        .unwrap();
    let (status, _, detail) = problem(r).await;
    assert_eq!(status, 400);
    assert!(detail.contains("confirm"), "{detail}");
    let r = http
        .post(format!("{base}/sessions"))
        .header("content-type", "text/plain")
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(problem(r).await.0, 400);

    let plan = serde_json::json!({
        "artwork": { "accession_number": "2026.16" },
        "lights": { "kind": "subset", "lights": [0, 5.0, 10] },
        "bracket_s": [0.016, 0.001, 0.004],
    });
    let r = http
        .post(format!("{base}/sessions"))
        .json(&plan)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let session: serde_json::Value = r.json().await.unwrap();
    assert_eq!(
        session["plan"]["bracket_s"],
        serde_json::json!([0.001, 0.004, 0.016])
    );
    assert_eq!(
        session["plan"]["lights"]["lights"],
        serde_json::json!([0, 5, 10])
    );
    let id = session["id"].as_str().unwrap();
    let r = http
        .get(format!("{base}/sessions/{id}/stack"))
        .send()
        .await
        .unwrap();
    let (status, _, detail) = problem(r).await;
    assert_eq!(status, 409);
    assert!(
        detail.contains("is Idle and has no stack.json yet"),
        "{detail}"
    );
    for query in [
        "x=NaN&y=0&z=1",
        "x=0&y=0&z=1&intensity=-1",
        "x=0&y=0&z=1&white=1e39",
    ] {
        let r = http
            .get(format!("{base}/sessions/{id}/relight?{query}"))
            .send()
            .await
            .unwrap();
        assert_eq!(problem(r).await.0, 400, "{query}");
    }

    // 40 requests per 10 s: the rest of this window is refused, with when to retry.
    let mut refused = None;
    for _ in 0..40 {
        let r = http.get(format!("{base}/rig")).send().await.unwrap();
        if r.status().as_u16() == 429 {
            refused = Some(r);
            break;
        }
    }
    let (_, headers, detail) = problem(refused.expect("a 429 within 40 requests")).await;
    let retry: u64 = headers[reqwest::header::RETRY_AFTER]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=10).contains(&retry), "{retry}");
    assert!(detail.contains("at most 40 requests per 10 s"), "{detail}");
}
