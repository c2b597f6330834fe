//! The paintings paper's per-pixel fit (§4.2): normal, albedo, F0 and roughness from a
//! photometric-stereo start, the reflectance model chosen on a sample where the recipe
//! says `auto`, then the varnished region found (or given) and the §5.3 uniform-specular
//! correction applied to it.

use std::time::Instant;

use serde::Serialize;

use super::{GlossyRegion, ModelChoice, Recipe, Stage, Timings};
use super::{Input, Method, MethodReport, Output, check_cancelled};
use crate::bands::Bands;
use crate::fit::{self, FitOptions, Solver};
use crate::model::Model;
use crate::results::read_mask;
use crate::{Irradiance, ReconstructError, StackGeometry, correct, evaluate};
use reflectd_core::store::manifest::Stack;

pub struct PaintingsFit;

/// Pixels sampled to choose a model automatically.
const MODEL_SELECTION_PIXELS: usize = 4000;

const DETAIL_LM: &str = "per-pixel fit over normal, F0 and sigma with closed-form albedo and the Eq. 16 penalty (paintings paper §4.2) by Levenberg–Marquardt with the analytic Jacobian (the simplex finishes where it stalls, hits a bound or fits poorly), photometric-stereo start with the 3 brightest responses dropped, cast shadows rejected and refitted";
const DETAIL_NM: &str = "per-pixel Nelder–Mead over normal, F0 and sigma with closed-form albedo and the Eq. 16 penalty (paintings paper §4.2), photometric-stereo start with the 3 brightest responses dropped, cast shadows rejected and refitted";

/// The fit's section of `report.json`.
#[derive(Clone, Debug, Serialize)]
pub struct FitReport {
    pub model: Model,
    /// How the model was chosen, where `--model auto` chose it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_selection: Option<fit::ModelSelection>,
    pub fit: FitSummary,
    /// The §5.3 uniform-specular correction, where a glossy region was given or found.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub correction: Option<correct::Correction>,
    /// How the glossy region was found, where reflectd detected it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub glossy_detection: Option<correct::Detection>,
}

/// What the per-pixel fit did, for the report.
#[derive(Clone, Debug, Serialize)]
pub struct FitSummary {
    pub pixels: usize,
    pub mean_evaluations: f64,
    pub mean_cost: f64,
    /// Median F0 and roughness over the fitted pixels.
    pub median_f0: f64,
    pub median_roughness: f64,
}

impl FitSummary {
    pub(crate) fn of(stack_fit: &fit::StackFit) -> FitSummary {
        // One pass over the fits (a frame of them is over a hundred megabytes: each pass
        // read it all again), the sums in the pixels' order; the two medians side by side.
        let (mut f0, mut sigma) = (Vec::new(), Vec::new());
        let (mut evals, mut cost) = (0.0, 0.0);
        for f in stack_fit.fits.iter().flatten() {
            f0.push(f.f0);
            sigma.push(f.sigma);
            evals += f.evals as f64;
            cost += f.cost;
        }
        let n = f0.len().max(1) as f64;
        let pixels = f0.len();
        let (median_f0, median_roughness) = rayon::join(
            || evaluate::quantile(&mut f0, 0.5),
            || evaluate::quantile(&mut sigma, 0.5),
        );
        FitSummary {
            pixels,
            mean_evaluations: evals / n,
            mean_cost: cost / n,
            median_f0,
            median_roughness,
        }
    }
}

