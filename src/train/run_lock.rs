//! One writer per run folder: a run holds an advisory lock on `RUN/.lock` (flock) for its whole
//! life, with its pid written inside. The kernel releases the lock when the process ends, however
//! it ends (a crash, kill -9), so a lock is never left behind; while it is held, a second
//! `train`, `--resume` or sweep on the folder is refused with the holder's pid.

use std::{
    fs::{File, OpenOptions},
    io::{Read, Seek, Write},
    os::fd::AsRawFd,
    path::{Path, PathBuf},
};

use anyhow::{bail, Context, Result};

/// The lock of a run folder, held until dropped.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

fn lock_path(dir: &Path) -> PathBuf {
    dir.join(".lock")
}

/// Tries the lock of `file` without waiting: true if taken.
fn try_lock(file: &File) -> Result<bool> {
    // SAFETY: flock on a file descriptor this function borrows for the call.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0 {
        return Ok(true);
    }
    let error = std::io::Error::last_os_error();
    match error.raw_os_error() {
        Some(libc::EWOULDBLOCK) => Ok(false),
        _ => Err(error.into()),
    }
}

/// The pid the lock file of `dir` names, if it reads as one.
fn recorded_pid(dir: &Path) -> Option<u32> {
    let mut text = String::new();
    File::open(lock_path(dir)).ok()?.read_to_string(&mut text).ok()?;
    text.trim().parse().ok()
}

/// Takes the lock of run folder `dir` (creating the folder), or says who holds it.
pub fn acquire(dir: &Path) -> Result<RunLock> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create run folder {}", dir.display()))?;
    let path = lock_path(dir);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    if !try_lock(&file).with_context(|| format!("cannot lock {}", path.display()))? {
        bail!("{}", in_use(dir));
    }
    file.set_len(0)?;
    file.rewind()?;
    write!(file, "{}", std::process::id())?;
    file.sync_all()?;
    Ok(RunLock { _file: file })
}

/// The pid of the process that holds the lock of `dir`, if one does (without taking it).
pub fn holder(dir: &Path) -> Option<u32> {
    let file = File::open(lock_path(dir)).ok()?;
    match try_lock(&file) {
        // Free: the test lock goes with the file handle, at once.
        Ok(true) => None,
        Ok(false) => Some(recorded_pid(dir).unwrap_or(0)),
        Err(_) => None,
    }
}

/// What a refusal says of a held folder.
pub fn in_use(dir: &Path) -> String {
    let pid = recorded_pid(dir).map_or("another process".to_string(), |pid| format!("pid {pid}"));
    format!(
        "run folder {} is in use by {pid} (a run still going): wait for it to finish, or stop it first (kill -TERM \
         writes its checkpoint); two writers would mix their rows",
        dir.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_folder_is_refused_with_the_holders_pid_and_freed_on_drop() {
        let dir = std::env::temp_dir().join(format!("cos-grf-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let lock = acquire(&dir).unwrap();
        assert_eq!(holder(&dir), Some(std::process::id()));
        let refused = acquire(&dir).unwrap_err().to_string();
        assert!(refused.contains(&format!("in use by pid {}", std::process::id())), "{refused}");
        drop(lock);
        assert_eq!(holder(&dir), None);
        let again = acquire(&dir).unwrap();
        drop(again);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
