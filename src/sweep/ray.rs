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
}

/// The Jobs API of one cluster.
pub struct Jobs {
    base: String,
    agent: ureq::Agent,
}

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
    /// Checks that a Ray dashboard answers at `address`.
    pub fn connect(address: &str) -> Result<Jobs> {
        let base = address.trim_end_matches('/').to_string();
        if !base.starts_with("http://") && !base.starts_with("https://") {
            bail!("--ray {address}: expected the dashboard's URL, e.g. http://HEAD:8265");
        }
        let agent = ureq::AgentBuilder::new().timeout(Duration::from_secs(30)).build();
        let jobs = Jobs { base, agent };
        let version: serde_json::Value = jobs.get("/api/version").with_context(|| {
            format!(
                "no Ray dashboard answers at {address}: start a cluster with `ray start --head` (and \
                 `ray start --address HEAD:6379` on the other nodes; README, \"Sweeps on a Ray cluster\")"
            )
        })?;
        if version.get("ray_version").is_none() {
            bail!("{address} answered, but not as a Ray dashboard: {version}");
        }
        Ok(jobs)
    }

    fn get(&self, path: &str) -> Result<serde_json::Value> {
        let response = self.agent.get(&format!("{}{path}", self.base)).call().map_err(api_error)?;
        Ok(response.into_json()?)
    }

    fn post(&self, path: &str, body: serde_json::Value) -> Result<serde_json::Value> {
        let response = self.agent.post(&format!("{}{path}", self.base)).send_json(body).map_err(api_error)?;
        Ok(response.into_json()?)
    }

    pub fn submit(&self, id: &str, entrypoint: &str, cpus: f64) -> Result<()> {
        let body = serde_json::json!({ "entrypoint": entrypoint, "submission_id": id, "entrypoint_num_cpus": cpus });
        self.post("/api/jobs/", body).with_context(|| format!("Ray refused job {id}"))?;
        Ok(())
    }

    pub fn info(&self, id: &str) -> Result<JobInfo> {
        Ok(serde_json::from_value(self.get(&format!("/api/jobs/{id}"))?)?)
    }

    pub fn logs(&self, id: &str) -> Result<String> {
        let logs = self.get(&format!("/api/jobs/{id}/logs"))?;
        Ok(logs.get("logs").and_then(|l| l.as_str()).unwrap_or_default().to_string())
    }

    pub fn stop(&self, id: &str) -> Result<()> {
        self.post(&format!("/api/jobs/{id}/stop"), serde_json::json!({}))?;
        Ok(())
    }
}

fn api_error(e: ureq::Error) -> anyhow::Error {
    match e {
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
    let missing = |what: &str, path: &str| {
        format!(
            "{{ echo \"cos-grf sweep: {what} {path} is not visible on node $(hostname): the binary and the results \
             folder must be on a filesystem every node sees, at the same path\"; exit {NOT_SHARED}; }}"
        )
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
        EnvConfig::Cn(_) => config.threads.max(config.update_threads).max(1),
        EnvConfig::Grf(_) => {
            let workers = if config.workers == 0 { config.num_envs.min(8) } else { config.workers };
            workers.div_ceil(4).max(config.threads)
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
    let jobs = Jobs::connect(&options.address)?;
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
    loop {
        if let Some(signal) = crate::stop::requested() {
            for flight in &flights {
                let _ = jobs.stop(&flight.id);
            }
            bail!(
                "stopped (signal {signal}): asked Ray to stop {} running jobs (each stops at its last update); run the \
                 same sweep again to resume them",
                flights.len()
            );
        }
        while flights.len() < spec.parallel {
            let Some((cell, attempt)) = queue.pop_front() else { break };
            // A retried cell may have left a checkpoint: plan it again.
            let cell_now = Cell { todo: todo(&cell.dir, &scenario, &cell.config)?, ..cell.clone() };
            let cpus = cpus_needed(&scenario, &cell_now);
            let args = spec.train_args(&cell_now, Some(cpus));
            let id = format!("cos-grf-{}-{}-seed{}-{stamp}-{attempt}", scenario.name, cell.variant.name(), cell.seed);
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
        let err = Jobs::connect("127.0.0.1:8265").err().unwrap().to_string();
        assert!(err.contains("expected the dashboard's URL"), "{err}");
        // Nothing listens on port 9 (discard) here.
        let err = format!("{:#}", Jobs::connect("http://127.0.0.1:9").err().unwrap());
        assert!(err.contains("no Ray dashboard answers") && err.contains("ray start --head"), "{err}");
    }
}
