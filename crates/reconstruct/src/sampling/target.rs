//! Target shapes as normal maps (§3–4). The paper transfers reflectance onto the surface
//! normals of a target (Stanford's rabbit 150x150, dragon 150x200 and Buddha 200x80,
//! rendered as normal maps); reflectd takes a target as
//!
//! * an EXR normal map, RGB = xyz in the camera frame, as reflectd's own
//!   `results/normal.exr` (zeros off the object) — [`read_normal_map`]; or
//! * an OBJ or PLY mesh ([`Mesh::parse_obj`], [`Mesh::parse_ply`]) rendered from a
//!   [`View`] by a small orthographic z-buffer rasteriser ([`Mesh::render`]).
//!
//! [`read_target`] picks between them by the file's extension; it is what
//! `reflectd transfer SOURCE --target FILE` calls.

use std::path::{Path, PathBuf};

use glam::DVec3;
use thiserror::Error;

use super::NormalMap;
use reflectd_core::image::Image;
use reflectd_core::store::{StoreError, exr_io};

/// The largest image side a target is rendered at: beyond it the z-buffer alone would
/// take gigabytes, and the paper's targets are a few hundred pixels.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// A stored vector shorter than this is "no normal here" (reflectd writes exact zeros).
const ZERO_LENGTH: f32 = 1e-3;

/// How far from unit length a stored normal may be before the map is refused: more than
/// rounding, less than a map stored as colours `(n + 1) / 2` would show.
const UNIT_TOLERANCE: f32 = 0.1;

/// Sub-pixel precision of the rasteriser's fixed-point screen coordinates (1/256 pixel):
/// exact integer edge functions are what make adjacent triangles meet without gaps or
/// double coverage.
const SUBPIXEL_BITS: u32 = 8;

/// Why a target could not be read or rendered.
#[derive(Debug, Error)]
pub enum TargetError {
    #[error("cannot read {}: {error}", path.display())]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    /// The EXR itself could not be decoded (the error names the file).
    #[error(transparent)]
    Exr(#[from] StoreError),
    #[error("{} is not a usable normal map: {error}", path.display())]
    NormalMap {
        path: PathBuf,
        error: NormalMapError,
    },
    #[error("{}: {error}", path.display())]
    Mesh { path: PathBuf, error: MeshError },
    #[error(
        "{} is not a target reflectd reads: it reads {expected}; convert the file or rename it \
         if its extension is wrong",
        path.display()
    )]
    UnknownExtension {
        path: PathBuf,
        expected: &'static str,
    },
}

/// What is wrong with a normal map's contents.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum NormalMapError {
    #[error(
        "it has {channels} channels and {samples} samples for {width}x{height} pixels; a normal map is RGB = xyz"
    )]
    Shape {
        width: u32,
        height: u32,
        channels: usize,
        samples: usize,
    },
    #[error(
        "pixel ({x}, {y}) is not finite: {value:?}; a normal map holds zeros, not NaN, off \
         the object"
    )]
    NonFinite { x: u32, y: u32, value: [f32; 3] },
    #[error(
        "pixel ({x}, {y}) holds {value:?}, of length {length:.3}, not a unit normal; a normal \
         map holds unit xyz (zeros off the object), so decode a map stored as colours \
         (n + 1) / 2 first"
    )]
    NotUnit {
        x: u32,
        y: u32,
        value: [f32; 3],
        length: f32,
    },
    #[error(
        "{negative} of its {valid} normals have z < 0: it looks like a normal map with z away \
         from the camera; reflectd's normals have x to the right, y up the image and z toward \
         the camera, so flip z (and check the signs of x and y) first"
    )]
    ZAway { negative: usize, valid: usize },
    #[error("no pixel holds a normal (all are zero); there is no shape to transfer onto")]
    Empty,
}

/// What is wrong with a mesh, its file, or the view it is rendered from.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum MeshError {
    #[error("OBJ line {line}: {problem}")]
    Obj { line: usize, problem: String },
    #[error("PLY header line {line}: {problem}")]
    PlyHeader { line: usize, problem: String },
    #[error("PLY element {element} {index}: {problem}")]
    Ply {
        element: String,
        index: usize,
        problem: String,
    },
    #[error(
        "the mesh has no faces (OBJ `f` lines, or a PLY `face` element); a point cloud cannot \
         be rendered as a normal map, so mesh it first"
    )]
    NoFaces,
    #[error("triangle {triangle} uses vertex {index}, but the mesh has {vertices} vertices")]
    IndexOutOfRange {
        triangle: usize,
        index: u32,
        vertices: usize,
    },
    #[error("vertex {vertex} has a non-finite coordinate {position:?}")]
    NonFiniteVertex { vertex: usize, position: [f64; 3] },
    #[error(
        "every triangle of the mesh has zero area, so it has no surface normals; check the \
         file's vertex coordinates and face indices"
    )]
    Degenerate,
    #[error(
        "the mesh does not face the camera: {away} of the {visible} pixels it covers show the \
         back of a triangle (its winding is reversed, or the view looks at its inside); reverse \
         the winding of every face (swap two indices of each) or look from the other side \
         (azimuth + 180°)"
    )]
    FacesAway { away: usize, visible: usize },
    #[error(
        "nothing of the mesh lands on a pixel centre of the {width}x{height} image from this \
         view (it is seen edge-on, or is too thin); choose another azimuth / elevation or a \
         larger image"
    )]
    NothingInView { width: u32, height: u32 },
    #[error("a {width}x{height} image: a target is 1 to {MAX_IMAGE_SIDE} pixels on a side")]
    ImageSize { width: u32, height: u32 },
    #[error("the view's {problem}")]
    View { problem: String },
}

/// A triangle mesh: positions in the mesh's own axes and counter-clockwise (outward-facing)
/// triangles indexing them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// Where a mesh is seen from. The camera is orthographic and looks at the centre of the
/// mesh's bounding box from the direction (azimuth, elevation), in the mesh's own axes:
/// azimuth turns about +y from +z toward +x, elevation lifts toward +y. So 0°, 0° looks
/// from +z toward −z with +y up the image and +x to its right; azimuth 90° looks from +x
/// (+z world then points to the image's left); elevation 90° looks down from +y (−z world
/// up the image). The scale is chosen so the mesh's projected bounding box fills the image
/// less `margin` (a fraction of each side, on each side), aspect preserved and centred.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub width: u32,
    pub height: u32,
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
    /// Fraction of the image's width (height) left empty at each side, in [0, 0.5).
    pub margin: f64,
}

impl View {
    /// The front view (from +z) at a given size with the default margin.
    pub fn front(width: u32, height: u32) -> View {
        View {
            width,
            height,
            azimuth_deg: 0.0,
            elevation_deg: 0.0,
            margin: 0.05,
        }
    }

    /// Camera axes in mesh coordinates: right, up, and toward the camera.
    fn axes(&self) -> [DVec3; 3] {
        let (az, el) = (
            self.azimuth_deg.to_radians(),
            self.elevation_deg.to_radians(),
        );
        let toward = DVec3::new(az.sin() * el.cos(), el.sin(), az.cos() * el.cos());
        // The horizontal right vector for this azimuth: well defined even looking straight
        // down or up, where `up × toward` would vanish.
        let right = DVec3::new(az.cos(), 0.0, -az.sin());
        let up = toward.cross(right);
        [right, up, toward]
    }

    fn check(&self) -> Result<(), MeshError> {
        let side = 1..=MAX_IMAGE_SIDE;
        if !side.contains(&self.width) || !side.contains(&self.height) {
            return Err(MeshError::ImageSize {
                width: self.width,
                height: self.height,
            });
        }
        if !self.azimuth_deg.is_finite() || !self.elevation_deg.is_finite() {
            return Err(MeshError::View {
                problem: format!(
                    "azimuth {} / elevation {} are not finite angles in degrees",
                    self.azimuth_deg, self.elevation_deg
                ),
            });
        }
        if !(0.0..0.5).contains(&self.margin) {
            return Err(MeshError::View {
                problem: format!(
                    "margin {} is not a fraction of the image in [0, 0.5)",
                    self.margin
                ),
            });
        }
        Ok(())
    }
}

impl Default for View {
    /// The paper's rabbit: 150x150 from the front.
    fn default() -> View {
        View::front(150, 150)
    }
}

// ---------------------------------------------------------------------------------------
// Normal maps from EXR.

/// Read an EXR normal map (RGB = xyz in the camera frame, as reflectd's
/// `results/normal.exr`): near-zero pixels are off the object, others are renormalised.
pub fn read_normal_map(path: &Path) -> Result<NormalMap, TargetError> {
    let image = exr_io::read_rgb(path)?;
    normal_map_from_image(&image).map_err(|error| TargetError::NormalMap {
        path: path.to_owned(),
        error,
    })
}

