//! `sweep --ray http://HEAD:8265`: every run of the grid as a job on a Ray cluster, through the
//! Ray Jobs REST API (no Python here). A job is the `cos-grf train` command the local sweep runs,
//! with the CPUs it needs declared (`entrypoint_num_cpus`), started on whichever node Ray picks.
//! The run folders must be on a filesystem every node sees, at the same path, as must the
//! binary: each job checks both first and fails at once, saying which, where they are not.
//! Finished runs are skipped, unfinished ones resumed, exactly as locally (the same plan); a
//! failed job is reported with its log's tail and retried (resuming what it left); Ctrl-C stops
//! the sweep's jobs.

use std::collections::VecDeque;
use std::path::Path;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use super::{log_path, todo, Cell, SweepSpec, Todo};
use crate::scenario::{EnvConfig, Scenario};

/// Exit status of a job whose node cannot see the binary or the results folder.
const NOT_SHARED: i32 = 97;

#[derive(Clone, Debug)]
pub struct RayOptions {
    /// The Ray dashboard's address, e.g. `http://127.0.0.1:8265`.
    pub address: String,
    /// How many times a failed job is started again (resuming from its checkpoint).
    pub retries: usize,
    /// The cluster's token (Ray's token authentication), sent as `Authorization: Bearer`.
    pub token: Option<String>,
}

impl RayOptions {
    /// The token from `--ray-token-file`, else from Ray's own variables (`RAY_AUTH_TOKEN`, then
    /// the file `RAY_AUTH_TOKEN_PATH` names); none when none is set. A dashboard without token
    /// authentication refuses requests that carry one, so none is made up.
    pub fn token_from(file: Option<&Path>) -> Result<Option<String>> {
        let read = |path: &Path| -> Result<String> {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read the Ray token file {}", path.display()))?;
            let token = text.trim().to_string();
            if token.is_empty() {
                bail!("the Ray token file {} is empty", path.display());
            }
            Ok(token)
        };
        if let Some(file) = file {
            return read(file).map(Some);
        }
        match std::env::var("RAY_AUTH_TOKEN") {
            Ok(token) if !token.trim().is_empty() => return Ok(Some(token.trim().to_string())),
            _ => {}
        }
        match std::env::var_os("RAY_AUTH_TOKEN_PATH") {
            Some(path) => read(Path::new(&path)).map(Some),
            None => Ok(None),
        }
    }
}

/// The Jobs API of one cluster.
pub struct Jobs {
    base: String,
    agent: ureq::Agent,
    token: Option<String>,
    /// The wait after a first failed attempt (doubling after each further one).
    first_wait: Duration,
}

/// Attempts of one API call before the sweep gives up on the dashboard (the waits between them
/// double from one second): a dashboard that restarts or drops a connection is not a failed run.
const API_ATTEMPTS: u32 = 5;

/// What the API says of a job.
#[derive(Clone, Debug, Deserialize)]
pub struct JobInfo {
    pub status: String,
    #[serde(default)]
    pub message: Option<String>,
    #[serde(default)]
    pub driver_node_id: Option<String>,
    #[serde(default)]
    pub driver_agent_http_address: Option<String>,
}

impl JobInfo {
    pub fn finished(&self) -> bool {
        matches!(self.status.as_str(), "SUCCEEDED" | "FAILED" | "STOPPED")
    }

    /// The node the job runs on: its address and the start of Ray's node id.
    pub fn node(&self) -> String {
        let host = self.driver_agent_http_address.as_deref().and_then(|a| {
            let rest = a.split("://").nth(1).unwrap_or(a);
            rest.split(':').next().map(str::to_string)
        });
        match (host, self.driver_node_id.as_deref()) {
            (Some(h), Some(id)) => format!("{h} ({})", &id[..id.len().min(8)]),
            (Some(h), None) => h,
            (None, Some(id)) => id[..id.len().min(8)].to_string(),
            (None, None) => "-".into(),
        }
    }
}

impl Jobs {
    /// Checks that a Ray dashboard answers at `address` (plain HTTP: this client has no TLS).
    pub fn connect(address: &str, token: Option<String>) -> Result<Jobs> {
        Jobs::connect_waiting(address, token, Duration::from_secs(1))
    }

