//! The binary as a user runs it: subcommands, errors that name the fix, and a set-up that needs no
//! environment variable at run time.

use std::process::{Command, Output};

fn cos_grf(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cos-grf")).args(args).output().expect("the binary runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn help_lists_the_subcommands() {
    let out = cos_grf(&["--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    for sub in ["train", "eval", "bench", "scenarios", "doctor"] {
        assert!(help.contains(sub), "{sub} missing from:\n{help}");
    }
}

#[test]
fn eval_of_a_missing_checkpoint_says_what_is_missing() {
    let out = cos_grf(&["eval", "counterattack_hard", "--checkpoint", "/nonexistent"]);
    assert!(!out.status.success());
    let err = text(&out.stderr);
    assert!(err.contains("/nonexistent is not a run folder"), "{err}");
}

#[test]
fn an_unknown_scenario_lists_the_valid_ones() {
    let out = cos_grf(&["train", "4vs1"]);
    assert!(!out.status.success());
    let err = text(&out.stderr);
    assert!(err.contains("unknown scenario \"4vs1\"") && err.contains("3vs1") && err.contains("dcn-10"), "{err}");
}

#[test]
fn scenarios_lists_shapes() {
    let out = cos_grf(&["scenarios"]);
    assert!(out.status.success());
    let listing = text(&out.stdout);
    let dcn10 = listing.lines().find(|l| l.starts_with("dcn-10")).expect("dcn-10 listed");
    let fields: Vec<_> = dcn10.split_whitespace().collect();
    assert_eq!(&fields[1..4], ["10", "32", "321"], "{dcn10}: the state ends with the time left");
}

/// The binary finds libtorch, libpython and the venv's packages with an empty environment:
/// no PATH, no LD_LIBRARY_PATH, no PYTHONHOME, no VIRTUAL_ENV.
#[test]
fn doctor_passes_with_an_empty_environment() {
    let out = Command::new(env!("CARGO_BIN_EXE_cos-grf")).arg("doctor").env_clear().output().unwrap();
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "doctor failed:\n{stdout}\n{}", text(&out.stderr));
    assert!(stdout.contains("libtorch: ok"), "{stdout}");
    let devices = stdout.lines().find_map(|l| l.strip_prefix("devices: ")).expect("devices reported");
    assert!(devices.contains("CUDA device(s)") || devices.starts_with("CPU only ("), "{devices}");
    let exe = stdout.lines().find_map(|l| l.strip_prefix("python.executable: ")).expect("executable reported");
    assert!(exe.ends_with(".venv/bin/python"), "embedded Python is not the venv's: {exe}");
    assert!(stdout.contains("python.engine: ok") && stdout.contains("python.gfootball: 2.10.2"), "{stdout}");
}

#[test]
fn a_missing_venv_names_the_set_up_command() {
    let out = Command::new(env!("CARGO_BIN_EXE_cos-grf"))
        .arg("doctor")
        .env("COS_GRF_PYTHON", "/nonexistent/.venv/bin/python")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = text(&out.stderr);
    assert!(err.contains("venv is missing") && err.contains("make setup"), "{err}");
}

#[test]
fn the_cn_benchmark_prints_and_writes_its_figures() {
    let csv = std::env::temp_dir().join(format!("cos-grf-bench-{}.csv", std::process::id()));
    let out = cos_grf(&[
        "bench",
        "cn",
        "--agents",
        "4",
        "--batches",
        "1,8",
        "--seconds",
        "0.05",
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let table = text(&out.stdout);
    assert!(table.contains("env steps/s") && table.contains("agent steps/s"), "{table}");
    let rows = std::fs::read_to_string(&csv).unwrap();
    let lines: Vec<_> = rows.lines().collect();
    assert_eq!(lines[0], "implementation,agents,batch,env_steps_per_s,agent_steps_per_s,note");
    assert_eq!(lines.len(), 3, "{rows}");
    for line in &lines[1..] {
        let fields: Vec<_> = line.split(',').collect();
        let (env_rate, agent_rate): (f64, f64) = (fields[3].parse().unwrap(), fields[4].parse().unwrap());
        assert!(env_rate > 0.0 && (agent_rate - 4.0 * env_rate).abs() < 1e-6 * agent_rate, "{line}");
    }
    std::fs::remove_file(csv).unwrap();
}

/// One row per scenario x environments x device x variant, with the ratios to MAPPO on the
/// same device and to the CPU.
#[test]
fn the_training_benchmark_measures_each_device_against_the_cpu() {
    let out = cos_grf(&[
        "bench",
        "train",
        "--scenarios",
        "dcn-2",
        "--variants",
        "cos,mappo",
        "--updates",
        "1",
        "--envs",
        "2,4",
        "--devices",
        "cpu,auto",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let table = text(&out.stdout);
    assert!(table.contains("devices: cpu = Cpu, auto = "), "{table}");
    let rows: Vec<Vec<&str>> =
        table.lines().filter(|l| l.starts_with("dcn-2")).map(|l| l.split_whitespace().collect()).collect();
    assert_eq!(rows.len(), 8, "{table}");
    for row in &rows {
        let [_, envs, device, variant, rate, x_mappo, x_cpu] = row[..] else { panic!("{row:?}") };
        assert!(["2", "4"].contains(&envs) && ["cpu", "auto"].contains(&device), "{row:?}");
        assert!(rate.parse::<f64>().unwrap() > 0.0, "{row:?}");
        let ratio = |r: &str| r.parse::<f64>().unwrap();
        if variant == "mappo" {
            assert_eq!(ratio(x_mappo), 1.0, "{row:?}");
        }
        if device == "cpu" {
            assert_eq!(ratio(x_cpu), 1.0, "{row:?}");
        }
        assert!(ratio(x_mappo) > 0.0 && ratio(x_cpu) > 0.0, "{row:?}");
    }
    let bad = cos_grf(&["bench", "train", "--devices", "tpu"]);
    assert!(!bad.status.success() && text(&bad.stderr).contains("expected auto, cpu, cuda or cuda:N"));
}

#[test]
fn the_benchmark_rejects_bad_input_with_the_fix() {
    let out = cos_grf(&["bench", "cn", "--agents", "5"]);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("--agents 5"), "{}", text(&out.stderr));
    let out = cos_grf(&[
        "bench",
        "cn",
        "--agents",
        "4",
        "--batches",
        "1",
        "--seconds",
        "0.01",
        "--peers",
        "/nonexistent/python",
    ]);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("make bench-venv"), "{}", text(&out.stderr));
}

#[test]
fn config_prints_what_train_runs_and_it_parses_back() {
    let out = cos_grf(&["config", "dcn-4", "--variant", "mappo", "--seed", "3", "--set", "jump=0.5"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let printed: toml::Table = toml::from_str(&text(&out.stdout)).expect("the output is TOML");
    let parsed: cos_grf::config::TrainConfig = printed["train"].clone().try_into().expect("a [train] table");
    let scenario = cos_grf::scenario::Scenario::load("dcn-4").unwrap();
    let want = {
        let mut c = cos_grf::config::TrainConfig {
            variant: cos_grf::config::Variant::Mappo,
            seed: 3,
            ..scenario.train.clone().unwrap()
        };
        c.cos.jump = 0.5;
        c
    };
    assert_eq!(parsed, want);
    assert_eq!(want.ppo.actor_lr, 7e-4, "the scenario's [train] table is applied, not only the built-in defaults");
    let bad = cos_grf(&["config", "dcn-4", "--set", "jumpp=0.5"]);
    assert!(!bad.status.success());
    assert!(text(&bad.stderr).contains("--set jumpp: unknown training option"), "{}", text(&bad.stderr));
}

/// Two MAPPO updates of dcn-2 (16 environments x 100 steps each) into `run_dir`.
fn train_two_mappo_updates(run_dir: &str, extra: &[&str]) {
    let args = ["train", "dcn-2", "--variant", "mappo", "--steps", "3200", "--run-dir", run_dir, "--quiet"];
    let train = cos_grf(&[args.as_slice(), extra].concat());
    assert!(train.status.success(), "{}", text(&train.stderr));
}

#[test]
fn eval_without_a_scenario_uses_the_one_the_checkpoint_records() {
    let dir = std::env::temp_dir().join(format!("cos-grf-eval-default-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run_dir = dir.to_str().unwrap();
    train_two_mappo_updates(run_dir, &["--eval-episodes", "4"]);
    let eval = cos_grf(&["eval", "--checkpoint", run_dir, "--episodes", "6"]);
    assert!(eval.status.success(), "{}", text(&eval.stderr));
    let said = text(&eval.stdout);
    assert!(said.contains("mappo on dcn-2 after 3200 steps, 6 episodes"), "{said}");
    let random = cos_grf(&["eval", "--random"]);
    assert!(!random.status.success(), "--random without a scenario is refused");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_runs_own_sampled_evaluation_is_the_one_eval_repeats_from_its_checkpoint() {
    let dir = std::env::temp_dir().join(format!("cos-grf-eval-repeat-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run_dir = dir.join("run");
    let out_dir = dir.join("eval");
    // An evaluation after each update: the last one follows an earlier evaluation and an update.
    train_two_mappo_updates(run_dir.to_str().unwrap(), &["--eval-interval", "1600", "--eval-episodes", "6"]);
    let eval = cos_grf(&[
        "eval",
        "--checkpoint",
        run_dir.to_str().unwrap(),
        "--episodes",
        "6",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(eval.status.success(), "{}", text(&eval.stderr));
    let run_rows = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    let again = std::fs::read_to_string(out_dir.join("summary.csv")).unwrap();
    let (header, rows) = run_rows.split_once('\n').unwrap();
    assert_eq!(rows.lines().count(), 2, "{run_rows}");
    assert_eq!(again.lines().next(), Some(header), "summary.csv has eval.csv's columns");
    assert_eq!(again.lines().nth(1), rows.lines().last(), "the run's last evaluation and `eval` of its checkpoint");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_quiet_resumed_value_based_run_says_its_replay_buffer_starts_empty() {
    let dir = std::env::temp_dir().join(format!("cos-grf-cli-buffer-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run_dir = dir.to_str().unwrap();
    // One update of dcn-2 (16 environments x 100 steps), then one more after a resume.
    let fresh = cos_grf(&["train", "dcn-2", "--variant", "vdn", "--steps", "1600", "--quiet", "--run-dir", run_dir]);
    assert!(fresh.status.success(), "{}", text(&fresh.stderr));
    assert!(!text(&fresh.stderr).contains("replay buffer"), "a quiet fresh run prints nothing of it");
    let resumed = cos_grf(&["train", "--resume", run_dir, "--steps", "3200", "--quiet"]);
    let err = text(&resumed.stderr);
    assert!(resumed.status.success(), "{err}");
    assert!(err.contains("replay buffer: up to 5000 episodes") && err.contains("this resumed run refills it"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn the_training_benchmark_measures_beside_other_runs_and_stops_them() {
    let out =
        cos_grf(&["bench", "train", "--scenarios", "dcn-2", "--variants", "mappo", "--updates", "1", "--beside", "1"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let table = text(&out.stdout);
    let line = table.lines().find(|l| l.contains("beside 1 other run(s)")).unwrap_or_else(|| panic!("{table}"));
    let ratio = |after: &str| -> f64 {
        line.split(after).nth(1).and_then(|t| t.split([';', ',']).next()).and_then(|v| v.trim().parse().ok()).unwrap()
    };
    assert!(ratio("x solo ") > 0.0, "{line}");
    assert!(line.contains("they made"), "{line}");
    // The runs it started beside itself are gone, their folders with them.
    let left: Vec<_> = std::fs::read_dir(std::env::temp_dir())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("cos-grf-bench-beside-"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
