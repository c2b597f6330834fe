//! The light files archives come with: RTIBuilder/relight `.lp` and relight `.dome`.
//!
//! `.lp`: the first line is the image count, then one `filename x y z` line per image
//! (the last three fields are numbers; a filename may hold spaces). The direction is in
//! RTIBuilder's frame: x to the image's right, y up the image, z toward the camera, which
//! is reflectd's world frame (DESIGN.md, "Frames and units") axis for axis, so the vector
//! is taken as is, normalised.
//!
//! `.dome` (relight's JSON, `Dome::toJson`): `lightConfiguration` ("directional",
//! "spherical" or "lights3d"), `directions`, `positionsSphere` and `positions3d` as
//! arrays of `{x, y, z}` (origin at the image centre, z up, the same axes as `.lp`;
//! positions in millimetres, or centimetres in older files: only their ratio to
//! `imageWidth` matters), `imageWidth`, and `ledAdjust`, one `{r, g, b}` per light that
//! multiplies the pixel values (each light's intensity and white balance). A `.dome`
//! names no images: they are the folder's image files sorted by name, as relight pairs
//! them.

use std::path::{Path, PathBuf};

use glam::DVec3;
use reflectd_core::store::manifest::LightSpec;
use serde::Deserialize;

use super::ImportError;

/// One image and the light it was taken under.
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    pub image: PathBuf,
    pub light: LightSpec,
    /// Multiplies the decoded linear RGB (a `.dome`'s `ledAdjust`; 1 for `.lp`).
    pub gain: [f64; 3],
}

/// A light file read: its entries and, for `.dome`, the imaged width in metres where the
/// lights are positions.
#[derive(Clone, Debug)]
pub struct Lights {
    pub entries: Vec<Entry>,
    pub image_width_m: Option<f64>,
}

/// The extensions taken for frames.
pub const IMAGE_EXTENSIONS: [&str; 5] = ["jpg", "jpeg", "png", "tif", "tiff"];