/// A normal map from an RGB image of xyz normals; refuses NaNs, non-unit vectors (a map
/// stored as colours) and maps whose z mostly points away from the camera (another
/// convention), since any of those would silently mismatch every correspondence.
pub fn normal_map_from_image(image: &Image) -> Result<NormalMap, NormalMapError> {
    let (width, height) = (image.width, image.height);
    let pixels = image.pixel_count();
    if image.channels != 3 || image.data.len() != pixels * 3 {
        return Err(NormalMapError::Shape {
            width,
            height,
            channels: image.channels,
            samples: image.data.len(),
        });
    }
    let mut normals = Vec::with_capacity(pixels);
    let mut valid = Vec::with_capacity(pixels);
    let mut negative = 0;
    for (k, px) in image.data.chunks_exact(3).enumerate() {
        let value = [px[0], px[1], px[2]];
        let (x, y) = ((k % width as usize) as u32, (k / width as usize) as u32);
        if value.iter().any(|v| !v.is_finite()) {
            return Err(NormalMapError::NonFinite { x, y, value });
        }
        let v = DVec3::from(value.map(f64::from));
        let length = v.length() as f32;
        if length < ZERO_LENGTH {
            normals.push([0.0; 3]);
            valid.push(false);
            continue;
        }
        if (length - 1.0).abs() > UNIT_TOLERANCE {
            return Err(NormalMapError::NotUnit {
                x,
                y,
                value,
                length,
            });
        }
        let n = v / v.length();
        negative += usize::from(n.z < 0.0);
        normals.push([n.x as f32, n.y as f32, n.z as f32]);
        valid.push(true);
    }
    let valid_count = valid.iter().filter(|v| **v).count();
    if valid_count == 0 {
        return Err(NormalMapError::Empty);
    }
    if negative * 2 > valid_count {
        return Err(NormalMapError::ZAway {
            negative,
            valid: valid_count,
        });
    }
    Ok(NormalMap {
        width,
        height,
        normals,
        valid,
    })
}

impl NormalMap {
    /// The map as an RGB image of xyz (zeros off the object), as `results/normal.exr`, for
    /// `exr_io::write`.
    pub fn to_image(&self) -> Image {
        Image::from_rgb(self.width, self.height, &self.normals)
    }
}

// ---------------------------------------------------------------------------------------
// Files.

/// Read a target: `.exr` is a normal map (the view's size is then ignored; the map is
/// used as it is), `.obj` / `.ply` a mesh rendered from `view`.
pub fn read_target(path: &Path, view: &View) -> Result<NormalMap, TargetError> {
    match lowercase_extension(path).as_deref() {
        Some("exr") => read_normal_map(path),
        Some("obj" | "ply") => render_mesh_file(path, view),
        _ => Err(TargetError::UnknownExtension {
            path: path.to_owned(),
            expected: "a normal map (.exr) or a mesh (.obj, .ply)",
        }),
    }
}

/// Read an OBJ or PLY mesh (by extension, case-insensitive) and render it from `view`.
pub fn render_mesh_file(path: &Path, view: &View) -> Result<NormalMap, TargetError> {
    let mesh = read_mesh(path)?;
    mesh.render(view).map_err(|error| TargetError::Mesh {
        path: path.to_owned(),
        error,
    })
}

/// Read an OBJ or PLY mesh, chosen by the extension (case-insensitive).
pub fn read_mesh(path: &Path) -> Result<Mesh, TargetError> {
    let extension = lowercase_extension(path);
    let parse: fn(&[u8]) -> Result<Mesh, MeshError> = match extension.as_deref() {
        // OBJ names and comments need not be UTF-8; the numbers are ASCII either way.
        Some("obj") => |bytes| Mesh::parse_obj(&String::from_utf8_lossy(bytes)),
        Some("ply") => Mesh::parse_ply,
        _ => {
            return Err(TargetError::UnknownExtension {
                path: path.to_owned(),
                expected: "meshes as .obj or .ply",
            });
        }
    };
    let bytes = std::fs::read(path).map_err(|error| TargetError::Read {
        path: path.to_owned(),
        error,
    })?;
    parse(&bytes).map_err(|error| TargetError::Mesh {
        path: path.to_owned(),
        error,
    })
}

fn lowercase_extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}

// ---------------------------------------------------------------------------------------
// OBJ.

impl Mesh {
    /// Parse Wavefront OBJ text: `v` positions, `f` faces (`i`, `i/j`, `i/j/k`, `i//k`,
    /// negative indices relative to the vertices so far; every index must name an element
    /// defined above the face, as the format asks) fan-triangulated. `vt` and `vn`
    /// are counted only to check the faces' references: normals are recomputed from the
    /// geometry, the same way for OBJ and PLY. Groups, objects, smoothing, materials and
    /// anything else are ignored.
    pub fn parse_obj(text: &str) -> Result<Mesh, MeshError> {
        let mut mesh = Mesh::default();
        let (mut texcoords, mut normals) = (0usize, 0usize);
        let mut corners: Vec<u32> = Vec::new();
        for (number, raw) in text.lines().enumerate() {
            let line = number + 1;
            let fail = |problem: String| MeshError::Obj { line, problem };
            let content = raw.split('#').next().unwrap_or("");
            let mut tokens = content.split_whitespace();
            let Some(keyword) = tokens.next() else {
                continue;
            };
            match keyword {
                "v" => mesh
                    .positions
                    .push(obj_triple(tokens, "vertex").map_err(fail)?),
                "vn" => {
                    obj_triple(tokens, "normal").map_err(fail)?;
                    normals += 1;
                }
                "vt" => texcoords += 1,
                "f" => {
                    corners.clear();
                    for token in tokens {
                        corners.push(
                            obj_corner(token, mesh.positions.len(), texcoords, normals)
                                .map_err(fail)?,
                        );
                    }
                    if corners.len() < 3 {
                        return Err(fail(format!(
                            "a face with {} vertices; a face needs at least 3",
                            corners.len()
                        )));
                    }
                    for pair in corners.get(1..).unwrap_or(&[]).windows(2) {
                        mesh.triangles.push([corners[0], pair[0], pair[1]]);
                    }
                }
                _ => {}
            }
        }
        if mesh.triangles.is_empty() {
            return Err(MeshError::NoFaces);
        }
        Ok(mesh)
    }
}

/// The first three numbers of a `v` / `vn` line (a `w` or colours after them are ignored).
fn obj_triple<'a>(
    mut tokens: impl Iterator<Item = &'a str>,
    what: &str,
) -> Result<[f64; 3], String> {
    let mut out = [0.0; 3];
    for slot in &mut out {
        let token = tokens
            .next()
            .ok_or_else(|| format!("a {what} needs three coordinates"))?;
        let value: f64 = token
            .parse()
            .map_err(|_| format!("{token:?} is not a number"))?;
        if !value.is_finite() {
            return Err(format!("a {what} with the non-finite coordinate {token:?}"));
        }
        *slot = value;
    }
    Ok(out)
}

/// One face corner `i`, `i/j`, `i/j/k` or `i//k`: the zero-based position index, after
/// checking every reference it makes.
fn obj_corner(
    token: &str,
    positions: usize,
    texcoords: usize,
    normals: usize,
) -> Result<u32, String> {
    let parts: Vec<&str> = token.split('/').collect();
    if parts.len() > 3 {
        return Err(format!(
            "face corner {token:?} is not one of i, i/j, i/j/k or i//k"
        ));
    }
    let position = obj_index(parts[0], positions, "vertex", token)?;
    for (part, count, what) in [
        (parts.get(1), texcoords, "texture coordinate"),
        (parts.get(2), normals, "normal"),
    ] {
        if let Some(part) = part.filter(|p| !p.is_empty()) {
            obj_index(part, count, what, token)?;
        }
    }
    u32::try_from(position).map_err(|_| format!("vertex index {position} is beyond 2^32"))
}

/// Resolve a 1-based (or negative, relative) OBJ index against the `count` defined so far.
fn obj_index(part: &str, count: usize, what: &str, token: &str) -> Result<usize, String> {
    let index: i64 = part
        .parse()
        .map_err(|_| format!("face corner {token:?}: {part:?} is not an index"))?;
    let resolved = if index > 0 {
        usize::try_from(index - 1).ok().filter(|i| *i < count)
    } else if index < 0 {
        usize::try_from(index.unsigned_abs())
            .ok()
            .and_then(|back| count.checked_sub(back))
    } else {
        None
    };
    resolved.ok_or_else(|| {
        if index == 0 {
            format!("face corner {token:?}: OBJ indices start at 1 (or count back from -1)")
        } else {
            format!(
                "face corner {token:?}: {what} index {index} is out of range: {count} \
                 {what}s are defined above this line (1..={count}, or -{count}..=-1)"
            )
        }
    })
}

