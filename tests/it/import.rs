//! `import-lp`: a dome capture as an archive holds it (8-bit sRGB JPEGs, 16-bit linear
//! PNGs or TIFFs, with a `.lp` or `.dome`), made from the simulator's renderer under
//! directional lights, imported and reconstructed by photometric stereo against the
//! simulator's ground truth; and every odd file refused with a message that says what to fix.

use std::path::{Path, PathBuf};

use glam::DVec3;
use reflectd::import::decode::linear_to_srgb;
use reflectd::import::{Curve, Encoding, ImportError, ImportOptions, import};
use reflectd_core::store::exr_io;
use reflectd_core::store::manifest::{LightSpec, Stack};
use reflectd_reconstruct::pipeline::{Recipe, reconstruct_dir};
use reflectd_sim::{Painting, PaintingSpec, Pinhole, PointLight, SceneView};

const W: u32 = 64;
const H: u32 = 48;

/// A simulated dome capture: 24 directional lights on three rings, frames as linear
/// radiance scaled to a camera's exposure (the brightest 0.5 % of samples clip), and the
/// ground-truth normals (zero off the painting).
struct Capture {
    directions: Vec<DVec3>,
    /// Exposure-scaled linear values, unclipped, per frame.
    frames: Vec<Vec<f32>>,
    normals: Vec<[f32; 3]>,
}

fn capture() -> Capture {
    // Far away and narrow: the nominal orthographic camera the import assumes.
    let pitch = 0.18 / W as f64;
    let distance = 200.0;
    let camera = Pinhole::nadir(W, H, distance / pitch, distance);
    let view = SceneView::new(
        camera,
        Painting::generate(&PaintingSpec::new(7, 0.20, 0.15)),
    );
    let mut directions = Vec::new();
    for (ring, elevation) in [25.0f64, 45.0, 65.0].into_iter().enumerate() {
        for k in 0..8 {
            let azimuth = (k as f64 + 0.5 * ring as f64) * 45.0;
            let (e, a) = (elevation.to_radians(), azimuth.to_radians());
            directions.push(DVec3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin()));
        }
    }
    // A light 10 km away is directional to within 1e-5 rad over the painting.
    let frames: Vec<Vec<f32>> = directions
        .iter()
        .map(|d| {
            let light = PointLight {
                position: *d * 1e4,
                intensity: 1e8,
            };
            view.render(&[light]).data
        })
        .collect();
    let mut all: Vec<f32> = frames.iter().flatten().copied().collect();
    all.sort_by(f32::total_cmp);
    let exposure = 1.0 / all[(all.len() as f64 * 0.995) as usize];
    let frames = frames
        .into_iter()
        .map(|f| f.into_iter().map(|v| v * exposure).collect())
        .collect();
    let truth = view.ground_truth();
    let normals = truth
        .normal
        .iter()
        .zip(&truth.on_painting)
        .map(|(n, on)| if *on { *n } else { [0.0; 3] })
        .collect();
    Capture {
        directions,
        frames,
        normals,
    }
}

fn clip(v: f32) -> f64 {
    (v as f64).clamp(0.0, 1.0)
}

/// Frame `k` as a camera's JPEG: clipped, sRGB-encoded, 8 bits, quality 90.
fn write_jpeg(path: &Path, frame: &[f32]) {
    let bytes: Vec<u8> = frame
        .iter()
        .map(|v| (linear_to_srgb(clip(*v)) * 255.0).round() as u8)
        .collect();
    jpeg_encoder::Encoder::new_file(path, 90)
        .unwrap()
        .encode(&bytes, W as u16, H as u16, jpeg_encoder::ColorType::Rgb)
        .unwrap();
}

fn linear16(frame: &[f32]) -> Vec<u16> {
    frame
        .iter()
        .map(|v| (clip(*v) * 65535.0).round() as u16)
        .collect()
}

/// A 16-bit linear PNG that says so (gAMA 1.0).
fn write_png16(path: &Path, frame: &[f32]) {
    let file = std::fs::File::create(path).unwrap();
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), W, H);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Sixteen);
    encoder.set_source_gamma(png::ScaledFloat::new(1.0));
    let bytes: Vec<u8> = linear16(frame)
        .iter()
        .flat_map(|v| v.to_be_bytes())
        .collect();
    encoder
        .write_header()
        .unwrap()
        .write_image_data(&bytes)
        .unwrap();
}