    /// [`Jobs::connect`] with the first wait between attempts of a call given.
    pub fn connect_waiting(address: &str, token: Option<String>, first_wait: Duration) -> Result<Jobs> {
        let base = address.trim_end_matches('/').to_string();
        if base.starts_with("https://") {
            bail!(
                "--ray {address}: this client speaks plain HTTP only; reach the dashboard over a private network as \
                 http://HEAD:8265, or through an SSH tunnel (ssh -N -L 8265:127.0.0.1:8265 HEAD, then --ray \
                 http://127.0.0.1:8265)"
            );
        }
        if !base.starts_with("http://") {
            bail!("--ray {address}: expected the dashboard's URL, e.g. http://HEAD:8265");
        }
        let agent = ureq::AgentBuilder::new().timeout(Duration::from_secs(30)).build();
        let jobs = Jobs { base, agent, token, first_wait };
        let version: serde_json::Value = jobs.get("/api/version").with_context(|| {
            format!(
                "no Ray dashboard answers at {address}: start a cluster with `ray start --head` (and \
                 `ray start --address HEAD:6379` on the other nodes; docs/cluster.md)"
            )
        })?;
        if version.get("ray_version").is_none() {
            bail!("{address} answered, but not as a Ray dashboard: {version}");
        }
        Ok(jobs)
    }

    /// One call, retried with a doubling wait on what may pass (no connection, a dropped one, a
    /// server error); a refusal (4xx) is not retried.
    fn call(&self, method: &str, path: &str, body: Option<&serde_json::Value>) -> Result<serde_json::Value> {
        let url = format!("{}{path}", self.base);
        let mut wait = self.first_wait;
        for attempt in 1..=API_ATTEMPTS {
            let mut request = self.agent.request(method, &url);
            if let Some(token) = &self.token {
                request = request.set("Authorization", &format!("Bearer {token}"));
            }
            let response = match body {
                Some(body) => request.send_json(body.clone()),
                None => request.call(),
            };
            match response {
                Ok(response) => return Ok(response.into_json()?),
                Err(ureq::Error::Status(code, response)) if code < 500 || attempt == API_ATTEMPTS => {
                    return Err(api_error(ureq::Error::Status(code, response), self.token.is_some()));
                }
                Err(e) if attempt == API_ATTEMPTS => {
                    return Err(api_error(e, self.token.is_some()))
                        .with_context(|| format!("{method} {url}: no answer after {API_ATTEMPTS} attempts"));
                }
                Err(_) => {
                    std::thread::sleep(wait);
                    wait *= 2;
                }
            }
        }
        unreachable!("the last attempt returns")
    }

    fn get(&self, path: &str) -> Result<serde_json::Value> {
        self.call("GET", path, None)
    }

    fn post(&self, path: &str, body: serde_json::Value) -> Result<serde_json::Value> {
        self.call("POST", path, Some(&body))
    }

    pub fn submit(&self, id: &str, entrypoint: &str, cpus: f64) -> Result<()> {
        let body = serde_json::json!({ "entrypoint": entrypoint, "submission_id": id, "entrypoint_num_cpus": cpus });
        self.post("/api/jobs/", body).with_context(|| format!("Ray refused job {id}"))?;
        Ok(())
    }

    pub fn info(&self, id: &str) -> Result<JobInfo> {
        Ok(serde_json::from_value(self.get(&format!("/api/jobs/{}", url_encode(id)))?)?)
    }

    pub fn logs(&self, id: &str) -> Result<String> {
        let logs = self.get(&format!("/api/jobs/{}/logs", url_encode(id)))?;
        Ok(logs.get("logs").and_then(|l| l.as_str()).unwrap_or_default().to_string())
    }

    pub fn stop(&self, id: &str) -> Result<()> {
        self.post(&format!("/api/jobs/{}/stop", url_encode(id)), serde_json::json!({}))?;
        Ok(())
    }
}

/// `s` as one URL path segment: everything but letters, digits and `-._~` percent-encoded.
fn url_encode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

