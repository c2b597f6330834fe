//! `reflectd export`: a simulated 16-light stack written as PTM 1.2 LRGB, HSH `.rti`
//! (orders 2 and 3), `.lp` and `.dome`, each read back here by a reader written from the
//! format's description (not the writer's code), the coefficients checked against an
//! independent least-squares fit, and the files relit under the stack's own lights and
//! compared with its frames.

// Loops run over the formats' numbered coefficients, indexing several arrays by them.
#![allow(clippy::needless_range_loop)]

use crate::common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use glam::DVec3;
use reflectd_core::geometry::surface_points;
use reflectd_core::store::exr_io;
use reflectd_core::store::manifest::{LightSpec, StackManifest};
use reflectd_reconstruct::export::{ExportError, HshOrder, Request, export_dir};
use reflectd_reconstruct::pipeline::Recipe;
use tokio_util::sync::CancellationToken;

/// One simulated session 64 px wide (flat fields, 16 point lights), captured once.
fn stack() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let recipe = Recipe {
            method: &reflectd_reconstruct::methods::PhotometricStereo,
            ..Default::default()
        };
        let s = dir.path().join("s");
        tokio::runtime::Runtime::new()
            .unwrap()
            .block_on(reflectd::scan::scan_simulated(
                &common::small_profile(64),
                &s,
                &recipe,
                &mut |_| {},
                &CancellationToken::new(),
            ))
            .unwrap();
        (dir, s)
    })
    .1
}

fn manifest(dir: &Path) -> StackManifest {
    serde_json::from_str(&std::fs::read_to_string(dir.join("stack.json")).unwrap()).unwrap()
}

/// The surface centre: where the optical axis meets the surface plane.
fn centre(m: &StackManifest) -> DVec3 {
    let p = m.camera.pose.position;
    let f = (m.camera.pose.look_at - p).normalize();
    let n = m.surface.normal.normalize();
    p + f * (m.surface.point - p).dot(n) / f.dot(n)
}

/// The stack's own response (pi radiance / irradiance facing the light) of every pixel
/// under light `k`, from its frame and flat field as DESIGN.md defines them, and the
/// direction from each pixel's surface point to the light. The simulated camera looks
/// down -z with +y up, so these world directions are RTI's axes.
fn responses(dir: &Path, m: &StackManifest, k: usize) -> Vec<Option<([f64; 3], DVec3)>> {
    let frame = exr_io::read_rgb(&dir.join(&m.frames[k].image)).unwrap();
    let flat = exr_io::read_rgb(&dir.join(m.frames[k].flat_field.as_ref().unwrap())).unwrap();
    let white = m.white_reflectance.unwrap();
    let n = m.surface.normal.normalize();
    surface_points(&m.camera, &m.surface)
        .unwrap()
        .iter()
        .enumerate()
        .map(|(p, x)| {
            let x = (*x)?;
            let l = match m.frames[k].light {
                LightSpec::Point { position, .. } => (position - x).normalize(),
                LightSpec::Directional { direction, .. } => direction.normalize(),
            };
            // Flat field: board radiance = white / pi * E_facing * cos.
            let cos = l.dot(n).max(1e-3);
            let r: [f64; 3] = std::array::from_fn(|c| {
                let e = std::f64::consts::PI * flat.data[p * 3 + c] as f64 / (white * cos);
                std::f64::consts::PI * frame.data[p * 3 + c] as f64 / e
            });
            Some((r, l))
        })
        .collect()
}

fn export(dir: &Path, out: &Path, order: HshOrder) -> reflectd_reconstruct::export::ExportReport {
    let t = Instant::now();
    let report = export_dir(
        dir,
        &Request {
            ptm: Some(out.join("stack.ptm")),
            rti: Some(out.join("stack.rti")),
            hsh_order: order,
            lp: Some(out.join("stack.lp")),
            dome: Some(out.join("stack.dome")),
        },
    )
    .unwrap();
    println!(
        "export {} ({:?}): {:.3} s in all, reading the stack {:.3} s",
        dir.display(),
        order,
        t.elapsed().as_secs_f64(),
        report.load_s
    );
    for w in &report.written {
        println!(
            "  {} {} bytes {:.3} s",
            w.path.display(),
            w.bytes,
            w.seconds
        );
    }
    report
}

