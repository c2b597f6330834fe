//! Every parser that takes outside bytes, fuzzed for a bounded number of seeded cases on
//! the stable toolchain (proptest's runner with a fixed ChaCha seed, so a run repeats
//! exactly): rig profiles, `stack.json`, scan plans, the firmware's wire frames, GRBL's
//! lines, `.lp` and `.dome` files. Each input is either random bytes or a valid file
//! mutated (bytes replaced, inserted, deleted, lines dropped or doubled, cut short), so
//! the parsers are driven past their first check. No input may panic or take more than
//! [`CASE_LIMIT`]; where an input is refused, nothing stored changes (the import's output
//! folder stays empty; the daemon's sessions and data folder stay as they were).
//!
//! The firmware's own decoder is also a nightly `cargo fuzz` target
//! (`firmware/fuzz/`), for longer runs by hand.

use std::path::Path;
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

use reflectd_core::profile::Profile;
use reflectd_core::store::manifest::Stack;

/// The longest any one input may take (a hang shows as a case over it).
const CASE_LIMIT: Duration = Duration::from_secs(2);

/// A runner of `cases` cases drawn from a fixed seed.
fn runner(cases: u32, seed: u8) -> TestRunner {
    let config = Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    };
    TestRunner::new_with_rng(
        config,
        TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]),
    )
}

/// One edit of a mutation.
#[derive(Clone, Debug)]
enum Edit {
    Replace(usize, u8),
    Insert(usize, u8),
    Delete(usize),
    DropLine(usize),
    DoubleLine(usize),
    Truncate(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    // Bytes that matter to the formats here more often than others.
    let byte = prop_oneof![
        any::<u8>(),
        prop::sample::select(b"\"'[]{}=,.:-+0123456789eE \n\t\\/\0".to_vec()),
    ];
    prop_oneof![
        (any::<usize>(), byte.clone()).prop_map(|(i, b)| Edit::Replace(i, b)),
        (any::<usize>(), byte).prop_map(|(i, b)| Edit::Insert(i, b)),
        any::<usize>().prop_map(Edit::Delete),
        any::<usize>().prop_map(Edit::DropLine),
        any::<usize>().prop_map(Edit::DoubleLine),
        any::<usize>().prop_map(Edit::Truncate),
    ]
}

fn apply(seed: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for e in edits {
        let n = v.len().max(1);
        match *e {
            Edit::Replace(i, b) if !v.is_empty() => v[i % n] = b,
            Edit::Insert(i, b) => v.insert(i % (v.len() + 1), b),
            Edit::Delete(i) if !v.is_empty() => {
                v.remove(i % n);
            }
            Edit::DropLine(i) | Edit::DoubleLine(i) => {
                let mut lines: Vec<Vec<u8>> =
                    v.split(|b| *b == b'\n').map(<[u8]>::to_vec).collect();
                let k = i % lines.len();
                if matches!(e, Edit::DropLine(_)) {
                    lines.remove(k);
                } else {
                    let line = lines[k].clone();
                    lines.insert(k, line);
                }
                v = lines.join(&b'\n');
            }
            Edit::Truncate(i) => v.truncate(i % (v.len() + 1)),
            _ => {}
        }
    }
    v
}

/// Random bytes, or one of `seeds` mutated by up to eight edits.
fn input(seeds: Vec<Vec<u8>>) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        1 => prop::collection::vec(any::<u8>(), 0..600),
        4 => (prop::sample::select(seeds), prop::collection::vec(edit(), 1..8))
            .prop_map(|(seed, edits)| apply(&seed, &edits)),
    ]
}

