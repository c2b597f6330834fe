//! The camera's view of the scene: a pinhole camera, point lights, and the
//! noise-free radiance image they produce on the painting.
//!
//! Rendering is a physically based single-bounce forward model: for every
//! pixel the surface point seen through the pixel centre is found once (a ray
//! cast against the height field), and each light adds
//! `brdf · (n·l)+ · I / d²` unless the height field (or the mat plane) casts a
//! shadow on it. Everything is in the shared world frame (metres, x right,
//! y up, z toward the camera); radiance is in W sr⁻¹ m⁻² per channel for a
//! light of radiant intensity `I` W/sr, so the absolute scale of frames is
//! meaningful and the stack manifest's `intensity` means the same thing.
//!
//! One sample per pixel (no anti-aliasing, no defocus) keeps the ground truth
//! exact per pixel: the ground-truth maps hold the very surface sample that
//! was shaded.

use crate::brdf::brdf;
use crate::scene::{Painting, SurfaceSample};

/// What a camera looks at: the painting, or one of the photometric-sampling paper's
/// objects on its backdrop.
pub trait Surface: Send + Sync + fmt::Debug {
    /// Where a ray meets the surface, None where it misses.
    fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<SurfaceSample>;
    /// True where the surface blocks the straight path from `point` to `light`.
    fn occluded(&self, point: DVec3, light: DVec3) -> bool;
}

impl Surface for Painting {
    fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<SurfaceSample> {
        Painting::intersect(self, origin, dir)
    }
    fn occluded(&self, point: DVec3, light: DVec3) -> bool {
        Painting::occluded(self, point, light)
    }
}

/// The character of the light a rig's lamps give and of the room they are in: the
/// photometric-sampling paper's claim is that the singular values carry it (§2.2, §3.3),
/// so the simulated frames must show it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lighting {
    /// The lamps' relative spectrum, linear RGB (luminance 1 keeps the radiant scale).
    pub spectrum: [f64; 3],
    /// Radius of each lamp's emitting disc (m), facing the scene's centre: 0 is a point;
    /// a softbox's soft shadows come from sampling the disc.
    pub source_radius_m: f64,
    /// The room's own light, as irradiance on a surface facing up (W/m² per channel);
    /// it is there in every frame, whichever lamp is on.
    pub ambient: [f64; 3],
}

impl Lighting {
    /// White point lamps in a dark room: the LED panel and the painting's rigs.
    pub const NEUTRAL: Lighting = Lighting {
        spectrum: [1.0; 3],
        source_radius_m: 0.0,
        ambient: [0.0; 3],
    };

    /// The paper's halogen lamp on the robot arm (Fig. 2(c)): small, warm (about 3000 K,
    /// linear sRGB scaled to luminance 1), in a lab with daylight from the windows (about
    /// 4 % of the lamp's irradiance at 0.6 m, slightly blue).
    pub const HALOGEN: Lighting = Lighting {
        spectrum: [1.318, 0.949, 0.567],
        source_radius_m: 0.0,
        ambient: [0.23, 0.25, 0.28],
    };

    /// The paper's diffuse source on its metal frame (Fig. 2(d)): an extended softbox,
    /// 0.24 m across, slightly cool, in a closed dark room.
    pub const DIFFUSE: Lighting = Lighting {
        spectrum: [0.96, 1.0, 1.06],
        source_radius_m: 0.12,
        ambient: [0.0; 3],
    };

    /// Point samples of a lamp at `position` aimed at the scene's centre: the point itself,
    /// or the centre and two rings of an extended disc, each with its share of `intensity`.
    pub fn samples(&self, position: DVec3, intensity: f64) -> Vec<PointLight> {
        if self.source_radius_m <= 0.0 {
            return vec![PointLight {
                position,
                intensity,
            }];
        }
        let axis = position.normalize_or(DVec3::Z);
        let t1 = axis.any_orthonormal_vector();
        let t2 = axis.cross(t1);
        let mut points = vec![position];
        for (ring, count) in [(0.45, 6), (0.85, 10)] {
            for k in 0..count {
                let a = std::f64::consts::TAU * (k as f64 + 0.5 * ring) / count as f64;
                points.push(position + self.source_radius_m * ring * (a.cos() * t1 + a.sin() * t2));
            }
        }
        let share = intensity / points.len() as f64;
        points
            .into_iter()
            .map(|position| PointLight {
                position,
                intensity: share,
            })
            .collect()
    }
}
use glam::DVec3;
use rayon::prelude::*;
use std::fmt;
use std::sync::Arc;