/// A 16-bit TIFF that says nothing of its encoding (linear, as `--encoding linear` tells).
fn write_tiff16(path: &Path, frame: &[f32]) {
    let file = std::fs::File::create(path).unwrap();
    tiff::encoder::TiffEncoder::new(file)
        .unwrap()
        .write_image::<tiff::encoder::colortype::RGB16>(W, H, &linear16(frame))
        .unwrap();
}

fn lp_text(names: &[String], directions: &[DVec3]) -> String {
    let mut text = format!("{}\n", names.len());
    for (name, d) in names.iter().zip(directions) {
        text += &format!("{name} {:.6} {:.6} {:.6}\n", d.x, d.y, d.z);
    }
    text
}

/// Mean angular error (degrees) of `stack`'s reconstructed normals on the painting.
fn mean_error_deg(stack: &Path, truth: &[[f32; 3]]) -> f64 {
    let normals = exr_io::read_rgb(&stack.join("results/normal.exr")).unwrap();
    let errors: Vec<f64> = truth
        .iter()
        .enumerate()
        .filter(|(_, t)| **t != [0.0; 3])
        .map(|(k, t)| {
            let n = normals.pixel(k);
            reflectd_reconstruct::evaluate::angle_deg([n[0], n[1], n[2]], *t)
        })
        .collect();
    assert!(
        errors.len() > truth.len() * 9 / 10,
        "the camera sees the painting"
    );
    errors.iter().sum::<f64>() / errors.len() as f64
}

fn ps(stack: &Path) {
    let recipe = Recipe {
        method: &reflectd_reconstruct::methods::PhotometricStereo,
        ..Default::default()
    };
    let report = reconstruct_dir(stack, &recipe).unwrap();
    assert_eq!(report.lights, 24);
}

/// The archive's folders: `rti/jpeg-exports/` (JPEGs) with `rti/assembly-files/capture.lp`
/// naming them by absolute Windows paths, as RTIBuilder on another machine wrote it;
/// `png/` (16-bit linear PNGs) with a `.lp` of bare names; `tiff/` likewise.
fn archive(root: &Path, c: &Capture) -> (PathBuf, PathBuf, PathBuf) {
    let (jpeg, assembly, png, tiff) = (
        root.join("rti/jpeg-exports"),
        root.join("rti/assembly-files"),
        root.join("png"),
        root.join("tiff"),
    );
    for d in [&jpeg, &assembly, &png, &tiff] {
        std::fs::create_dir_all(d).unwrap();
    }
    let mut windows = Vec::new();
    let mut bare_png = Vec::new();
    let mut bare_tiff = Vec::new();
    for (k, frame) in c.frames.iter().enumerate() {
        write_jpeg(&jpeg.join(format!("IMG_{k:02}.jpg")), frame);
        write_png16(&png.join(format!("img_{k:02}.png")), frame);
        write_tiff16(&tiff.join(format!("img {k:02}.tif")), frame);
        windows.push(format!(r"C:\Users\rti\Capture\jpeg-exports\IMG_{k:02}.jpg"));
        bare_png.push(format!("img_{k:02}.png"));
        bare_tiff.push(format!("img {k:02}.tif"));
    }
    let lps = (
        assembly.join("capture.lp"),
        png.join("capture.lp"),
        tiff.join("capture.lp"),
    );
    std::fs::write(&lps.0, lp_text(&windows, &c.directions)).unwrap();
    std::fs::write(&lps.1, lp_text(&bare_png, &c.directions)).unwrap();
    std::fs::write(&lps.2, lp_text(&bare_tiff, &c.directions)).unwrap();
    lps
}

