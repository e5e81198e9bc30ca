//! Scenarios: one TOML file each in `scenarios/`, embedded in the binary at build time, or any
//! `.toml` file given by path. Unknown names, unknown fields and bad values are errors that say
//! what is valid.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::env::cn::CnConfig;

mod embedded {
    include!(concat!(env!("OUT_DIR"), "/scenarios.rs"));
}

/// A GRF academy scenario, as its `[env]` table states it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GrfConfig {
    /// The gfootball scenario name, e.g. `academy_3_vs_1_with_keeper`.
    pub engine_scenario: String,
    /// Left-team players under our control (the keeper excluded).
    pub controlled_players: usize,
    pub representation: String,
    pub rewards: String,
    /// The most steps an episode lasts: the academy scenarios set `game_duration = 400`, and
    /// gfootball ends such an episode at its 401st `step()`.
    #[serde(default = "academy_episode_limit")]
    pub episode_limit: usize,
}

fn academy_episode_limit() -> usize {
    401
}

impl GrfConfig {
    pub fn validate(&self) -> Result<()> {
        if !(1..=11).contains(&self.controlled_players) {
            bail!("env.controlled_players = {}: must be between 1 and 11", self.controlled_players);
        }
        if self.representation != "simple115v2" {
            bail!("env.representation = {:?}: only \"simple115v2\" is supported", self.representation);
        }
        if self.episode_limit == 0 {
            bail!("env.episode_limit = 0: an episode must last at least one step (the academy scenarios end at 401)");
        }
        Ok(())
    }
}

/// Which environment a scenario runs, with its settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EnvConfig {
    Cn(CnConfig),
    Grf(GrfConfig),
}

impl EnvConfig {
    /// The shapes of the scenario's environment, without building one.
    pub fn info(&self) -> crate::env::EnvInfo {
        match self {
            EnvConfig::Cn(cn) => cn.info(),
            EnvConfig::Grf(grf) => crate::env::grf::info(grf),
        }
    }

    /// The names of the discrete actions, by index (none for continuous ones).
    pub fn action_names(&self) -> &'static [&'static str] {
        match self {
            EnvConfig::Cn(cn) if cn.actions == crate::env::cn::CnActions::Discrete => {
                &crate::env::cn::rules::DISCRETE_NAMES
            }
            EnvConfig::Cn(_) => &[],
            EnvConfig::Grf(_) => &crate::python::engine::ACTION_NAMES,
        }
    }
}

/// A scenario's name (its file's stem) names run folders and report files: it must be one plain
/// path component, so that nothing made from it lands outside the folder it is meant for.
pub fn check_name(name: &str) -> Result<()> {
    let plain = !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains(['/', '\\'])
        && !name.chars().any(char::is_control);
    if !plain {
        bail!(
            "scenario name {name:?} cannot name a folder or file: rename the scenario file (letters, digits, '-', '_' \
             and '.' make a safe name; not '..', '/' or control characters)"
        );
    }
    Ok(())
}

/// A scenario file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// The name it was loaded by (file stem); not part of the file.
    #[serde(skip)]
    pub name: String,
    pub description: String,
    pub env: EnvConfig,
    /// Training defaults of this scenario (any `TrainConfig` field; the rest keep their defaults).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train: Option<TrainConfig>,
    /// The paper's mean end steps on this scenario, by variant name (what `report` measures
    /// each run against).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub paper_end_steps: std::collections::BTreeMap<String, f64>,
    /// Published figures to mark on the evaluation curves (`[[references]]`): an anchor's
    /// final win rate, say, where the paper gives none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub references: Vec<Reference>,
}

/// A published figure for one variant on one of the evaluation curves' metrics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    pub metric: ReferenceMetric,
    pub variant: crate::config::Variant,
    pub value: f64,
    /// Where it comes from and at what budget, as the picture's legend shows it.
    pub source: String,
}

/// The evaluation curves a [`Reference`] can mark.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceMetric {
    EndStep,
    Return,
    WinRate,
}

impl ReferenceMetric {
    /// The name of its curves in `report`'s files (`curves_SCENARIO_NAME.png`).
    pub fn name(self) -> &'static str {
        match self {
            ReferenceMetric::EndStep => "end_step",
            ReferenceMetric::Return => "return",
            ReferenceMetric::WinRate => "win_rate",
        }
    }
}

