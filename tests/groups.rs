//! The groups of a CoS run, seen as a user sees them: the per-update columns of `train.csv`,
//! `eval --groups` (do the groups matter to the policy?), the traced groups against what the
//! agents did, and the VQ presets.

use std::process::Output;

fn cos_grf(args: &[&str]) -> Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_cos-grf")).args(args).output().expect("the binary runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// The mean KL printed by `eval --groups`.
fn printed_kl(said: &str) -> f64 {
    let tail = said.split("mean KL(learned || ").nth(1).expect("a KL line");
    tail.split(") ").nth(1).and_then(|t| t.split_whitespace().next()).and_then(|v| v.parse().ok()).expect("a number")
}

#[test]
fn eval_groups_replaces_them_and_says_what_it_cost() {
    let dir = std::env::temp_dir().join(format!("cos-grf-groups-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = dir.join("cos");
    let run = run.to_str().unwrap();
    // Four updates of dcn-2 with the GCP acting from the start: its head reads nothing but e^j.
    let train = cos_grf(&[
        "train",
        "dcn-2",
        "--variant",
        "cos",
        "--steps",
        "6400",
        "--quiet",
        "--run-dir",
        run,
        "--eval-episodes",
        "8",
        "--set",
        "vq_preset=grouped",
        "--set",
        "jump=0",
        "--set",
        "jump_ramp=0",
    ]);
    assert!(train.status.success(), "{}", text(&train.stderr));

    // Every update row says how the groups stood.
    let rows = std::fs::read_to_string(dir.join("cos/train.csv")).unwrap();
    let mut lines = rows.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no {name} column"));
    for line in lines {
        let cells: Vec<&str> = line.split(',').collect();
        let shares: Vec<f64> = cells[column("group_shares")].split(' ').map(|v| v.parse().unwrap()).collect();
        assert_eq!(shares.len(), 2, "one share per entry (K = 2 agents): {line}");
        assert!((shares.iter().sum::<f64>() - 1.0).abs() < 1e-3, "{shares:?}");
        for name in ["one_group_share", "group_keep_rate"] {
            let v: f64 = cells[column(name)].parse().unwrap();
            assert!((0.0..=1.0).contains(&v), "{name} = {v}");
        }
        assert!(cells[column("z_spread")].parse::<f64>().unwrap() > 0.0);
        assert_eq!(cells[column("entry_shift")].split(' ').count(), 2);
    }

    let learned = cos_grf(&["eval", "--checkpoint", run, "--episodes", "8"]);
    assert!(learned.status.success(), "{}", text(&learned.stderr));
    assert!(!text(&learned.stdout).contains("mean KL"), "no replacement, no comparison");

    let trace = dir.join("shuffled");
    let shuffled = cos_grf(&[
        "eval",
        "--checkpoint",
        run,
        "--episodes",
        "8",
        "--groups",
        "shuffle",
        "--trace",
        "--out",
        trace.to_str().unwrap(),
    ]);
    let said = text(&shuffled.stdout);
    assert!(shuffled.status.success(), "{}", text(&shuffled.stderr));
    assert!(said.contains("learned groups, 8 episodes") && said.contains("groups shuffle, 8 episodes"), "{said}");
    assert!(said.contains("groups shuffle against learned: end step"), "{said}");
    // The GCP reads only e^j: another entry gives another action distribution.
    assert!(printed_kl(&said) > 0.0, "{said}");
    assert!(said.contains("groups against destination landmark"), "{said}");
    let labels = std::fs::read_to_string(trace.join("group_labels.csv")).unwrap();
    assert!(
        labels.starts_with(
            "kind,group,label,agent_steps,share_of_group,nmi,nmi_by_y,nmi_within,nmi_within_chance,purity"
        ),
        "{labels}"
    );
    let episodes = std::fs::read_to_string(trace.join("episodes.csv")).unwrap();
    assert!(episodes.lines().next().unwrap().ends_with("group_kl"), "{episodes}");

    // Every agent in entry 0: a fixed group, and an entry the codebook does not have.
    let fixed = cos_grf(&["eval", "--checkpoint", run, "--episodes", "8", "--groups", "fixed:0"]);
    assert!(fixed.status.success() && text(&fixed.stdout).contains("groups fixed:0 against learned"));
    let beyond = cos_grf(&["eval", "--checkpoint", run, "--episodes", "8", "--groups", "fixed:2"]);
    assert!(!beyond.status.success());
    assert!(text(&beyond.stderr).contains("this codebook has 2 entries, 0 to 1"), "{}", text(&beyond.stderr));
    let garbled = cos_grf(&["eval", "--checkpoint", run, "--groups", "some"]);
    assert!(text(&garbled.stderr).contains("expected learned, shuffle or fixed:K"), "{}", text(&garbled.stderr));

    // MAPPO has no groups to replace.
    let mappo = dir.join("mappo");
    let mappo = mappo.to_str().unwrap();
    let train = cos_grf(&["train", "dcn-2", "--variant", "mappo", "--steps", "1600", "--quiet", "--run-dir", mappo]);
    assert!(train.status.success(), "{}", text(&train.stderr));
    let refused = cos_grf(&["eval", "--checkpoint", mappo, "--groups", "shuffle"]);
    assert!(!refused.status.success());
    assert!(text(&refused.stderr).contains("and mappo has none"), "{}", text(&refused.stderr));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_vq_preset_expands_into_its_settings_and_named_keys_win() {
    // The printed configuration's `[train.vq]` table, keys with their values as TOML writes them.
    let vq_of = |said: &str| -> Vec<String> {
        let printed: toml::Table = toml::from_str(said).unwrap_or_else(|e| panic!("{e}:\n{said}"));
        printed["train"]["vq"].as_table().unwrap().iter().map(|(k, v)| format!("{k} = {v}")).collect()
    };
    let grouped = cos_grf(&["config", "dcn-4", "--set", "vq.preset=grouped"]);
    let said = text(&grouped.stdout);
    assert!(grouped.status.success(), "{}", text(&grouped.stderr));
    let vq = vq_of(&said);
    for line in ["space = \"sphere\"", "codebook_update = \"gradient\"", "split_coef = 0.1", "beta = 1.0"] {
        assert!(vq.contains(&line.to_string()), "{line} missing from:\n{said}");
    }
    // The old flat name of the preset key says the same.
    assert_eq!(text(&cos_grf(&["config", "dcn-4", "--set", "vq_preset=grouped"]).stdout), said);
    // The default is the paper's reading.
    let default = text(&cos_grf(&["config", "dcn-4"]).stdout);
    let vq = vq_of(&default);
    assert!(vq.contains(&"space = \"raw\"".into()) && vq.contains(&"split_coef = 0.0".into()), "{default}");
    // In a scenario file, the table's own keys win over its preset, in the nested form and in
    // the flat one.
    let dir = std::env::temp_dir().join(format!("cos-grf-preset-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("dcn-4-grouped.toml");
    let head = "description = \"d\"\n[env]\nkind = \"cn\"\nlandmarks = 2\nactions = \"discrete\"\n";
    for train in ["[train.vq]\npreset = \"grouped\"\nbeta = 0.5\n", "[train]\nvq_preset = \"grouped\"\nvq_beta = 0.5\n"]
    {
        std::fs::write(&file, format!("{head}{train}")).unwrap();
        let from_file = text(&cos_grf(&["config", file.to_str().unwrap()]).stdout);
        let vq = vq_of(&from_file);
        assert!(vq.contains(&"space = \"sphere\"".into()) && vq.contains(&"beta = 0.5".into()), "{from_file}");
    }
    std::fs::write(&file, format!("{head}[train.vq]\npreset = \"groupy\"\n")).unwrap();
    let bad = cos_grf(&["config", file.to_str().unwrap()]);
    assert!(
        text(&bad.stderr).contains("vq.preset = \"groupy\": unknown preset; valid: paper, grouped"),
        "{}",
        text(&bad.stderr)
    );
    let unknown = cos_grf(&["config", "dcn-4", "--set", "vq.preset=groupy"]);
    assert!(text(&unknown.stderr).contains("unknown preset"), "{}", text(&unknown.stderr));
    // vq.token = intention reads CN's landmarks: refused on GRF, before any engine starts.
    let grf = cos_grf(&["config", "3vs1", "--set", "vq.token=intention"]);
    assert!(text(&grf.stderr).contains("vq.token = \"intention\" reads CN's landmarks"), "{}", text(&grf.stderr));
    std::fs::remove_dir_all(&dir).unwrap();
}
