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
    let cases = count("Test cases:");
    assert!(cases[0] >= 1000, "{summary}");
    assert_eq!(cases[0], cases[1], "every generated case passed: {summary}");
}
