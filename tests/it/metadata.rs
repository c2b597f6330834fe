//! What a result file says about itself: every result EXR carries the artwork, the rig,
//! the capture date, the light count, the method and its parameters and the software in
//! its header, read back with the `exr` crate and with OpenEXR's own Python binding; every
//! PNG preview carries the same as text chunks.

use std::collections::BTreeMap;
use std::path::Path;

use crate::common;

const ACCESSION: &str = "2026.17.3";
/// A title beyond Latin-1: both formats keep it whole (UTF-8).
const TITLE: &str = "Étude for a portrait — 習作";

/// The custom and standard text attributes of an EXR's first header, by the exr crate.
fn exr_text(path: &Path) -> BTreeMap<String, String> {
    use exr::meta::attribute::AttributeValue;
    let meta = exr::meta::MetaData::read_from_file(path, false).unwrap();
    let layer = &meta.headers[0].own_attributes;
    let text = |t: &exr::meta::attribute::Text| String::from_utf8(t.bytes().to_vec()).unwrap();
    let mut out: BTreeMap<String, String> = layer
        .other
        .iter()
        .filter_map(|(name, value)| match value {
            AttributeValue::Text(t) => Some((text(name), text(t))),
            _ => None,
        })
        .collect();
    for (name, value) in [
        ("comments", &layer.comments),
        ("capDate", &layer.capture_date),
        ("software", &layer.software_name),
    ] {
        if let Some(t) = value {
            out.insert(name.into(), text(t));
        }
    }
    out
}

/// A PNG's international text chunks.
fn png_text(path: &Path) -> BTreeMap<String, String> {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let reader = decoder.read_info().unwrap();
    reader
        .info()
        .utf8_text
        .iter()
        .map(|chunk| (chunk.keyword.clone(), chunk.get_text().unwrap()))
        .collect()
}

#[test]
fn result_files_say_what_they_are_in_their_headers_and_text_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let table = common::scaled(common::default_table(), 48);
    let profile = dir.path().join("small.toml");
    std::fs::write(&profile, toml::to_string(&table).unwrap()).unwrap();
    let session = dir.path().join("session");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .args([
            "scan",
            "--method",
            "ps",
            "--accession",
            ACCESSION,
            "--title",
            TITLE,
        ])
        .arg("--profile")
        .arg(&profile)
        .arg("--out")
        .arg(&session)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let results = session.join("results");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(session.join("stack.json")).unwrap()).unwrap();
    let started = manifest["capture"]["started"].as_str().unwrap().to_string();
    assert_eq!(
        manifest["capture"]["artwork"]["accession_number"],
        ACCESSION
    );

    // Every map and every preview, not only the normal map.
    for name in ["normal.exr", "albedo.exr", "residual.exr", "height.exr"] {
        let text = exr_text(&results.join(name));
        assert_eq!(text["accessionNumber"], ACCESSION, "{name}");
        assert_eq!(text["artworkTitle"], TITLE, "{name}");
        assert_eq!(text["comments"], TITLE, "{name}");
        assert_eq!(text["rigProfile"], "sim-led16", "{name}");
        assert_eq!(text["lightCount"], "16", "{name}");
        assert_eq!(text["captureDate"], started, "{name}");
        // OpenEXR's own form: "YYYY:MM:DD hh:mm:ss".
        let cap_date = format!("{} {}", started[..10].replace('-', ":"), &started[11..19]);
        assert_eq!(text["capDate"], cap_date, "{name}");
        assert_eq!(text["method"], "ps", "{name}");
        let parameters: serde_json::Value =
            serde_json::from_str(&text["methodParameters"]).unwrap();
        assert_eq!(parameters["report"]["method"], "ps", "{parameters}");
        assert!(text["software"].starts_with("reflectd "), "{name}");
    }
    for name in ["normal.png", "albedo.png", "height.png", "mask.png"] {
        let path = results.join(name);
        if !path.exists() {
            continue;
        }
        let text = png_text(&path);
        assert_eq!(text["accessionNumber"], ACCESSION, "{name}");
        assert_eq!(text["Title"], TITLE, "{name}");
        assert_eq!(text["Creation Time"], started, "{name}");
        assert_eq!(text["method"], "ps", "{name}");
        assert_eq!(text["lightCount"], "16", "{name}");
    }

    // OpenEXR's own reader (its Python binding, which `tests/setup` installs).
    let script = r#"
import json, sys, OpenEXR
header = OpenEXR.InputFile(sys.argv[1]).header()
def text(v):
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)
print(json.dumps({k: text(header[k]) for k in
    ["accessionNumber", "artworkTitle", "comments", "capDate", "lightCount", "method", "software"]}))
"#;
    let read = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(results.join("normal.exr"))
        .output()
        .expect("python3 runs");
    assert!(
        read.status.success(),
        "OpenEXR's Python binding could not read the header (run tests/setup): {}",
        String::from_utf8_lossy(&read.stderr)
    );
    let by_openexr: serde_json::Value = serde_json::from_slice(&read.stdout).unwrap();
    assert_eq!(by_openexr["accessionNumber"], ACCESSION);
    assert_eq!(by_openexr["artworkTitle"], TITLE);
    assert_eq!(by_openexr["comments"], TITLE);
    assert_eq!(by_openexr["lightCount"], "16");
    assert_eq!(by_openexr["method"], "ps");
    assert!(
        by_openexr["software"]
            .as_str()
            .unwrap()
            .starts_with("reflectd ")
    );
}
