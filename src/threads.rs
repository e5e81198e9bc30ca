//! Every cos-grf process runs libtorch's OpenMP thread pool with the passive wait policy.
//!
//! libtorch's CPU threads are OpenMP's (libgomp). By default a thread that finds no work spins
//! at its barrier for a while before it sleeps; with one thread per core in each of two processes,
//! the spinning threads of one hold the cores the other needs, and both fall to a small fraction
//! of their speed. With `OMP_WAIT_POLICY=PASSIVE` an idle thread sleeps at once, which costs a
//! process alone next to nothing and keeps two processes on one machine at about their share.
//! libgomp reads the variable when it is loaded, before `main` runs, so a process started
//! without it puts it into its environment and replaces itself with the same command (one
//! `exec`, the same pid); the engine workers it starts inherit it. A value the user set is kept.

use std::ffi::OsString;

/// OpenMP's variable, and the value cos-grf runs with unless told otherwise.
pub const VARIABLE: &str = "OMP_WAIT_POLICY";
pub const PASSIVE: &str = "PASSIVE";

/// Set by the process that re-executed itself, so that the new image knows who chose the policy.
const CHOSEN_HERE: &str = "COS_GRF_SET_OMP_WAIT_POLICY";

/// Makes sure the policy is in force: with `OMP_WAIT_POLICY` unset, sets it to `PASSIVE` and
/// re-executes this process's own command. Returns (without re-executing) when it is set, or when
/// the re-execution cannot happen (then the process goes on with OpenMP's default, and says so).
pub fn ensure_passive_wait() {
    if std::env::var_os(VARIABLE).is_some() {
        return;
    }
    let Ok(exe) = std::env::current_exe() else { return };
    let args: Vec<OsString> = std::env::args_os().skip(1).collect();
    use std::os::unix::process::CommandExt;
    let error = std::process::Command::new(&exe).args(&args).env(VARIABLE, PASSIVE).env(CHOSEN_HERE, "1").exec();
    eprintln!(
        "warning: could not restart {} with {VARIABLE}={PASSIVE} ({error}); libtorch's threads will spin while idle, \
         which slows every other process on this machine: set {VARIABLE}={PASSIVE} in the environment",
        exe.display()
    );
}

/// What is in force in this process, for `cos-grf doctor`.
pub fn describe_wait_policy() -> String {
    match std::env::var(VARIABLE) {
        Ok(value) if std::env::var_os(CHOSEN_HERE).is_some() => format!("{VARIABLE}={value} (set by cos-grf)"),
        Ok(value) => format!("{VARIABLE}={value} (from the environment)"),
        Err(_) => format!("{VARIABLE} unset: libtorch's idle threads spin (set it to {PASSIVE})"),
    }
}