// ---------------------------------------------------------------------------------------
// PLY.

#[derive(Clone, Copy, Debug, PartialEq)]
enum PlyFormat {
    Ascii,
    LittleEndian,
    BigEndian,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum PlyScalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyScalar {
    fn parse(name: &str) -> Option<PlyScalar> {
        Some(match name {
            "char" | "int8" => PlyScalar::I8,
            "uchar" | "uint8" => PlyScalar::U8,
            "short" | "int16" => PlyScalar::I16,
            "ushort" | "uint16" => PlyScalar::U16,
            "int" | "int32" => PlyScalar::I32,
            "uint" | "uint32" => PlyScalar::U32,
            "float" | "float32" => PlyScalar::F32,
            "double" | "float64" => PlyScalar::F64,
            _ => return None,
        })
    }

    fn is_integer(self) -> bool {
        !matches!(self, PlyScalar::F32 | PlyScalar::F64)
    }
}

#[derive(Clone, Debug)]
enum PlyProperty {
    Scalar(String, PlyScalar),
    List {
        name: String,
        count: PlyScalar,
        item: PlyScalar,
    },
}

impl PlyProperty {
    fn name(&self) -> &str {
        match self {
            PlyProperty::Scalar(name, _) | PlyProperty::List { name, .. } => name,
        }
    }
}

#[derive(Clone, Debug)]
struct PlyElement {
    name: String,
    count: usize,
    properties: Vec<PlyProperty>,
}

struct PlyHeader {
    format: PlyFormat,
    elements: Vec<PlyElement>,
    /// Where the body starts in the file.
    body: usize,
    /// The header's line count, for the ascii body's line numbers.
    lines: usize,
}

fn parse_ply_header(bytes: &[u8]) -> Result<PlyHeader, MeshError> {
    let mut offset = 0;
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    let mut line = 0;
    loop {
        line += 1;
        let fail = |problem: String| MeshError::PlyHeader { line, problem };
        let rest = bytes.get(offset..).unwrap_or(&[]);
        let Some(end) = rest.iter().position(|b| *b == b'\n') else {
            return Err(fail(
                "the header ends without an `end_header` line: the file is truncated or not PLY"
                    .into(),
            ));
        };
        let text = std::str::from_utf8(&rest[..end])
            .map_err(|_| fail("a header line that is not text: this is not a PLY file".into()))?;
        offset += end + 1;
        let words: Vec<&str> = text.split_whitespace().collect();
        if line == 1 {
            if words != ["ply"] {
                return Err(fail(
                    "the file does not start with `ply`: it is not a PLY file".into(),
                ));
            }
            continue;
        }
        match words.as_slice() {
            ["end_header"] => break,
            [] => {}
            ["comment" | "obj_info", ..] => {}
            ["format", kind, version] => {
                if *version != "1.0" {
                    return Err(fail(format!(
                        "PLY version {version} is not supported; reflectd reads 1.0"
                    )));
                }
                format = Some(match *kind {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::LittleEndian,
                    "binary_big_endian" => PlyFormat::BigEndian,
                    other => {
                        return Err(fail(format!(
                            "format {other:?} is not supported; reflectd reads ascii, \
                             binary_little_endian and binary_big_endian"
                        )));
                    }
                });
            }
            ["element", name, count] => {
                let count: usize = count
                    .parse()
                    .map_err(|_| fail(format!("element {name}: {count:?} is not a count")))?;
                elements.push(PlyElement {
                    name: name.to_string(),
                    count,
                    properties: Vec::new(),
                });
            }
            ["property", "list", count, item, name] => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| fail("a property before any element".into()))?;
                let count = ply_type(count).map_err(&fail)?;
                let item = ply_type(item).map_err(&fail)?;
                if !count.is_integer() {
                    return Err(fail(format!(
                        "list {name}: its count type must be an integer"
                    )));
                }
                element.properties.push(PlyProperty::List {
                    name: name.to_string(),
                    count,
                    item,
                });
            }
            ["property", kind, name] => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| fail("a property before any element".into()))?;
                let kind = ply_type(kind).map_err(&fail)?;
                element
                    .properties
                    .push(PlyProperty::Scalar(name.to_string(), kind));
            }
            _ => return Err(fail(format!("{text:?} is not a PLY header line"))),
        }
    }
    let format = format.ok_or_else(|| MeshError::PlyHeader {
        line,
        problem: "the header has no `format` line".into(),
    })?;
    Ok(PlyHeader {
        format,
        elements,
        body: offset,
        lines: line,
    })
}

fn ply_type(name: &str) -> Result<PlyScalar, String> {
    PlyScalar::parse(name).ok_or_else(|| {
        format!(
            "property type {name:?} is not a PLY type (char, uchar, short, ushort, int, uint, \
             float, double or their int8 … float64 names)"
        )
    })
}

/// The body, read one element instance at a time: `begin` before each, `end` after it.
enum PlyBody<'a> {
    Ascii {
        lines: std::iter::Enumerate<std::str::Lines<'a>>,
        first_line: usize,
        line: usize,
        tokens: std::vec::IntoIter<&'a str>,
    },
    Binary {
        bytes: &'a [u8],
        offset: usize,
        big_endian: bool,
    },
}

impl<'a> PlyBody<'a> {
    fn begin(&mut self) -> Result<(), String> {
        if let PlyBody::Ascii {
            lines,
            first_line,
            line,
            tokens,
        } = self
        {
            loop {
                let (k, text) = lines
                    .next()
                    .ok_or("the ascii body ends early: the file is truncated")?;
                *line = *first_line + k;
                let words: Vec<&'a str> = text.split_whitespace().collect();
                if !words.is_empty() {
                    *tokens = words.into_iter();
                    return Ok(());
                }
            }
        }
        Ok(())
    }

    fn end(&mut self) -> Result<(), String> {
        if let PlyBody::Ascii { line, tokens, .. } = self {
            if let Some(extra) = tokens.next() {
                return Err(format!(
                    "line {line} has more values ({extra:?} on) than the header's properties \
                     declare"
                ));
            }
        }
        Ok(())
    }

    fn value(&mut self, kind: PlyScalar) -> Result<f64, String> {
        match self {
            PlyBody::Ascii { line, tokens, .. } => {
                let token = tokens.next().ok_or_else(|| {
                    format!("line {line} has fewer values than the header declares")
                })?;
                let parsed = if kind.is_integer() {
                    token.parse::<i64>().ok().map(|v| v as f64)
                } else {
                    token.parse::<f64>().ok()
                };
                parsed.ok_or_else(|| format!("line {line}: {token:?} is not a {kind:?} value"))
            }
            PlyBody::Binary {
                bytes,
                offset,
                big_endian,
            } => {
                let (be, data): (bool, &'a [u8]) = (*big_endian, bytes);
                let mut take = |n: usize| -> Result<&'a [u8], String> {
                    let rest: &'a [u8] = data.get(*offset..).unwrap_or(&[]);
                    let chunk = rest.get(..n).ok_or_else(|| {
                        format!(
                            "the binary body ends early (the file is truncated): {} of {n} \
                             bytes left at byte {}",
                            rest.len(),
                            *offset
                        )
                    })?;
                    *offset += n;
                    Ok(chunk)
                };
                Ok(match kind {
                    PlyScalar::I8 => f64::from(i8::from_ne_bytes(array(take(1)?))),
                    PlyScalar::U8 => f64::from(u8::from_ne_bytes(array(take(1)?))),
                    PlyScalar::I16 => {
                        let b = array(take(2)?);
                        f64::from(if be {
                            i16::from_be_bytes(b)
                        } else {
                            i16::from_le_bytes(b)
                        })
                    }
                    PlyScalar::U16 => {
                        let b = array(take(2)?);
                        f64::from(if be {
                            u16::from_be_bytes(b)
                        } else {
                            u16::from_le_bytes(b)
                        })
                    }
                    PlyScalar::I32 => {
                        let b = array(take(4)?);
                        f64::from(if be {
                            i32::from_be_bytes(b)
                        } else {
                            i32::from_le_bytes(b)
                        })
                    }
                    PlyScalar::U32 => {
                        let b = array(take(4)?);
                        f64::from(if be {
                            u32::from_be_bytes(b)
                        } else {
                            u32::from_le_bytes(b)
                        })
                    }
                    PlyScalar::F32 => {
                        let b = array(take(4)?);
                        f64::from(if be {
                            f32::from_be_bytes(b)
                        } else {
                            f32::from_le_bytes(b)
                        })
                    }
                    PlyScalar::F64 => {
                        let b = array(take(8)?);
                        if be {
                            f64::from_be_bytes(b)
                        } else {
                            f64::from_le_bytes(b)
                        }
                    }
                })
            }
        }
    }
}

