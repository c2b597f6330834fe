//! The height map as a mesh: binary PLY and OBJ, read back here by readers written from
//! the formats (not the writer's code), in metres in the world frame, one vertex per kept
//! pixel, faces wound to face the camera.

use crate::common;
use reflectd_reconstruct::mesh;

/// A binary little-endian PLY as written by reflectd: (positions, normals, colours, faces).
type Parsed = (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<[u8; 3]>, Vec<[u32; 3]>);

fn read_ply(bytes: &[u8]) -> Parsed {
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .expect("a PLY header")
        + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    assert!(
        header.starts_with("ply\nformat binary_little_endian 1.0\n"),
        "{header}"
    );
    let count = |element: &str| -> usize {
        header
            .lines()
            .find_map(|l| l.strip_prefix(&format!("element {element} ")))
            .unwrap()
            .parse()
            .unwrap()
    };
    let (vertices, faces) = (count("vertex"), count("face"));
    let properties: Vec<&str> = header
        .lines()
        .filter(|l| l.starts_with("property"))
        .collect();
    assert_eq!(
        properties,
        [
            "property float x",
            "property float y",
            "property float z",
            "property float nx",
            "property float ny",
            "property float nz",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "property list uchar int vertex_indices"
        ]
    );
    let mut at = end;
    let f32_at = |at: &mut usize| {
        let v = f32::from_le_bytes(bytes[*at..*at + 4].try_into().unwrap());
        *at += 4;
        v
    };
    let (mut p, mut n, mut c, mut f) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..vertices {
        p.push([f32_at(&mut at), f32_at(&mut at), f32_at(&mut at)]);
        n.push([f32_at(&mut at), f32_at(&mut at), f32_at(&mut at)]);
        c.push([bytes[at], bytes[at + 1], bytes[at + 2]]);
        at += 3;
    }
    for _ in 0..faces {
        assert_eq!(bytes[at], 3);
        at += 1;
        let mut face = [0u32; 3];
        for v in &mut face {
            *v = i32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as u32;
            at += 4;
        }
        f.push(face);
    }
    assert_eq!(at, bytes.len(), "trailing bytes");
    (p, n, c, f)
}

/// An OBJ's vertices, normals and faces (0-based).
type ParsedObj = (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<[u32; 3]>);

fn read_obj(text: &str) -> ParsedObj {
    let (mut v, mut vn, mut f) = (Vec::new(), Vec::new(), Vec::new());
    for line in text.lines() {
        let mut words = line.split_whitespace();
        let three = |words: &mut std::str::SplitWhitespace| {
            [0, 1, 2].map(|_| words.next().unwrap().parse::<f32>().unwrap())
        };
        match words.next() {
            Some("v") => v.push(three(&mut words)),
            Some("vn") => vn.push(three(&mut words)),
            Some("f") => f.push([0, 1, 2].map(|_| {
                let corner = words.next().unwrap();
                let (vertex, normal) = corner.split_once("//").unwrap();
                assert_eq!(vertex, normal);
                vertex.parse::<u32>().unwrap() - 1
            })),
            _ => {}
        }
    }
    (v, vn, f)
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_height_map_is_a_mesh_in_metres_that_faces_the_camera() {
    let profile = common::small_profile(64);
    let dir = tempfile::tempdir().unwrap();
    let ps = reflectd_reconstruct::pipeline::Recipe {
        method: &reflectd_reconstruct::methods::PhotometricStereo,
        ..Default::default()
    };
    reflectd::scan::scan_simulated(
        &profile,
        dir.path(),
        &ps,
        &mut |_| {},
        &tokio_util::sync::CancellationToken::new(),
    )
    .await
    .unwrap();
    let (w, h) = (
        profile.camera.width as usize,
        profile.camera.height as usize,
    );
    for step in [1, 3] {
        let mesh = mesh::of_stack(dir.path(), step).unwrap();
        let ply = dir.path().join(format!("surface-{step}.ply"));
        let obj = dir.path().join(format!("surface-{step}.obj"));
        mesh.write(&ply).unwrap();
        mesh.write(&obj).unwrap();
        let (p, n, c, f) = read_ply(&std::fs::read(&ply).unwrap());
        assert_eq!(
            (p.len(), n.len(), c.len()),
            (
                mesh.positions.len(),
                mesh.positions.len(),
                mesh.positions.len()
            )
        );
        // A vertex per kept pixel (the simulated frame is all painting), two triangles
        // per grid cell.
        let (cols, rows) = (w.div_ceil(step), h.div_ceil(step));
        assert_eq!(p.len(), cols * rows, "step {step}");
        assert_eq!(f.len(), 2 * (cols - 1) * (rows - 1), "step {step}");
        assert!(f.iter().flatten().all(|&i| (i as usize) < p.len()));
        // Metres in the world frame: the painting's patch under the camera, centred on
        // the origin, its relief a few millimetres at most.
        let span = |axis: usize| {
            let (lo, hi) = p.iter().fold((f32::MAX, f32::MIN), |(lo, hi), v| {
                (lo.min(v[axis]), hi.max(v[axis]))
            });
            (lo, hi)
        };
        let (x, y, z) = (span(0), span(1), span(2));
        assert!(x.0 < 0.0 && x.1 > 0.0 && x.1 - x.0 < 1.0, "x {x:?}");
        assert!(y.0 < 0.0 && y.1 > 0.0 && y.1 - y.0 < 1.0, "y {y:?}");
        assert!(z.1 - z.0 > 1e-5 && z.1 - z.0 < 0.01, "relief {z:?}");
        // Unit normals, and faces wound to face the camera (+z): their geometric
        // normals agree with the fitted ones.
        assert!(
            n.iter()
                .all(|v| ((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() - 1.0).abs() < 1e-3)
        );
        let facing = f
            .iter()
            .filter(|[a, b, c]| {
                let g = cross(
                    sub(p[*b as usize], p[*a as usize]),
                    sub(p[*c as usize], p[*a as usize]),
                );
                g[2] > 0.0
            })
            .count();
        assert_eq!(
            facing,
            f.len(),
            "step {step}: faces wound away from the camera"
        );
        // The OBJ holds the same mesh.
        let (v, vn, of) = read_obj(&std::fs::read_to_string(&obj).unwrap());
        assert_eq!((v.len(), vn.len(), of), (p.len(), n.len(), f.clone()));
        assert!(
            v.iter()
                .zip(&p)
                .all(|(a, b)| (0..3).all(|i| (a[i] - b[i]).abs() < 1e-6))
        );
        let bytes = std::fs::metadata(&ply).unwrap().len();
        eprintln!(
            "step {step}: {} vertices, {} faces, PLY {bytes} bytes",
            p.len(),
            f.len()
        );
    }
    // The command writes the same mesh.
    let out = dir.path().join("cli.ply");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .args(["mesh", "--step", "3", "--out"])
        .arg(&out)
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(dir.path().join("surface-3.ply")).unwrap()
    );
    // Anything but .ply or .obj is refused, saying so.
    let e = mesh::of_stack(dir.path(), 2)
        .unwrap()
        .write(&dir.path().join("surface.stl"))
        .unwrap_err();
    assert!(e.to_string().contains(".ply or .obj"), "{e}");
}