/// Photometric stereo on each imported archive against the simulator's normals.
/// PNG/TIFF at 16 bits carry the linear radiance to 1.5e-5: their error is photometric
/// stereo's own on this scene (varnish highlights, cast shadows at 25° elevation). The
/// JPEG costs more: 8-bit sRGB codes are 0.4 % steps in the mid-tones but 2-3 % in the
/// shadows after linearising, and its 8x8 DCT quantisation at quality 90 adds about one
/// code of error, correlated between frames only through the scene, so the per-pixel
/// least-squares normal moves by a few tenths of a degree to a degree.
#[test]
fn imported_captures_reconstruct_to_the_simulated_normals() {
    let c = capture();
    let root = tempfile::tempdir().unwrap();
    let (jpeg_lp, png_lp, tiff_lp) = archive(root.path(), &c);

    let jpeg = root.path().join("stacks/jpeg");
    let done = import(&jpeg_lp, &jpeg, &ImportOptions::default()).unwrap();
    assert_eq!((done.frames, done.width, done.height), (24, W, H));
    assert!(done.encodings.iter().all(|e| *e == Curve::Srgb));
    let png = root.path().join("stacks/png");
    let done = import(&png_lp, &png, &ImportOptions::default()).unwrap();
    assert!(
        done.encodings.iter().all(|e| *e == Curve::Linear),
        "gAMA 1.0 is linear"
    );
    let tiff = root.path().join("stacks/tiff");
    let said = import(
        &tiff_lp,
        &root.path().join("stacks/tiff-as-is"),
        &ImportOptions::default(),
    )
    .unwrap();
    assert!(
        said.encodings.iter().all(|e| *e == Curve::Srgb),
        "a TIFF that says nothing is sRGB"
    );
    let options = ImportOptions {
        encoding: Some(Encoding::Linear),
        ..Default::default()
    };
    import(&tiff_lp, &tiff, &options).unwrap();

    // The stack: directional lights as the .lp gave them, the nominal camera.
    let stack = Stack::open(&jpeg).unwrap();
    for (frame, d) in stack.manifest.frames.iter().zip(&c.directions) {
        let LightSpec::Directional {
            direction,
            intensity: None,
        } = frame.light
        else {
            panic!("{:?}", frame.light)
        };
        assert!((direction - *d).length() < 1e-5);
    }
    let cam = stack.manifest.camera;
    assert_eq!((cam.width, cam.height, cam.pose.up), (W, H, DVec3::Y));
    // The 16-bit linear frame is the exposure-scaled radiance, quantised.
    let frame = exr_io::read_rgb(&png.join(&stack.manifest.frames[5].image)).unwrap();
    let worst = frame
        .data
        .iter()
        .zip(&c.frames[5])
        .map(|(a, b)| (*a as f64 - clip(*b)).abs())
        .fold(0.0, f64::max);
    assert!(worst <= 0.5 / 65535.0 + 1e-7, "{worst}");

    let mut errors = Vec::new();
    for dir in [&png, &tiff, &jpeg] {
        ps(dir);
        errors.push(mean_error_deg(dir, &c.normals));
    }
    println!(
        "mean normal error: png16 {:.3} deg, tiff16 {:.3} deg, jpeg q90 {:.3} deg",
        errors[0], errors[1], errors[2]
    );
    // Measured: 1.05 deg (16 bit) and 1.81 deg (JPEG).
    assert!(errors[0] < 1.5, "png16 {}", errors[0]);
    assert!((errors[0] - errors[1]).abs() < 1e-6, "the same samples");
    assert!(errors[2] < 2.5, "jpeg {}", errors[2]);
    assert!(
        errors[2] - errors[0] < 1.2,
        "jpeg costs {} deg",
        errors[2] - errors[0]
    );
}

/// A small archive folder: four 8 x 6 8-bit PNGs (no colour chunks: sRGB) and the
/// `.lp` lines naming them.
fn small_archive(dir: &Path) -> Vec<String> {
    std::fs::create_dir_all(dir).unwrap();
    let directions = [
        DVec3::new(0.5, 0.0, 0.866),
        DVec3::new(-0.5, 0.0, 0.866),
        DVec3::new(0.0, 0.5, 0.866),
        DVec3::new(0.0, 0.0, 1.0),
    ];
    let mut lines = Vec::new();
    for (k, d) in directions.iter().enumerate() {
        write_png8(&dir.join(format!("img_{k}.png")), 8, 6, k as u8);
        lines.push(format!("img_{k}.png {} {} {}", d.x, d.y, d.z));
    }
    lines
}