/// Run `check` on `cases` inputs; fail on a panic (proptest reports it with the input),
/// a case over [`CASE_LIMIT`], or whatever `check` refuses. Returns the slowest case.
fn fuzz(
    name: &str,
    cases: u32,
    seeds: Vec<Vec<u8>>,
    check: impl Fn(&[u8]) -> Result<(), TestCaseError>,
) -> Duration {
    let slowest = std::cell::Cell::new(Duration::ZERO);
    let started = Instant::now();
    runner(cases, name.len() as u8)
        .run(&input(seeds), |bytes| {
            let t = Instant::now();
            check(&bytes)?;
            let took = t.elapsed();
            slowest.set(slowest.get().max(took));
            prop_assert!(took < CASE_LIMIT, "{name}: one input took {took:?}");
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    eprintln!(
        "{name}: {cases} inputs in {:.2?}, slowest {:.2?}",
        started.elapsed(),
        slowest.get()
    );
    slowest.get()
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn profiles() -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("rig-profiles");
    let mut seeds: Vec<Vec<u8>> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| std::fs::read(e.unwrap().path()).unwrap())
        .collect();
    seeds.sort();
    seeds
}

#[test]
fn rig_profiles() {
    fuzz("profile", 400, profiles(), |bytes| {
        // A profile that parses is validated as it is read; either way, no panic.
        let _ = Profile::from_toml(&text(bytes), "fuzzed.toml".as_ref());
        Ok(())
    });
}

/// A small simulated session's manifest, the seed for `stack.json` inputs.
fn session_manifest() -> &'static (tempfile::TempDir, Vec<u8>) {
    static SESSION: std::sync::OnceLock<(tempfile::TempDir, Vec<u8>)> = std::sync::OnceLock::new();
    SESSION.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let recipe = reflectd_reconstruct::pipeline::Recipe {
            method: &reflectd_reconstruct::methods::PhotometricStereo,
            ..Default::default()
        };
        tokio::runtime::Runtime::new()
            .unwrap()
            .block_on(reflectd::scan::scan_simulated(
                &crate::common::small_profile(32),
                &dir.path().join("s"),
                &recipe,
                &mut |_| {},
                &tokio_util::sync::CancellationToken::new(),
            ))
            .unwrap();
        let manifest = std::fs::read(dir.path().join("s/stack.json")).unwrap();
        (dir, manifest)
    })
}