// -- independent readers, from the format descriptions ----------------------------------

/// Split off one line (up to '\n'), trimming a trailing '\r' and spaces.
fn line<'a>(bytes: &mut &'a [u8]) -> &'a str {
    let end = bytes
        .iter()
        .position(|b| *b == b'\n')
        .expect("a header line");
    let text = std::str::from_utf8(&bytes[..end]).unwrap();
    *bytes = &bytes[end + 1..];
    text.trim_end_matches(['\r', ' '])
}

struct Ptm {
    width: usize,
    height: usize,
    scale: [f64; 6],
    bias: [i64; 6],
    /// Top-down, row-major: the file's bottom-up rows turned over.
    coeff: Vec<[u8; 6]>,
    rgb: Vec<[u8; 3]>,
}

impl Ptm {
    fn read(mut b: &[u8]) -> Ptm {
        assert_eq!(line(&mut b), "PTM_1.2");
        assert_eq!(line(&mut b), "PTM_FORMAT_LRGB");
        let width: usize = line(&mut b).parse().unwrap();
        let height: usize = line(&mut b).parse().unwrap();
        let scale: Vec<f64> = line(&mut b)
            .split(' ')
            .map(|s| s.parse().unwrap())
            .collect();
        // Integers: RTIViewer reads the bias line with toInt.
        let bias: Vec<i64> = line(&mut b)
            .split(' ')
            .map(|s| s.parse().unwrap())
            .collect();
        assert_eq!((scale.len(), bias.len()), (6, 6));
        assert_eq!(
            b.len(),
            width * height * 9,
            "coefficient and RGB blocks, nothing else"
        );
        let (coeffs, colours) = b.split_at(width * height * 6);
        let mut coeff = vec![[0u8; 6]; width * height];
        let mut rgb = vec![[0u8; 3]; width * height];
        for (i, c) in coeffs.chunks_exact(6).enumerate() {
            let (row, x) = (i / width, i % width);
            coeff[(height - 1 - row) * width + x].copy_from_slice(c);
        }
        for (i, c) in colours.chunks_exact(3).enumerate() {
            let (row, x) = (i / width, i % width);
            rgb[(height - 1 - row) * width + x].copy_from_slice(c);
        }
        Ptm {
            width,
            height,
            scale: std::array::from_fn(|i| scale[i]),
            bias: std::array::from_fn(|i| bias[i]),
            coeff,
            rgb,
        }
    }

    fn a(&self, p: usize) -> [f64; 6] {
        std::array::from_fn(|i| (self.coeff[p][i] as f64 - self.bias[i] as f64) * self.scale[i])
    }

    /// Colour in 0..255 units under (lu, lv): RGB * L / 255.
    fn relight(&self, p: usize, lu: f64, lv: f64) -> [f64; 3] {
        let a = self.a(p);
        let l = a[0] * lu * lu + a[1] * lv * lv + a[2] * lu * lv + a[3] * lu + a[4] * lv + a[5];
        self.rgb[p].map(|c| c as f64 * l / 255.0)
    }
}

struct Rti {
    width: usize,
    height: usize,
    terms: usize,
    scale: Vec<f32>,
    bias: Vec<f32>,
    /// Per pixel (top-down), 3 * terms bytes: R's terms, G's, B's.
    data: Vec<u8>,
}

impl Rti {
    fn read(mut b: &[u8]) -> Rti {
        assert_eq!(line(&mut b), "#HSH1.2");
        assert_eq!(line(&mut b), "3", "RTI type 3 = HSH");
        let size: Vec<usize> = line(&mut b)
            .split(' ')
            .map(|s| s.parse().unwrap())
            .collect();
        let basis: Vec<usize> = line(&mut b)
            .split(' ')
            .map(|s| s.parse().unwrap())
            .collect();
        assert_eq!(size[2], 3, "three colour bands");
        assert_eq!(&basis[1..], &[2, 1], "basis type 2, one byte a term");
        let terms = basis[0];
        let float =
            |b: &[u8], i: usize| f32::from_le_bytes(b[i * 4..i * 4 + 4].try_into().unwrap());
        let scale = (0..terms).map(|i| float(b, i)).collect();
        let bias = (0..terms).map(|i| float(b, terms + i)).collect();
        let data = b[terms * 8..].to_vec();
        assert_eq!(data.len(), size[0] * size[1] * 3 * terms);
        Rti {
            width: size[0],
            height: size[1],
            terms,
            scale,
            bias,
            data,
        }
    }