fn write_png8(path: &Path, w: u32, h: u32, seed: u8) {
    let file = std::fs::File::create(path).unwrap();
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    let bytes: Vec<u8> = (0..w * h * 3)
        .map(|i| {
            40 + (i as u8)
                .wrapping_mul(7)
                .wrapping_add(seed.wrapping_mul(31))
                % 180
        })
        .collect();
    encoder
        .write_header()
        .unwrap()
        .write_image_data(&bytes)
        .unwrap();
}

fn lp_of(lines: &[String]) -> String {
    format!("{}\n{}\n", lines.len(), lines.join("\n"))
}

/// Import `text` as `dir/capture.lp` into `dir/out`: the error's message, after checking
/// that nothing was left behind (no stack, no staging folder).
fn refused(dir: &Path, text: &str) -> String {
    let lp = dir.join("capture.lp");
    std::fs::write(&lp, text).unwrap();
    let out = dir.join("out");
    let err = import(&lp, &out, &ImportOptions::default()).unwrap_err();
    assert!(
        !out.exists(),
        "{err}: a stack was left at {}",
        out.display()
    );
    let staging: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("importing"))
        .collect();
    assert!(staging.is_empty(), "{err}: staging left: {staging:?}");
    err.to_string()
}

#[test]
fn odd_files_are_refused_saying_what_to_fix() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path();
    let lines = small_archive(dir);
    let with = |k: usize, line: &str| {
        let mut l = lines.clone();
        l[k] = line.to_string();
        lp_of(&l)
    };

    let m = refused(dir, "");
    assert!(
        m.contains("is empty: a .lp starts with the image count"),
        "{m}"
    );
    let m = refused(dir, &format!("5\n{}\n", lines.join("\n")));
    assert!(
        m.contains("declares 5 images but has 4 lines after the count"),
        "{m}"
    );
    // A byte-order mark and Windows line ends are what Notepad leaves: accepted.
    let bom = format!("\u{feff}4\r\n{}\r\n", lines.join("\r\n"));
    std::fs::write(dir.join("bom.lp"), bom).unwrap();
    let out = dir.join("bom");
    assert_eq!(
        import(&dir.join("bom.lp"), &out, &ImportOptions::default())
            .unwrap()
            .frames,
        4
    );
    std::fs::remove_dir_all(&out).unwrap();
    let m = refused(dir, &format!("four\n{}\n", lines.join("\n")));
    assert!(
        m.contains("line 1 (\"four\"): the first line must be the image count"),
        "{m}"
    );
    let m = refused(dir, &with(2, "gone.png 0 0.5 0.866"));
    assert!(m.contains("line 4: image \"gone.png\" not found"), "{m}");
    std::fs::write(dir.join("junk.png"), b"not a png").unwrap();
    let m = refused(dir, &with(1, "junk.png -0.5 0 0.866"));
    assert!(m.contains("junk.png is not a readable image: PNG:"), "{m}");
    let m = refused(dir, &with(0, "img_0.png 0 0 0"));
    assert!(
        m.contains("line 2 (\"img_0.png 0 0 0\"): the direction [0, 0, 0] is (close to) zero"),
        "{m}"
    );
    let m = refused(dir, &with(0, "img_0.png nan 0 1"));
    assert!(m.contains("is not finite"), "{m}");
    let m = refused(dir, &with(0, "img_0.png 0.5 0 -0.866"));
    assert!(m.contains("points at or below the surface plane"), "{m}");
    let m = refused(dir, &with(3, "img_3.png 0.1 y 0.9"));
    assert!(
        m.contains("line 5 (\"img_3.png 0.1 y 0.9\"): y is \"y\", not a number"),
        "{m}"
    );
    let m = refused(dir, &with(3, "0.1 0.2 0.9"));
    assert!(
        m.contains("has 3 fields; each line is `filename x y z`"),
        "{m}"
    );
    write_png8(&dir.join("wide.png"), 10, 6, 9);
    let m = refused(dir, &with(3, "wide.png 0 0 1"));
    assert!(
        m.contains("wide.png is 10x6 but")
            && m.contains("img_0.png is 8x6; every image of a capture must be the same size"),
        "{m}"
    );
    // Three lights in one plane with the surface normal: the stack's own check, before
    // anything is put in place.
    let m = refused(
        dir,
        &lp_of(&[
            "img_0.png 0.5 0 0.866".into(),
            "img_1.png -0.5 0 0.866".into(),
            "img_3.png 0 0 1".into(),
        ]),
    );
    assert!(
        m.contains("the imported stack does not open") && m.contains("lie in one plane"),
        "{m}"
    );

    // An existing non-empty --out is left alone; an empty one is used.
    let lp = dir.join("capture.lp");
    std::fs::write(&lp, lp_of(&lines)).unwrap();
    let out = dir.join("taken");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("notes.txt"), "keep").unwrap();
    let m = import(&lp, &out, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        m.contains("taken is not empty; give --out a new or empty folder"),
        "{m}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "keep"
    );
    let empty = dir.join("empty");
    std::fs::create_dir(&empty).unwrap();
    assert_eq!(
        import(&lp, &empty, &ImportOptions::default())
            .unwrap()
            .frames,
        4
    );
    assert!(matches!(
        import(
            &dir.join("capture.txt"),
            &dir.join("x"),
            &ImportOptions::default()
        ),
        Err(ImportError::UnknownLightFile { .. })
    ));
}

