//! Simulated devices and scenes for reflectd.
//!
//! The simulator is reflectd's stand-in for a museum: a procedural oil
//! painting with known ground truth ([`scene`]), the photometric-sampling paper's
//! sphere and head in four materials ([`objects`]), the roughness paper's printed,
//! glossy sheet with embossing, dents and a fold ([`sheet`]), a physically based
//! reflectance model fuller than the one the reconstruction fits ([`brdf`]),
//! a pinhole camera and point lights that render noise-free radiance
//! ([`camera`]), a raw sensor with shot and read noise and a 12-bit ADC
//! ([`sensor`]), and the LED panel running the firmware crate ([`panel`]).
//!
//! Invariant: nothing here calls reconstruction code. The ground truth comes
//! from this independent forward model only, so a reconstruction tested
//! against it meets real model error (exact Fresnel, Smith shadowing,
//! Beckmann tails, Fresnel-attenuated diffuse, cast shadows, sensor noise).
//!
//! All geometry is in the shared world frame: metres, x to the right of the
//! image, y up the image, z toward the camera, the painting in `z = 0`.

pub mod board;
pub mod brdf;
pub mod camera;
pub mod objects;
pub mod panel;
pub mod scene;
pub mod sensor;
pub mod sheet;

pub use camera::{GroundTruth, Lighting, Pinhole, PointLight, RadianceImage, SceneView, Surface};
pub use objects::{Material, ObjectScene, ObjectSpec, Shape};
pub use scene::{Painting, PaintingSpec, SurfaceSample};
pub use sensor::{RawFrame, Sensor};
pub use sheet::{Sheet, SheetSpec};