/// A slice `take` returned, as an array (it has exactly N bytes; a shorter one, which
/// cannot happen, reads as zeros rather than panicking).
fn array<const N: usize>(bytes: &[u8]) -> [u8; N] {
    bytes
        .split_first_chunk::<N>()
        .map(|(head, _)| *head)
        .unwrap_or([0; N])
}

impl Mesh {
    /// Parse a PLY 1.0 file (ascii, binary_little_endian or binary_big_endian): the
    /// `vertex` element's x, y, z (other properties skipped by their types) and the `face`
    /// element's `vertex_indices` (or `vertex_index`) lists, fan-triangulated; other
    /// elements are read past.
    pub fn parse_ply(bytes: &[u8]) -> Result<Mesh, MeshError> {
        let header = parse_ply_header(bytes)?;
        let header_error = |problem: String| MeshError::PlyHeader {
            line: header.lines,
            problem,
        };
        let vertex = header
            .elements
            .iter()
            .find(|e| e.name == "vertex")
            .ok_or_else(|| header_error("the header declares no `element vertex`".into()))?;
        let vertices = vertex.count;
        if u32::try_from(vertices).is_err() {
            return Err(header_error(format!(
                "{vertices} vertices: reflectd indexes at most 2^32"
            )));
        }
        let mut axes = [None; 3];
        for (slot, axis) in axes.iter_mut().zip(["x", "y", "z"]) {
            match vertex.properties.iter().position(|p| p.name() == axis) {
                Some(k) if matches!(vertex.properties[k], PlyProperty::Scalar(..)) => {
                    *slot = Some(k)
                }
                _ => {
                    return Err(header_error(format!(
                        "element vertex has no scalar property {axis}"
                    )));
                }
            }
        }
        let Some(face) = header.elements.iter().find(|e| e.name == "face") else {
            return Err(MeshError::NoFaces);
        };
        let index_list = face
            .properties
            .iter()
            .position(|p| {
                matches!(p, PlyProperty::List { name, .. }
                    if name == "vertex_indices" || name == "vertex_index")
            })
            .ok_or_else(|| {
                header_error(
                    "element face has no list property vertex_indices (or vertex_index)".into(),
                )
            })?;

        let body_bytes = bytes.get(header.body..).unwrap_or(&[]);
        let mut body = match header.format {
            PlyFormat::Ascii => PlyBody::Ascii {
                lines: std::str::from_utf8(body_bytes)
                    .map_err(|_| header_error("the ascii body is not text".into()))?
                    .lines()
                    .enumerate(),
                first_line: header.lines + 1,
                line: header.lines,
                tokens: Vec::new().into_iter(),
            },
            PlyFormat::LittleEndian | PlyFormat::BigEndian => PlyBody::Binary {
                bytes: body_bytes,
                offset: 0,
                big_endian: header.format == PlyFormat::BigEndian,
            },
        };

        let mut mesh = Mesh::default();
        // Every instance takes at least a byte, so the file's size bounds what is reserved.
        let bound = |count: usize| count.min(bytes.len());
        let mut corners: Vec<u32> = Vec::new();
        for element in &header.elements {
            // The first `vertex` and `face` elements are the mesh; any repeats are skipped.
            let is_vertex = std::ptr::eq(element, vertex);
            let is_face = std::ptr::eq(element, face);
            if element.properties.is_empty() {
                // Nothing to read, however large its count claims to be.
                continue;
            }
            if is_vertex {
                mesh.positions.reserve(bound(element.count));
            }
            if is_face {
                mesh.triangles.reserve(bound(element.count));
            }
            for index in 0..element.count {
                let fail = |problem: String| MeshError::Ply {
                    element: element.name.clone(),
                    index,
                    problem,
                };
                body.begin().map_err(fail)?;
                let mut position = [0.0; 3];
                corners.clear();
                for (k, property) in element.properties.iter().enumerate() {
                    match property {
                        PlyProperty::Scalar(_, kind) => {
                            let value = body.value(*kind).map_err(fail)?;
                            if let Some(axis) = axes.iter().position(|a| *a == Some(k)) {
                                if is_vertex {
                                    position[axis] = value;
                                }
                            }
                        }
                        PlyProperty::List { count, item, .. } => {
                            let n = body.value(*count).map_err(fail)?;
                            if n < 0.0 {
                                return Err(fail(format!("a list of {n} items")));
                            }
                            let wanted = is_face && k == index_list;
                            for _ in 0..n as u64 {
                                let value = body.value(*item).map_err(fail)?;
                                if wanted {
                                    corners.push(ply_index(value, vertices).map_err(fail)?);
                                }
                            }
                            if wanted && corners.len() < 3 {
                                return Err(fail(format!(
                                    "a face with {} vertices; a face needs at least 3",
                                    corners.len()
                                )));
                            }
                        }
                    }
                }
                body.end().map_err(fail)?;
                if is_vertex {
                    if position.iter().any(|v| !v.is_finite()) {
                        return Err(fail(format!("a non-finite coordinate {position:?}")));
                    }
                    mesh.positions.push(position);
                }
                if is_face {
                    for pair in corners.get(1..).unwrap_or(&[]).windows(2) {
                        mesh.triangles.push([corners[0], pair[0], pair[1]]);
                    }
                }
            }
        }
        if mesh.triangles.is_empty() {
            return Err(MeshError::NoFaces);
        }
        Ok(mesh)
    }
}

fn ply_index(value: f64, vertices: usize) -> Result<u32, String> {
    if value.fract() == 0.0 && value >= 0.0 && value < vertices as f64 {
        Ok(value as u32)
    } else {
        Err(format!(
            "vertex index {value} is out of range: the file has {vertices} vertices (0..{vertices})"
        ))
    }
}

// ---------------------------------------------------------------------------------------
// Rendering.

impl Mesh {
    /// Check what the renderer relies on: faces, finite positions, indices in range.
    pub fn check(&self) -> Result<(), MeshError> {
        if self.triangles.is_empty() {
            return Err(MeshError::NoFaces);
        }
        if let Some((vertex, p)) = self
            .positions
            .iter()
            .enumerate()
            .find(|(_, p)| p.iter().any(|v| !v.is_finite()))
        {
            return Err(MeshError::NonFiniteVertex {
                vertex,
                position: *p,
            });
        }
        for (triangle, t) in self.triangles.iter().enumerate() {
            if let Some(index) = t.iter().find(|i| **i as usize >= self.positions.len()) {
                return Err(MeshError::IndexOutOfRange {
                    triangle,
                    index: *index,
                    vertices: self.positions.len(),
                });
            }
        }
        Ok(())
    }