fn api_error(e: ureq::Error, sent_token: bool) -> anyhow::Error {
    match e {
        ureq::Error::Status(code @ (401 | 403), _) if !sent_token => anyhow::anyhow!(
            "HTTP {code}: the Ray dashboard wants a token (its cluster runs RAY_AUTH_MODE=token): set RAY_AUTH_TOKEN, or \
             pass --ray-token-file FILE, with the cluster's token (`ray get-auth-token` on the head node prints it)"
        ),
        ureq::Error::Status(code @ (401 | 403), _) => anyhow::anyhow!(
            "HTTP {code}: the Ray dashboard refused the token given (RAY_AUTH_TOKEN or --ray-token-file): it is not \
             this cluster's (`ray get-auth-token` on the head node prints the right one)"
        ),
        ureq::Error::Status(code, response) => {
            let text = response.into_string().unwrap_or_default();
            // The dashboard answers a refusal with a Python traceback: its last line says why.
            let why = text.lines().rev().find(|l| !l.trim().is_empty() && l.trim() != ".").unwrap_or("");
            anyhow::anyhow!("HTTP {code}: {}", why.trim())
        }
        other => anyhow::anyhow!("{other}"),
    }
}

/// `s` as one word for `sh`.
fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The job's shell command: check that this node sees the binary and the results folder, then
/// become the run (so that Ray's stop reaches the trainer, which stops at its last update),
/// its output appended to the run's `train.log` as locally.
pub fn entrypoint(exe: &Path, out: &Path, dir: &Path, args: &[String]) -> String {
    let (exe, out, dir) = (exe.display().to_string(), out.display().to_string(), dir.display().to_string());
    // Every value the shell sees is one single-quoted word: a path holding `$(...)`, quotes,
    // backticks or a newline is printed, never run.
    let missing = |what: &str, path: &str| {
        let before = sh_quote(&format!("cos-grf sweep: {what} {path} is not visible on node"));
        let after =
            sh_quote(": the binary and the results folder must be on a filesystem every node sees, at the same path");
        format!("{{ printf '%s %s%s\\n' {before} \"$(hostname)\" {after}; exit {NOT_SHARED}; }}")
    };
    let command: Vec<String> = std::iter::once(sh_quote(&exe)).chain(args.iter().map(|a| sh_quote(a))).collect();
    format!(
        "test -x {q_exe} || {no_exe}; test -d {q_out} || {no_out}; mkdir -p {q_dir} && exec {command} >> {q_log} 2>&1",
        q_exe = sh_quote(&exe),
        no_exe = missing("the binary", &exe),
        q_out = sh_quote(&out),
        no_out = missing("the results folder", &out),
        q_dir = sh_quote(&dir),
        command = command.join(" "),
        q_log = sh_quote(&log_path(Path::new(&dir)).display().to_string()),
    )
}

/// The CPUs a run takes, as declared to Ray: CN, its libtorch threads (acting and the update
/// take turns); GRF, its engines at four to a core (the default of 8 workers when not set).
pub fn cpus_needed(scenario: &Scenario, cell: &Cell) -> usize {
    let config = &cell.config;
    match scenario.env {
        EnvConfig::Cn(_) => config.run.threads.max(config.run.update_threads).max(1),
        EnvConfig::Grf(_) => {
            let workers = if config.run.workers == 0 { config.num_envs.min(8) } else { config.run.workers };
            workers.div_ceil(4).max(config.run.threads)
        }
    }
}

struct Flight<'a> {
    cell: &'a Cell,
    id: String,
    attempt: usize,
    status: String,
}