impl Scenario {
    /// The names of the scenarios built into the binary.
    pub fn builtin_names() -> Vec<&'static str> {
        embedded::EMBEDDED.iter().map(|(name, _)| *name).collect()
    }

    /// Loads a built-in scenario by name (`dcn-4`, `3vs1`, ...) or a scenario file by path.
    pub fn load(name_or_path: &str) -> Result<Scenario> {
        if name_or_path.ends_with(".toml") || name_or_path.contains('/') {
            let path = Path::new(name_or_path);
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read scenario file {}", path.display()))?;
            let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            return Self::parse(&name, &text).with_context(|| format!("in scenario file {}", path.display()));
        }
        match embedded::EMBEDDED.iter().find(|(name, _)| *name == name_or_path) {
            Some((name, text)) => Self::parse(name, text).with_context(|| format!("in built-in scenario {name}")),
            None => bail!(
                "unknown scenario {name_or_path:?}; valid scenarios: {} (or a path to a .toml scenario file)",
                Self::builtin_names().join(", ")
            ),
        }
    }

    /// Parses and validates the text of a scenario file.
    pub fn parse(name: &str, text: &str) -> Result<Scenario> {
        check_name(name)?;
        let plain = |e: toml::de::Error| anyhow::anyhow!("{}", e.to_string().trim_end());
        let mut table: toml::Table = toml::from_str(text).map_err(plain)?;
        // Older forms (flat keys, a preset) are brought into the current one first.
        let normalised = match table.get_mut("train") {
            Some(toml::Value::Table(train)) => crate::config::normalise(train).context("in [train]")?,
            _ => false,
        };
        let mut scenario: Scenario = if normalised {
            toml::Value::Table(table).try_into().map_err(plain)?
        } else {
            // Straight from the text otherwise, so that errors point at its lines.
            toml::from_str(text).map_err(plain)?
        };
        scenario.name = name.to_string();
        match &scenario.env {
            EnvConfig::Cn(cn) => cn.validate()?,
            EnvConfig::Grf(grf) => grf.validate()?,
        }
        if let Some(train) = &scenario.train {
            train.validate()?;
        }
        for r in &scenario.references {
            anyhow::ensure!(r.value.is_finite(), "[[references]] {:?}: its value must be a number", r.source);
            anyhow::ensure!(
                r.metric != ReferenceMetric::WinRate || (0.0..=1.0).contains(&r.value),
                "[[references]] {:?}: a win rate is a fraction in [0, 1], not {}",
                r.source,
                r.value
            );
        }
        Ok(scenario)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_scenario_parses() {
        let names = Scenario::builtin_names();
        for expected in [
            "dcn-2",
            "ccn-2",
            "dcn-4",
            "dcn-6",
            "dcn-10",
            "ccn-4",
            "ccn-6",
            "ccn-10",
            "3vs1",
            "counterattack_easy",
            "counterattack_hard",
        ] {
            assert!(names.contains(&expected), "{expected} missing from {names:?}");
        }
        for name in names {
            let scenario = Scenario::load(name).unwrap();
            assert_eq!(scenario.name, name);
        }
    }

    #[test]
    fn cn_scenarios_have_their_agent_counts() {
        for (name, agents) in [("dcn-4", 4), ("ccn-6", 6), ("dcn-10", 10)] {
            match Scenario::load(name).unwrap().env {
                EnvConfig::Cn(cn) => assert_eq!(cn.n_agents(), agents),
                other => panic!("{name} is not CN: {other:?}"),
            }
        }
    }

    #[test]
    fn unknown_scenario_lists_the_valid_ones() {
        let err = format!("{:#}", Scenario::load("dcn-5").unwrap_err());
        assert!(err.contains("unknown scenario \"dcn-5\""), "{err}");
        assert!(err.contains("dcn-4") && err.contains("3vs1") && err.contains("ccn-10"), "{err}");
    }

    #[test]
    fn references_name_a_variant_and_a_metric_and_a_win_rate_is_a_fraction() {
        let hard = Scenario::load("counterattack_hard").unwrap();
        let r = &hard.references[0];
        assert_eq!((r.metric, r.variant, r.value), (ReferenceMetric::WinRate, crate::config::Variant::Mappo, 0.82));
        let base = "description = \"x\"\n[env]\nkind = \"cn\"\nlandmarks = 2\nactions = \"discrete\"\n";
        let with = |r: &str| Scenario::parse("x", &format!("{base}[[references]]\n{r}\n"));
        assert!(with("metric = \"end_step\"\nvariant = \"cos\"\nvalue = 19.8\nsource = \"p\"").is_ok());
        let err =
            format!("{:#}", with("metric = \"win_rate\"\nvariant = \"cos\"\nvalue = 82\nsource = \"p\"").unwrap_err());
        assert!(err.contains("a win rate is a fraction in [0, 1], not 82"), "{err}");
        let err = format!(
            "{:#}",
            with("metric = \"win_rate\"\nvariant = \"nope\"\nvalue = 0.5\nsource = \"p\"").unwrap_err()
        );
        assert!(err.contains("nope"), "{err}");
    }

    #[test]
    fn unknown_field_is_named() {
        let text = "description = \"x\"\n[env]\nkind = \"cn\"\nlandmarks = 2\nactions = \"discrete\"\nlandmark = 3\n";
        let err = format!("{:#}", Scenario::parse("x", text).unwrap_err());
        assert!(err.contains("unknown field `landmark`"), "{err}");
    }

    #[test]
    fn bad_values_name_their_field() {
        let text = "description = \"x\"\n[env]\nkind = \"cn\"\nlandmarks = 0\nactions = \"discrete\"\n";
        let err = format!("{:#}", Scenario::parse("x", text).unwrap_err());
        assert!(err.contains("env.landmarks = 0"), "{err}");
        let text = "description = \"x\"\n[env]\nkind = \"cn\"\nlandmarks = 2\nactions = \"diagonal\"\n";
        let err = format!("{:#}", Scenario::parse("x", text).unwrap_err());
        assert!(err.contains("diagonal") && err.contains("discrete") && err.contains("continuous"), "{err}");
        let text =
            "description = \"x\"\n[env]\nkind = \"cn\"\nlandmarks = 2\nactions = \"discrete\"\non_solved = \"stop\"\n";
        let err = format!("{:#}", Scenario::parse("x", text).unwrap_err());
        assert!(err.contains("bonus") && err.contains("continue"), "{err}");
        let text = "description = \"x\"\n[env]\nkind = \"mpe\"\n";
        let err = format!("{:#}", Scenario::parse("x", text).unwrap_err());
        assert!(err.contains("mpe") && err.contains("cn") && err.contains("grf"), "{err}");
    }

    #[test]
    fn scenario_files_load_by_path() {
        let dir = std::env::temp_dir().join(format!("cos-grf-scenario-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tiny.toml");
        std::fs::write(
            &path,
            "description = \"one landmark\"\n[env]\nkind = \"cn\"\nlandmarks = 1\nactions = \"continuous\"\n",
        )
        .unwrap();
        let scenario = Scenario::load(path.to_str().unwrap()).unwrap();
        assert_eq!(scenario.name, "tiny");
        match scenario.env {
            EnvConfig::Cn(cn) => assert_eq!((cn.n_agents(), cn.max_steps), (2, 25)),
            other => panic!("not CN: {other:?}"),
        }
        let missing = format!("{:#}", Scenario::load("/nonexistent/x.toml").unwrap_err());
        assert!(missing.contains("cannot read scenario file /nonexistent/x.toml"), "{missing}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn names_that_would_leave_their_folder_are_refused() {
        for name in ["..", ".", "", "a/b", "x\ny"] {
            let err = Scenario::parse(
                name,
                "description = \"d\"\n[env]\nkind = \"cn\"\nlandmarks = 2\nactions = \"discrete\"\n",
            );
            assert!(err.unwrap_err().to_string().contains("cannot name a folder or file"), "{name:?}");
        }
        let dir = std::env::temp_dir().join(format!("cos-grf-names-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("...toml");
        std::fs::write(&file, "description = \"d\"\n[env]\nkind = \"cn\"\nlandmarks = 2\nactions = \"discrete\"\n")
            .unwrap();
        let err = format!("{:#}", Scenario::load(file.to_str().unwrap()).unwrap_err());
        assert!(err.contains("\"..\" cannot name a folder"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