    fn coefficient(&self, p: usize, c: usize, t: usize) -> f64 {
        let byte = self.data[(p * 3 + c) * self.terms + t];
        byte as f64 / 255.0 * self.scale[t] as f64 + self.bias[t] as f64
    }

    /// Value (the white = 1) of channel c under unit direction l.
    fn relight(&self, p: usize, c: usize, l: DVec3) -> f64 {
        let h = hsh(l);
        (0..self.terms)
            .map(|t| self.coefficient(p, c, t) * h[t])
            .sum()
    }
}

/// HSH basis as hshfitter's make_hsh_matrix writes it (theta from z, phi = atan2(y, x)).
fn hsh(l: DVec3) -> [f64; 9] {
    use std::f64::consts::PI;
    let phi = l.y.atan2(l.x).rem_euclid(2.0 * PI);
    let z = l.z;
    let s = (z - z * z).sqrt();
    [
        1.0 / (2.0 * PI).sqrt(),
        (6.0 / PI).sqrt() * phi.cos() * s,
        (3.0 / (2.0 * PI)).sqrt() * (2.0 * z - 1.0),
        (6.0 / PI).sqrt() * s * phi.sin(),
        (30.0 / PI).sqrt() * (2.0 * phi).cos() * (z * z - z),
        (30.0 / PI).sqrt() * phi.cos() * (2.0 * z - 1.0) * s,
        (5.0 / (2.0 * PI)).sqrt() * (6.0 * z * z - 6.0 * z + 1.0),
        (30.0 / PI).sqrt() * (2.0 * z - 1.0) * s * phi.sin(),
        (30.0 / PI).sqrt() * (z * z - z) * (2.0 * phi).sin(),
    ]
}

/// Least squares by the normal equations, Gauss-Jordan: for the reference fit; `ridge`
/// added to the diagonal times its mean (the HSH fit's regularisation, 0 for the PTM).
fn least_squares(rows: &[Vec<f64>], rhs: &[f64], ridge: f64) -> Vec<f64> {
    let n = rows[0].len();
    let mut m = vec![vec![0.0; n + 1]; n];
    for (r, y) in rows.iter().zip(rhs) {
        for i in 0..n {
            for j in 0..n {
                m[i][j] += r[i] * r[j];
            }
            m[i][n] += r[i] * y;
        }
    }
    let mean = (0..n).map(|i| m[i][i]).sum::<f64>() / n as f64;
    for (i, row) in m.iter_mut().enumerate() {
        row[i] += ridge * mean;
    }
    for c in 0..n {
        let p = (c..n)
            .max_by(|a, b| m[*a][c].abs().total_cmp(&m[*b][c].abs()))
            .unwrap();
        m.swap(c, p);
        for r in 0..n {
            if r != c {
                let f = m[r][c] / m[c][c];
                for k in c..=n {
                    m[r][k] -= f * m[c][k];
                }
            }
        }
    }
    (0..n).map(|i| m[i][n] / m[i][i]).collect()
}

/// Relative RMS error of `estimate` against `truth` over all pairs.
fn relative_rms(pairs: &[(f64, f64)]) -> f64 {
    let e: f64 = pairs.iter().map(|(e, t)| (e - t).powi(2)).sum();
    let t: f64 = pairs.iter().map(|(_, t)| t * t).sum();
    (e / t).sqrt()
}

// -- tests --------------------------------------------------------------------------------

