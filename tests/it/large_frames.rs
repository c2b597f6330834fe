//! Issue 17, "Large frames": how a reconstruction's time and memory grow from half a
//! megapixel to 24 (6000 x 4000, 16 lights). Ignored in the default run (it takes many
//! minutes and gigabytes of disk); run it in release:
//!
//! ```text
//! nice -n 19 cargo test --release --test it large_frames -- --ignored --nocapture
//! ```
//!
//! For each size it writes the default simulated 16-LED rig's stack at that camera size
//! (`reflectd::sim_stack`: the same field of view, the sensor's noise, a band of rows at a
//! time), runs the release `reflectd reconstruct DIR` on it as a child process (the
//! default recipe: the paintings fit, the model chosen, the glossy region found; bands
//! only where the stack would not fit in memory, or as the case asks), and records the
//! child's wall time and peak resident memory (`wait4`'s rusage of that child alone), the
//! stack's bytes on disk, the time to write it, and `report.json`'s timings and tiling;
//! then it removes the stack (after the last case of its size: cases of one size share
//! it, so its write time is the same figure) and prints a table.
//!
//! `LARGE_FRAMES` lists the cases, `WxH` or `WxH/ROWS` (forced bands of ROWS rows); by
//! default `900x600,1800x1200,3000x2000,6000x4000,6000x4000/256`. `LARGE_FRAMES_DIR` is
//! where stacks are written (default: the system's temporary folder), and
//! `LARGE_FRAMES_TIMEOUT_S` stops a reconstruction that runs longer (default 1500 s).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use reflectd::sim_stack::{self, Options};
use reflectd_core::profile::Profile;

struct Case {
    width: u32,
    height: u32,
    band_rows: Option<u32>,
}

#[derive(Default)]
struct Row {
    label: String,
    megapixels: f64,
    stack_gb: f64,
    write_s: f64,
    wall_s: f64,
    peak_rss_gb: f64,
    outcome: String,
    report: serde_json::Value,
}

fn cases() -> Vec<Case> {
    let spec = std::env::var("LARGE_FRAMES")
        .unwrap_or_else(|_| "900x600,1800x1200,3000x2000,6000x4000,6000x4000/256".into());
    spec.split(',')
        .map(|c| {
            let (size, rows) = match c.trim().split_once('/') {
                Some((size, rows)) => (size, Some(rows.parse().expect("ROWS"))),
                None => (c.trim(), None),
            };
            let (w, h) = size.split_once('x').expect("WxH");
            Case {
                width: w.parse().expect("W"),
                height: h.parse().expect("H"),
                band_rows: rows,
            }
        })
        .collect()
}

/// Free bytes on the file system holding `dir`.
fn free_bytes(dir: &Path) -> u64 {
    use std::os::unix::ffi::OsStrExt;
    let path = std::ffi::CString::new(dir.as_os_str().as_bytes()).unwrap();
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a NUL-terminated path and a statvfs to fill.
    assert_eq!(unsafe { libc::statvfs(path.as_ptr(), &mut s) }, 0);
    s.f_bavail as u64 * s.f_frsize as u64
}