/// A pinhole camera: intrinsics in pixels, pose in the world frame.
#[derive(Clone, Debug)]
pub struct Pinhole {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub position: DVec3,
    pub look_at: DVec3,
    pub up: DVec3,
}

impl Pinhole {
    /// A camera `distance` metres above the origin looking straight down the
    /// `-z` axis with image up along `+y`, principal point at the image centre.
    pub fn nadir(width: u32, height: u32, focal_px: f64, distance: f64) -> Pinhole {
        Pinhole {
            width,
            height,
            fx: focal_px,
            fy: focal_px,
            cx: 0.5 * width as f64,
            cy: 0.5 * height as f64,
            position: DVec3::new(0.0, 0.0, distance),
            look_at: DVec3::ZERO,
            up: DVec3::Y,
        }
    }

    /// The same camera cropped to image rows `rows` (the principal point moved up by
    /// `rows.start`): its pixel `(i, j)` sees what this camera's `(i, rows.start + j)`
    /// sees, bit for bit, so a frame too large for memory renders a band of rows at a
    /// time (a [`SceneView`] of each band holds only that band's surface hits).
    pub fn rows(&self, rows: std::ops::Range<u32>) -> Pinhole {
        let rows = rows.start.min(self.height)..rows.end.min(self.height);
        Pinhole {
            height: rows.end.saturating_sub(rows.start),
            cy: self.cy - rows.start as f64,
            ..self.clone()
        }
    }

    /// Unit vectors (forward, right, image-down) of the camera.
    pub fn basis(&self) -> (DVec3, DVec3, DVec3) {
        let forward = (self.look_at - self.position).normalize();
        let right = forward.cross(self.up).normalize();
        let down = -right.cross(forward);
        (forward, right, down)
    }

    /// Ray through continuous pixel coordinates `(u, v)` (pixel `(i, j)` has its
    /// centre at `(i + 0.5, j + 0.5)`): origin at the camera centre, unit direction.
    pub fn ray(&self, u: f64, v: f64) -> (DVec3, DVec3) {
        let (forward, right, down) = self.basis();
        let dir = forward + (u - self.cx) / self.fx * right + (v - self.cy) / self.fy * down;
        (self.position, dir.normalize())
    }

    /// Continuous pixel coordinates of a world point, `None` behind the camera.
    pub fn project(&self, p: DVec3) -> Option<(f64, f64)> {
        let (forward, right, down) = self.basis();
        let q = p - self.position;
        let z = q.dot(forward);
        if z <= 0.0 {
            return None;
        }
        Some((
            self.cx + self.fx * q.dot(right) / z,
            self.cy + self.fy * q.dot(down) / z,
        ))
    }
}

/// An isotropic point light: irradiance on a surface facing it at distance
/// `d` is `intensity / d²` (W/m² for `intensity` in W/sr).
#[derive(Clone, Copy, Debug)]
pub struct PointLight {
    pub position: DVec3,
    pub intensity: f64,
}

/// Linear radiance image, RGB f32 interleaved, row-major from the top-left pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct RadianceImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl RadianceImage {
    pub fn zeros(width: u32, height: u32) -> RadianceImage {
        RadianceImage {
            width,
            height,
            data: vec![0.0; width as usize * height as usize * 3],
        }
    }

    /// A constant image (every channel of every pixel `value`).
    pub fn uniform(width: u32, height: u32, value: f32) -> RadianceImage {
        RadianceImage {
            width,
            height,
            data: vec![value; width as usize * height as usize * 3],
        }
    }

    /// RGB of pixel `(i, j)` (column, row from the top).
    pub fn pixel(&self, i: u32, j: u32) -> [f32; 3] {
        let k = (j as usize * self.width as usize + i as usize) * 3;
        [self.data[k], self.data[k + 1], self.data[k + 2]]
    }
}

