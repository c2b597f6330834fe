//! A reconstructed surface as a triangle mesh, for Blender, MeshLab and 3D viewers: one
//! vertex per kept pixel (every `step`-th in both directions) at its point on the
//! surface plane raised by the height map, in metres in the world frame, with the fitted
//! normal and the albedo as an sRGB colour; two triangles per grid cell whose corners
//! are all kept, wound counter-clockwise as the camera sees them.
//!
//! Written as binary little-endian PLY (Greg Turk's format as MeshLab, Blender and
//! CloudCompare read it: `element vertex` with float `x y z nx ny nz` and uchar
//! `red green blue`, `element face` with a `list uchar int vertex_indices`) and as
//! Wavefront OBJ (`v x y z r g b`, the vertex-colour extension MeshLab and Blender read,
//! `vn`, and `f a//a b//b c//c`, 1-based).

use std::io::Write;
use std::path::Path;

use reflectd_core::geometry::SurfacePoints;
use reflectd_core::store::manifest::Stack;
use reflectd_core::store::png_io::srgb8;
use reflectd_core::store::{StoreError, exr_io, write_atomic};

use crate::ReconstructError;
use crate::pipeline::PipelineError;
use crate::results::RESULTS_DIR;

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    /// World frame, metres.
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    /// sRGB.
    pub colours: Vec<[u8; 3]>,
    /// Vertex indices, counter-clockwise seen from the camera.
    pub faces: Vec<[u32; 3]>,
}

/// The mesh of a reconstructed stack (its `results/height.exr`, `normal.exr` and
/// `albedo.exr`), keeping every `step`-th pixel in both directions.
pub fn of_stack(dir: &Path, step: usize) -> Result<Mesh, PipelineError> {
    let stack = Stack::open(dir)?;
    let results = dir.join(RESULTS_DIR);
    let read = |name: &str| exr_io::read_rgb(&results.join(name));
    let (height, normal, albedo) = (
        read("height.exr")?,
        read("normal.exr")?,
        read("albedo.exr")?,
    );
    let camera = stack.manifest.camera;
    let (w, h) = (camera.width as usize, camera.height as usize);
    for (map, image) in [
        ("height.exr", &height),
        ("normal.exr", &normal),
        ("albedo.exr", &albedo),
    ] {
        if (image.width as usize, image.height as usize) != (w, h) {
            return Err(ReconstructError::MapSize {
                map,
                found: (image.width, image.height),
                expected: (camera.width, camera.height),
            }
            .into());
        }
    }
    let surface = stack.manifest.surface;
    let points = SurfacePoints::new(&camera, &surface).ok_or(ReconstructError::BadCamera)?;
    let up = surface.normal.normalize();
    let step = step.max(1);
    let (cols, rows) = (w.div_ceil(step), h.div_ceil(step));
    let mut mesh = Mesh::default();
    // The vertex of each grid node, where its pixel has a point, a height and a normal.
    let mut index = vec![None; cols * rows];
    for gy in 0..rows {
        for gx in 0..cols {
            let pixel = gy * step * w + gx * step;
            let at = |image: &reflectd_core::image::Image, c: usize| image.data[pixel * 3 + c];
            let n = [at(&normal, 0), at(&normal, 1), at(&normal, 2)];
            let z = at(&height, 0);
            let Some(point) = points.get(pixel) else {
                continue;
            };
            if !z.is_finite() || !n.iter().all(|v| v.is_finite()) {
                continue;
            }
            let p = point + up * z as f64;
            index[gy * cols + gx] = Some(mesh.positions.len() as u32);
            mesh.positions.push([p.x as f32, p.y as f32, p.z as f32]);
            mesh.normals.push(n);
            mesh.colours
                .push([0, 1, 2].map(|c| srgb8(at(&albedo, c).max(0.0))));
        }
    }
    for gy in 0..rows.saturating_sub(1) {
        for gx in 0..cols.saturating_sub(1) {
            let corner = |dx: usize, dy: usize| index[(gy + dy) * cols + gx + dx];
            // Rows run down the image, so (left, below, right) is counter-clockwise.
            if let (Some(a), Some(b), Some(c), Some(d)) =
                (corner(0, 0), corner(1, 0), corner(0, 1), corner(1, 1))
            {
                mesh.faces.push([a, c, b]);
                mesh.faces.push([b, c, d]);
            }
        }
    }
    Ok(mesh)
}

impl Mesh {
    /// Binary little-endian PLY.
    pub fn to_ply(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(64 + self.positions.len() * 27 + self.faces.len() * 13);
        let header = format!(
            "ply\nformat binary_little_endian 1.0\ncomment reflectd {}: metres, world frame\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            env!("CARGO_PKG_VERSION"),
            self.positions.len(),
            self.faces.len()
        );
        out.extend_from_slice(header.as_bytes());
        for ((p, n), c) in self.positions.iter().zip(&self.normals).zip(&self.colours) {
            for v in p.iter().chain(n) {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(c);
        }
        for face in &self.faces {
            out.push(3);
            for i in face {
                out.extend_from_slice(&(*i as i32).to_le_bytes());
            }
        }
        out
    }

    /// Wavefront OBJ with vertex colours.
    pub fn to_obj(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.positions.len() * 80 + self.faces.len() * 40);
        let _ = writeln!(
            out,
            "# reflectd {}: metres, world frame",
            env!("CARGO_PKG_VERSION")
        );
        for (p, c) in self.positions.iter().zip(&self.colours) {
            let [r, g, b] = c.map(|v| v as f32 / 255.0);
            let _ = writeln!(out, "v {} {} {} {r:.4} {g:.4} {b:.4}", p[0], p[1], p[2]);
        }
        for n in &self.normals {
            let _ = writeln!(out, "vn {} {} {}", n[0], n[1], n[2]);
        }
        for f in &self.faces {
            let [a, b, c] = f.map(|i| i + 1);
            let _ = writeln!(out, "f {a}//{a} {b}//{b} {c}//{c}");
        }
        out
    }

    /// Write the mesh as PLY or OBJ, by the file's extension, durably.
    pub fn write(&self, path: &Path) -> Result<(), StoreError> {
        let extension = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        let bytes = match extension.as_deref() {
            Some("ply") => self.to_ply(),
            Some("obj") => self.to_obj(),
            _ => {
                return Err(StoreError::Encode {
                    path: path.to_owned(),
                    message: "a mesh is written as .ply or .obj".into(),
                });
            }
        };
        write_atomic(path, &bytes)
    }
}