impl Method for PaintingsFit {
    fn name(&self) -> &'static str {
        "fit"
    }

    fn about(&self) -> &'static str {
        "the paintings paper's per-pixel fit: normal, albedo, F0 and roughness, with the §5.3 correction"
    }

    fn check(&self, lights: usize) -> Result<(), ReconstructError> {
        if lights > fit::MAX_LIGHTS {
            return Err(ReconstructError::TooManyLights {
                count: lights,
                max: fit::MAX_LIGHTS,
            });
        }
        Ok(())
    }

    fn reconstruct(
        &self,
        input: &Input<'_>,
        timings: &mut Timings,
    ) -> Result<Output, ReconstructError> {
        let Input {
            stack,
            bands,
            recipe,
            listener,
        } = *input;
        let t = Instant::now();
        // A mask is checked before the fit: a bad one should not cost a fit's time.
        let mask = glossy_region(stack, bands.geometry(), &recipe.glossy)?;
        if recipe.model == ModelChoice::Auto {
            listener.stage(Stage::ModelSelection);
        }
        let (options, model_selection) = fit_options(bands, recipe)?;
        timings.model_selection_s = t.elapsed().as_secs_f64();
        check_cancelled(listener)?;

        let t = Instant::now();
        let total = bands.pixel_count();
        listener.stage(Stage::Fit { done: 0, total });
        // The highlight pixels' observations, for the §5.3 pools after the fit: in bands,
        // two visits of the frames fewer.
        let keep = match recipe.glossy {
            GlossyRegion::None => fit::Keep::NOTHING,
            _ => fit::Keep {
                pixels: &correct::is_highlight,
                max_bytes: total * correct::KEPT_HIGHLIGHT_BYTES_PER_PIXEL,
            },
        };
        let (mut stack_fit, highlights) = fit::fit_stack_reporting(
            bands,
            &options,
            &|done, total| listener.stage(Stage::Fit { done, total }),
            &|| listener.cancelled(),
            &keep,
        )?;
        timings.fit_s = t.elapsed().as_secs_f64();
        check_cancelled(listener)?;

        let t = Instant::now();
        let summary = FitSummary::of(&stack_fit);
        let mut glossy_detection = None;
        let region = if recipe.glossy == GlossyRegion::None {
            None
        } else {
            listener.stage(Stage::GlossyDetection);
            match mask {
                Some(mask) => Some(mask),
                None => correct::detect_glossy(bands, highlights.as_ref(), &stack_fit, &options)?
                    .map(|(region, found)| {
                        glossy_detection = Some(found);
                        region
                    }),
            }
        };
        timings.detection_s = t.elapsed().as_secs_f64();
        check_cancelled(listener)?;

        let t = Instant::now();
        let mut correction = None;
        if let Some(region) = &region {
            listener.stage(Stage::Correction);
            // Detection's provisional lobe is a close start.
            let start = glossy_detection.as_ref().map(|d| [d.f0, d.sigma]);
            correction = correct::joint(
                bands,
                highlights.as_ref(),
                &stack_fit,
                region,
                &options,
                start,
            )?;
            if let Some(c) = &correction {
                correct::apply(bands, &mut stack_fit, region, c, &options)?;
            }
        }
        timings.correction_s = t.elapsed().as_secs_f64();

        Ok(output(
            bands.geometry(),
            &stack_fit,
            &options,
            model_selection,
            summary,
            region,
            correction,
            glossy_detection,
        ))
    }
}

/// The fit's output from its fits (corrected where there was a correction) and what was
/// found on the way; shared with a reconstruction made in parts (`pipeline::parts`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn output(
    geometry: &StackGeometry,
    stack_fit: &fit::StackFit,
    options: &FitOptions,
    model_selection: Option<fit::ModelSelection>,
    summary: FitSummary,
    region: Option<Vec<bool>>,
    correction: Option<correct::Correction>,
    glossy_detection: Option<correct::Detection>,
) -> Output {
    Output {
        maps: stack_fit.maps(geometry),
        // The region the correction used, for the operator to check.
        masks: region
            .map(|region| vec![("glossy_region", region)])
            .unwrap_or_default(),
        images: Vec::new(),
        report: MethodReport::Fit(Box::new(FitReport {
            model: options.model,
            model_selection,
            fit: summary,
            correction,
            glossy_detection,
        })),
        detail: match options.solver {
            Solver::LevenbergMarquardt | Solver::SimdLevenbergMarquardt => DETAIL_LM,
            Solver::NelderMead => DETAIL_NM,
        },
    }
}

/// Fit options for a stack, with the model chosen as asked (and how, for `auto`).
pub(crate) fn fit_options(
    bands: &(impl Bands + ?Sized),
    recipe: &Recipe,
) -> Result<(FitOptions, Option<fit::ModelSelection>), ReconstructError> {
    let mut options = options_for(bands, recipe, Model::Paper);
    let mut selection = None;
    options.model = match recipe.model {
        ModelChoice::Paper => Model::Paper,
        ModelChoice::Microfacet => Model::Microfacet,
        ModelChoice::Auto => {
            let s = fit::choose_model(
                bands,
                &options,
                &[Model::Paper, Model::Microfacet],
                MODEL_SELECTION_PIXELS,
            )?;
            let chosen = s.chosen;
            selection = Some(s);
            chosen
        }
    };
    Ok((options, selection))
}

/// Fit options for a stack with `model`.
pub(crate) fn options_for(
    bands: &(impl Bands + ?Sized),
    recipe: &Recipe,
    model: Model,
) -> FitOptions {
    FitOptions {
        // Albedo on a relative scale can exceed 1 without being wrong.
        albedo_penalty: bands.irradiance() == Irradiance::Absolute,
        solver: recipe.solver,
        model,
        ..FitOptions::default()
    }
}

/// The region as a per-pixel mask, or None when there is to be no correction.
pub(crate) fn glossy_region(
    stack: &Stack,
    geometry: &StackGeometry,
    region: &GlossyRegion,
) -> Result<Option<Vec<bool>>, ReconstructError> {
    match region {
        GlossyRegion::None | GlossyRegion::Detect => Ok(None),
        GlossyRegion::Mask(path) => {
            let path = if path.is_absolute() {
                path.clone()
            } else {
                stack.dir.join(path)
            };
            let cam = &geometry.camera;
            Ok(Some(read_mask(&path, (cam.width, cam.height))?))
        }
    }
}
