//! Near-light photometric stereo with the paintings paper's §4.3 outlier rule: normal and
//! albedo only (the fit's start, on its own).

use std::time::Instant;

use super::{Input, Method, MethodReport, Output, check_cancelled};
use super::{Stage, Timings};
use crate::{Maps, ReconstructError, ps};

pub struct PhotometricStereo;

const DETAIL: &str = "near-light photometric stereo, inverse-square compensated, responses outside m±2s dropped (paintings paper §4.3)";

impl Method for PhotometricStereo {
    fn name(&self) -> &'static str {
        "ps"
    }

    fn about(&self) -> &'static str {
        "near-light photometric stereo only: normal and albedo"
    }

    fn reconstruct(
        &self,
        input: &Input<'_>,
        timings: &mut Timings,
    ) -> Result<Output, ReconstructError> {
        let maps = normals(input, timings)?;
        Ok(Output {
            maps,
            masks: Vec::new(),
            images: Vec::new(),
            report: MethodReport::Ps,
            detail: DETAIL,
        })
    }
}

/// Photometric stereo on the input's bands, told as the fit's stage and timed as it: this
/// method's whole work, and the normals the photometric-sampling method starts from.
pub(super) fn normals(input: &Input<'_>, timings: &mut Timings) -> Result<Maps, ReconstructError> {
    let t = Instant::now();
    let total = input.bands.pixel_count();
    input.listener.stage(Stage::Fit { done: 0, total });
    let maps = ps::photometric_stereo(input.bands)?;
    check_cancelled(input.listener)?;
    input.listener.stage(Stage::Fit { done: total, total });
    timings.fit_s = t.elapsed().as_secs_f64();
    Ok(maps)
}