/// Every file under `dir` with a hash of its bytes, for checking that nothing changed.
fn snapshot(dir: &Path) -> Vec<(std::path::PathBuf, u64)> {
    use std::hash::{Hash, Hasher};
    let mut files = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let mut h = std::collections::hash_map::DefaultHasher::new();
                std::fs::read(&path).unwrap().hash(&mut h);
                files.push((path, h.finish()));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn stack_manifests() {
    let (session, manifest) = session_manifest();
    let real = session.path().join("s");
    // Each input replaces a copy's stack.json; the frames and results stay as captured.
    let copy = tempfile::tempdir().unwrap();
    for sub in ["frames", "flat", "results"] {
        std::fs::create_dir_all(copy.path().join(sub)).unwrap();
        for e in std::fs::read_dir(real.join(sub)).unwrap() {
            let e = e.unwrap();
            if e.path().is_file() {
                std::fs::copy(e.path(), copy.path().join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    let before: Vec<_> = snapshot(copy.path());
    fuzz("stack.json", 300, vec![manifest.clone()], |bytes| {
        std::fs::write(copy.path().join("stack.json"), bytes).unwrap();
        if let Ok(stack) = Stack::open(copy.path()) {
            // A manifest that opens names files inside the stack, or none that resolve.
            for f in &stack.manifest.frames {
                let p = stack.resolve(&f.image);
                prop_assert!(
                    !p.exists()
                        || p.canonicalize()
                            .unwrap()
                            .starts_with(copy.path().canonicalize().unwrap()),
                    "{} resolves outside the stack",
                    f.image
                );
            }
        }
        Ok(())
    });
    std::fs::remove_file(copy.path().join("stack.json")).unwrap();
    assert_eq!(
        snapshot(copy.path()),
        before,
        "reading manifests changed the stack"
    );
}

#[test]
fn grbl_lines() {
    let seeds: Vec<Vec<u8>> = [
        "<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>",
        "<Run|WPos:12.500,-3.000,0.000|Bf:15,128|FS:500,0|Ov:100,100,100|A:F>",
        "<Alarm|MPos:1.000,2.000,3.000|Pn:XYZ>",
        "ok",
        "error:9",
        "ALARM:1",
        "Grbl 1.1h ['$' for help]",
        "[MSG:Reset to continue]",
        "$110=1800.000",
        "$22=1",
        "[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]",
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    fuzz("GRBL line", 3000, seeds, |bytes| {
        let _ = reflectd_devices::grbl::parse_line(&text(bytes));
        Ok(())
    });
}

#[test]
fn firmware_wire_frames() {
    use reflectd_firmware::wire::Reply;
    use reflectd_firmware::wire::{
        Decoder, MAX_FRAME, encode_command, encode_reply, parse_command, parse_reply,
    };
    use reflectd_firmware::{Command, Response};
    let mut seeds = Vec::new();
    for (seq, command) in [
        Command::Identify,
        Command::Status,
        Command::SetLed {
            index: 3,
            current_ma: 350,
        },
        Command::Shutter { pulse_ms: 20 },
    ]
    .iter()
    .enumerate()
    {
        let mut out = [0u8; MAX_FRAME];
        let n = encode_command(seq as u8, command, &mut out);
        seeds.push(out[..n].to_vec());
    }
    let mut out = [0u8; MAX_FRAME];
    let n = encode_reply(7, &Reply::Response(Response::Ack), &mut out);
    seeds.push(out[..n].to_vec());
    // Several frames back to back, as a link delivers them.
    seeds.push(seeds.concat());
    fuzz("wire frames", 3000, seeds, |bytes| {
        let mut decoder = Decoder::default();
        for b in bytes {
            if let Some(Ok(payload)) = decoder.push(*b) {
                let _ = parse_reply(&payload);
                let _ = parse_command(&payload);
            }
        }
        Ok(())
    });
}

#[test]
fn lp_and_dome_files() {
    let lp = b"3\nimg_000.jpg 0.5 0.0 0.866025\nimg_001.jpg -0.25 0.433013 0.866025\nimg_002.jpg -0.25 -0.433013 0.866025\n".to_vec();
    let lp_crlf = b"\xef\xbb\xbf2\r\nC:\\captures\\a.tif 0 0 1\r\n..\\b.tif 0.6 0 0.8\r\n".to_vec();
    let dome = br#"{"lights":{"positions":[[0,0,500],[300,0,400],[0,300,400]]},"imageWidth":100,"ledAdjust":[[1,1,1],[0.9,1,1.1],[1,1,1]]}"#.to_vec();
    let dir = tempfile::tempdir().unwrap();
    fuzz("lp/dome", 600, vec![lp, lp_crlf, dome], |bytes| {
        let lp = dir.path().join("f.lp");
        let dome = dir.path().join("f.dome");
        std::fs::write(&lp, bytes).unwrap();
        std::fs::write(&dome, bytes).unwrap();
        let _ = reflectd::import::lights::read_lp(&lp);
        let _ = reflectd::import::lights::read_dome(&dome, None);
        Ok(())
    });
}

/// A refused import leaves its output folder as it was: absent, or empty.
#[test]
fn a_refused_import_stores_nothing() {
    let dir = tempfile::tempdir().unwrap();
    // Two real frames for the mutated .lp files to name.
    for name in ["a.png", "b.png"] {
        let file = std::fs::File::create(dir.path().join(name)).unwrap();
        let mut e = png::Encoder::new(std::io::BufWriter::new(file), 4, 3);
        e.set_color(png::ColorType::Rgb);
        e.write_header()
            .unwrap()
            .write_image_data(&[100; 36])
            .unwrap();
    }
    let seed = b"3\na.png 0.5 0 0.866\nb.png 0 0.5 0.866\na.png -0.5 0 0.866\n".to_vec();
    let options = reflectd::import::ImportOptions::default();
    fuzz("import", 200, vec![seed], |bytes| {
        let lp = dir.path().join("in.lp");
        std::fs::write(&lp, bytes).unwrap();
        let out = dir.path().join("out");
        match reflectd::import::import(&lp, &out, &options) {
            Ok(_) => {
                std::fs::remove_dir_all(&out).unwrap();
            }
            Err(_) => prop_assert!(
                !out.exists() || std::fs::read_dir(&out).unwrap().next().is_none(),
                "a refused import left files in {}",
                out.display()
            ),
        }
        Ok(())
    });
}

/// Scan plans through the API: a refused plan (4xx) changes no session and nothing in
/// the data folder; none is answered with a 5xx.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scan_plans_through_the_api() {
    let data = tempfile::tempdir().unwrap();
    let base = format!(
        "http://{}/api/v1",
        crate::common::serve(crate::common::small_profile(32), data.path()).await
    );
    let http = reqwest::Client::new();
    // The daemon allows 300 requests in 10 s from one client: pace them so that a 429
    // (which is not a refusal of the plan) never comes.
    let mut window = (Instant::now(), 0u32);
    let mut pace = async move || {
        if window.1 >= 250 {
            let left = Duration::from_secs(11).saturating_sub(window.0.elapsed());
            tokio::time::sleep(left).await;
            window = (Instant::now(), 0);
        }
        window.1 += 1;
    };
    let seeds: Vec<Vec<u8>> = [
        r#"{"artwork":{"accession_number":"2026.1","title":"A"},"method":"ps"}"#,
        r#"{"artwork":{"accession_number":"X"},"lights":{"kind":"subset","lights":[0,2,4]},"bracket_s":[0.002,0.008]}"#,
        r#"{"artwork":{"accession_number":"Y"},"lights":{"kind":"grid","zenith_deg":[20,40],"azimuth_steps":6}}"#,
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    // The inputs are drawn first (the runner is synchronous), then sent in turn.
    use proptest::strategy::ValueTree;
    let strategy = input(seeds);
    let mut draw = runner(150, 9);
    let inputs: Vec<Vec<u8>> = (0..150)
        .map(|_| strategy.new_tree(&mut draw).unwrap().current())
        .collect();
    let (mut refused, mut accepted) = (0, 0);
    for bytes in inputs {
        // The daemon's session records live in the data folder too.
        let before = snapshot(data.path());
        pace().await;
        // `POST /sessions` reads a plan as `POST /queue` does (one `Sessions::create`),
        // and leaves an accepted one idle: nothing runs to write beside the next check.
        let r = http
            .post(format!("{base}/sessions"))
            .header("content-type", "application/json")
            .body(bytes.clone())
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        assert!(status < 500, "{status} for {:?}", text(&bytes));
        assert_ne!(status, 429, "the fuzz outran the rate limit");
        if (400..500).contains(&status) {
            refused += 1;
            assert_eq!(
                snapshot(data.path()),
                before,
                "a refused plan changed what is stored: {:?}",
                text(&bytes)
            );
        } else {
            accepted += 1;
        }
    }
    eprintln!("scan plans: {refused} refused, {accepted} accepted");
    assert!(refused > 50, "{refused} refused");
}

/// Names in a manifest that would climb out of the stack's folder are refused, in every
/// usual form; a name that only looks encoded stays a plain name inside it.
#[test]
fn manifest_names_cannot_leave_the_stack() {
    let (session, manifest) = session_manifest();
    let copy = tempfile::tempdir().unwrap();
    let real = session.path().join("s");
    for sub in ["frames", "flat"] {
        std::fs::create_dir_all(copy.path().join(sub)).unwrap();
        for e in std::fs::read_dir(real.join(sub)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), copy.path().join(sub).join(e.file_name())).unwrap();
        }
    }
    let original: serde_json::Value = serde_json::from_slice(manifest).unwrap();
    for (key, name) in [
        ("image", "../stack.json"),
        ("image", "../../../../etc/passwd"),
        ("image", "/etc/passwd"),
        ("image", "frames/../../outside.exr"),
        ("image", "..\\..\\outside.exr"),
        ("image", "C:\\captures\\light_00.exr"),
        ("flat_field", "../flat/white_00.exr"),
        ("flat_field", "/tmp/white_00.exr"),
    ] {
        let mut m = original.clone();
        m["frames"][0][key] = name.into();
        std::fs::write(copy.path().join("stack.json"), m.to_string()).unwrap();
        let err = Stack::open(copy.path()).expect_err(name).to_string();
        assert!(
            err.contains(&format!("frames[0].{key}"))
                && err.contains("not a file inside the stack folder"),
            "{name}: {err}"
        );
    }
    let mut m = original.clone();
    m["ground_truth"]["normal"] = "../../truth/normal.exr".into();
    std::fs::write(copy.path().join("stack.json"), m.to_string()).unwrap();
    let err = Stack::open(copy.path()).unwrap_err().to_string();
    assert!(err.contains("ground_truth.normal"), "{err}");
    // The captured manifest itself opens.
    let mut m = original.clone();
    m.as_object_mut().unwrap().remove("ground_truth");
    std::fs::write(copy.path().join("stack.json"), m.to_string()).unwrap();
    Stack::open(copy.path()).unwrap();
}

/// Session ids and file names in the API's paths, in the usual traversal forms (plain,
/// percent-encoded, doubly encoded, backslashed, absolute): each is refused or not
/// found, and no answer carries a file from outside the session's folder.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_paths_cannot_leave_the_data_folder() {
    let root = tempfile::tempdir().unwrap();
    let data = root.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    const SECRET: &str = "not-for-the-api-5b1e";
    std::fs::write(root.path().join("secret.json"), SECRET).unwrap();
    std::fs::write(data.join("secret.json"), SECRET).unwrap();
    let base = format!(
        "http://{}/api/v1",
        crate::common::serve(crate::common::small_profile(32), &data).await
    );
    let http = reqwest::Client::new();
    // One finished session, so its id is real.
    let created: serde_json::Value = http
        .post(format!("{base}/queue"))
        .json(&serde_json::json!({"artwork": {"accession_number": "T-1"}, "method": "ps"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let id = created["id"].as_str().unwrap().to_string();
    crate::common::until_state(&http, &base, &id, &["completed"]).await;
    let climbs = [
        "..%2Fsecret.json",
        "..%2F..%2Fsecret.json",
        "%2e%2e%2fsecret.json",
        "%252e%252e%252fsecret.json",
        "..%5Csecret.json",
        "..%5C..%5Csecret.json",
        "%2Fetc%2Fpasswd",
        "....%2F%2Fsecret.json",
        "secret.json%00.png",
        "..",
        "%2e%2e",
    ];
    let mut checked = 0;
    for climb in climbs {
        for path in [
            format!("/sessions/{climb}"),
            format!("/sessions/{climb}/report"),
            format!("/sessions/{climb}/stack"),
            format!("/sessions/{id}/maps/{climb}"),
            format!("/sessions/{id}/sampling/{climb}"),
            format!("/sessions/{id}/sampling/sphere/{climb}"),
            format!("/sessions/{id}/exports/{climb}"),
            format!("/sessions/{id}/frames/{climb}"),
        ] {
            let r = http.get(format!("{base}{path}")).send().await.unwrap();
            let status = r.status().as_u16();
            let body = r.text().await.unwrap();
            assert!(matches!(status, 400 | 404 | 405), "{path}: {status} {body}");
            assert!(!body.contains(SECRET), "{path} answered with the secret");
            checked += 1;
        }
    }
    eprintln!("traversal: {checked} paths refused");
}