fn dome_json(directions: &[[f64; 3]], adjust: &[[f64; 3]]) -> String {
    let xyz: Vec<_> = directions
        .iter()
        .map(|d| serde_json::json!({"x": d[0], "y": d[1], "z": d[2]}))
        .collect();
    let rgb: Vec<_> = adjust
        .iter()
        .map(|c| serde_json::json!({"r": c[0], "g": c[1], "b": c[2]}))
        .collect();
    serde_json::json!({
        "label": "test dome", "notes": "", "imageWidth": 0.0, "domeDiameter": 0.0,
        "verticalOffset": 0.0, "lightConfiguration": "directional",
        "directions": xyz, "positionsSphere": [], "positions3d": [], "ledAdjust": rgb,
    })
    .to_string()
}

/// A `.dome` (relight's JSON) gives the stack its equivalent `.lp` gives, and applies
/// each light's `ledAdjust` (intensity and white balance) to that light's radiance.
#[test]
fn a_dome_imports_as_its_lp_does() {
    let root = tempfile::tempdir().unwrap();
    let images = root.path().join("images");
    let lines = small_archive(&images);
    let lp = images.join("capture.lp");
    std::fs::write(&lp, lp_of(&lines)).unwrap();
    let directions: Vec<[f64; 3]> = lines
        .iter()
        .map(|l| {
            let f: Vec<f64> = l.split(' ').skip(1).map(|v| v.parse().unwrap()).collect();
            [f[0], f[1], f[2]]
        })
        .collect();
    let from_lp = root.path().join("lp");
    import(&lp, &from_lp, &ImportOptions::default()).unwrap();

    let dome = root.path().join("capture.dome");
    std::fs::write(&dome, dome_json(&directions, &[[1.0; 3]; 4])).unwrap();
    let options = ImportOptions {
        images: Some(images.clone()),
        ..Default::default()
    };
    let from_dome = root.path().join("dome");
    import(&dome, &from_dome, &options).unwrap();
    let (a, b) = (
        Stack::open(&from_lp).unwrap(),
        Stack::open(&from_dome).unwrap(),
    );
    assert_eq!(a.manifest.camera, b.manifest.camera);
    assert_eq!(a.manifest.surface, b.manifest.surface);
    for k in 0..4 {
        assert_eq!(a.manifest.frames[k].light, b.manifest.frames[k].light);
        let (fa, fb) = (
            exr_io::read_rgb(&a.frame_path(k)).unwrap(),
            exr_io::read_rgb(&b.frame_path(k)).unwrap(),
        );
        assert_eq!(fa, fb, "frame {k}");
    }

    // Light 1 twice as red and half as blue: its frame, and only its, scaled.
    let mut adjust = [[1.0; 3]; 4];
    adjust[1] = [2.0, 1.0, 0.5];
    std::fs::write(&dome, dome_json(&directions, &adjust)).unwrap();
    let adjusted = root.path().join("adjusted");
    import(&dome, &adjusted, &options).unwrap();
    let c = Stack::open(&adjusted).unwrap();
    for (k, gain) in adjust.iter().enumerate() {
        let (fa, fc) = (
            exr_io::read_rgb(&a.frame_path(k)).unwrap(),
            exr_io::read_rgb(&c.frame_path(k)).unwrap(),
        );
        for (pa, pc) in fa.data.chunks(3).zip(fc.data.chunks(3)) {
            for ch in 0..3 {
                assert_eq!(pc[ch], pa[ch] * gain[ch] as f32, "frame {k}");
            }
        }
    }

    // Lights at positions on the dome (mm, as imageWidth): point lights in metres, over
    // a camera whose pixel is imageWidth / width.
    let positions: Vec<_> = directions
        .iter()
        .map(|d| serde_json::json!({"x": d[0] * 200.0, "y": d[1] * 200.0, "z": d[2] * 200.0}))
        .collect();
    let spherical = serde_json::json!({
        "lightConfiguration": "spherical", "imageWidth": 80.0,
        "directions": [], "positionsSphere": positions,
    });
    std::fs::write(&dome, spherical.to_string()).unwrap();
    let points = root.path().join("points");
    import(&dome, &points, &options).unwrap();
    let p = Stack::open(&points).unwrap();
    let LightSpec::Point {
        position,
        intensity: None,
    } = p.manifest.frames[0].light
    else {
        panic!("{:?}", p.manifest.frames[0].light)
    };
    assert!(
        (position - DVec3::new(0.1, 0.0, 0.1732)).length() < 1e-9,
        "{position}"
    );
    let pitch = reflectd_reconstruct::StackGeometry::from_manifest(&p.manifest).pixel_pitch();
    assert!((pitch.0 - 0.080 / 8.0).abs() < 1e-12, "{pitch:?}");

    // Fewer images than lights, and an ledAdjust list of the wrong length.
    std::fs::write(&dome, dome_json(&directions[..3], &[])).unwrap();
    let m = import(&dome, &root.path().join("x"), &options)
        .unwrap_err()
        .to_string();
    assert!(
        m.contains("declares 3 images but has 4 image files in"),
        "{m}"
    );
    std::fs::write(&dome, dome_json(&directions, &adjust[..2])).unwrap();
    let m = import(&dome, &root.path().join("x"), &options)
        .unwrap_err()
        .to_string();
    assert!(m.contains("ledAdjust: has 2 entries for 4 lights"), "{m}");
    assert!(!root.path().join("x").exists());
}

