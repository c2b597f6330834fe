//! The rig's pace first: each thread's scheduling priority comes from the work it does.
//!
//! A capture holds a light on an artwork, so when the machine is busy the capture's
//! threads run before the API's, and the API's before a reconstruction's, which waits
//! for nothing but the CPU. On Linux each thread has its own nice value and a new thread
//! takes its creator's. A process may raise its threads' nice values (lower their
//! priority) without privilege, but not lower them again, so the capture keeps the
//! process's own and the others are lowered from it, once, as their threads start.
//! On other systems this does nothing.

/// What a thread is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Work {
    /// Driving the rig: lights, camera, HDR merge, frames to disk, their intake.
    Capture,
    /// Answering HTTP requests and event streams.
    Api,
    /// Fitting a stack after its capture.
    Reconstruction,
}

impl Work {
    /// How far below the process's own priority it runs, as a nice increment. The API
    /// gets about a third of a busy core's share of the capture (CFS weights 335 : 1024);
    /// a reconstruction about a third of the API's.
    pub const fn niceness(self) -> i32 {
        match self {
            Work::Capture => 0,
            Work::Api => 5,
            Work::Reconstruction => 10,
        }
    }
}

/// Run the calling thread at `work`'s priority: `work.niceness()` below the process's
/// own (its main thread's). A thread already lower stays where it is; a failure is
/// logged, never fatal, since only the order of work under load depends on it.
pub fn set_current_thread(work: Work) {
    lower_current_thread(work.niceness());
}

/// Run the calling thread `niceness` (0..=19) below the process's own priority.
pub fn lower_current_thread(niceness: i32) {
    #[cfg(target_os = "linux")]
    {
        use rustix::process::{getpid, getpriority_process, setpriority_process};
        use rustix::thread::gettid;
        // On Linux the process id names the main thread, whose nice value is the
        // process's own; the thread id names this thread alone.
        let base = getpriority_process(Some(getpid())).unwrap_or(0);
        let want = (base + niceness).min(19);
        let tid = gettid();
        match getpriority_process(Some(tid)) {
            Ok(now) if now >= want => {}
            _ => {
                if let Err(e) = setpriority_process(Some(tid), want) {
                    tracing::debug!("setting this thread's nice value to {want}: {e}");
                }
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = niceness;
}

/// This thread's nice value (Linux; 0 elsewhere).
pub fn current_thread_niceness() -> i32 {
    #[cfg(target_os = "linux")]
    {
        rustix::process::getpriority_process(Some(rustix::thread::gettid())).unwrap_or(0)
    }
    #[cfg(not(target_os = "linux"))]
    0
}
