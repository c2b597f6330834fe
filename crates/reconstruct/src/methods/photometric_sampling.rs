//! The photometric-sampling paper's characterisation as a method: photometric-stereo
//! normals and albedo (the source normals transference matches), every pixel's luminance
//! matrices decomposed (`results/sampling/`, see [`crate::sampling::characterise`]), the
//! session's reflectance transferred onto the paper's sphere (Fig. 7,
//! `results/sampling/sphere/`), and the eigenspace of the two databases (Fig. 11, the
//! tables and plots in `results/sampling/`).

use super::{Input, Method, MethodReport, Output, Timings};
use crate::results::RESULTS_DIR;
use crate::sampling::characterise::{
    self, CharacteriseError, SAMPLING_DIR, SamplingReport, SvdOptions, TRIPLETS_FILE, Triplets,
};
use crate::sampling::luminance::SamplingGrid;
use crate::sampling::transfer::{self, SessionTransfer};
use crate::sampling::{NormalMap, eigenspace, plot};
use crate::{Maps, ReconstructError};
use reflectd_core::store::manifest::Stack;

pub struct PhotometricSampling;

const DETAIL: &str = "per-pixel SVD of the luminance matrices (photometric-sampling paper §2, Eq. 2) with [13]'s sine-fit correction; normals by near-light photometric stereo";

impl Method for PhotometricSampling {
    fn name(&self) -> &'static str {
        "sampling"
    }

    fn about(&self) -> &'static str {
        "the photometric-sampling paper: each pixel's luminance matrix (azimuth x zenith) and its SVD, Figs. 3 and 4, and normals for transference (an arm rig's concentric circles)"
    }

    fn check(&self, lights: usize) -> Result<(), ReconstructError> {
        // Three azimuths on two circles at the least.
        if lights < 6 {
            return Err(ReconstructError::TooFewLights {
                count: lights,
                needed: 6,
            });
        }
        Ok(())
    }

    fn reconstruct(
        &self,
        input: &Input<'_>,
        timings: &mut Timings,
    ) -> Result<Output, ReconstructError> {
        // A stack not taken on circles is refused before any work.
        let grid = SamplingGrid::from_manifest(&input.stack.manifest)
            .map_err(|e| ReconstructError::Sampling(Box::new(e.into())))?;
        // The paper's three components, or all a grid of fewer circles has.
        let options = SvdOptions {
            components: 3.min(grid.azimuths().min(grid.zeniths())),
            ..SvdOptions::default()
        };
        let maps = super::photometric_stereo::normals(input, timings)?;
        let failed = |e| match e {
            CharacteriseError::Cancelled => ReconstructError::Cancelled,
            e => ReconstructError::Sampling(Box::new(e)),
        };
        let mut report =
            characterise::characterise(input.stack, &options, input.listener).map_err(failed)?;
        onto_the_sphere(input, &maps, &mut report).map_err(failed)?;
        Ok(Output {
            maps,
            masks: Vec::new(),
            images: Vec::new(),
            report: MethodReport::Sampling {
                sampling: Box::new(report),
            },
            detail: DETAIL,
        })
    }
}

/// Fig. 7 and Fig. 11 for the session: its reflectance transferred onto the paper's
/// sphere, and the eigenspace of the session's database beside the sphere's. Adds the
/// files to the report and writes it again.
fn onto_the_sphere(
    input: &Input<'_>,
    maps: &Maps,
    report: &mut SamplingReport,
) -> Result<(), CharacteriseError> {
    let stack: &Stack = input.stack;
    let folder = stack.dir.join(RESULTS_DIR).join(SAMPLING_DIR);
    let triplets = Triplets::read(&folder.join(TRIPLETS_FILE))?;
    let normals = NormalMap {
        width: maps.width,
        height: maps.height,
        normals: maps.normal.clone(),
        valid: maps.valid.clone(),
    };
    let request = SessionTransfer::default();
    let lit = transfer::lit_mask(&triplets, request.source_lit_fraction);
    let moved =
        transfer::transfer_stack(stack, triplets, normals, &request, &folder, input.listener)
            .map_err(|e| match e {
                transfer::TransferError::Cancelled => CharacteriseError::Cancelled,
                e => CharacteriseError::Transfer(Box::new(e)),
            })?;
    let step = moved.steps.into_iter().next_back();
    if let Some(step) = &step {
        let under = |f: &String| format!("{SAMPLING_DIR}/{}/{f}", step.database);
        // Not the frames one by one: the stack is listed by its manifest.
        report.files.extend(
            step.files
                .iter()
                .filter(|f| !f.starts_with("frames/"))
                .map(under),
        );
    }
    report.sphere = step;

    let light = stack
        .manifest
        .capture
        .as_ref()
        .and_then(|c| c.pointer("/scene/lighting"))
        .and_then(|l| l.as_str())
        .unwrap_or("unlabelled")
        .to_string();
    let eig = |e| CharacteriseError::Eigenspace(Box::new(e));
    let sphere_dir = folder.join(transfer::SPHERE_DIR);
    let sphere_mask = crate::sampling::NormalMap::sphere(transfer::SPHERE_SIZE).valid;
    let spaces = vec![
        eigenspace::eigenspace_of_stack(&stack.dir, "session", &light, Some(&lit)).map_err(eig)?,
        eigenspace::eigenspace_of_stack(&sphere_dir, "sphere", &light, Some(&sphere_mask))
            .map_err(eig)?,
    ];
    let written = eigenspace::write_tables(&spaces, &folder)
        .map_err(eig)?
        .into_iter()
        .chain(plot::write_plots(&spaces, &folder).map_err(eig)?);
    for path in written {
        if let Some(name) = path.file_name() {
            report
                .files
                .push(format!("{SAMPLING_DIR}/{}", name.to_string_lossy()));
        }
    }
    report.write(&stack.dir)?;
    Ok(())
}