    /// Render the mesh's normals from `view` (see [`View`]) by an orthographic z-buffer
    /// over pixel centres, with the top-left fill rule on exact fixed-point edge functions
    /// so adjacent triangles leave no gaps. Normals are smooth: area-weighted vertex
    /// normals interpolated and renormalised, in the camera frame. Where the interpolated
    /// normal turns away from the camera (n_z < 0, only near silhouettes) its z is clamped
    /// to 0, i.e. to the silhouette. Pixels where the nearest triangle is seen from its back
    /// (through a hole of an open mesh) are left invalid: they show the surface's inside;
    /// if such pixels are most of the image the mesh "does not face the camera" (an error).
    pub fn render(&self, view: &View) -> Result<NormalMap, MeshError> {
        view.check()?;
        self.check()?;
        let positions: Vec<DVec3> = self.positions.iter().map(|p| DVec3::from(*p)).collect();
        let corner = |t: &[u32; 3], k: usize| positions[t[k] as usize];

        // Bounding box of the vertices the triangles use.
        let (mut low, mut high) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        for t in &self.triangles {
            for k in 0..3 {
                low = low.min(corner(t, k));
                high = high.max(corner(t, k));
            }
        }
        let diagonal = (high - low).length();
        let centre = 0.5 * (low + high);

        // Area-weighted vertex normals: the cross product's length is twice the area.
        let tiny_area = (1e-12 * diagonal * diagonal).max(f64::MIN_POSITIVE);
        let mut vertex_normals = vec![DVec3::ZERO; positions.len()];
        let mut face_normals = Vec::with_capacity(self.triangles.len());
        let mut any_area = false;
        for t in &self.triangles {
            let [a, b, c] = [corner(t, 0), corner(t, 1), corner(t, 2)];
            let cross = (b - a).cross(c - a);
            let has_area = cross.length() > tiny_area;
            any_area |= has_area;
            face_normals.push(if has_area { cross } else { DVec3::ZERO });
            if has_area {
                for &i in t {
                    vertex_normals[i as usize] += cross;
                }
            }
        }
        if !any_area {
            return Err(MeshError::Degenerate);
        }

        // Project into the camera frame and fit the projected box into the image.
        let [right, up, toward] = view.axes();
        let camera: Vec<DVec3> = positions
            .iter()
            .map(|p| {
                let d = *p - centre;
                DVec3::new(d.dot(right), d.dot(up), d.dot(toward))
            })
            .collect();
        let (mut pmin, mut pmax) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for t in &self.triangles {
            for &i in t {
                let c = camera[i as usize];
                for (axis, v) in [c.x, c.y].into_iter().enumerate() {
                    pmin[axis] = pmin[axis].min(v);
                    pmax[axis] = pmax[axis].max(v);
                }
            }
        }
        let (width, height) = (view.width as usize, view.height as usize);
        let usable = [
            f64::from(view.width) * (1.0 - 2.0 * view.margin),
            f64::from(view.height) * (1.0 - 2.0 * view.margin),
        ];
        let tiny_extent = 1e-9 * diagonal;
        let scale = (0..2)
            .filter(|&axis| pmax[axis] - pmin[axis] > tiny_extent)
            .map(|axis| usable[axis] / (pmax[axis] - pmin[axis]))
            .fold(f64::INFINITY, f64::min);
        let nothing = MeshError::NothingInView {
            width: view.width,
            height: view.height,
        };
        if !scale.is_finite() {
            return Err(nothing);
        }
        let middle = [0.5 * (pmin[0] + pmax[0]), 0.5 * (pmin[1] + pmax[1])];
        let unit = f64::from(1u32 << SUBPIXEL_BITS);
        // Screen coordinates (x right, y down, in 1/256 pixel).
        let screen: Vec<[i64; 2]> = camera
            .iter()
            .map(|c| {
                let sx = 0.5 * f64::from(view.width) + scale * (c.x - middle[0]);
                let sy = 0.5 * f64::from(view.height) - scale * (c.y - middle[1]);
                [(sx * unit).round() as i64, (sy * unit).round() as i64]
            })
            .collect();

        // Z-buffer: depth toward the camera (larger is nearer), and the winning triangle.
        let mut depth = vec![f64::NEG_INFINITY; width * height];
        let mut winner = vec![usize::MAX; width * height];
        let mut front = Vec::with_capacity(self.triangles.len());
        for (t_index, t) in self.triangles.iter().enumerate() {
            let raster = Raster::new(t, &screen);
            // Camera y up is screen y down: a counter-clockwise (front) face has a negative
            // screen area.
            front.push(raster.as_ref().is_some_and(|r| r.front));
            let Some(raster) = raster else { continue };
            let (columns, rows) = raster.pixels(width, height);
            let z = raster.order.map(|k| camera[t[k] as usize].z);
            for j in rows {
                for i in columns.clone() {
                    let Some(w) = raster.weights(i, j) else {
                        continue;
                    };
                    let d = (w[0] * z[0] + w[1] * z[1] + w[2] * z[2]) / raster.area;
                    let pixel = j * width + i;
                    if d > depth[pixel] {
                        depth[pixel] = d;
                        winner[pixel] = t_index;
                    }
                }
            }
        }

        // Resolve: interpolate the winners' normals in the camera frame.
        let to_camera = |n: DVec3| DVec3::new(n.dot(right), n.dot(up), n.dot(toward));
        let mut normals = vec![[0.0f32; 3]; width * height];
        let mut valid = vec![false; width * height];
        let (mut visible, mut away) = (0usize, 0usize);
        for (pixel, &t_index) in winner.iter().enumerate() {
            let Some(t) = self.triangles.get(t_index) else {
                continue;
            };
            visible += 1;
            if !front.get(t_index).copied().unwrap_or(false) {
                away += 1;
                continue;
            }
            let Some(raster) = Raster::new(t, &screen) else {
                continue;
            };
            let Some(w) = raster.weights(pixel % width, pixel / width) else {
                continue;
            };
            let geometric = to_camera(face_normals[t_index]).normalize_or_zero();
            let mut n = DVec3::ZERO;
            for (weight, k) in w.iter().zip(raster.order) {
                n += *weight * vertex_normals[t[k] as usize].normalize_or_zero();
            }
            let mut n = to_camera(n).normalize_or(geometric);
            if n.z < 0.0 {
                n = DVec3::new(n.x, n.y, 0.0).normalize_or(geometric);
            }
            normals[pixel] = [n.x as f32, n.y as f32, n.z as f32];
            valid[pixel] = true;
        }
        if visible == 0 {
            return Err(nothing);
        }
        if away * 2 > visible {
            return Err(MeshError::FacesAway { away, visible });
        }
        Ok(NormalMap {
            width: view.width,
            height: view.height,
            normals,
            valid,
        })
    }
}

/// One triangle set up for rasterising: its corners reordered so the screen area is
/// positive, with exact integer edge functions.
struct Raster {
    /// Which of the triangle's corners is at each raster corner.
    order: [usize; 3],
    corners: [[i64; 2]; 3],
    area: f64,
    front: bool,
}

impl Raster {
    fn new(t: &[u32; 3], screen: &[[i64; 2]]) -> Option<Raster> {
        let at = |k: usize| screen.get(t[k] as usize).copied();
        let (a, b, c) = (at(0)?, at(1)?, at(2)?);
        let area = edge(a, b, c);
        if area == 0 {
            return None;
        }
        let front = area < 0;
        let (order, corners) = if front {
            ([0, 2, 1], [a, c, b])
        } else {
            ([0, 1, 2], [a, b, c])
        };
        Some(Raster {
            order,
            corners,
            area: area.unsigned_abs() as f64,
            front,
        })
    }

    /// The pixel columns and rows whose centres may fall inside.
    fn pixels(
        &self,
        width: usize,
        height: usize,
    ) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let span = |axis: usize, size: usize| {
            let low = self.corners.iter().map(|c| c[axis]).min().unwrap_or(0);
            let high = self.corners.iter().map(|c| c[axis]).max().unwrap_or(-1);
            let half = 1i64 << (SUBPIXEL_BITS - 1);
            // First centre at or after `low`, last at or before `high`.
            let first = -(-(low - half)).div_euclid(1 << SUBPIXEL_BITS);
            let last = (high - half).div_euclid(1 << SUBPIXEL_BITS);
            let first = first.clamp(0, size as i64) as usize;
            let end = (last + 1).clamp(0, size as i64) as usize;
            first..end.max(first)
        };
        (span(0, width), span(1, height))
    }

    /// The (unnormalised) barycentric weights of pixel (i, j)'s centre, if it is inside
    /// under the top-left rule.
    fn weights(&self, i: usize, j: usize) -> Option<[f64; 3]> {
        let half = 1i64 << (SUBPIXEL_BITS - 1);
        let p = [
            ((i as i64) << SUBPIXEL_BITS) + half,
            ((j as i64) << SUBPIXEL_BITS) + half,
        ];
        let [a, b, c] = self.corners;
        let mut w = [0.0; 3];
        for (slot, (from, to)) in w.iter_mut().zip([(b, c), (c, a), (a, b)]) {
            let e = edge(from, to, p);
            if e < 0 || (e == 0 && !top_left(from, to)) {
                return None;
            }
            *slot = e as f64;
        }
        Some(w)
    }
}

/// Twice the signed area of (a, b, p) in screen coordinates (y down): positive when p is
/// on the interior side of a → b for a triangle of positive area.
fn edge(a: [i64; 2], b: [i64; 2], p: [i64; 2]) -> i64 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

