//! The bridge between async capture and the synchronous pipeline of
//! `reflectd-reconstruct`, in two parts.
//!
//! While a session captures, its [`intake`] thread takes frames from a bounded channel as
//! they land and normalises each at once (an [`Intake`]). When the capture ends, the
//! session gives the rig back and hands the intake to the [`ReconstructionPool`]: one
//! daemon-wide thread with one rayon pool and a bounded queue of jobs, which
//! reconstructs them one after another, telling each job's listener of its stages and
//! stopping a job whose token is cancelled. The rig is never held while a fit runs.

use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::Arc;

use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use crate::capture::FrameReady;
use crate::priority::Work;
use reflectd_reconstruct::StackGeometry;
use reflectd_reconstruct::methods::Listener;
use reflectd_reconstruct::pipeline::{Intake, PipelineError, Recipe, Report, Stage};

/// Frames waiting for the intake before capture has to wait: a few frames of memory.
pub const FRAME_QUEUE: usize = 4;

/// Reconstructions waiting for the pool beyond the one it runs. A session whose capture
/// ends with the queue full waits (without the rig) for room.
pub const JOB_QUEUE: usize = 4;

/// Told of each [`Stage`] of one reconstruction, from the pool's threads.
pub type OnStage = Arc<dyn Fn(Stage) + Send + Sync>;

/// A capture's intake, running on its own thread: send it frames, then [`IntakeThread::end`].
pub struct IntakeThread {
    frames: mpsc::Sender<FrameReady>,
    thread: std::thread::JoinHandle<Result<Intake, PipelineError>>,
}

/// Start the intake of a capture into `dir`; `geometry` lists every light the capture
/// will take, in order.
pub fn intake(
    dir: PathBuf,
    geometry: StackGeometry,
    recipe: Recipe,
) -> Result<IntakeThread, PipelineError> {
    let mut intake = Intake::new(dir, geometry, recipe)?;
    let (frames, mut rx) = mpsc::channel::<FrameReady>(FRAME_QUEUE);
    let thread = std::thread::Builder::new()
        .name("intake".into())
        .spawn(move || {
            while let Some(frame) = rx.blocking_recv() {
                intake.add_frame(frame.index, &frame.radiance, frame.flat_field.as_deref())?;
            }
            Ok(intake)
        })
        .map_err(|e| PipelineError::Panicked(format!("starting the intake thread: {e}")))?;
    Ok(IntakeThread { frames, thread })
}

impl IntakeThread {
    /// Where capture sends the frames it has made durable.
    pub fn sender(&self) -> mpsc::Sender<FrameReady> {
        self.frames.clone()
    }

    /// Every frame is sent: the intake, ready to reconstruct.
    pub async fn end(self) -> Result<Intake, PipelineError> {
        let IntakeThread { frames, thread } = self;
        drop(frames);
        tokio::task::spawn_blocking(move || join(thread))
            .await
            .map_err(|e| PipelineError::Panicked(e.to_string()))?
    }
}

/// How many threads a [`ReconstructionPool`]'s rayon pool runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Threads {
    /// Every core: for a single scan, whose fit starts only once its capture is over.
    EveryCore,
    /// Every core but one (one on a one-core machine): for the daemon, whose queue starts
    /// the next capture while this fit runs. The core left free is the capture's: its
    /// renders, merges and durable writes, and the device links' threads, so a fit
    /// never makes a light wait through a bracket.
    LeaveOneCore,
}

impl Threads {
    /// The pool's size on a machine with `cores` cores.
    pub fn on(self, cores: usize) -> usize {
        match self {
            Threads::EveryCore => cores.max(1),
            Threads::LeaveOneCore => cores.saturating_sub(1).max(1),
        }
    }

    /// The pool's size on this machine.
    pub fn here(self) -> usize {
        self.on(std::thread::available_parallelism().map_or(1, |n| n.get()))
    }
}

/// The daemon's reconstructions: one thread and one rayon pool, jobs in order, at the
/// priority of [`Work::Reconstruction`]: below a capture's and the API's.
#[derive(Clone)]
pub struct ReconstructionPool {
    jobs: mpsc::Sender<Job>,
}