/// Runs the sweep's plan on the cluster, at most `--parallel` jobs in flight.
pub fn run(spec: &SweepSpec, options: &RayOptions) -> Result<()> {
    let jobs = Jobs::connect(&options.address, options.token.clone())?;
    std::fs::create_dir_all(&spec.out)?;
    let mut spec = spec.clone();
    spec.out = spec.out.canonicalize().with_context(|| format!("cannot resolve {}", spec.out.display()))?;
    let scenario = Scenario::load(&spec.scenario)?;
    let cells = spec.plan()?;
    let exe = std::env::current_exe().context("cannot find the cos-grf executable")?;
    super::announce_skips(&cells);
    crate::stop::install();
    let stamp = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let mut queue: VecDeque<(&Cell, usize)> = cells.iter().filter(|c| c.todo != Todo::Skip).map(|c| (c, 0)).collect();
    let total = queue.len();
    let (mut flights, mut done, mut failed): (Vec<Flight>, usize, Vec<String>) = (Vec::new(), 0, Vec::new());
    let started = Instant::now();
    let mut last_counts = None;
    // Whatever ends the loop with an error (the dashboard gone for good), the jobs this sweep
    // started are asked to stop: the next sweep would otherwise find their folders in use.
    let mut drive = || -> Result<()> {
        loop {
            if let Some(signal) = crate::stop::requested() {
                let running = flights.len();
                for flight in flights.drain(..) {
                    let _ = jobs.stop(&flight.id);
                }
                bail!(
                    "stopped (signal {signal}): asked Ray to stop {running} running jobs (each stops at its last update); \
                     run the same sweep again to resume them"
                );
            }
            while flights.len() < spec.parallel {
                let Some((cell, attempt)) = queue.pop_front() else { break };
                // A retried cell may have left a checkpoint: plan it again.
                let cell_now = Cell { todo: todo(&cell.dir, &scenario, &cell.config)?, ..cell.clone() };
                let cpus = cpus_needed(&scenario, &cell_now);
                let args = spec.train_args(&cell_now, Some(cpus));
                let id =
                    format!("cos-grf-{}-{}-seed{}-{stamp}-{attempt}", scenario.name, cell.variant.name(), cell.seed);
                jobs.submit(&id, &entrypoint(&exe, &spec.out, &cell.dir, &args), cpus as f64)?;
                let how = if cell_now.todo == Todo::Fresh { "train" } else { "resume" };
                println!("submit  {id} ({how}, {cpus} CPUs): {}", cell.dir.display());
                flights.push(Flight { cell, id, attempt, status: "SUBMITTED".into() });
            }
            if flights.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_secs(1));
            let mut k = 0;
            while k < flights.len() {
                let info = jobs.info(&flights[k].id)?;
                if info.status != flights[k].status {
                    let f = &flights[k];
                    println!("{:<7} {} on {}: {}", info.status.to_lowercase(), f.id, info.node(), f.cell.dir.display());
                    flights[k].status = info.status.clone();
                }
                if !info.finished() {
                    k += 1;
                    continue;
                }
                let flight = flights.swap_remove(k);
                if info.status == "SUCCEEDED" {
                    done += 1;
                    continue;
                }
                report_failure(&jobs, &flight, &info);
                if flight.attempt < options.retries {
                    println!(
                        "retry   {} (attempt {} of {})",
                        flight.cell.dir.display(),
                        flight.attempt + 2,
                        options.retries + 1
                    );
                    queue.push_back((flight.cell, flight.attempt + 1));
                } else {
                    failed.push(flight.cell.dir.display().to_string());
                }
            }
            // Printed when any of them changes, a job that starts running included.
            let running = flights.iter().filter(|f| f.status == "RUNNING").count();
            let counts = (done, running, flights.len(), queue.len(), failed.len());
            if last_counts != Some(counts) {
                println!(
                    "runs: {done} done, {running} running, {} pending, {} failed of {total} [{:.0} s]",
                    flights.len() - running + queue.len(),
                    failed.len(),
                    started.elapsed().as_secs_f64()
                );
                last_counts = Some(counts);
            }
        }
        Ok(())
    };
    if let Err(e) = drive() {
        if flights.is_empty() {
            return Err(e);
        }
        let ids: Vec<String> = flights.iter().map(|f| f.id.clone()).collect();
        let stopped = ids.iter().filter(|id| jobs.stop(id).is_ok()).count();
        return Err(e.context(format!(
            "the sweep gave up; it asked Ray to stop the {} jobs it had started ({stopped} answered); run the same sweep \
             again to resume them",
            ids.len()
        )));
    }
    if !failed.is_empty() {
        bail!("{} of {total} runs failed: {}", failed.len(), failed.join(", "));
    }
    Ok(())
}

