//! `cos-grf sweep --ray` against a real local Ray cluster (a head and one more node on
//! 127.0.0.1), started from the project's `.venv-ray` (`make ray-venv`; `make test` makes it)
//! and stopped whatever happens. Skipped, saying so, where that venv is absent.

use std::net::TcpListener;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A port nothing listens on now.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The cluster's `ray start --block` processes, each leading a process group of its own; a
/// temporary folder that names only this cluster's processes.
struct Cluster {
    nodes: Vec<Child>,
    temp: PathBuf,
    dashboard: String,
}

impl Cluster {
    fn start(ray: &Path) -> Cluster {
        let temp = PathBuf::from(format!("/tmp/cosgrf-ray-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&temp);
        let (gcs, dashboard) = (free_port(), free_port());
        let node = |args: Vec<String>| -> Child {
            Command::new(ray)
                .arg("start")
                .args(args)
                .args(["--block", "--disable-usage-stats"])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .process_group(0)
                .spawn()
                .expect("ray start")
        };
        let head = node(vec![
            "--head".into(),
            format!("--port={gcs}"),
            "--dashboard-host=127.0.0.1".into(),
            format!("--dashboard-port={dashboard}"),
            format!("--ray-client-server-port={}", free_port()),
            format!("--dashboard-agent-listen-port={}", free_port()),
            format!("--metrics-export-port={}", free_port()),
            "--num-cpus=2".into(),
            format!("--temp-dir={}", temp.display()),
        ]);
        let mut cluster = Cluster { nodes: vec![head], temp, dashboard: format!("http://127.0.0.1:{dashboard}") };
        cluster.wait_for_dashboard();
        let worker = node(vec![
            format!("--address=127.0.0.1:{gcs}"),
            format!("--dashboard-agent-listen-port={}", free_port()),
            format!("--metrics-export-port={}", free_port()),
            "--num-cpus=1".into(),
        ]);
        cluster.nodes.push(worker);
        cluster
    }

    fn wait_for_dashboard(&self) {
        let started = Instant::now();
        while started.elapsed() < Duration::from_secs(180) {
            let version = Command::new("curl").args(["-sf", &format!("{}/api/version", self.dashboard)]).output();
            if version.is_ok_and(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).contains("ray_version")) {
                return;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        panic!("the Ray dashboard did not come up in 180 s");
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        // `ray start --block` stops its node's processes on SIGTERM; whatever is left of this
        // cluster still names its temporary folder on its command line.
        for node in &mut self.nodes {
            unsafe { libc::kill(-(node.id() as i32), libc::SIGTERM) };
        }
        let started = Instant::now();
        for node in &mut self.nodes {
            while node.try_wait().ok().flatten().is_none() && started.elapsed() < Duration::from_secs(30) {
                std::thread::sleep(Duration::from_millis(200));
            }
            unsafe { libc::kill(-(node.id() as i32), libc::SIGKILL) };
            let _ = node.wait();
        }
        let _ = Command::new("pkill").args(["-9", "-f", &self.temp.display().to_string()]).status();
        let _ = std::fs::remove_dir_all(&self.temp);
    }
}

fn sweep(args: &[&str], out: &Path, ray: Option<&str>) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_cos-grf"));
    command.arg("sweep").args(args).arg("--out").arg(out);
    if let Some(address) = ray {
        command.args(["--ray", address]);
    }
    let out = command.output().unwrap();
    eprintln!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

/// Every file of a run folder, relative to it, but the logs (whose text differs).
fn files(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_none_or(|e| e != "log") {
                out.push(path.strip_prefix(dir).unwrap().display().to_string());
            }
        }
    }
    out.sort();
    out
}

fn header_and_rows(path: &Path) -> (Vec<String>, usize) {
    let mut reader = csv::Reader::from_path(path).unwrap();
    let header = reader.headers().unwrap().iter().map(String::from).collect();
    (header, reader.records().count())
}

fn finished(dir: &Path) -> (bool, u64) {
    let meta = cos_grf::train::checkpoint::load_meta(dir).unwrap();
    (meta.finished, meta.step)
}

/// The sweep arguments of one dcn-2 MAPPO run of 100 updates that checkpoints after each.
fn one_long_run(seed: u64) -> Vec<String> {
    let args = format!("dcn-2 --variants mappo --seeds {seed} --steps 160000 --set checkpoint_interval=1");
    args.split(' ').map(String::from).chain(["--set".into(), "eval_interval=1000000".into()]).collect()
}

/// Starts a sweep of `args` on the cluster and returns it, with its run's folder, once that
/// run has written its first checkpoint.
fn sweep_until_first_checkpoint(args: &[String], out: &Path, address: &str, seed: u64) -> (Child, PathBuf) {
    let child = Command::new(env!("CARGO_BIN_EXE_cos-grf"))
        .arg("sweep")
        .args(args)
        .arg("--out")
        .arg(out)
        .args(["--ray", address])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let run = out.join(format!("dcn-2/mappo/seed{seed}"));
    let started = Instant::now();
    while !run.join("checkpoints/latest.toml").exists() {
        assert!(started.elapsed() < Duration::from_secs(180), "no checkpoint in 180 s");
        std::thread::sleep(Duration::from_millis(200));
    }
    (child, run)
}

#[test]
fn a_sweep_runs_on_a_ray_cluster_as_it_runs_here_skips_what_is_done_and_resumes_what_was_stopped() {
    let ray = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-ray/bin/ray");
    if !ray.exists() {
        eprintln!("SKIPPED: no {} (make ray-venv creates it)", ray.display());
        return;
    }
    let root = std::env::temp_dir().join(format!("cos-grf-ray-sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let cluster = Cluster::start(&ray);
    let address = cluster.dashboard.clone();
    let grid = ["dcn-2", "--variants", "mappo,cos", "--seeds", "0..2", "--steps", "3200", "--parallel", "3"];
    let grid: Vec<&str> = grid.iter().copied().chain(["--set", "eval_episodes=8"]).collect();

    // The same grid here and on the cluster: the same run folders.
    let (local, remote) = (root.join("local"), root.join("ray"));
    assert!(sweep(&grid, &local, None).status.success());
    let out = sweep(&grid, &remote, Some(&address));
    assert!(out.status.success());
    let said = String::from_utf8_lossy(&out.stdout);
    assert_eq!(said.matches("submit  cos-grf-dcn-2-").count(), 4, "{said}");
    assert_eq!(said.matches("succeeded cos-grf-dcn-2-").count(), 4, "{said}");
    assert!(said.contains("runs: 4 done, 0 running, 0 pending, 0 failed of 4"), "{said}");
    for variant in ["mappo", "cos"] {
        for seed in ["seed0", "seed1"] {
            let (a, b) = (local.join("dcn-2").join(variant).join(seed), remote.join("dcn-2").join(variant).join(seed));
            assert_eq!(files(&a), files(&b), "{variant} {seed}");
            for csv in ["train.csv", "eval.csv"] {
                assert_eq!(header_and_rows(&a.join(csv)), header_and_rows(&b.join(csv)), "{variant} {seed} {csv}");
            }
            assert_eq!(finished(&b), (true, 3200), "{variant} {seed}");
            assert!(std::fs::read_to_string(b.join("train.log")).unwrap().contains("final evaluation"));
        }
    }
    // Again: everything is finished, nothing is submitted.
    let out = sweep(&grid, &remote, Some(&address));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && said.matches("skip ").count() == 4 && !said.contains("submit"), "{said}");

    // A run stopped mid-way (Ctrl-C to the sweep stops its jobs) is resumed by the next sweep.
    let long = one_long_run(7);
    let (child, run) = sweep_until_first_checkpoint(&long, &remote, &address, 7);
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let stopped = child.wait_with_output().unwrap();
    let said = String::from_utf8_lossy(&stopped.stdout);
    assert!(!stopped.status.success(), "{said}");
    let (done, step) = {
        let started = Instant::now();
        // The job stops at its last update and checkpoints it.
        loop {
            let log = std::fs::read_to_string(run.join("train.log")).unwrap_or_default();
            if log.contains("--resume") || started.elapsed() > Duration::from_secs(60) {
                break finished(&run);
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    };
    assert!(!done && step < 160_000, "stopped mid-way: finished {done}, step {step}");
    let long: Vec<&str> = long.iter().map(String::as_str).collect();
    let out = sweep(&long, &remote, Some(&address));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && said.contains("(resume, 1 CPUs)"), "{said}");
    assert_eq!(finished(&run), (true, 160_000));
    let (_, rows) = header_and_rows(&run.join("train.csv"));
    assert_eq!(rows, 100, "every update once, across the stop");

    // A job that dies (its trainer killed) is reported with its log's tail and started again,
    // resuming its checkpoint.
    let dying = one_long_run(8);
    let (child, run) = sweep_until_first_checkpoint(&dying, &remote, &address, 8);
    let killed = Command::new("pkill").args(["-9", "-f", &run.display().to_string()]).status().unwrap();
    assert!(killed.success(), "the trainer was found");
    let out = child.wait_with_output().unwrap();
    let said = String::from_utf8_lossy(&out.stdout);
    eprintln!("{said}");
    assert!(out.status.success(), "{said}");
    assert!(said.contains("FAILED  cos-grf-dcn-2-mappo-seed8-") && said.contains("exit code -9"), "{said}");
    assert!(said.contains("retry   ") && said.contains("(resume, 1 CPUs)"), "{said}");
    assert_eq!(finished(&run), (true, 160_000));
    drop(cluster);
    std::fs::remove_dir_all(&root).unwrap();
}
