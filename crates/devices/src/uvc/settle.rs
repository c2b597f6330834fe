//! The parts of the UVC camera driver that decide, kept apart from the camera so they
//! are tested without one: when a frame was really taken at the exposure asked for, and
//! which of a camera's formats to stream.
//!
//! A UVC camera applies a new exposure some frames after it is set: the frames already
//! in its pipeline (and in the driver's buffers) were exposed before. So after setting
//! an exposure the driver reads the control back with every frame, and keeps a frame only
//! once the read-back value has held for the pipeline's depth of frames. A camera that
//! cannot take the exact value rounds it to a step of its own: the frame is then tagged
//! with the exposure the camera reports, not the one asked for, and the HDR merge uses
//! that.

/// How the settling is judged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SettleConfig {
    /// Frames a change takes to reach the output once the control reads back (the
    /// driver's queued buffers and the sensor's own pipeline).
    pub pipeline_frames: u32,
    /// A read-back within this relative difference of the request counts as the request.
    pub tolerance: f64,
    /// A read-back that stays different from the request for this many frames is taken
    /// as the camera's own rounding of it.
    pub rounded_after: u32,
    /// Frames to wait at most before giving up.
    pub max_frames: u32,
}

impl Default for SettleConfig {
    fn default() -> Self {
        SettleConfig {
            pipeline_frames: 2,
            tolerance: 0.02,
            rounded_after: 6,
            max_frames: 40,
        }
    }
}

/// What to do with a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Verdict {
    /// Exposed before the new exposure took effect.
    Discard,
    /// Taken at `exposure_s` (the camera's value, which may differ from the request).
    Keep { exposure_s: f64 },
    /// The exposure never settled; `last_s` is the last value read back.
    GaveUp { last_s: Option<f64> },
}

/// Settling of one requested exposure.
#[derive(Clone, Debug)]
pub struct ExposureSettler {
    requested_s: f64,
    config: SettleConfig,
    frames: u32,
    /// The read-back value, and the frame it first appeared at.
    held: Option<(f64, u32)>,
}

impl ExposureSettler {
    pub fn new(requested_s: f64, config: SettleConfig) -> ExposureSettler {
        ExposureSettler {
            requested_s,
            config,
            frames: 0,
            held: None,
        }
    }

    /// One frame has arrived; `readback_s` is the exposure the camera reports now (None
    /// where it cannot be read back: then only the pipeline's depth is waited out, plus
    /// the rounding allowance).
    pub fn frame(&mut self, readback_s: Option<f64>) -> Verdict {
        self.frames += 1;
        let config = &self.config;
        let verdict = match readback_s {
            None => (self.frames > config.pipeline_frames + config.rounded_after).then_some(
                Verdict::Keep {
                    exposure_s: self.requested_s,
                },
            ),
            Some(value) => {
                let same = |a: f64, b: f64| (a - b).abs() <= config.tolerance * b.abs();
                match self.held {
                    Some((held, _)) if same(value, held) => {}
                    _ => self.held = Some((value, self.frames)),
                }
                let (held, since) = self.held.unwrap_or((value, self.frames));
                let stable = self.frames - since;
                let wanted = if same(held, self.requested_s) {
                    config.pipeline_frames
                } else {
                    config.rounded_after.max(config.pipeline_frames)
                };
                (stable >= wanted).then_some(Verdict::Keep { exposure_s: held })
            }
        };
        match verdict {
            Some(keep) => keep,
            None if self.frames >= config.max_frames => Verdict::GaveUp { last_s: readback_s },
            None => Verdict::Discard,
        }
    }
}

/// A pixel format a UVC camera offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    /// Raw sensor values or grey: the closest to linear radiance a UVC camera gives.
    Gray,
    RawRgb,
    Yuyv,
    Nv12,
    /// Lossy, and its block artefacts are not noise that averages out: the last resort.
    Mjpeg,
}