/// Per-pixel ground truth of what the camera sees (row-major from the top-left).
/// Pixels whose ray misses the surface hold zeros and `on_painting = false`.
pub struct GroundTruth {
    pub width: u32,
    pub height: u32,
    /// Unit normals in the world frame.
    pub normal: Vec<[f32; 3]>,
    pub albedo: Vec<[f32; 3]>,
    pub f0: Vec<f32>,
    /// Beckmann slope parameter m.
    pub roughness: Vec<f32>,
    pub glossy: Vec<bool>,
    pub on_painting: Vec<bool>,
    /// Height of the seen surface point above `z = 0` (m).
    pub height_m: Vec<f32>,
}

/// The scene as seen through a camera: per-pixel surface hits are computed
/// once at construction (one sample per pixel, at the pixel centre's ray), so
/// rendering a light is shading plus a shadow test.
pub struct SceneView {
    camera: Pinhole,
    surface: Arc<dyn Surface>,
    lighting: Lighting,
    hits: Vec<Option<SurfaceSample>>,
}

impl fmt::Debug for SceneView {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SceneView")
            .field("camera", &self.camera)
            .field("surface", &self.surface)
            .field("lighting", &self.lighting)
            .finish_non_exhaustive()
    }
}

impl SceneView {
    pub fn new(camera: Pinhole, painting: Painting) -> SceneView {
        Self::with_shared(camera, Arc::new(painting))
    }

    /// As [`SceneView::new`] for any surface, possibly shared between several views.
    pub fn with_shared(camera: Pinhole, surface: Arc<dyn Surface>) -> SceneView {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let hits = (0..w * h)
            .into_par_iter()
            .map(|k| {
                let (u, v) = ((k % w) as f64 + 0.5, (k / w) as f64 + 0.5);
                let (o, d) = camera.ray(u, v);
                surface.intersect(o, d)
            })
            .collect();
        SceneView {
            camera,
            surface,
            lighting: Lighting::NEUTRAL,
            hits,
        }
    }

    /// The same view under lamps and a room of another character.
    pub fn with_lighting(mut self, lighting: Lighting) -> SceneView {
        self.lighting = lighting;
        self
    }

    pub fn lighting(&self) -> &Lighting {
        &self.lighting
    }

    pub fn camera(&self) -> &Pinhole {
        &self.camera
    }

    /// The surface sample seen at pixel `(i, j)`, if the ray hit anything.
    pub fn surface_at(&self, i: u32, j: u32) -> Option<&SurfaceSample> {
        self.hits[j as usize * self.camera.width as usize + i as usize].as_ref()
    }

    /// Radiance of one surface point toward the camera under one light.
    fn shade(&self, s: &SurfaceSample, light: &PointLight) -> [f64; 3] {
        let to_light = light.position - s.position;
        let d2 = to_light.length_squared();
        let l = to_light / d2.sqrt();
        let n_dot_l = s.normal.dot(l);
        if n_dot_l <= 0.0 {
            return [0.0; 3];
        }
        let v = (self.camera.position - s.position).normalize();
        if s.normal.dot(v) <= 0.0 || self.surface.occluded(s.position, light.position) {
            return [0.0; 3];
        }
        let e = n_dot_l * light.intensity / d2;
        brdf(s.normal, l, v, s.albedo, s.f0, s.roughness).map(|f| f * e)
    }

    /// Noise-free scene radiance (W sr⁻¹ m⁻² per channel) with the given
    /// lights on: the sum over lights (over their discs' samples, times the lamps'
    /// spectrum) of `brdf · (n·l)+ · I / d²`, zero where the height field casts a shadow
    /// or `n·l ≤ 0`, plus the room's ambient light on a Lambertian surface that sees
    /// the part `(1 + n_z) / 2` of the sky. No lights in a dark room: all zeros.
    pub fn render(&self, lights: &[PointLight]) -> RadianceImage {
        let (w, h) = (self.camera.width, self.camera.height);
        let mut img = RadianceImage::zeros(w, h);
        let ambient = self.lighting.ambient;
        if (lights.is_empty() && ambient == [0.0; 3]) || w == 0 {
            return img;
        }
        let spectrum = self.lighting.spectrum;
        let lights: Vec<PointLight> = lights
            .iter()
            .flat_map(|l| self.lighting.samples(l.position, l.intensity))
            .collect();
        let w = w as usize;
        img.data
            .par_chunks_mut(w * 3)
            .zip(self.hits.par_chunks(w))
            .for_each(|(row, hits)| {
                for (px, hit) in row.chunks_exact_mut(3).zip(hits) {
                    let Some(s) = hit else { continue };
                    let mut sum = [0.0f64; 3];
                    for light in &lights {
                        let r = self.shade(s, light);
                        for c in 0..3 {
                            sum[c] += r[c];
                        }
                    }
                    let sky = 0.5 * (1.0 + s.normal.z);
                    for c in 0..3 {
                        let room = s.albedo[c] / std::f64::consts::PI * ambient[c] * sky;
                        px[c] = (sum[c] * spectrum[c] + room) as f32;
                    }
                }
            });
        img
    }