/// Whether a → b is a top edge (horizontal, interior below) or a left edge (interior to
/// its right) of a positive-area triangle: centres exactly on those edges are inside, so
/// a centre on an edge two triangles share is drawn once.
fn top_left(a: [i64; 2], b: [i64; 2]) -> bool {
    (a[1] == b[1] && b[0] > a[0]) || b[1] < a[1]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A UV sphere of radius `radius` about `centre`, outward-facing (counter-clockwise seen
    /// from outside). `rings` even puts vertices on the equator at ±x, so the front view's
    /// projected box is the sphere's.
    fn uv_sphere(rings: u32, segments: u32, radius: f64, centre: [f64; 3]) -> Mesh {
        let c = DVec3::from(centre);
        let mut positions = vec![(c + DVec3::Y * radius).to_array()];
        for ring in 1..rings {
            let theta = std::f64::consts::PI * f64::from(ring) / f64::from(rings);
            for s in 0..segments {
                let phi = std::f64::consts::TAU * f64::from(s) / f64::from(segments);
                let d = DVec3::new(
                    theta.sin() * phi.cos(),
                    theta.cos(),
                    theta.sin() * phi.sin(),
                );
                positions.push((c + d * radius).to_array());
            }
        }
        positions.push((c - DVec3::Y * radius).to_array());
        let south = positions.len() as u32 - 1;
        let at = |ring: u32, s: u32| 1 + (ring - 1) * segments + s % segments;
        let mut triangles = Vec::new();
        for s in 0..segments {
            triangles.push([0, at(1, s), at(1, s + 1)]);
            triangles.push([south, at(rings - 1, s + 1), at(rings - 1, s)]);
            for ring in 1..rings - 1 {
                let (a, b) = (at(ring, s), at(ring, s + 1));
                let (d, e) = (at(ring + 1, s), at(ring + 1, s + 1));
                triangles.push([a, d, e]);
                triangles.push([a, e, b]);
            }
        }
        // Orient every triangle outward, whatever the parametrisation's handedness.
        for t in &mut triangles {
            let [a, b, d] = t.map(|i| DVec3::from(positions[i as usize]));
            if (b - a).cross(d - a).dot((a + b + d) / 3.0 - c) < 0.0 {
                t.swap(1, 2);
            }
        }
        Mesh {
            positions,
            triangles,
        }
    }

    fn obj_text(mesh: &Mesh) -> String {
        let mut text = String::from("# a test sphere\nmtllib sphere.mtl\no sphere\ng body\ns 1\n");
        for p in &mesh.positions {
            text += &format!("v {} {} {}\n", p[0], p[1], p[2]);
        }
        text += "usemtl skin\n";
        for t in &mesh.triangles {
            text += &format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
        }
        text
    }

    /// An ascii PLY with extra vertex properties and an extra element to skip.
    fn ply_ascii(mesh: &Mesh) -> Vec<u8> {
        let mut text = format!(
            "ply\nformat ascii 1.0\ncomment made by a test\nelement vertex {}\n\
             property float confidence\nproperty double x\nproperty double y\n\
             property double z\nproperty uchar red\nelement face {}\n\
             property list uchar int vertex_indices\nelement edge 1\nproperty int vertex1\n\
             property int vertex2\nend_header\n",
            mesh.positions.len(),
            mesh.triangles.len()
        );
        for p in &mesh.positions {
            text += &format!("0.5 {} {} {} 200\n", p[0], p[1], p[2]);
        }
        for t in &mesh.triangles {
            text += &format!("3 {} {} {}\n", t[0], t[1], t[2]);
        }
        text += "0 1\n";
        text.into_bytes()
    }

    /// A binary PLY: float x y z among a uchar and a double, uint-counted texture lists
    /// beside uchar-counted int indices, and a trailing element.
    fn ply_binary(mesh: &Mesh, big_endian: bool) -> Vec<u8> {
        let format = if big_endian {
            "binary_big_endian"
        } else {
            "binary_little_endian"
        };
        let mut bytes = format!(
            "ply\r\nformat {format} 1.0\r\nelement vertex {}\r\nproperty uchar flags\r\n\
             property float x\r\nproperty float y\r\nproperty float z\r\n\
             property double quality\r\nelement face {}\r\n\
             property list uint float texcoord\r\nproperty list uchar int vertex_index\r\n\
             element material 1\r\nproperty ushort id\r\nend_header\r\n",
            mesh.positions.len(),
            mesh.triangles.len()
        )
        .into_bytes();
        let put = |b: &mut Vec<u8>, le: &[u8], be: &[u8]| {
            b.extend_from_slice(if big_endian { be } else { le })
        };
        for p in &mesh.positions {
            bytes.push(7);
            for v in p {
                let v = *v as f32;
                put(&mut bytes, &v.to_le_bytes(), &v.to_be_bytes());
            }
            put(&mut bytes, &0.25f64.to_le_bytes(), &0.25f64.to_be_bytes());
        }
        for t in &mesh.triangles {
            put(&mut bytes, &2u32.to_le_bytes(), &2u32.to_be_bytes());
            for v in [0.5f32, 0.75] {
                put(&mut bytes, &v.to_le_bytes(), &v.to_be_bytes());
            }
            bytes.push(3);
            for i in t {
                let i = *i as i32;
                put(&mut bytes, &i.to_le_bytes(), &i.to_be_bytes());
            }
        }
        put(&mut bytes, &9u16.to_le_bytes(), &9u16.to_be_bytes());
        bytes
    }

    fn angle_deg(a: [f32; 3], b: [f32; 3]) -> f64 {
        let (a, b) = (DVec3::from(a.map(f64::from)), DVec3::from(b.map(f64::from)));
        a.normalize()
            .dot(b.normalize())
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }

    fn assert_matches_the_analytic_sphere(map: &NormalMap) {
        assert_eq!((map.width, map.height), (150, 150));
        let covered = map.valid.iter().filter(|v| **v).count() as f64 / (150.0 * 150.0);
        assert!(
            (covered / std::f64::consts::FRAC_PI_4 - 1.0).abs() < 0.01,
            "covers {covered}"
        );
        let sphere = NormalMap::sphere(150);
        let (mut sum, mut count) = (0.0, 0);
        for k in 0..map.pixel_count() {
            if map.valid[k] && sphere.valid[k] {
                sum += angle_deg(map.normals[k], sphere.normals[k]);
                count += 1;
            }
            if !map.valid[k] {
                assert_eq!(map.normals[k], [0.0; 3]);
            }
        }
        let mean = sum / count as f64;
        assert!(mean < 1.0, "mean angle {mean}°");
    }

    fn sphere_view() -> View {
        View {
            margin: 0.0,
            ..View::front(150, 150)
        }
    }

    #[test]
    fn a_sphere_from_obj_and_ply_renders_as_the_analytic_sphere() {
        let mesh = uv_sphere(40, 80, 2.0, [1.0, -3.0, 0.5]);
        let dir = tempfile::tempdir().unwrap();
        let files = [
            ("sphere.obj", obj_text(&mesh).into_bytes()),
            ("sphere.ply", ply_ascii(&mesh)),
            ("sphere_le.PLY", ply_binary(&mesh, false)),
            ("sphere_be.ply", ply_binary(&mesh, true)),
        ];
        for (name, bytes) in files {
            let path = dir.path().join(name);
            std::fs::write(&path, bytes).unwrap();
            let read = read_mesh(&path).unwrap();
            assert_eq!(read.triangles, mesh.triangles, "{name}");
            assert_eq!(read.positions.len(), mesh.positions.len(), "{name}");
            let map = read_target(&path, &sphere_view()).unwrap();
            assert_matches_the_analytic_sphere(&map);
        }
    }

    #[test]
    fn a_sphere_keeps_its_aspect_and_margin_in_a_wide_image() {
        let mesh = uv_sphere(20, 40, 1.0, [0.0; 3]);
        let view = View {
            width: 200,
            height: 100,
            margin: 0.1,
            ..View::default()
        };
        let map = mesh.render(&view).unwrap();
        // 80 pixels across, centred: columns 60..140, rows 10..90.
        let columns: Vec<usize> = (0..200)
            .filter(|i| (0..100).any(|j| map.valid[j * 200 + i]))
            .collect();
        let rows: Vec<usize> = (0..100)
            .filter(|j| (0..200).any(|i| map.valid[j * 200 + i]))
            .collect();
        assert_eq!((columns[0], *columns.last().unwrap()), (60, 139));
        assert_eq!((rows[0], *rows.last().unwrap()), (10, 89));
    }

    /// A unit square through the origin with normal `normal`, counter-clockwise about it.
    fn square(normal: DVec3) -> Mesh {
        let n = normal.normalize();
        let e1 = n.any_orthonormal_vector();
        let e2 = n.cross(e1);
        let corners = [-e1 - e2, e1 - e2, e1 + e2, -e1 + e2];
        Mesh {
            positions: corners.iter().map(|c| c.to_array()).collect(),
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    fn only_normal(map: &NormalMap) -> DVec3 {
        let valid: Vec<DVec3> = (0..map.pixel_count())
            .filter(|k| map.valid[*k])
            .map(|k| DVec3::from(map.normals[k].map(f64::from)))
            .collect();
        assert!(!valid.is_empty());
        let first = valid[0];
        assert!(valid.iter().all(|n| (*n - first).length() < 1e-5));
        first
    }

    #[test]
    fn a_tilted_plane_seen_from_the_side_has_its_normal_in_the_camera_frame() {
        let plane = square(DVec3::new(1.0, 0.0, 1.0));
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let from = |azimuth_deg: f64, elevation_deg: f64| View {
            azimuth_deg,
            elevation_deg,
            ..View::front(60, 60)
        };
        // From +z: the normal leans right; from +x, +z is to the image's left.
        let front = only_normal(&plane.render(&from(0.0, 0.0)).unwrap());
        assert!((front - DVec3::new(h, 0.0, h)).length() < 1e-5, "{front}");
        let side = only_normal(&plane.render(&from(90.0, 0.0)).unwrap());
        assert!((side - DVec3::new(-h, 0.0, h)).length() < 1e-5, "{side}");
        // Head-on from its normal's direction.
        let head_on = only_normal(&plane.render(&from(45.0, 0.0)).unwrap());
        assert!((head_on - DVec3::Z).length() < 1e-5, "{head_on}");

        // A floor seen from 45° up: its normal points up the image and toward the camera.
        let floor = square(DVec3::Y);
        let tilted = only_normal(&floor.render(&from(0.0, 45.0)).unwrap());
        assert!((tilted - DVec3::new(0.0, h, h)).length() < 1e-5, "{tilted}");
        let above = only_normal(&floor.render(&from(30.0, 90.0)).unwrap());
        assert!((above - DVec3::Z).length() < 1e-5, "{above}");
    }

    /// A cube of side 2 with its own vertices per face, so smooth normals are the faces'.
    fn cube() -> Mesh {
        let mut mesh = Mesh::default();
        for axis in 0..3 {
            // The face's in-plane axes, cyclic so that u × v is +axis.
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            for sign in [1.0, -1.0] {
                let base = mesh.positions.len() as u32;
                for (a, b) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                    let mut p = [0.0; 3];
                    (p[axis], p[u], p[v]) = (sign, a, b);
                    mesh.positions.push(p);
                }
                let (first, second) = if sign > 0.0 {
                    ([0, 1, 2], [0, 2, 3])
                } else {
                    ([0, 2, 1], [0, 3, 2])
                };
                mesh.triangles.push(first.map(|i| i + base));
                mesh.triangles.push(second.map(|i| i + base));
            }
        }
        mesh
    }

    #[test]
    fn a_cube_from_azimuth_90_shows_its_plus_x_face_head_on() {
        let cube = cube();
        let view = View {
            azimuth_deg: 90.0,
            ..View::front(50, 50)
        };
        let map = cube.render(&view).unwrap();
        assert!((only_normal(&map) - DVec3::Z).length() < 1e-5);
        // The face fills the image less the margin: 45x45 pixels.
        assert_eq!(map.valid.iter().filter(|v| **v).count(), 45 * 45);

        // From 45° the right half of the image is the +x face, the left half +z.
        let map = cube
            .render(&View {
                azimuth_deg: 45.0,
                ..View::front(50, 50)
            })
            .unwrap();
        let h = std::f64::consts::FRAC_1_SQRT_2 as f32;
        let (left, right) = (map.normals[25 * 50 + 10], map.normals[25 * 50 + 40]);
        assert!(angle_deg(right, [h, 0.0, h]) < 1e-3, "{right:?}");
        assert!(angle_deg(left, [-h, 0.0, h]) < 1e-3, "{left:?}");
    }

    #[test]
    fn adjacent_triangles_cover_every_pixel_centre_exactly_once() {
        // A 32x32-pixel square split into jittered quads of two triangles each, with
        // vertices and edges through pixel centres: the top-left rule must draw each
        // centre once, however the shared edges fall.
        let (cells, step) = (8i64, 4 * 256);
        let mut seed = 12345u64;
        let mut jitter = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            [-256, -128, 0, 64, 128, 300][(seed >> 33) as usize % 6]
        };
        let mut screen = Vec::new();
        for j in 0..=cells {
            for i in 0..=cells {
                let inner = |k: i64| k > 0 && k < cells;
                let dx = if inner(i) { jitter() } else { 0 };
                let dy = if inner(j) { jitter() } else { 0 };
                screen.push([i * step + dx, j * step + dy]);
            }
        }
        let at = |i: i64, j: i64| (j * (cells + 1) + i) as u32;
        let mut triangles = Vec::new();
        for j in 0..cells {
            for i in 0..cells {
                let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
                // Alternate the diagonal, and mix both orientations.
                if (i + j) % 2 == 0 {
                    triangles.push([a, b, c]);
                    triangles.push([a, d, c]);
                } else {
                    triangles.push([a, b, d]);
                    triangles.push([b, c, d]);
                }
            }
        }
        let mut coverage = vec![0u32; 32 * 32];
        for t in &triangles {
            let raster = Raster::new(t, &screen).unwrap();
            let (columns, rows) = raster.pixels(32, 32);
            for j in rows {
                for i in columns.clone() {
                    if raster.weights(i, j).is_some() {
                        coverage[j * 32 + i] += 1;
                    }
                }
            }
        }
        for (k, c) in coverage.iter().enumerate() {
            assert_eq!(*c, 1, "pixel ({}, {})", k % 32, k / 32);
        }
    }

    #[test]
    fn reversed_winding_does_not_face_the_camera() {
        let mut mesh = uv_sphere(16, 32, 1.0, [0.0; 3]);
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
        let err = mesh.render(&View::default()).unwrap_err();
        assert!(matches!(err, MeshError::FacesAway { away, visible } if away == visible));
        let message = err.to_string();
        assert!(message.contains("does not face the camera") && message.contains("winding"));

        // A plane seen from behind is the same error; from its front it renders.
        let plane = square(DVec3::Z);
        let behind = View {
            azimuth_deg: 180.0,
            ..View::default()
        };
        assert!(matches!(
            plane.render(&behind),
            Err(MeshError::FacesAway { .. })
        ));
        assert!(plane.render(&View::default()).is_ok());
    }

    #[test]
    fn bad_views_and_degenerate_meshes_are_refused() {
        let plane = square(DVec3::Z);
        for (width, height) in [(0, 10), (10, 0), (MAX_IMAGE_SIDE + 1, 10)] {
            let view = View::front(width, height);
            assert_eq!(
                plane.render(&view),
                Err(MeshError::ImageSize { width, height })
            );
        }
        let view = View {
            margin: 0.5,
            ..View::default()
        };
        assert!(matches!(plane.render(&view), Err(MeshError::View { .. })));
        let view = View {
            azimuth_deg: f64::NAN,
            ..View::default()
        };
        assert!(matches!(plane.render(&view), Err(MeshError::View { .. })));
        // Edge-on, nothing covers a pixel centre.
        let edge_on = View {
            azimuth_deg: 90.0,
            ..View::default()
        };
        assert!(matches!(
            plane.render(&edge_on),
            Err(MeshError::NothingInView { .. })
        ));
        let line = Mesh {
            positions: vec![[0.0; 3], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]],
            triangles: vec![[0, 1, 2]],
        };
        assert_eq!(line.render(&View::default()), Err(MeshError::Degenerate));
        let out_of_range = Mesh {
            positions: vec![[0.0; 3]; 3],
            triangles: vec![[0, 1, 3]],
        };
        assert!(matches!(
            out_of_range.render(&View::default()),
            Err(MeshError::IndexOutOfRange { index: 3, .. })
        ));
        let not_finite = Mesh {
            positions: vec![[0.0; 3], [f64::INFINITY, 0.0, 0.0], [0.0, 1.0, 0.0]],
            triangles: vec![[0, 1, 2]],
        };
        assert!(matches!(
            not_finite.render(&View::default()),
            Err(MeshError::NonFiniteVertex { vertex: 1, .. })
        ));
    }

    #[test]
    fn obj_face_forms_and_relative_indices_parse() {
        let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0 1.0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
                    vn 0 0 1\n# comment\nf 1/1/1 2/2/1 3/3/1 4/4/1 # a quad\n\
                    f -4//-1 -3//-1 -2//-1\nf 1/1 3/3 4/4\n  \nl 1 2\n";
        let mesh = Mesh::parse_obj(text).unwrap();
        assert_eq!(
            mesh.triangles,
            vec![[0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 3]]
        );
        assert_eq!(mesh.positions[3], [0.0, 1.0, 0.0]);
    }

    fn obj_problem(text: &str) -> (usize, String) {
        match Mesh::parse_obj(text) {
            Err(MeshError::Obj { line, problem }) => (line, problem),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn malformed_obj_files_say_what_and_where() {
        let quad = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n";
        let (line, problem) = obj_problem(&format!("{quad}f 1 2 9\n"));
        assert_eq!(line, 5);
        assert!(
            problem.contains("out of range") && problem.contains('9'),
            "{problem}"
        );
        let err = Mesh::parse_obj(&format!("{quad}f 1 2 9\n")).unwrap_err();
        assert!(err.to_string().starts_with("OBJ line 5:"), "{err}");

        let (line, problem) = obj_problem(&format!("{quad}f 1 2 3\nf 1 2\n"));
        assert_eq!(line, 6);
        assert!(problem.contains("2 vertices"), "{problem}");
        let (_, problem) = obj_problem(&format!("{quad}f 0 1 2\n"));
        assert!(problem.contains("start at 1"), "{problem}");
        let (_, problem) = obj_problem(&format!("{quad}f -5 1 2\n"));
        assert!(problem.contains("out of range"), "{problem}");
        let (_, problem) = obj_problem(&format!("{quad}f 1/1 2/1 3/1\n"));
        assert!(problem.contains("texture coordinate"), "{problem}");
        let (_, problem) = obj_problem(&format!("{quad}f 1/a 2 3\n"));
        assert!(problem.contains("not an index"), "{problem}");
        let (line, problem) = obj_problem("v 0 0 0\nv 1 nan 0\n");
        assert_eq!(line, 2);
        assert!(problem.contains("non-finite"), "{problem}");
        let (_, problem) = obj_problem("v 0 0\n");
        assert!(problem.contains("three coordinates"), "{problem}");
        assert_eq!(Mesh::parse_obj(quad), Err(MeshError::NoFaces));
        assert_eq!(Mesh::parse_obj(""), Err(MeshError::NoFaces));
    }

    fn ply_problem(bytes: &[u8]) -> (String, usize, String) {
        match Mesh::parse_ply(bytes) {
            Err(MeshError::Ply {
                element,
                index,
                problem,
            }) => (element, index, problem),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn malformed_ply_files_say_what_and_where() {
        let mesh = uv_sphere(4, 6, 1.0, [0.0; 3]);
        let whole = ply_binary(&mesh, false);
        // Cut inside the faces: the last full face is whole, the next is not.
        let (element, index, problem) = ply_problem(&whole[..whole.len() - 9]);
        assert_eq!(element, "face");
        assert_eq!(index, mesh.triangles.len() - 1);
        assert!(problem.contains("truncated"), "{problem}");
        let (element, _, problem) = ply_problem(&whole[..whole.len() - 1]);
        assert_eq!(element, "material");
        assert!(problem.contains("truncated"), "{problem}");
        let err = Mesh::parse_ply(&whole[..whole.len() - 9]).unwrap_err();
        assert!(err.to_string().starts_with("PLY element face"), "{err}");

        let ascii = |faces: &str| {
            format!(
                "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
                 property float z\nelement face 2\nproperty list uchar uint vertex_indices\n\
                 end_header\n0 0 0\n1 0 0\n0 1 0\n{faces}"
            )
            .into_bytes()
        };
        assert_eq!(
            Mesh::parse_ply(&ascii("3 0 1 2\n4 0 1 2 0\n"))
                .unwrap()
                .triangles
                .len(),
            3
        );
        let (element, index, problem) = ply_problem(&ascii("3 0 1 2\n2 0 1\n"));
        assert_eq!((element.as_str(), index), ("face", 1));
        assert!(problem.contains("2 vertices"), "{problem}");
        let (_, index, problem) = ply_problem(&ascii("3 0 1 3\n3 0 1 2\n"));
        assert_eq!(index, 0);
        assert!(
            problem.contains("out of range") && problem.contains('3'),
            "{problem}"
        );
        let (_, _, problem) = ply_problem(&ascii("3 0 1 2\n"));
        assert!(problem.contains("ends early"), "{problem}");
        let (_, _, problem) = ply_problem(&ascii("3 0 1 2\n3 0 1 2 7\n"));
        assert!(problem.contains("more values"), "{problem}");
        let nan = String::from_utf8(ascii("3 0 1 2\n3 0 1 2\n"))
            .unwrap()
            .replace("1 0 0\n", "1 nan 0\n");
        let (element, index, problem) = ply_problem(nan.as_bytes());
        assert_eq!((element.as_str(), index), ("vertex", 1));
        assert!(problem.contains("non-finite"), "{problem}");

        // An element without properties is read past whatever its count, and a second
        // `face` element is skipped, not mistaken for the first.
        let extra = String::from_utf8(ascii("3 0 1 2\n3 2 1 0\n2 7 8\n"))
            .unwrap()
            .replace(
                "end_header",
                "element nothing 18446744073709551615\nelement face 1\n\
                 property list uchar uint other\nend_header",
            );
        assert_eq!(
            Mesh::parse_ply(extra.as_bytes()).unwrap().triangles.len(),
            2
        );

        let header_problem = |bytes: &[u8]| match Mesh::parse_ply(bytes) {
            Err(MeshError::PlyHeader { problem, .. }) => problem,
            other => panic!("{other:?}"),
        };
        let text = String::from_utf8(ascii("")).unwrap();
        assert!(
            header_problem(text.replace("ascii 1.0", "ascii 2.0").as_bytes()).contains("version")
        );
        assert!(
            header_problem(text.replace("ascii", "binary_middle_endian").as_bytes())
                .contains("not supported")
        );
        assert!(header_problem(text.replace("uint", "quad").as_bytes()).contains("not a PLY type"));
        assert!(
            header_problem(text.replace("property float z\n", "").as_bytes())
                .contains("property z")
        );
        assert!(header_problem(b"solid stl\n").contains("not a PLY file"));
        assert!(header_problem(b"ply\nformat ascii 1.0\n").contains("end_header"));
        let no_faces = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n\
                        property float y\nproperty float z\nend_header\n0 0 0\n";
        assert_eq!(
            Mesh::parse_ply(no_faces.as_bytes()),
            Err(MeshError::NoFaces)
        );
    }

    #[test]
    fn unknown_extensions_say_what_is_read() {
        let err = render_mesh_file(Path::new("rabbit.stl"), &View::default()).unwrap_err();
        assert!(matches!(err, TargetError::UnknownExtension { .. }));
        assert!(err.to_string().contains(".obj or .ply"), "{err}");
        let err = read_target(Path::new("rabbit"), &View::default()).unwrap_err();
        let message = err.to_string();
        assert!(
            message.contains(".exr") && message.contains(".obj"),
            "{message}"
        );
        let err = read_target(Path::new("/nonexistent/rabbit.OBJ"), &View::default()).unwrap_err();
        assert!(matches!(err, TargetError::Read { .. }), "{err}");
    }

    #[test]
    fn an_exr_normal_map_round_trips_and_another_convention_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let sphere = NormalMap::sphere(40);
        let path = dir.path().join("normal.exr");
        exr_io::write(&path, &sphere.to_image()).unwrap();
        let back = read_target(&path, &View::front(1, 1)).unwrap();
        assert_eq!((back.width, back.height), (40, 40));
        assert_eq!(back.valid, sphere.valid);
        for (a, b) in back.normals.iter().zip(&sphere.normals) {
            assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6));
        }

        // z away from the camera.
        let mut flipped = sphere.to_image();
        flipped.data.chunks_exact_mut(3).for_each(|p| p[2] = -p[2]);
        exr_io::write(&path, &flipped).unwrap();
        let err = read_normal_map(&path).unwrap_err();
        assert!(matches!(
            err,
            TargetError::NormalMap {
                error: NormalMapError::ZAway { .. },
                ..
            }
        ));
        assert!(err.to_string().contains("z away from the camera"), "{err}");

        // A pixel far from unit length, and a NaN, are named.
        let mut colours = sphere.to_image();
        let k = 20 * 40 + 21;
        colours.data[k * 3..k * 3 + 3].copy_from_slice(&[0.5, 0.5, 0.5]);
        assert!(matches!(
            normal_map_from_image(&colours),
            Err(NormalMapError::NotUnit { x: 21, y: 20, .. })
        ));
        colours.data[3] = f32::NAN;
        exr_io::write(&path, &colours).unwrap();
        let err = read_normal_map(&path).unwrap_err();
        assert!(err.to_string().contains("pixel (1, 0)"), "{err}");
        assert_eq!(
            normal_map_from_image(&Image::new(4, 4, 3)),
            Err(NormalMapError::Empty)
        );
        assert!(matches!(
            normal_map_from_image(&Image::new(4, 4, 1)),
            Err(NormalMapError::Shape { .. })
        ));
    }
}
