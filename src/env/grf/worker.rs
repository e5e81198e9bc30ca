//! The worker process: `cos-grf __grf-worker` hosts k engines and answers the trainer's requests
//! on stdin/stdout until stdin closes.

use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::os::fd::{FromRawFd, RawFd};

use anyhow::{bail, Context, Result};

use super::batch::EngineBatch;
use super::protocol::{read_request, write_reply, Reply};
use crate::scenario::GrfConfig;

/// Serves requests until the trainer closes stdin. Python and the engine may print whatever
/// they like: stdout is moved to stderr first, and the protocol keeps the original stdout.
pub fn serve(config: &GrfConfig, envs: usize) -> Result<()> {
    // A terminal's Ctrl-C and a scheduler's SIGTERM reach the whole process group: the trainer
    // decides what they mean.
    crate::stop::ignore_stop_signals();
    let protocol_out = detach_stdout()?;
    die_with_parent();
    let mut output = BufWriter::new(protocol_out);
    let mut input = BufReader::new(std::io::stdin().lock());
    let mut batch = match EngineBatch::new(config, envs) {
        Ok(batch) => batch,
        Err(e) => {
            // The trainer reports this rather than restarting a worker that can never start.
            write_reply(&mut output, &Reply::Failed { message: format!("{e:#}") })?;
            return Err(e);
        }
    };
    while let Some(request) = read_request(&mut input)? {
        let reply = match batch.serve(&request) {
            Ok(step) => Reply::Batch(step.clone()),
            Err(e) => Reply::Failed { message: format!("{e:#}") },
        };
        write_reply(&mut output, &reply)?;
        output.flush()?;
    }
    Ok(())
}

/// Duplicates fd 1 for the protocol and points fd 1 at stderr.
fn detach_stdout() -> Result<File> {
    std::io::stdout().flush()?;
    // SAFETY: plain descriptor calls on fds this process owns; the duplicate is owned by the File.
    unsafe {
        let fd: RawFd = libc::dup(1);
        if fd < 0 || libc::dup2(2, 1) < 0 {
            bail!("cannot set up the worker's protocol channel: {}", std::io::Error::last_os_error());
        }
        Ok(File::from_raw_fd(fd))
    }
}

/// A worker must not outlive its trainer, even one killed with SIGKILL while the worker is busy
/// inside a step (a closed stdin is only noticed between requests).
fn die_with_parent() {
    #[cfg(target_os = "linux")]
    // SAFETY: prctl with PR_SET_PDEATHSIG only sets a signal for this process.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
    }
}

/// The arguments the trainer passes to start a worker.
pub fn worker_args(config: &GrfConfig, envs: usize) -> Result<Vec<String>> {
    let config = toml::to_string(config).context("serialising the GRF config for a worker")?;
    Ok(vec![WORKER_COMMAND.into(), "--envs".into(), envs.to_string(), "--config".into(), config])
}

/// The hidden subcommand that runs [`serve`].
pub const WORKER_COMMAND: &str = "__grf-worker";
