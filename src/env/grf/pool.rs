//! Worker processes: spawning, sending each its request and taking every reply as it comes (so
//! no engine waits for another), noticing a worker that died or hangs, and killing them all on
//! drop.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};

use super::protocol::{read_reply, write_request, Reply, Request};
use super::worker::worker_args;
use crate::scenario::GrfConfig;

/// How the worker processes are started and watched.
#[derive(Clone, Debug)]
pub struct PoolOptions {
    /// The `cos-grf` binary to run in worker mode (default: this executable; tests, whose
    /// executable is the test harness, name the binary).
    pub exe: Option<PathBuf>,
    /// A reply slower than this means the worker hangs: it is killed and replaced.
    pub step_timeout: Duration,
    /// Time a new worker has to build its engines and answer its first reset.
    pub start_timeout: Duration,
    /// Where the workers' stderr goes (appended); none: only its last lines are kept, for the
    /// message of a lost worker.
    pub log: Option<PathBuf>,
    /// A worker lost this many times in a row (no good reply between) ends the batch with an
    /// error instead of being replaced again: one that fails at every step would otherwise
    /// keep a run going with every episode dropped.
    pub max_consecutive_losses: u32,
}

impl Default for PoolOptions {
    fn default() -> Self {
        PoolOptions {
            exe: std::env::var_os("COS_GRF_WORKER_EXE").map(PathBuf::from),
            step_timeout: Duration::from_secs(60),
            start_timeout: Duration::from_secs(180),
            log: None,
            max_consecutive_losses: 5,
        }
    }
}

/// What became of one request.
pub enum Outcome {
    Done(Reply),
    /// The worker died or hung; it has been killed and must be [`WorkerPool::restart`]ed.
    Lost(String),
}

struct Worker {
    child: Child,
    stdin: BufWriter<ChildStdin>,
    /// Bumped at every restart, so that a late line from a dead worker's reader is ignored.
    generation: u64,
    envs: usize,
    /// When the reply to the request in flight is due, and the time it was given; none: nothing
    /// in flight.
    due: Option<(Instant, Duration)>,
    /// The last lines the worker wrote to stderr.
    stderr_tail: Arc<Mutex<VecDeque<String>>>,
}

/// Lines of a worker's stderr kept for the message that reports its loss.
const STDERR_TAIL: usize = 12;

type Message = (usize, u64, Result<Option<Reply>>);

pub struct WorkerPool {
    config: GrfConfig,
    options: PoolOptions,
    workers: Vec<Worker>,
    replies: Receiver<Message>,
    sender: Sender<Message>,
    /// Outcomes that came in while one worker was waited for alone (a restart), not yet taken.
    early: Vec<(usize, Outcome)>,
}

impl WorkerPool {
    /// Starts one worker per entry of `envs_per_worker`, hosting that many environments.
    pub fn start(config: &GrfConfig, envs_per_worker: &[usize], options: PoolOptions) -> Result<WorkerPool> {
        let (sender, replies) = channel();
        let mut pool =
            WorkerPool { config: config.clone(), options, workers: Vec::new(), replies, sender, early: Vec::new() };
        for (w, &envs) in envs_per_worker.iter().enumerate() {
            let worker = pool.spawn(w, envs, 0)?;
            pool.workers.push(worker);
        }
        Ok(pool)
    }

    pub fn len(&self) -> usize {
        self.workers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.workers.is_empty()
    }

    /// The process ids of the workers (for tests and diagnostics).
    pub fn pids(&self) -> Vec<u32> {
        self.workers.iter().map(|w| w.child.id()).collect()
    }