struct Job {
    intake: Intake,
    on_stage: OnStage,
    cancel: CancellationToken,
    done: oneshot::Sender<Result<Report, PipelineError>>,
}

/// What the pipeline hears of a job: its stages go to the job's listener, and its token
/// stops it.
struct Watched {
    on_stage: OnStage,
    cancel: CancellationToken,
}

impl Listener for Watched {
    fn stage(&self, stage: Stage) {
        (self.on_stage)(stage)
    }

    fn cancelled(&self) -> bool {
        self.cancel.is_cancelled()
    }
}

impl ReconstructionPool {
    /// Start the pool's thread, its rayon pool `threads` wide; it ends once every handle
    /// is dropped and its queue is done.
    pub fn start(threads: Threads) -> Result<ReconstructionPool, PipelineError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.here())
            .thread_name(|i| format!("reconstruct-{i}"))
            .start_handler(|_| crate::priority::set_current_thread(Work::Reconstruction))
            .build()
            .map_err(|e| {
                PipelineError::Panicked(format!("starting the reconstruction pool: {e}"))
            })?;
        let (jobs, mut rx) = mpsc::channel::<Job>(JOB_QUEUE);
        std::thread::Builder::new()
            .name("reconstruct".into())
            .spawn(move || {
                crate::priority::set_current_thread(Work::Reconstruction);
                while let Some(job) = rx.blocking_recv() {
                    let Job {
                        intake,
                        on_stage,
                        cancel,
                        done,
                    } = job;
                    let result = if cancel.is_cancelled() {
                        Err(reflectd_reconstruct::ReconstructError::Cancelled.into())
                    } else {
                        run(&pool, intake, &Watched { on_stage, cancel })
                    };
                    // Nobody waiting any more (the session's task was dropped): fine.
                    let _ = done.send(result);
                }
            })
            .map_err(|e| {
                PipelineError::Panicked(format!("starting the reconstruction thread: {e}"))
            })?;
        Ok(ReconstructionPool { jobs })
    }

    /// Reconstruct a capture's stack; `on_stage` hears where it has got to, and
    /// cancelling `cancel` stops it (with `ReconstructError::Cancelled`).
    pub async fn reconstruct(
        &self,
        intake: Intake,
        on_stage: OnStage,
        cancel: CancellationToken,
    ) -> Result<Report, PipelineError> {
        let (done, result) = oneshot::channel();
        let job = Job {
            intake,
            on_stage,
            cancel,
            done,
        };
        self.jobs
            .send(job)
            .await
            .map_err(|_| PipelineError::Panicked("the reconstruction pool has stopped".into()))?;
        result
            .await
            .map_err(|_| PipelineError::Panicked("the reconstruction pool dropped a job".into()))?
    }
}

/// One job on the pool, a panic in it an error.
fn run(
    pool: &rayon::ThreadPool,
    intake: Intake,
    listener: &Watched,
) -> Result<Report, PipelineError> {
    let finished = std::panic::catch_unwind(AssertUnwindSafe(|| {
        pool.install(|| intake.finish(listener))
    }));
    finished.unwrap_or_else(|panic| {
        Err(PipelineError::Panicked(
            crate::capture::runner::panic_message(&*panic),
        ))
    })
}

/// Join a thread, turning a panic into an error.
fn join<T>(handle: std::thread::JoinHandle<Result<T, PipelineError>>) -> Result<T, PipelineError> {
    handle.join().unwrap_or_else(|panic| {
        Err(PipelineError::Panicked(
            crate::capture::runner::panic_message(&*panic),
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::Threads;

    /// The daemon's pool leaves a core to the capture wherever there is one to leave.
    #[test]
    fn the_daemons_pool_leaves_one_core_and_a_single_scan_takes_them_all() {
        for (cores, every, leave_one) in [(0, 1, 1), (1, 1, 1), (2, 2, 1), (16, 16, 15)] {
            assert_eq!(Threads::EveryCore.on(cores), every, "{cores} cores");
            assert_eq!(Threads::LeaveOneCore.on(cores), leave_one, "{cores} cores");
        }
    }
}