/// Run `command` to its end (killing it after `limit`): its exit status (None: killed),
/// wall time and peak resident set (bytes), from the rusage of this child alone.
fn run_measured(command: &mut Command, limit: Duration) -> (Option<i32>, f64, u64) {
    let started = Instant::now();
    let child = command.spawn().unwrap();
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: a zeroed rusage for wait4 to fill.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let mut killed = false;
    loop {
        // SAFETY: our own child, reaped here (the Child handle is not waited on).
        let done = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
        assert!(done >= 0, "wait4: {}", std::io::Error::last_os_error());
        if done == pid {
            break;
        }
        if !killed && started.elapsed() > limit {
            // SAFETY: signalling our own child, not yet reaped.
            unsafe { libc::kill(pid, libc::SIGKILL) };
            killed = true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let wall = started.elapsed().as_secs_f64();
    drop(child);
    let code = (!killed && libc::WIFEXITED(status)).then(|| libc::WEXITSTATUS(status));
    // ru_maxrss is in KiB on Linux.
    (code, wall, usage.ru_maxrss as u64 * 1024)
}

/// A stack written for a case, kept for the next case of the same size.
struct Written {
    size: (u32, u32),
    dir: tempfile::TempDir,
    written: sim_stack::Written,
}

fn measure(case: &Case, base: &Path, limit: Duration, kept: &mut Option<Written>) -> Row {
    if kept.as_ref().map(|k| k.size) != Some((case.width, case.height)) {
        // The last size's stack goes before the next is written.
        *kept = None;
        let profile =
            sim_stack::scaled_profile(&Profile::embedded_default(), case.width, Some(case.height))
                .unwrap();
        let dir = tempfile::tempdir_in(base).unwrap();
        let written =
            sim_stack::write(&profile, &dir.path().join("stack"), &Options::default()).unwrap();
        *kept = Some(Written {
            size: (case.width, case.height),
            dir,
            written,
        });
    }
    let Written { dir, written, .. } = kept.as_ref().unwrap();
    let stack = dir.path().join("stack");
    let _ = std::fs::remove_dir_all(stack.join("results"));
    let mut row = Row {
        label: format!(
            "{}x{}{}",
            case.width,
            case.height,
            case.band_rows.map_or(String::new(), |r| format!(" /{r}"))
        ),
        megapixels: case.width as f64 * case.height as f64 / 1e6,
        stack_gb: written.bytes as f64 / 1e9,
        write_s: written.seconds,
        ..Row::default()
    };
    eprintln!(
        "{}: stack written, {:.2} GB in {:.1} s; reconstructing",
        row.label, row.stack_gb, row.write_s
    );
    let log = std::fs::File::create(dir.path().join("reconstruct.log")).unwrap();
    let mut command = Command::new(env!("CARGO_BIN_EXE_reflectd"));
    command
        .arg("reconstruct")
        .arg(&stack)
        .stdout(Stdio::null())
        .stderr(log);
    if let Some(rows) = case.band_rows {
        command.args(["--band-rows", &rows.to_string()]);
    }
    let (code, wall, rss) = run_measured(&mut command, limit);
    row.wall_s = wall;
    row.peak_rss_gb = rss as f64 / 1e9;
    row.outcome = match code {
        Some(0) => "ok".into(),
        Some(c) => format!("exit {c}"),
        None => format!("stopped after {:.0} s", limit.as_secs_f64()),
    };
    if code == Some(0) {
        row.report = serde_json::from_str(
            &std::fs::read_to_string(stack.join("results/report.json")).unwrap(),
        )
        .unwrap();
    } else {
        let log = std::fs::read_to_string(dir.path().join("reconstruct.log")).unwrap_or_default();
        let tail: Vec<&str> = log.lines().rev().take(5).collect();
        eprintln!("{}: {} ({:?})", row.label, row.outcome, tail);
    }
    row
}

const STAGES: [&str; 8] = [
    "read_s",
    "normalise_s",
    "model_selection_s",
    "fit_s",
    "detection_s",
    "correction_s",
    "height_s",
    "write_s",
];

fn print_table(rows: &[Row]) {
    let mut header = format!(
        "| {:<16} | {:>6} | {:>8} | {:>7} | {:>8} | {:>8} |",
        "case", "MP", "stack GB", "write s", "wall s", "peak GB"
    );
    for stage in STAGES {
        header += &format!(" {:>8} |", stage.trim_end_matches("_s"));
    }
    header += " bands (rows x n, visits) | outcome |";
    println!("{header}");
    println!(
        "{}",
        header
            .chars()
            .map(|c| if c == '|' { '|' } else { '-' })
            .collect::<String>()
    );
    for r in rows {
        let mut line = format!(
            "| {:<16} | {:>6.2} | {:>8.2} | {:>7.1} | {:>8.1} | {:>8.2} |",
            r.label, r.megapixels, r.stack_gb, r.write_s, r.wall_s, r.peak_rss_gb
        );
        for stage in STAGES {
            match r.report["timings"][stage].as_f64() {
                Some(s) => line += &format!(" {s:>8.1} |"),
                None => line += &format!(" {:>8} |", "-"),
            }
        }
        let t = &r.report["tiling"];
        let bands = if t.is_object() {
            format!("{} x {}, {}", t["band_rows"], t["bands"], t["visits"])
        } else {
            "in memory".into()
        };
        line += &format!(" {bands:<24} | {} |", r.outcome);
        println!("{line}");
    }
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!(
        "({cores} cores; the reconstruction's threads: {})",
        rows.iter()
            .find_map(|r| r.report["threads"].as_u64())
            .unwrap_or(0)
    );
}

#[test]
#[ignore = "minutes to an hour and gigabytes of disk: run in release with --ignored --nocapture"]
fn large_frames_reconstruct_end_to_end() {
    let base = std::env::var_os("LARGE_FRAMES_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(std::env::temp_dir);
    let limit = Duration::from_secs_f64(
        std::env::var("LARGE_FRAMES_TIMEOUT_S")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(1500.0),
    );
    let cases = cases();
    // A noisy f32 frame barely compresses: 12 bytes a pixel a light, and the results.
    let largest = cases
        .iter()
        .map(|c| c.width as u64 * c.height as u64 * 16 * 12 * 3 / 2)
        .max()
        .unwrap_or(0);
    let free = free_bytes(&base);
    eprintln!(
        "{}: {:.1} GB free; the largest case needs about {:.1} GB",
        base.display(),
        free as f64 / 1e9,
        largest as f64 / 1e9
    );
    assert!(free > largest, "not enough disk for the largest case");
    let mut rows = Vec::new();
    let mut kept = None;
    for case in &cases {
        let row = measure(case, &base, limit, &mut kept);
        eprintln!(
            "{}: {} in {:.1} s, peak {:.2} GB; timings {}; tiling {}",
            row.label,
            row.outcome,
            row.wall_s,
            row.peak_rss_gb,
            row.report["timings"],
            row.report["tiling"]
        );
        rows.push(row);
    }
    print_table(&rows);
    assert!(rows.iter().all(|r| r.outcome == "ok"));
}
