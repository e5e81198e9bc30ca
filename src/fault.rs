//! Test-only fault injection: with `COS_GRF_FAULT_AT=POINT` (or `POINT@N`, the Nth time it is
//! reached) in its environment, the process aborts when it reaches the named point, as a kill -9
//! or a lost node would stop it there. The run-folder tests use it to check that what a run
//! leaves behind at any such moment can be resumed, or is refused with a reason. Unset, it costs
//! one environment lookup per point.

use std::sync::atomic::{AtomicUsize, Ordering};

/// The variable that names the point to abort at.
pub const VARIABLE: &str = "COS_GRF_FAULT_AT";

/// How many times the point the variable names has been reached.
static REACHED: AtomicUsize = AtomicUsize::new(0);

/// Aborts the process if `VARIABLE` names `point` (and this is the Nth time it is reached).
pub fn inject(point: &str) {
    let Some(wanted) = std::env::var_os(VARIABLE) else { return };
    let wanted = wanted.to_string_lossy();
    let (name, nth) = match wanted.split_once('@') {
        Some((name, n)) => (name, n.parse::<usize>().unwrap_or(1)),
        None => (wanted.as_ref(), 1),
    };
    if name == point && REACHED.fetch_add(1, Ordering::SeqCst) + 1 == nth {
        eprintln!("{VARIABLE}={wanted}: aborting here (fault injection)");
        std::process::abort();
    }
}