#[test]
fn the_lights_are_written_as_lp_and_dome_in_the_cameras_axes() {
    let dir = stack();
    let out = tempfile::tempdir().unwrap();
    export_dir(
        dir,
        &Request {
            lp: Some(out.path().join("a.lp")),
            dome: Some(out.path().join("a.dome")),
            ..Default::default()
        },
    )
    .unwrap();
    let m = manifest(dir);
    let c = centre(&m);
    let text = std::fs::read_to_string(out.path().join("a.lp")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap().parse::<usize>().unwrap(),
        m.frames.len()
    );
    let dome: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("a.dome")).unwrap()).unwrap();
    assert_eq!(dome["lightConfiguration"], "lights3d");
    let width_mm = dome["imageWidth"].as_f64().unwrap();
    let expected_width = 64.0 * (m.camera.pose.position - c).length() / m.camera.intrinsics.fx;
    assert!((width_mm - expected_width * 1e3).abs() < 1e-6, "{width_mm}");
    let mut count = 0;
    for (k, (line, frame)) in lines.zip(&m.frames).enumerate() {
        let f: Vec<&str> = line.split(' ').collect();
        assert_eq!(f[0], frame.image);
        let d = DVec3::new(
            f[1].parse().unwrap(),
            f[2].parse().unwrap(),
            f[3].parse().unwrap(),
        );
        let LightSpec::Point { position, .. } = frame.light else {
            panic!("the simulated panel's lights are points");
        };
        let expected = (position - c).normalize();
        assert!(
            (d - expected).length() < 2e-6,
            "light {k}: {d} vs {expected}"
        );
        let p = &dome["positions3d"][k];
        let mm = DVec3::new(
            p["x"].as_f64().unwrap(),
            p["y"].as_f64().unwrap(),
            p["z"].as_f64().unwrap(),
        );
        assert!(
            (mm - (position - c) * 1e3).length() < 1e-6,
            "light {k}: {mm}"
        );
        let dd = &dome["directions"][k];
        assert!((dd["z"].as_f64().unwrap() - expected.z).abs() < 1e-9);
        count += 1;
    }
    assert_eq!(count, 16);
    // ledAdjust: each light brought to the mean intensity, where the manifest has them.
    let intensities: Option<Vec<f64>> = m.frames.iter().map(|f| f.light.intensity()).collect();
    let adjust = dome["ledAdjust"].as_array().unwrap();
    match intensities {
        Some(i) => {
            let mean = i.iter().sum::<f64>() / i.len() as f64;
            for (a, i) in adjust.iter().zip(&i) {
                assert!((a["g"].as_f64().unwrap() - mean / i).abs() < 1e-9);
            }
        }
        None => assert!(adjust.is_empty()),
    }
}