/// The commands: `import-lp FILE --out DIR`, and `reconstruct DIR --lp FILE`, which
/// imports into DIR and reconstructs it.
#[test]
fn import_lp_and_reconstruct_lp_commands() {
    let root = tempfile::tempdir().unwrap();
    let images = root.path().join("images");
    let lp = images.join("capture.lp");
    std::fs::write(&lp, lp_of(&small_archive(&images))).unwrap();
    let reflectd = |args: &[&std::ffi::OsStr]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
            .args(args)
            .output()
            .unwrap()
    };
    let stack = root.path().join("stack");
    let run = reflectd(&[
        "reconstruct".as_ref(),
        stack.as_os_str(),
        "--lp".as_ref(),
        lp.as_os_str(),
        "--method".as_ref(),
        "ps".as_ref(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stack.join("results/normal.exr").is_file());
    let again = reflectd(&[
        "import-lp".as_ref(),
        lp.as_os_str(),
        "--out".as_ref(),
        stack.as_os_str(),
    ]);
    assert!(!again.status.success());
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(
        stderr.contains("is not empty; give --out a new or empty folder"),
        "{stderr}"
    );
    let linear = root.path().join("linear");
    let run = reflectd(&[
        "import-lp".as_ref(),
        lp.as_os_str(),
        "--out".as_ref(),
        linear.as_os_str(),
        "--encoding".as_ref(),
        "linear".as_ref(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let manifest = std::fs::read_to_string(linear.join("stack.json")).unwrap();
    assert!(
        manifest.contains("\"encoding\": \"linear\"")
            && manifest.contains("\"decided_by\": \"--encoding\"")
    );
}