/// Prints why a job failed: Ray's message, the tail of its own log (the node checks) and of
/// the run's `train.log`.
fn report_failure(jobs: &Jobs, flight: &Flight, info: &JobInfo) {
    println!(
        "FAILED  {} ({}): {}",
        flight.id,
        // Ray's message goes on with the job log, shown below.
        info.message.as_deref().and_then(|m| m.lines().next()).unwrap_or(&info.status).trim_end_matches(':'),
        flight.cell.dir.display()
    );
    let tail = |text: &str| -> Vec<String> {
        let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
        lines[lines.len().saturating_sub(10)..].iter().map(|l| format!("        | {l}")).collect()
    };
    let shown = [
        ("job log", jobs.logs(&flight.id).unwrap_or_default()),
        ("train.log", std::fs::read_to_string(log_path(&flight.cell.dir)).unwrap_or_default()),
    ];
    for (name, text) in shown {
        let lines = tail(&text);
        if !lines.is_empty() {
            println!("        {name}, last lines:");
            for line in lines {
                println!("{line}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_entrypoint_checks_the_shared_paths_then_becomes_the_run() {
        let args = vec!["train".to_string(), "--set".to_string(), "combine='x y'".to_string()];
        let e = entrypoint(Path::new("/opt/cos grf"), Path::new("/shared/out"), Path::new("/shared/out/a"), &args);
        assert!(e.starts_with("test -x '/opt/cos grf' || {"), "{e}");
        assert!(e.contains("test -d '/shared/out' || {") && e.contains("exit 97"), "{e}");
        assert!(
            e.ends_with(
                "exec '/opt/cos grf' 'train' '--set' 'combine='\\''x y'\\''' >> '/shared/out/a/train.log' 2>&1"
            ),
            "{e}"
        );
        // The command is what sh runs: the quoting round-trips.
        let out = std::process::Command::new("sh")
            .arg("-c")
            .arg(format!("printf '%s\\n' {}", sh_quote("a'b c")))
            .output()
            .unwrap();
        assert_eq!(String::from_utf8(out.stdout).unwrap(), "a'b c\n");
    }

    #[test]
    fn a_node_that_cannot_see_the_binary_or_the_results_fails_at_once_saying_which() {
        let run = |exe: &str, out: &str| {
            let e = entrypoint(Path::new(exe), Path::new(out), &Path::new(out).join("x"), &[]);
            std::process::Command::new("sh").arg("-c").arg(e).output().unwrap()
        };
        let out = run("/bin/true", "/nonexistent-cos-grf-results");
        assert_eq!(out.status.code(), Some(NOT_SHARED));
        let said = String::from_utf8_lossy(&out.stdout);
        assert!(said.contains("the results folder /nonexistent-cos-grf-results is not visible on node"), "{said}");
        let out = run("/nonexistent-cos-grf", "/tmp");
        assert_eq!(out.status.code(), Some(NOT_SHARED));
        assert!(String::from_utf8_lossy(&out.stdout).contains("the binary /nonexistent-cos-grf is not visible"));
    }

    #[test]
    fn a_job_names_its_node_by_address_and_id() {
        let info: JobInfo = serde_json::from_str(
            r#"{"status": "RUNNING", "driver_node_id": "a1d7f664f88e843f", "driver_agent_http_address": "http://192.0.2.2:52365"}"#,
        )
        .unwrap();
        assert_eq!(info.node(), "192.0.2.2 (a1d7f664)");
        assert!(!info.finished());
        let pending: JobInfo = serde_json::from_str(r#"{"status": "PENDING"}"#).unwrap();
        assert_eq!(pending.node(), "-");
    }

    #[test]
    fn an_address_that_is_no_url_or_no_dashboard_is_refused_with_the_fix() {
        let err = Jobs::connect("127.0.0.1:8265", None).err().unwrap().to_string();
        assert!(err.contains("expected the dashboard's URL"), "{err}");
        // Nothing listens on port 9 (discard) here.
        let quick = Duration::from_millis(5);
        let err = format!("{:#}", Jobs::connect_waiting("http://127.0.0.1:9", None, quick).err().unwrap());
        assert!(err.contains("no Ray dashboard answers") && err.contains("ray start --head"), "{err}");
        assert!(err.contains("no answer after 5 attempts"), "{err}");
        let err = Jobs::connect("https://127.0.0.1:8265", None).err().unwrap().to_string();
        assert!(err.contains("plain HTTP only") && err.contains("ssh -N -L"), "{err}");
    }

    /// A stand-in for a Ray dashboard on 127.0.0.1: each request, in order, gets what `script`
    /// returns for its head (the request line and headers); `None` drops the connection unanswered.
    fn fake_dashboard(script: impl Fn(usize, &str) -> Option<(u16, String)> + Send + 'static) -> String {
        use std::io::{Read, Write};
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let address = format!("http://{}", listener.local_addr().unwrap());
        std::thread::spawn(move || {
            for (n, stream) in listener.incoming().enumerate() {
                let Ok(mut stream) = stream else { return };
                let mut head = Vec::new();
                let mut byte = [0u8; 1];
                while !head.ends_with(b"\r\n\r\n") && stream.read(&mut byte).is_ok_and(|k| k == 1) {
                    head.push(byte[0]);
                }
                let head = String::from_utf8_lossy(&head).into_owned();
                let length = head
                    .lines()
                    .find_map(|l| l.to_ascii_lowercase().strip_prefix("content-length:").map(|v| v.trim().to_string()))
                    .and_then(|v| v.parse::<usize>().ok())
                    .unwrap_or(0);
                let mut body = vec![0u8; length];
                let _ = stream.read_exact(&mut body);
                if let Some((code, text)) = script(n, &head) {
                    let reply = format!(
                        "HTTP/1.1 {code} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{text}",
                        text.len()
                    );
                    let _ = stream.write_all(reply.as_bytes());
                }
            }
        });
        address
    }

    const VERSION: &str = r#"{"ray_version": "2.61.0"}"#;

    #[test]
    fn a_dashboard_that_wants_a_token_gets_it_and_one_that_refuses_it_says_so() {
        let address = fake_dashboard(|_, head| {
            let authorised = head.lines().any(|l| l.eq_ignore_ascii_case("authorization: Bearer s3cret"));
            Some(if authorised { (200, VERSION.to_string()) } else { (401, "Unauthorized".to_string()) })
        });
        let quick = Duration::from_millis(5);
        let err = format!("{:#}", Jobs::connect_waiting(&address, None, quick).err().unwrap());
        assert!(err.contains("HTTP 401") && err.contains("wants a token") && err.contains("RAY_AUTH_TOKEN"), "{err}");
        let wrong = format!("{:#}", Jobs::connect_waiting(&address, Some("guess".into()), quick).err().unwrap());
        assert!(wrong.contains("refused the token given"), "{wrong}");
        assert!(Jobs::connect_waiting(&address, Some("s3cret".into()), quick).is_ok());
    }

    #[test]
    fn dropped_connections_and_server_errors_are_retried_and_refusals_are_not() {
        // Two requests dropped, one answered 503, then the dashboard answers.
        let address = fake_dashboard(|n, _| match n {
            0 | 1 => None,
            2 => Some((503, "busy".into())),
            _ => Some((200, VERSION.into())),
        });
        assert!(Jobs::connect_waiting(&address, None, Duration::from_millis(5)).is_ok());
        // A refusal is an answer: the first 404 ends the call.
        let count = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let seen = count.clone();
        let address = fake_dashboard(move |n, _| {
            seen.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            Some(if n == 0 { (200, VERSION.into()) } else { (404, "Job not found".into()) })
        });
        let jobs = Jobs::connect_waiting(&address, None, Duration::from_millis(5)).unwrap();
        let err = format!("{:#}", jobs.info("cos-grf-x").err().unwrap());
        assert!(err.contains("HTTP 404"), "{err}");
        assert_eq!(count.load(std::sync::atomic::Ordering::SeqCst), 2, "not retried");
    }

    #[test]
    fn job_ids_are_one_path_segment() {
        assert_eq!(url_encode("cos-grf-dcn-4-cos-seed0-17-0"), "cos-grf-dcn-4-cos-seed0-17-0");
        assert_eq!(url_encode("a/b c?d"), "a%2Fb%20c%3Fd");
    }

    #[test]
    fn no_value_in_the_entrypoint_runs_as_shell_code() {
        let marker = std::env::temp_dir().join(format!("cos-grf-injected-{}", std::process::id()));
        let _ = std::fs::remove_file(&marker);
        let m = marker.display();
        // Results folders a node does not have, each trying another way to run code.
        for out in [
            format!("/x$(touch {m})"),
            format!("/x`touch {m}`"),
            format!("/x\"; touch {m}; \""),
            format!("/x'; touch {m}; '"),
            format!("/x\ntouch {m}"),
        ] {
            let e = entrypoint(Path::new("/bin/true"), Path::new(&out), &Path::new(&out).join("run"), &[]);
            let result = std::process::Command::new("sh").arg("-c").arg(&e).output().unwrap();
            assert_eq!(result.status.code(), Some(NOT_SHARED), "{out:?}: {e}");
            assert!(
                String::from_utf8_lossy(&result.stdout).contains(&format!("the results folder {out} is not visible"))
            );
            assert!(!marker.exists(), "{out:?} ran code: {e}");
        }
    }
}
