//! The daemon under load (ignored by default: it takes about four minutes; run with
//! `cargo test --test it load -- --ignored --nocapture`): simulated scans of the embedded
//! 16-LED rig are queued back to back for a minute alone, then as many again while 200
//! clients hold the rig's event stream and status requests arrive at 1,000 a second on
//! loopback (a minute or more of load), then as many alone again. Every request must be
//! answered, every stream must stay open and keep receiving the scans' events, and the
//! loaded captures must take within 5 % of the mean of the unloaded runs (before and
//! after, so the machine's own drift is bracketed).
//!
//! The daemon runs as `reflectd serve` runs it ([`reflectd::daemon::runtime`]: the API's
//! threads below the capture's). The simulated rig's camera renders on the same cores
//! as the load, so in simulation the capture is as CPU-bound as the load: a real camera
//! is not. The load's clients stand in for browsers on other machines: they run on
//! threads of their own at the lowest priority (`SCHED_IDLE` through `chrt`, where it
//! runs; else nice 19), so what they themselves cost is not taken from the daemon,
//! which still does all of its own work of answering them. What each kind of thread
//! spent of the CPU in each run is printed beside the figures. The latencies printed are
//! the idle client's: they include its own wait for a core, so they bound the daemon's.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use futures::StreamExt;
use reflectd::daemon::{Config, Daemon};
use reflectd_core::profile::Profile;
use serde_json::{Value, json};

/// The load's threads: idle priority, only what the rest leaves (the stand-in for
/// clients on other machines).
fn idle_this_thread() {
    reflectd::priority::lower_current_thread(19);
    let tid = rustix::thread::gettid().as_raw_nonzero().to_string();
    let idle = std::process::Command::new("chrt")
        .args(["--idle", "-p", "0", &tid])
        .status()
        .is_ok_and(|s| s.success());
    IDLE.fetch_and(idle, Ordering::Relaxed);
}

/// Whether every load thread got `SCHED_IDLE`.
static IDLE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// CPU seconds this process's threads have spent, by kind (their names less any
/// number); `exited` for threads no longer running.
fn cpu_by_thread() -> std::collections::BTreeMap<String, f64> {
    let ticks = |stat: &str| -> Option<f64> {
        // After the name's closing parenthesis: state is field 3, utime 14, stime 15.
        let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
        let t: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
        Some(t / 100.0)
    };
    let mut by = std::collections::BTreeMap::new();
    let mut live = 0.0;
    for task in std::fs::read_dir("/proc/self/task")
        .into_iter()
        .flatten()
        .flatten()
    {
        let path = task.path();
        let (Ok(comm), Ok(stat)) = (
            std::fs::read_to_string(path.join("comm")),
            std::fs::read_to_string(path.join("stat")),
        ) else {
            continue;
        };
        let Some(t) = ticks(&stat) else { continue };
        let kind = comm
            .trim()
            .trim_end_matches(|c: char| c.is_ascii_digit() || c == '-');
        *by.entry(kind.to_string()).or_insert(0.0) += t;
        live += t;
    }
    let total = std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| ticks(&s))
        .unwrap_or(live);
    by.insert("exited".into(), (total - live).max(0.0));
    by
}

/// What each kind of thread spent between two [`cpu_by_thread`]s, as a line.
fn cpu_line(
    from: &std::collections::BTreeMap<String, f64>,
    to: &std::collections::BTreeMap<String, f64>,
) -> String {
    to.iter()
        .map(|(k, t)| (k, t - from.get(k).copied().unwrap_or(0.0)))
        .filter(|(_, t)| *t >= 0.05)
        .map(|(k, t)| format!("{k} {t:.1} s"))
        .collect::<Vec<_>>()
        .join(", ")
}

const STREAMS: usize = 200;
const STATUS_PER_S: u64 = 1000;
/// Each run of scans lasts at least this long.
const RUN: Duration = Duration::from_secs(60);