    /// The per-pixel ground truth (the same samples that `render` shades).
    pub fn ground_truth(&self) -> GroundTruth {
        let n = self.hits.len();
        let mut gt = GroundTruth {
            width: self.camera.width,
            height: self.camera.height,
            normal: Vec::with_capacity(n),
            albedo: Vec::with_capacity(n),
            f0: Vec::with_capacity(n),
            roughness: Vec::with_capacity(n),
            glossy: Vec::with_capacity(n),
            on_painting: Vec::with_capacity(n),
            height_m: Vec::with_capacity(n),
        };
        for hit in &self.hits {
            match hit {
                Some(s) => {
                    gt.normal.push(s.normal.as_vec3().to_array());
                    gt.albedo.push(s.albedo.map(|a| a as f32));
                    gt.f0.push(s.f0 as f32);
                    gt.roughness.push(s.roughness as f32);
                    gt.glossy.push(s.glossy);
                    gt.on_painting.push(s.on_painting);
                    gt.height_m.push(s.position.z as f32);
                }
                None => {
                    gt.normal.push([0.0; 3]);
                    gt.albedo.push([0.0; 3]);
                    gt.f0.push(0.0);
                    gt.roughness.push(0.0);
                    gt.glossy.push(false);
                    gt.on_painting.push(false);
                    gt.height_m.push(0.0);
                }
            }
        }
        gt
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{MAT_ALBEDO, MAT_F0, MAT_ROUGHNESS, PaintingSpec};
    use std::f64::consts::PI;

    /// A 0.04 x 0.03 m painting seen 64 x 48 over a 0.08 x 0.06 m field, so
    /// a frame of mat surrounds it.
    fn small_view(camera: Pinhole) -> SceneView {
        SceneView::new(
            camera,
            Painting::generate(&PaintingSpec::new(5, 0.04, 0.03)),
        )
    }

    fn wide_camera() -> Pinhole {
        // 64 px across 0.08 m at 0.5 m: fx = 0.5 * 64 / 0.08.
        Pinhole::nadir(64, 48, 400.0, 0.5)
    }

    #[test]
    fn camera_frame_conventions() {
        let cam = wide_camera();
        let (o, d) = cam.ray(32.0, 24.0);
        assert_eq!(o, DVec3::new(0.0, 0.0, 0.5));
        assert!((d - DVec3::NEG_Z).length() < 1e-12);
        // Right of the image is +x, top of the image is +y.
        let (_, d) = cam.ray(64.0, 0.0);
        assert!(d.x > 0.0 && d.y > 0.0);
        let p = DVec3::new(0.01, -0.02, 0.0);
        let (u, v) = cam.project(p).unwrap();
        let (o, d) = cam.ray(u, v);
        let t = -o.z / d.z;
        assert!((o + t * d - p).length() < 1e-12);
        // u = cx + fx x / d, v = cy - fy y / d.
        assert!((u - 40.0).abs() < 1e-9 && (v - 40.0).abs() < 1e-9);
    }

    #[test]
    fn head_on_mat_matches_closed_form() {
        // Camera straight above a mat point; the pixel (60, 24) centre ray is
        // the optical axis; light at the camera: l = v = n.
        let mut cam = wide_camera();
        cam.position = DVec3::new(0.035, 0.0, 0.5);
        cam.look_at = DVec3::new(0.035, 0.0, 0.0);
        cam.cx = 60.5;
        cam.cy = 24.5;
        let view = small_view(cam.clone());
        let s = view.surface_at(60, 24).unwrap();
        assert!(!s.on_painting);
        let light = PointLight {
            position: cam.position,
            intensity: 2.5,
        };
        let img = view.render(&[light]);
        // Independent closed form: F(1) = F0, D(1) = 1/(π m²), G = 1,
        // diffuse (1 - F0) A / π, irradiance I / d².
        let spec = MAT_F0 / (4.0 * PI * MAT_ROUGHNESS * MAT_ROUGHNESS);
        let expect = ((1.0 - MAT_F0) * MAT_ALBEDO / PI + spec) * 2.5 / 0.25;
        for c in img.pixel(60, 24) {
            assert!(
                ((c as f64) - expect).abs() < 1e-5 * expect,
                "{c} vs {expect}"
            );
        }
    }

    #[test]
    fn render_matches_ground_truth_shading() {
        let cam = wide_camera();
        let view = small_view(cam.clone());
        let gt = view.ground_truth();
        let light = PointLight {
            position: DVec3::new(0.05, 0.03, 0.4),
            intensity: 3.0,
        };
        let img = view.render(&[light]);
        let mut checked = 0;
        for j in 0..48u32 {
            for i in 0..64u32 {
                let k = (j * 64 + i) as usize;
                let (o, d) = cam.ray(i as f64 + 0.5, j as f64 + 0.5);
                // Recompute the point on the ray from the ground-truth height.
                let t = (gt.height_m[k] as f64 - o.z) / d.z;
                let p = o + t * d;
                let n = DVec3::from_array(gt.normal[k].map(|x| x as f64)).normalize();
                let l = (light.position - p).normalize();
                let v = -d;
                let a = gt.albedo[k].map(|x| x as f64);
                let f = brdf(n, l, v, a, gt.f0[k] as f64, gt.roughness[k] as f64);
                let e = n.dot(l).max(0.0) * 3.0 / (light.position - p).length_squared();
                let got = img.pixel(i, j);
                if got == [0.0; 3] {
                    continue; // shadowed
                }
                checked += 1;
                for c in 0..3 {
                    let want = f[c] * e;
                    assert!(
                        (got[c] as f64 - want).abs() < 1e-3 * want + 1e-6,
                        "pixel ({i},{j}) ch {c}: {} vs {want}",
                        got[c]
                    );
                }
            }
        }
        assert!(checked > 2500, "only {checked} lit pixels");
        // The painting fills about a quarter of the view, the mat the rest.
        assert!(gt.on_painting.iter().filter(|&&b| b).count() > 600);
        assert!(gt.glossy.iter().any(|&b| b));
        assert!(gt.on_painting.iter().any(|&b| !b));
    }

    #[test]
    fn a_band_of_rows_renders_as_the_same_rows_of_the_whole_frame() {
        let cam = wide_camera();
        let surface: Arc<dyn Surface> =
            Arc::new(Painting::generate(&PaintingSpec::new(5, 0.04, 0.03)));
        let lights = [PointLight {
            position: DVec3::new(0.05, 0.03, 0.1),
            intensity: 3.0,
        }];
        for lighting in [Lighting::NEUTRAL, Lighting::DIFFUSE, Lighting::HALOGEN] {
            let whole = SceneView::with_shared(cam.clone(), surface.clone())
                .with_lighting(lighting)
                .render(&lights);
            // Bands that start and end anywhere, and one past the frame's last row.
            for rows in [0..1, 0..7, 7..30, 29..48, 40..60] {
                let band = SceneView::with_shared(cam.rows(rows.clone()), surface.clone())
                    .with_lighting(lighting)
                    .render(&lights);
                let end = rows.end.min(48) as usize;
                assert_eq!(
                    (band.width, band.height),
                    (64, (end - rows.start as usize) as u32)
                );
                let row = 64 * 3;
                assert!(
                    band.data == whole.data[rows.start as usize * row..end * row],
                    "rows {rows:?} differ"
                );
            }
        }
    }

    #[test]
    fn inverse_square_and_horizon() {
        let cam = wide_camera();
        let view = small_view(cam);
        let near = PointLight {
            position: DVec3::new(0.0, 0.0, 0.3),
            intensity: 1.0,
        };
        let far = PointLight {
            position: DVec3::new(0.0, 0.0, 0.6),
            intensity: 1.0,
        };
        let (a, b) = (view.render(&[near]), view.render(&[far]));
        // The centre pixel sees almost the same directions from both lights.
        let (ra, rb) = (a.pixel(32, 24)[1] as f64, b.pixel(32, 24)[1] as f64);
        assert!(ra > 0.0);
        assert!((rb / ra - 0.25).abs() < 0.01, "ratio {}", rb / ra);
        // Over the whole image, within 15 % (angles change off-centre).
        let (sa, sb): (f64, f64) = (
            a.data.iter().map(|&x| x as f64).sum(),
            b.data.iter().map(|&x| x as f64).sum(),
        );
        assert!((sb / sa - 0.25).abs() < 0.04, "sum ratio {}", sb / sa);
        // Two lights add.
        let both = view.render(&[near, far]);
        let rsum = both.pixel(32, 24)[1] as f64;
        assert!((rsum - ra - rb).abs() < 1e-5 * rsum);

        let below = PointLight {
            position: DVec3::new(0.5, 0.1, -0.02),
            intensity: 10.0,
        };
        assert!(view.render(&[below]).data.iter().all(|&x| x == 0.0));
        assert!(view.render(&[]).data.iter().all(|&x| x == 0.0));
    }

    #[test]
    fn grazing_light_casts_shadows_behind_tall_strokes() {
        let painting = Painting::generate(&PaintingSpec::new(5, 0.04, 0.03));
        let (nx, _, dx, _) = painting.grid();
        // Independent horizon scan: a far light along +x at elevation e is
        // blocked from (x, y) when some x' > x on the same row rises above the
        // straight path z(x') = h(x) + (x' - x) tan e. Compare `occluded`
        // wherever the scan is unambiguous (10 µm margin either way).
        let mut blocked = 0;
        let mut clear = 0;
        for elev_deg in [2.0f64, 5.0, 10.0] {
            let tan_e = elev_deg.to_radians().tan();
            for row in 0..12 {
                let y = -0.0145 + row as f64 * 0.0025;
                for i in (0..nx).step_by(3) {
                    let x = -0.02 + (i as f64 + 0.5) * dx;
                    let s = painting.sample(x, y);
                    // Beyond 1 mm ahead, and within it (past the first
                    // 0.2 mm, where the local slope decides).
                    let (mut far, mut near) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
                    let mut xp = x + 2.0 * dx;
                    while xp < 0.02 {
                        let above = painting.height(xp, y) - (s.position.z + (xp - x) * tan_e);
                        if xp - x < 1e-3 {
                            near = near.max(above);
                        } else {
                            far = far.max(above);
                        }
                        xp += 0.25 * dx;
                    }
                    let h_x = -s.normal.x / s.normal.z;
                    let light = DVec3::new(
                        x + elev_deg.to_radians().cos(),
                        y,
                        s.position.z + elev_deg.to_radians().sin(),
                    );
                    let occ = painting.occluded(s.position, light);
                    if far.max(near) > 10e-6 {
                        blocked += 1;
                        assert!(occ, "({x}, {y}) at {elev_deg}°: blocked by {far}, {near}");
                    } else if far < -10e-6 && near < -3e-6 && h_x < tan_e - 0.05 {
                        clear += 1;
                        assert!(!occ, "({x}, {y}) at {elev_deg}°: clear by {far}, {near}");
                    }
                }
            }
        }
        println!("horizon scan: {blocked} blocked, {clear} clear");
        assert!(
            blocked > 50 && clear > 1000,
            "blocked {blocked}, clear {clear}"
        );
        // Through the renderer: a grazing light leaves some pixels that face
        // it (n·l > 0) dark.
        let view = SceneView::new(wide_camera(), painting);
        let light = PointLight {
            position: DVec3::new(1.0, 0.0, 0.035),
            intensity: 1.0,
        };
        let img = view.render(&[light]);
        let mut dark_facing = 0;
        for j in 0..48 {
            for i in 0..64 {
                let s = view.surface_at(i, j).unwrap();
                let l = (light.position - s.position).normalize();
                if s.on_painting && s.normal.dot(l) > 0.02 && img.pixel(i, j) == [0.0; 3] {
                    dark_facing += 1;
                }
            }
        }
        assert!(dark_facing > 5, "{dark_facing} shadowed facing pixels");
    }
}