#[test]
fn the_ptm_and_hsh_read_back_fit_the_stack_and_relight_its_frames() {
    let dir = stack();
    let m = manifest(dir);
    let (w, h) = (m.camera.width as usize, m.camera.height as usize);
    let frames: Vec<_> = (0..m.frames.len()).map(|k| responses(dir, &m, k)).collect();
    for order in [HshOrder::Two, HshOrder::Three] {
        let out = tempfile::tempdir().unwrap();
        let report = export(dir, out.path(), order);
        let white = report.white.unwrap();

        let ptm = Ptm::read(&std::fs::read(out.path().join("stack.ptm")).unwrap());
        assert_eq!((ptm.width, ptm.height), (w, h));
        let rti = Rti::read(&std::fs::read(out.path().join("stack.rti")).unwrap());
        assert_eq!(
            (rti.width, rti.height, rti.terms),
            (w, h, order_terms(order))
        );

        // Coefficients: an independent fit of a few pixels, to within half a step of the
        // quantisation (plus f32 rounding in the writer's fit).
        for p in [0, w * h / 2 + w / 3, w * h - 1, 17 * w + 40] {
            let obs: Vec<([f64; 3], DVec3)> = frames.iter().map(|f| f[p].unwrap()).collect();
            let lum: Vec<f64> = obs
                .iter()
                .map(|(r, _)| (r[0] + r[1] + r[2]) / 3.0 / white)
                .collect();
            let sums: [f64; 3] =
                std::array::from_fn(|c| obs.iter().map(|(r, _)| r[c].max(0.0)).sum());
            let chroma = sums.map(|s| s / (sums.iter().sum::<f64>() / 3.0));
            let peak = chroma.iter().cloned().fold(0.0, f64::max);
            let rows: Vec<Vec<f64>> = obs
                .iter()
                .map(|(_, l)| vec![l.x * l.x, l.y * l.y, l.x * l.y, l.x, l.y, 1.0])
                .collect();
            let target: Vec<f64> = lum.iter().map(|y| 255.0 * y * peak).collect();
            let a = least_squares(&rows, &target, 0.0);
            let got = ptm.a(p);
            for i in 0..6 {
                let tol = ptm.scale[i] * 0.5 + 1e-3 * a[i].abs().max(1.0);
                assert!(
                    (got[i] - a[i]).abs() <= tol,
                    "pixel {p} a{i}: {} vs {}",
                    got[i],
                    a[i]
                );
            }
            let rgb = chroma.map(|c| (255.0 * c / peak).round());
            for c in 0..3 {
                assert!(
                    (ptm.rgb[p][c] as f64 - rgb[c]).abs() <= 1.0,
                    "pixel {p} rgb"
                );
            }
            let terms = rti.terms;
            let rows: Vec<Vec<f64>> = obs.iter().map(|(_, l)| hsh(*l)[..terms].to_vec()).collect();
            for c in 0..3 {
                let target: Vec<f64> = obs.iter().map(|(r, _)| r[c] / white).collect();
                let x = least_squares(&rows, &target, reflectd_reconstruct::export::hsh::RIDGE);
                for t in 0..terms {
                    let tol = rti.scale[t] as f64 / 255.0 * 0.5 + 1e-4 * x[t].abs().max(1.0);
                    let got = rti.coefficient(p, c, t);
                    assert!(
                        (got - x[t]).abs() <= tol,
                        "pixel {p} channel {c} term {t}: {got} vs {}",
                        x[t]
                    );
                }
            }
        }

        // Relit under each of the stack's own lights, against that light's frame; and,
        // to show the bound can fail, the PTM read with its rows the wrong way up.
        let (mut ptm_pairs, mut hsh_pairs, mut flipped) = (Vec::new(), Vec::new(), Vec::new());
        for f in &frames {
            for (p, o) in f.iter().enumerate() {
                let Some((r, l)) = o else { continue };
                let colour = ptm.relight(p, l.x, l.y);
                let mirror = (h - 1 - p / w) * w + p % w;
                let wrong = ptm.relight(mirror, l.x, l.y);
                for c in 0..3 {
                    ptm_pairs.push((colour[c] / 255.0 * white, r[c]));
                    flipped.push((wrong[c] / 255.0 * white, r[c]));
                    hsh_pairs.push((rti.relight(p, c, *l) * white, r[c]));
                }
            }
        }
        let (e_ptm, e_hsh) = (relative_rms(&ptm_pairs), relative_rms(&hsh_pairs));
        let e_flipped = relative_rms(&flipped);
        println!(
            "{order:?}: relit at the stack's lights, relative RMS error PTM {e_ptm:.4}, HSH {e_hsh:.4}; PTM upside down {e_flipped:.4}"
        );
        // Bounds: a biquadratic in (lu, lv) and a 4- or 9-term HSH are smooth, low-order
        // fits of a painting lit from 16 directions whose varnish has sharp highlights, so
        // neither reproduces a frame exactly (measured: PTM 0.213, HSH order 2 0.216 and
        // order 3 0.181 on this stack). The bounds leave a margin
        // over those and still fail a file read upside down (see `e_flipped`).
        assert!(e_ptm < PTM_BOUND, "PTM {e_ptm}");
        let hsh_bound = if order == HshOrder::Two {
            HSH2_BOUND
        } else {
            HSH3_BOUND
        };
        assert!(e_hsh < hsh_bound, "HSH {e_hsh}");
        assert!(e_flipped > 2.0 * PTM_BOUND, "upside down {e_flipped}");
    }
}

const PTM_BOUND: f64 = 0.25;
const HSH2_BOUND: f64 = 0.25;
const HSH3_BOUND: f64 = 0.25;

fn order_terms(o: HshOrder) -> usize {
    match o {
        HshOrder::Two => 4,
        HshOrder::Three => 9,
    }
}