    fn spawn(&self, index: usize, envs: usize, generation: u64) -> Result<Worker> {
        let exe = match &self.options.exe {
            Some(exe) => exe.clone(),
            None => std::env::current_exe().context("cannot find the cos-grf executable to start workers")?,
        };
        let mut log = match &self.options.log {
            Some(path) => Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(path)
                    .with_context(|| format!("cannot open the worker log {}", path.display()))?,
            ),
            None => None,
        };
        let mut child = Command::new(&exe)
            .args(worker_args(&self.config, envs)?)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start worker {index} ({})", exe.display()))?;
        // Its stderr to the log (if any), its last lines kept for the report of its loss.
        let stderr_tail = Arc::new(Mutex::new(VecDeque::new()));
        let (stderr, tail) = (child.stderr.take().expect("piped"), stderr_tail.clone());
        std::thread::Builder::new()
            .name(format!("grf-worker-{index}-stderr"))
            .spawn(move || {
                for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                    if let Some(log) = log.as_mut() {
                        let _ = writeln!(log, "{line}");
                    }
                    let mut tail = tail.lock().unwrap_or_else(|e| e.into_inner());
                    if tail.len() == STDERR_TAIL {
                        tail.pop_front();
                    }
                    tail.push_back(line);
                }
            })
            .context("cannot start a worker stderr thread")?;
        let stdout = child.stdout.take().expect("piped");
        let stdin = BufWriter::new(child.stdin.take().expect("piped"));
        let sender = self.sender.clone();
        std::thread::Builder::new()
            .name(format!("grf-worker-{index}"))
            .spawn(move || {
                let mut stdout = BufReader::new(stdout);
                loop {
                    let reply = read_reply(&mut stdout);
                    let end = !matches!(reply, Ok(Some(_)));
                    if sender.send((index, generation, reply)).is_err() || end {
                        break;
                    }
                }
            })
            .context("cannot start a worker reader thread")?;
        Ok(Worker { child, stdin, generation, envs, due: None, stderr_tail })
    }

    /// Sends `request` to worker `w`, which must have none in flight; its reply is owed within
    /// `timeout`. A worker that cannot be written to is lost at once (the outcome is returned).
    pub fn send(&mut self, w: usize, request: &Request, timeout: Duration) -> Option<Outcome> {
        debug_assert!(self.workers[w].due.is_none(), "worker {w} already has a request in flight");
        match write_request(&mut self.workers[w].stdin, request) {
            Ok(()) => {
                self.workers[w].due = Some((Instant::now() + timeout, timeout));
                None
            }
            Err(e) => Some(Outcome::Lost(self.kill(w, &format!("cannot send to it ({e})")))),
        }
    }

    /// Whether worker `w`'s last request has not yet been taken by a `receive`: sent and not
    /// answered, or answered while another worker was waited for.
    pub fn awaits(&self, w: usize) -> bool {
        self.workers[w].due.is_some() || self.early.iter().any(|(from, _)| *from == w)
    }

    /// Whether any worker owes a reply.
    pub fn in_flight(&self) -> bool {
        self.workers.iter().any(|w| w.due.is_some())
    }

    /// The workers whose requests are done, each once: those that came in while one worker was
    /// waited for alone, or else at least one (waiting for it), and every other answer already
    /// there.
    pub fn receive(&mut self) -> Vec<(usize, Outcome)> {
        if self.early.is_empty() {
            self.wait()
        } else {
            self.receive_ready()
        }
    }

    /// The outcomes already there, without waiting.
    pub fn receive_ready(&mut self) -> Vec<(usize, Outcome)> {
        let mut done = std::mem::take(&mut self.early);
        done.extend(self.drain());
        done
    }

    /// Waits until a worker in flight answers or is lost, then takes what else is there.
    fn wait(&mut self) -> Vec<(usize, Outcome)> {
        let mut done = Vec::new();
        while done.is_empty() && self.in_flight() {
            let due = self.workers.iter().filter_map(|w| w.due.map(|(at, _)| at)).min().expect("one in flight");
            match self.replies.recv_timeout(due.saturating_duration_since(Instant::now())) {
                Ok(message) => done.extend(self.accept(message)),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => done.extend(self.expire()),
            }
        }
        done.extend(self.drain());
        done
    }

    fn drain(&mut self) -> Vec<(usize, Outcome)> {
        let mut done = Vec::new();
        while let Ok(message) = self.replies.try_recv() {
            done.extend(self.accept(message));
        }
        done
    }

    /// Waits for worker `w`'s answer only; the others that answer meanwhile are kept for the
    /// next [`receive`](Self::receive).
    fn receive_from(&mut self, w: usize) -> Outcome {
        loop {
            if let Some(k) = self.early.iter().position(|(from, _)| *from == w) {
                return self.early.swap_remove(k).1;
            }
            if self.workers[w].due.is_none() {
                return Outcome::Lost(format!("worker {w} was waited for with no request in flight"));
            }
            let done = self.wait();
            self.early.extend(done);
        }
    }

    /// A message from a reader thread: the outcome it means for its worker, unless it is stale
    /// (a replaced worker's, or an answer nobody waits for).
    fn accept(&mut self, (w, generation, reply): Message) -> Option<(usize, Outcome)> {
        if generation != self.workers[w].generation || self.workers[w].due.is_none() {
            return None;
        }
        self.workers[w].due = None;
        let outcome = match reply {
            Ok(Some(reply)) => Outcome::Done(reply),
            Ok(None) => Outcome::Lost(self.kill(w, "it exited")),
            Err(e) => Outcome::Lost(self.kill(w, &format!("its reply was unreadable ({e:#})"))),
        };
        Some((w, outcome))
    }

    /// Kills every worker whose reply is overdue.
    fn expire(&mut self) -> Vec<(usize, Outcome)> {
        let now = Instant::now();
        let overdue: Vec<(usize, Duration)> = (0..self.workers.len())
            .filter_map(|w| self.workers[w].due.filter(|&(at, _)| at <= now).map(|(_, given)| (w, given)))
            .collect();
        overdue
            .into_iter()
            .map(|(w, given)| {
                let why = format!("it did not answer within {:.0} s", given.as_secs_f64());
                (w, Outcome::Lost(self.kill(w, &why)))
            })
            .collect()
    }

    /// Sends `requests[w]` to every worker `w` that has one, then gathers the replies.
    pub fn round(&mut self, requests: &[Option<Request>], timeout: Duration) -> Vec<Option<Outcome>> {
        let mut outcomes: Vec<Option<Outcome>> = (0..self.workers.len()).map(|_| None).collect();
        for (w, request) in requests.iter().enumerate() {
            if let Some(request) = request {
                outcomes[w] = self.send(w, request, timeout);
            }
        }
        for (w, request) in requests.iter().enumerate() {
            if request.is_some() && outcomes[w].is_none() {
                outcomes[w] = Some(self.receive_from(w));
            }
        }
        outcomes
    }

    /// Takes worker `w` as lost for `why` (it is killed; [`restart`](Self::restart) replaces it).
    pub fn lose(&mut self, w: usize, why: &str) -> String {
        self.kill(w, why)
    }

    /// Kills worker `w` and reaps it; returns a description of what happened to it.
    fn kill(&mut self, w: usize, why: &str) -> String {
        let worker = &mut self.workers[w];
        let _ = worker.child.kill();
        worker.due = None;
        let status = worker.child.wait().map(|s| s.to_string()).unwrap_or_else(|e| e.to_string());
        worker.generation += 1;
        // The stderr thread reads until the pipe closes: give it a moment to take the last lines.
        std::thread::sleep(Duration::from_millis(50));
        let tail: Vec<String> = worker.stderr_tail.lock().unwrap_or_else(|e| e.into_inner()).iter().cloned().collect();
        let last = if tail.is_empty() {
            String::new()
        } else {
            format!("; its last stderr lines:\n    {}", tail.join("\n    "))
        };
        format!("worker {w} (pid {}) was lost: {why}; {status}{last}", worker.child.id())
    }

    /// How many times in a row a worker may be lost before the batch gives up on it.
    pub fn max_consecutive_losses(&self) -> u32 {
        self.options.max_consecutive_losses
    }

    /// Replaces worker `w` (already killed by [`round`](Self::round)) and resets its
    /// environments from `seeds`.
    pub fn restart(&mut self, w: usize, seeds: Vec<u64>) -> Result<Reply> {
        let (envs, generation) = (self.workers[w].envs, self.workers[w].generation);
        self.workers[w] = self.spawn(w, envs, generation)?;
        let mut requests: Vec<Option<Request>> = (0..self.workers.len()).map(|_| None).collect();
        requests[w] = Some(Request::Reset { seeds });
        match self.round(&requests, self.options.start_timeout).swap_remove(w) {
            Some(Outcome::Done(reply)) => Ok(reply),
            Some(Outcome::Lost(why)) => bail!("a replacement worker failed to start: {why}"),
            None => Err(anyhow!("no outcome for worker {w}")),
        }
    }

    pub fn start_timeout(&self) -> Duration {
        self.options.start_timeout
    }

    pub fn step_timeout(&self) -> Duration {
        self.options.step_timeout
    }
}

impl Drop for WorkerPool {
    /// Closing stdin ends a worker cleanly; one that does not end promptly is killed.
    fn drop(&mut self) {
        let grace = Instant::now() + Duration::from_secs(2);
        let workers = std::mem::take(&mut self.workers);
        let mut children: Vec<Child> = workers.into_iter().map(|w| w.child).collect();
        for child in &mut children {
            while Instant::now() < grace {
                match child.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}