/// Queue a scan and wait until its capture is over (the rig is free again); how long
/// that took from the request.
async fn capture(http: &reqwest::Client, base: &str, accession: &str) -> (String, Duration) {
    let started = Instant::now();
    let created: Value = http
        .post(format!("{base}/queue"))
        .json(&json!({ "artwork": { "accession_number": accession }, "method": "ps" }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let id = created["id"].as_str().unwrap().to_string();
    let s = crate::common::until_state(
        http,
        base,
        &id,
        &["reconstructing", "completed", "failed", "aborted"],
    )
    .await;
    assert!(
        !["failed", "aborted"].contains(&s["state"].as_str().unwrap()),
        "{s}"
    );
    (id, started.elapsed())
}

/// `count` scans queued one after another (each as the last one's capture ends, as the
/// queue runs them, so a capture overlaps the last one's reconstruction); their captures'
/// total time.
async fn captures(http: &reqwest::Client, base: &str, run: &str, count: usize) -> Duration {
    let mut total = Duration::ZERO;
    for k in 0..count {
        total += capture(http, base, &format!("LOAD-{run}-{k}")).await.1;
    }
    total
}

#[test]
#[ignore = "a few minutes of load; run by hand"]
fn under_load_the_scan_keeps_its_pace_and_every_request_is_answered() {
    let data = tempfile::tempdir().unwrap();
    let config = Config {
        // The load is one client: its limit is raised for the run.
        requests_per_10s: u32::MAX,
        ..Config::local(
            "127.0.0.1:0".parse().unwrap(),
            Profile::embedded_default(),
            data.path().to_owned(),
        )
    };
    let served = reflectd::daemon::runtime().unwrap();
    let daemon = served.block_on(Daemon::bind(config)).unwrap();
    let base = format!("http://{}/api/v1", daemon.addr);
    served.spawn(daemon.serve(std::future::pending()));
    let clients = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("load")
        .on_thread_start(idle_this_thread)
        .build()
        .unwrap();
    // The scans are queued and timed from this thread, at the test's own priority.
    let operator = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    operator.block_on(run(base, clients.handle().clone()));
}

async fn run(base: String, clients: tokio::runtime::Handle) {
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(256)
        .build()
        .unwrap();
    // The load's own connections, driven on the load's threads.
    let load_http = reqwest::Client::builder()
        .pool_max_idle_per_host(256)
        .build()
        .unwrap();
    let load_nice = clients
        .spawn(async { reflectd::priority::current_thread_niceness() })
        .await
        .unwrap();

    // Scans alone until a minute has passed: the run every other one repeats.
    let mut count = 0;
    let mut alone = Duration::ZERO;
    let cpu = cpu_by_thread();
    let before = Instant::now();
    while before.elapsed() < RUN {
        alone += capture(&http, &base, &format!("LOAD-alone-{count}"))
            .await
            .1;
        count += 1;
    }
    eprintln!(
        "unloaded: {count} captures in {alone:.2?}; CPU: {}",
        cpu_line(&cpu, &cpu_by_thread())
    );
    // Let the last reconstruction finish, so every run starts on an idle machine.
    tokio::time::sleep(Duration::from_secs(5)).await;

    // 200 clients on the rig's event stream, each counting the events it receives.
    let events = Arc::new(AtomicU64::new(0));
    let connected = Arc::new(AtomicU64::new(0));
    let mut streams = Vec::new();
    for _ in 0..STREAMS {
        let (http, url) = (load_http.clone(), format!("{base}/rig/events"));
        let (events, connected) = (events.clone(), connected.clone());
        streams.push(clients.spawn(async move {
            let r = http.get(url).send().await.unwrap();
            assert_eq!(r.status(), 200);
            connected.fetch_add(1, Ordering::Relaxed);
            let mut body = r.bytes_stream();
            let mut mine = 0u64;
            while let Some(chunk) = body.next().await {
                let Ok(chunk) = chunk else { break };
                let n = chunk.windows(7).filter(|w| *w == b"event: ").count() as u64;
                mine += n;
                events.fetch_add(n, Ordering::Relaxed);
            }
            mine
        }));
    }
    while connected.load(Ordering::Relaxed) < STREAMS as u64 {
        assert!(
            streams.iter().all(|s| !s.is_finished()),
            "an event stream was refused"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Status requests at 1,000 a second, each on its own task, each timed.
    let (sent, answered) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let latencies = Arc::new(std::sync::Mutex::new(Vec::<Duration>::new()));
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let load = {
        let (http, base, stop) = (load_http.clone(), base.clone(), stop.clone());
        let (sent, answered, latencies) = (sent.clone(), answered.clone(), latencies.clone());
        clients.spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_micros(1_000_000 / STATUS_PER_S));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
            let mut inflight = tokio::task::JoinSet::new();
            while !stop.load(Ordering::Relaxed) {
                tick.tick().await;
                sent.fetch_add(1, Ordering::Relaxed);
                let (http, base) = (http.clone(), base.clone());
                let (answered, latencies) = (answered.clone(), latencies.clone());
                inflight.spawn(async move {
                    let t = Instant::now();
                    if let Ok(r) = http.get(format!("{base}/rig")).send().await
                        && r.status() == 200
                        && r.bytes().await.is_ok()
                    {
                        answered.fetch_add(1, Ordering::Relaxed);
                        latencies.lock().unwrap().push(t.elapsed());
                    }
                });
                while inflight.try_join_next().is_some() {}
            }
            // Every request sent is waited for: one not answered is the daemon's.
            while inflight.join_next().await.is_some() {}
        })
    };
    let events_before = events.load(Ordering::Relaxed);
    let cpu = cpu_by_thread();
    let load_started = Instant::now();
    let loaded = captures(&http, &base, "loaded", count).await;
    let load_s = load_started.elapsed().as_secs_f64();
    let cpu_loaded = cpu_line(&cpu, &cpu_by_thread());
    stop.store(true, Ordering::Relaxed);
    load.await.unwrap();
    let (sent, answered) = (
        sent.load(Ordering::Relaxed),
        answered.load(Ordering::Relaxed),
    );
    let mut lat = latencies.lock().unwrap().clone();
    lat.sort();
    let q = |p: f64| lat[((lat.len() - 1) as f64 * p) as usize];
    let open = streams.iter().filter(|s| !s.is_finished()).count();
    let received = events.load(Ordering::Relaxed) - events_before;
    eprintln!(
        "loaded: {count} captures in {loaded:.2?} ({:+.1} %); {sent} status requests in {load_s:.1} s ({:.0}/s), {answered} answered, latency p50 {:.2?} p99 {:.2?} max {:.2?}; {open} of {STREAMS} streams open, {received} events delivered ({:.0} per stream); the load's threads at nice {load_nice}, idle policy {}; CPU: {cpu_loaded}",
        100.0 * (loaded.as_secs_f64() / alone.as_secs_f64() - 1.0),
        sent as f64 / load_s,
        q(0.5),
        q(0.99),
        lat[lat.len() - 1],
        received as f64 / STREAMS as f64,
        IDLE.load(Ordering::Relaxed),
    );
    assert_eq!(answered, sent, "requests went unanswered");
    assert_eq!(open, STREAMS, "event streams closed under load");
    assert!(
        received >= (STREAMS * count) as u64 * 32,
        "{received} events"
    );
    assert!(
        load_s >= RUN.as_secs_f64() * 0.9,
        "the load lasted {load_s:.1} s"
    );
    // The requests are sent on time, not as answers come back; an idle-priority client
    // on a machine the capture keeps busy falls a little behind (972 a second measured).
    assert!(
        sent as f64 >= 0.95 * STATUS_PER_S as f64 * load_s,
        "{sent} status requests in {load_s:.1} s"
    );
    // The machine's own drift is bracketed: one more capture alone, after the load.
    for s in streams {
        s.abort();
    }
    tokio::time::sleep(Duration::from_secs(5)).await;
    let cpu = cpu_by_thread();
    let after = captures(&http, &base, "after", count).await;
    let unloaded = (alone + after) / 2;
    eprintln!(
        "unloaded again: {after:.2?}; loaded against their mean: {:+.1} %; CPU: {}",
        100.0 * (loaded.as_secs_f64() / unloaded.as_secs_f64() - 1.0),
        cpu_line(&cpu, &cpu_by_thread())
    );
    assert!(
        loaded.as_secs_f64() <= 1.05 * unloaded.as_secs_f64(),
        "the captures took {loaded:.2?} under load against {unloaded:.2?} alone"
    );
}