pub fn read_lp(path: &Path) -> Result<Lights, ImportError> {
    let text = read_text(path)?;
    let dir = path.parent().unwrap_or(Path::new("."));
    // A byte-order mark from a Windows editor is not part of the count.
    let mut lines = text
        .trim_start_matches('\u{feff}')
        .lines()
        .enumerate()
        .map(|(k, l)| (k + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let Some((_, first)) = lines.next() else {
        return Err(ImportError::Empty {
            path: path.to_owned(),
        });
    };
    let declared: usize = match first.parse() {
        Ok(n) if n > 0 => n,
        _ => {
            return Err(ImportError::BadLine {
                path: path.to_owned(),
                line: 1,
                text: first.to_string(),
                problem: "the first line must be the image count, a positive whole number".into(),
            });
        }
    };
    let rest: Vec<(usize, &str)> = lines.collect();
    if rest.len() != declared {
        return Err(ImportError::CountMismatch {
            path: path.to_owned(),
            declared,
            found: rest.len(),
            what: "lines after the count".into(),
        });
    }
    let mut entries = Vec::with_capacity(declared);
    for (line, text) in rest {
        let bad = |problem: String| ImportError::BadLine {
            path: path.to_owned(),
            line,
            text: text.to_string(),
            problem,
        };
        let fields: Vec<&str> = text.split_whitespace().collect();
        if fields.len() < 4 {
            return Err(bad(format!(
                "has {} fields; each line is `filename x y z`",
                fields.len()
            )));
        }
        let (name, xyz) = fields.split_at(fields.len() - 3);
        let mut v = [0.0; 3];
        for (k, f) in xyz.iter().enumerate() {
            v[k] = f
                .parse()
                .map_err(|_| bad(format!("{} is {f:?}, not a number", ["x", "y", "z"][k])))?;
        }
        let direction = unit_direction(DVec3::from_array(v))
            .map_err(|problem| bad(format!("the direction {problem}")))?;
        let name = name.join(" ");
        let image = resolve(dir, &name).ok_or_else(|| ImportError::MissingImage {
            path: path.to_owned(),
            line,
            name: name.clone(),
            looked_in: vec![dir.to_owned(), dir.parent().unwrap_or(dir).to_owned()],
        })?;
        entries.push(Entry {
            image,
            light: LightSpec::Directional {
                direction,
                intensity: None,
            },
            gain: [1.0; 3],
        });
    }
    Ok(Lights {
        entries,
        image_width_m: None,
    })
}

/// A light direction made unit, or why it cannot be one.
fn unit_direction(v: DVec3) -> Result<DVec3, String> {
    if !v.is_finite() {
        return Err(format!("{v} is not finite"));
    }
    if v.length() < 1e-4 {
        return Err(format!(
            "{v} is (close to) zero; it must point toward the light"
        ));
    }
    let d = v.normalize();
    if d.z <= 0.0 {
        return Err(format!(
            "{v} points at or below the surface plane (z must be positive, toward the camera)"
        ));
    }
    Ok(d)
}

/// Where an image named in a `.lp` is. The name's Windows separators become `/`; a
/// relative name is looked for beside the `.lp` file. Failing that (an absolute path from
/// another machine, or a folder since moved), its trailing components are tried, longest
/// first, beside the `.lp` and in the folder above it (RTIBuilder keeps the `.lp` in
/// `assembly-files/` beside `jpeg-exports/`), down to the bare file name.
pub fn resolve(dir: &Path, name: &str) -> Option<PathBuf> {
    let name = name.replace('\\', "/");
    let given = Path::new(&name);
    let direct = if given.is_absolute() {
        given.to_owned()
    } else {
        dir.join(given)
    };
    if direct.is_file() {
        return Some(direct);
    }
    let parts: Vec<&str> = name
        .split('/')
        .filter(|p| !p.is_empty() && !p.ends_with(':') && *p != "." && *p != "..")
        .collect();
    let bases = [dir.to_owned(), dir.join("..")];
    (0..parts.len()).find_map(|start| {
        let suffix: PathBuf = parts[start..].iter().collect();
        bases.iter().map(|b| b.join(&suffix)).find(|p| p.is_file())
    })
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct DomeFile {
    #[serde(default)]
    light_configuration: Option<String>,
    #[serde(default)]
    directions: Vec<Xyz>,
    #[serde(default)]
    positions_sphere: Vec<Xyz>,
    #[serde(default)]
    positions3d: Vec<Xyz>,
    #[serde(default)]
    led_adjust: Vec<Rgb>,
    #[serde(default)]
    image_width: f64,
}

#[derive(Deserialize)]
struct Xyz {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Deserialize)]
struct Rgb {
    r: f64,
    g: f64,
    b: f64,
}

/// A `.dome` and its images: those in `images` (default: the `.dome`'s folder) with an
/// image extension, sorted by file name.
pub fn read_dome(path: &Path, images: Option<&Path>) -> Result<Lights, ImportError> {
    let text = read_text(path)?;
    if text.trim().is_empty() {
        return Err(ImportError::Empty {
            path: path.to_owned(),
        });
    }
    let invalid = |key: &str, problem: String| ImportError::Dome {
        path: path.to_owned(),
        key: key.to_string(),
        problem,
    };
    let mut de = serde_json::Deserializer::from_str(&text);
    let dome: DomeFile = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| invalid(&e.path().to_string(), e.inner().to_string()))?;
    let config = dome.light_configuration.as_deref().unwrap_or("directional");
    // Positions in the file's unit (mm, or cm in older files) over imageWidth in the same
    // unit: taken as mm, which keeps their ratio, the only thing that matters.
    let (key, vectors, positional) = match config {
        "directional" => ("directions", &dome.directions, false),
        "spherical" => ("positionsSphere", &dome.positions_sphere, true),
        "lights3d" => ("positions3d", &dome.positions3d, true),
        other => {
            return Err(invalid(
                "lightConfiguration",
                format!("is {other:?}; relight writes directional, spherical or lights3d"),
            ));
        }
    };
    if vectors.is_empty() {
        return Err(invalid(
            key,
            format!("is empty; lightConfiguration {config:?} needs one entry per light"),
        ));
    }
    if positional && !(dome.image_width.is_finite() && dome.image_width > 0.0) {
        return Err(invalid(
            "imageWidth",
            format!(
                "is {}; light positions need the imaged width (same unit as the positions)",
                dome.image_width
            ),
        ));
    }
    if !dome.led_adjust.is_empty() && dome.led_adjust.len() != vectors.len() {
        return Err(invalid(
            "ledAdjust",
            format!(
                "has {} entries for {} lights; give one {{r, g, b}} per light or none",
                dome.led_adjust.len(),
                vectors.len()
            ),
        ));
    }
    let folder = images
        .map(Path::to_owned)
        .unwrap_or_else(|| path.parent().unwrap_or(Path::new(".")).to_owned());
    let files = image_files(&folder)?;
    if files.len() != vectors.len() {
        return Err(ImportError::CountMismatch {
            path: path.to_owned(),
            declared: vectors.len(),
            found: files.len(),
            what: format!("image files in {}", folder.display()),
        });
    }
    let mut entries = Vec::with_capacity(files.len());
    for (k, (v, image)) in vectors.iter().zip(files).enumerate() {
        let v = DVec3::new(v.x, v.y, v.z);
        let light = if positional {
            if !v.is_finite() || v.z <= 0.0 {
                return Err(invalid(
                    &format!("{key}[{k}]"),
                    format!("{v} must be finite with z above the surface (z > 0)"),
                ));
            }
            LightSpec::Point {
                position: v * 1e-3,
                intensity: None,
            }
        } else {
            LightSpec::Directional {
                direction: unit_direction(v).map_err(|p| invalid(&format!("{key}[{k}]"), p))?,
                intensity: None,
            }
        };
        let gain = match dome.led_adjust.get(k) {
            Some(c) => {
                let gain = [c.r, c.g, c.b];
                if !gain.iter().all(|g| g.is_finite() && *g > 0.0) {
                    return Err(invalid(
                        &format!("ledAdjust[{k}]"),
                        format!("is {gain:?}; each factor must be positive"),
                    ));
                }
                gain
            }
            None => [1.0; 3],
        };
        entries.push(Entry { image, light, gain });
    }
    Ok(Lights {
        entries,
        image_width_m: positional.then_some(dome.image_width * 1e-3),
    })
}

fn image_files(folder: &Path) -> Result<Vec<PathBuf>, ImportError> {
    let read = std::fs::read_dir(folder).map_err(|error| ImportError::Read {
        path: folder.to_owned(),
        error,
    })?;
    let mut files: Vec<PathBuf> = read
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    Ok(files)
}

fn read_text(path: &Path) -> Result<String, ImportError> {
    let bytes = std::fs::read(path).map_err(|error| ImportError::Read {
        path: path.to_owned(),
        error,
    })?;
    // RTIBuilder on Windows may write Latin-1 names: keep what decodes.
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lp_image_names_from_other_machines_are_found() {
        let root = tempfile::tempdir().unwrap();
        let (assembly, exports) = (
            root.path().join("assembly-files"),
            root.path().join("jpeg-exports"),
        );
        std::fs::create_dir_all(&assembly).unwrap();
        std::fs::create_dir_all(exports.join("sub")).unwrap();
        std::fs::write(exports.join("a.jpg"), b"").unwrap();
        std::fs::write(exports.join("sub/b.jpg"), b"").unwrap();
        std::fs::write(assembly.join("c.jpg"), b"").unwrap();
        let found = |name: &str| resolve(&assembly, name).map(|p| p.canonicalize().unwrap());
        let a = Some(exports.join("a.jpg").canonicalize().unwrap());
        assert_eq!(found(r"..\jpeg-exports\a.jpg"), a);
        assert_eq!(found(r"C:\Users\rti\Object\jpeg-exports\a.jpg"), a);
        assert_eq!(found("/home/rti/Object/jpeg-exports/a.jpg"), a);
        // A bare name is looked for beside the .lp and in the folder above, not in siblings.
        assert_eq!(found("a.jpg"), None);
        assert_eq!(resolve(&exports, "c.jpg"), None);
        assert_eq!(
            found(r"D:\x\jpeg-exports\sub\b.jpg"),
            Some(exports.join("sub/b.jpg").canonicalize().unwrap())
        );
        assert_eq!(
            found(r"E:\elsewhere\c.jpg"),
            Some(assembly.join("c.jpg").canonicalize().unwrap())
        );
        assert_eq!(found(r"C:\nowhere\d.jpg"), None);
    }
}