#[test]
fn bad_stacks_are_refused_saying_what_to_fix() {
    let tmp = tempfile::tempdir().unwrap();
    let lp = |d: &Path| Request {
        lp: Some(d.join("x.lp")),
        ptm: Some(d.join("x.ptm")),
        ..Default::default()
    };
    let missing = tmp.path().join("nowhere");
    let e = export_dir(&missing, &lp(tmp.path())).unwrap_err();
    assert!(e.to_string().contains("no stack.json"), "{e}");

    // A stack whose manifest lists no frames.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(stack().join("stack.json")).unwrap())
            .unwrap();
    m["frames"] = serde_json::json!([]);
    std::fs::write(empty.join("stack.json"), m.to_string()).unwrap();
    let e = export_dir(&empty, &lp(tmp.path())).unwrap_err();
    assert!(matches!(e, ExportError::NoLights), "{e}");
    assert!(
        e.to_string()
            .contains("list each frame's image and its light"),
        "{e}"
    );
    assert!(!tmp.path().join("x.lp").exists() && !tmp.path().join("x.ptm").exists());

    // Through the binary: a non-zero exit and the message, no panic.
    let run = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
            .arg("export")
            .args(args)
            .output()
            .unwrap()
    };
    let o = run(&[missing.to_str().unwrap(), "--lp", "x.lp"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && stderr.contains("no stack.json") && !stderr.contains("panicked"),
        "{stderr}"
    );
    let o = run(&[stack().to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && stderr.contains("--ptm, --rti, --lp or --dome"),
        "{stderr}"
    );
}

/// Sizes and times at the paintings paper's 1121 x 1130 frame (run with `--ignored
/// --nocapture`; a print, not a timed assertion).
#[test]
#[ignore]
fn export_paper_size_timings() {
    let dir = tempfile::tempdir().unwrap();
    let profile = reflectd_core::profile::Profile::from_toml(
        include_str!("../../rig-profiles/sim-led16-paper-size.toml"),
        Path::new("sim-led16-paper-size.toml"),
    )
    .unwrap();
    let recipe = Recipe {
        method: &reflectd_reconstruct::methods::PhotometricStereo,
        ..Default::default()
    };
    let s: PathBuf = dir.path().join("s");
    tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(reflectd::scan::scan_simulated(
            &profile,
            &s,
            &recipe,
            &mut |_| {},
            &CancellationToken::new(),
        ))
        .unwrap();
    for order in [HshOrder::Two, HshOrder::Three] {
        export(&s, &dir.path().join("out"), order);
    }
}

/// Every reconstruction leaves its lights as `results/lights.lp` and `lights.dome`
/// (listed in the report), the same lights `export` writes, named from `results/`.
#[test]
fn every_reconstruction_writes_its_lights_for_rti_tools() {
    let dir = stack();
    let out = tempfile::tempdir().unwrap();
    export_dir(
        dir,
        &Request {
            lp: Some(out.path().join("a.lp")),
            dome: Some(out.path().join("a.dome")),
            ..Default::default()
        },
    )
    .unwrap();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results/report.json")).unwrap())
            .unwrap();
    let files = report["files"].as_array().unwrap();
    assert!(files.contains(&"lights.lp".into()) && files.contains(&"lights.dome".into()));
    let session = std::fs::read_to_string(dir.join("results/lights.lp")).unwrap();
    let exported = std::fs::read_to_string(out.path().join("a.lp")).unwrap();
    let (mut ours, mut theirs) = (session.lines(), exported.lines());
    assert_eq!(ours.next(), theirs.next());
    for (a, b) in ours.zip(theirs) {
        let (name, rest) = a.split_once(' ').unwrap();
        let (exported_name, exported_rest) = b.split_once(' ').unwrap();
        assert_eq!(name, format!("../{exported_name}"));
        assert!(dir.join("results").join(name).exists(), "{name}");
        assert_eq!(rest, exported_rest);
    }
    let session: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results/lights.dome")).unwrap())
            .unwrap();
    let exported: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("a.dome")).unwrap()).unwrap();
    assert_eq!(session["positions3d"], exported["positions3d"]);
}
