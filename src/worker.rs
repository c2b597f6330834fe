//! The reconstruction worker: the bridge between async capture and the synchronous
//! pipeline of `reflectd-reconstruct`. It runs on its own thread with its own rayon pool,
//! takes frames from a bounded channel as they land and hands them to an
//! [`Intake`](pipeline::Intake), which normalises each at once; when capture drops the
//! sender, it reconstructs and writes maps, previews and `report.json`.

use std::path::PathBuf;

use tokio::sync::mpsc;

use crate::capture::FrameReady;
use reflectd_reconstruct::StackGeometry;
use reflectd_reconstruct::pipeline;

/// Frames waiting for the worker before capture has to wait: a few frames of memory.
pub const FRAME_QUEUE: usize = 4;

/// Start the worker for a capture into `dir`; `geometry` lists every light the capture
/// will take, in order. Send frames as they land, drop the sender when capture is done,
/// then join the handle for the report.
pub fn spawn(
    dir: PathBuf,
    geometry: StackGeometry,
    recipe: Recipe,
    on_stage: OnStage,
) -> (
    mpsc::Sender<FrameReady>,
    std::thread::JoinHandle<Result<Report, PipelineError>>,
) {
    let (tx, mut rx) = mpsc::channel::<FrameReady>(FRAME_QUEUE);
    let handle = std::thread::Builder::new()
        .name("reconstruct".into())
        .spawn(move || {
            let pool = pool()?;
            let mut intake = Intake::new(dir, geometry, recipe)?;
            while let Some(frame) = rx.blocking_recv() {
                pool.install(|| {
                    intake.add_frame(frame.index, &frame.radiance, frame.flat_field.as_deref())
                })?;
            }
            pool.install(|| intake.finish(&*on_stage))
        })
        .expect("spawning a thread");
    (tx, handle)
}

/// Join a worker thread, turning a panic into an error.
pub fn join(
    handle: std::thread::JoinHandle<Result<Report, PipelineError>>,
) -> Result<Report, PipelineError> {
    handle.join().unwrap_or_else(|panic| {
        Err(PipelineError::Panicked(
            crate::capture::runner::panic_message(&*panic),
        ))
    })
}

/// The reconstruction's own rayon pool (capture's HDR merge uses the global one).
pub fn pool() -> Result<rayon::ThreadPool, PipelineError> {
    rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("reconstruct-{i}"))
        .build()
        .map_err(|e| PipelineError::Panicked(format!("starting the reconstruction pool: {e}")))
}

// Until the daemon-wide pool replaces this module, its callers reach the pipeline here.
pub use pipeline::*;
