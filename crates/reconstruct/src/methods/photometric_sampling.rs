//! The photometric-sampling paper's characterisation as a method: photometric-stereo
//! normals and albedo (the source normals transference matches), and every pixel's
//! luminance matrices decomposed (`results/sampling/`, see [`crate::sampling::characterise`]).

use super::{Input, Method, MethodReport, Output, Timings};
use crate::ReconstructError;
use crate::sampling::characterise::{self, CharacteriseError, SvdOptions};
use crate::sampling::luminance::SamplingGrid;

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
        SamplingGrid::from_manifest(&input.stack.manifest)
            .map_err(|e| ReconstructError::Sampling(Box::new(e.into())))?;
        let maps = super::photometric_stereo::normals(input, timings)?;
        let report =
            characterise::characterise(input.stack, &SvdOptions::default(), input.listener)
                .map_err(|e| match e {
                    CharacteriseError::Cancelled => ReconstructError::Cancelled,
                    e => ReconstructError::Sampling(Box::new(e)),
                })?;
        Ok(Output {
            maps,
            masks: Vec::new(),
            report: MethodReport::Sampling(Box::new(report)),
            detail: DETAIL,
        })
    }
}