impl PixelFormat {
    /// Lower is better for radiometry.
    fn rank(self) -> u8 {
        match self {
            PixelFormat::Gray | PixelFormat::RawRgb => 0,
            PixelFormat::Yuyv => 1,
            PixelFormat::Nv12 => 2,
            PixelFormat::Mjpeg => 3,
        }
    }
}

/// One of a camera's modes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Mode {
    pub format: PixelFormat,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

/// The mode to stream for a `width` x `height` capture: that size exactly, in the most
/// radiometric format offered (uncompressed before MJPEG), at the lowest frame rate (the
/// longest exposures). None where the camera does not offer the size.
pub fn choose_mode(modes: &[Mode], width: u32, height: u32) -> Option<Mode> {
    modes
        .iter()
        .filter(|m| (m.width, m.height) == (width, height))
        .min_by_key(|m| (m.format.rank(), m.fps))
        .copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scripted camera: the exposure it reports, frame by frame.
    fn run(requested: f64, readbacks: &[Option<f64>]) -> Vec<Verdict> {
        let mut s = ExposureSettler::new(requested, SettleConfig::default());
        readbacks.iter().map(|r| s.frame(*r)).collect()
    }

    #[test]
    fn frames_are_kept_once_the_new_exposure_has_held_for_the_pipeline() {
        // Reads back the old 10 ms for two frames, then the new 40 ms.
        let v = run(
            0.040,
            &[
                Some(0.010),
                Some(0.010),
                Some(0.040),
                Some(0.040),
                Some(0.040),
            ],
        );
        use Verdict::*;
        assert_eq!(
            v,
            [
                Discard,
                Discard,
                Discard,
                Discard,
                Keep { exposure_s: 0.040 }
            ]
        );
    }

    #[test]
    fn a_rounded_exposure_is_kept_at_the_cameras_value_after_a_longer_wait() {
        // This camera cannot expose longer than a frame at 30 fps: asked for 40 ms, it
        // reports 33.3 ms.
        let mut readbacks = vec![Some(0.010)];
        readbacks.extend([Some(0.0333); 8]);
        let v = run(0.040, &readbacks);
        let kept = v.iter().position(|v| matches!(v, Verdict::Keep { .. }));
        // Stable from frame 2 (index 1); kept after the rounding allowance of 6 frames.
        assert_eq!(kept, Some(7));
        assert_eq!(v[7], Verdict::Keep { exposure_s: 0.0333 });
    }

    #[test]
    fn a_readback_that_wanders_never_settles_and_gives_up() {
        let readbacks: Vec<_> = (0..40).map(|i| Some(0.01 + 0.001 * i as f64)).collect();
        let v = run(0.040, &readbacks);
        assert!(v[..39].iter().all(|v| *v == Verdict::Discard));
        assert_eq!(
            v[39],
            Verdict::GaveUp {
                last_s: Some(0.01 + 0.039)
            }
        );
    }

    #[test]
    fn without_a_readback_the_pipeline_and_the_allowance_are_waited_out() {
        let v = run(0.02, &[None; 10]);
        let kept = v.iter().position(|v| matches!(v, Verdict::Keep { .. }));
        assert_eq!(kept, Some(8));
    }

    #[test]
    fn the_mode_is_the_exact_size_uncompressed_at_the_lowest_rate() {
        let m = |format, width, height, fps| Mode {
            format,
            width,
            height,
            fps,
        };
        let modes = [
            m(PixelFormat::Mjpeg, 1920, 1080, 30),
            m(PixelFormat::Yuyv, 1920, 1080, 5),
            m(PixelFormat::Yuyv, 1920, 1080, 2),
            m(PixelFormat::Yuyv, 640, 480, 30),
            m(PixelFormat::Nv12, 1920, 1080, 10),
        ];
        assert_eq!(
            choose_mode(&modes, 1920, 1080),
            Some(m(PixelFormat::Yuyv, 1920, 1080, 2))
        );
        assert_eq!(choose_mode(&modes[..1], 1920, 1080), Some(modes[0]));
        assert_eq!(choose_mode(&modes, 1280, 720), None);
    }
}
