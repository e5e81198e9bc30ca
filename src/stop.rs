//! Stopping a run from the keyboard or a scheduler: the first SIGINT or SIGTERM asks the trainer
//! to stop after the step in hand (it then writes its checkpoint and CSV rows, names the
//! `--resume` command and exits 130 or 143); a second SIGINT exits at once. Engine workers ignore
//! both, which a terminal (SIGINT) and a scheduler (SIGTERM: Slurm, systemd) send to the whole
//! process group: the trainer stops them, and never replaces a worker once a stop is asked for.

use std::sync::atomic::{AtomicI32, Ordering};

/// The first stop signal received (0: none).
static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(signal: libc::c_int) {
    if SIGNAL.compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst).is_err() && signal == libc::SIGINT {
        // A second Ctrl-C: leave now (only async-signal-safe calls here).
        unsafe { libc::_exit(130) };
    }
}

/// Installs the handlers for SIGINT and SIGTERM. Called by the trainer before any environment
/// exists, so that the engine's libraries (SDL installs its own handler where it finds the
/// default one) leave it in place.
pub fn install() {
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a plain handler that touches one atomic (and `_exit`), installed with
        // sigaction, SA_RESTART so that interrupted reads and writes carry on.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as *const () as libc::sighandler_t;
            action.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(signal, &action, std::ptr::null_mut());
        }
    }
}

/// For engine workers: SIGINT and SIGTERM are the trainer's to act on (a worker also dies with
/// its trainer, see `env::grf::worker`).
pub fn ignore_stop_signals() {
    // SAFETY: setting signals' dispositions to ignored.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_IGN);
        libc::signal(libc::SIGTERM, libc::SIG_IGN);
    }
}

/// The stop signal received so far, if any.
pub fn requested() -> Option<i32> {
    match SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        signal => Some(signal),
    }
}

/// `SIGINT` or `SIGTERM`, the stop signals' names.
pub fn name(signal: i32) -> &'static str {
    if signal == libc::SIGTERM {
        "SIGTERM"
    } else {
        "SIGINT"
    }
}

/// Whether a child `cos-grf` process ended on a stop signal: at its last update, as its
/// handler ends it (130, 143), or killed by one before the handler was installed.
pub fn ended_by_stop(status: &std::process::ExitStatus) -> bool {
    use std::os::unix::process::ExitStatusExt;
    matches!(status.code(), Some(130 | 143)) || matches!(status.signal(), Some(libc::SIGINT | libc::SIGTERM))
}

/// What collecting returns when a stop was asked for midway (the partial rollout is dropped: the
/// learner is as the last finished update left it).
#[derive(Debug)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted by a stop signal")
    }
}

impl std::error::Error for Interrupted {}

/// A run that stopped on a signal, with the exit status the process should end with.
#[derive(Debug)]
pub struct Stopped {
    pub signal: i32,
    pub message: String,
}

impl Stopped {
    /// 128 + the signal number: 130 for SIGINT, 143 for SIGTERM.
    pub fn exit_code(&self) -> u8 {
        (128 + self.signal) as u8
    }
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Stopped {}
