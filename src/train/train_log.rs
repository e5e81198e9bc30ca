//! `train.csv`: one row per update, the run loop's columns around the family's own (its
//! `Metrics`, named by the family). The columns are documented in `docs/outputs.md` and
//! `docs/families.md`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::algo::stats::{Metrics, Value};

/// The columns the run loop writes before the family's.
pub const HEAD: [&str; 7] =
    ["step", "update", "episodes", "return_mean", "end_step_mean", "success_rate", "goal_diff_mean"];
/// The columns the run loop writes after the family's.
pub const TAIL: [&str; 8] =
    ["steps_per_s", "collect_s", "env_s", "update_s", "policy_lag", "wall_s", "worker_restarts", "dropped_episodes"];

/// What the run loop measured of one update, besides the family's measures.
#[derive(Clone, Debug, Default)]
pub struct Common {
    pub step: u64,
    pub update: u64,
    pub episodes: u64,
    /// Means over the training episodes that ended in this rollout (none if none did).
    pub return_mean: Option<f64>,
    pub end_step_mean: Option<f64>,
    pub success_rate: Option<f64>,
    pub goal_diff_mean: Option<f64>,
    pub steps_per_s: f64,
    pub collect_s: f64,
    pub env_s: f64,
    pub update_s: f64,
    /// Updates between the parameters that collected the rollout and those it updated (0
    /// serially; 1 with `ppo.collect = "overlap"` from the second update on).
    pub policy_lag: u64,
    pub wall_s: f64,
    pub worker_restarts: u64,
    pub dropped_episodes: u64,
}

impl Common {
    fn head(&self) -> [Value; 7] {
        [
            self.step.into(),
            self.update.into(),
            self.episodes.into(),
            self.return_mean.into(),
            self.end_step_mean.into(),
            self.success_rate.into(),
            self.goal_diff_mean.into(),
        ]
    }

    fn tail(&self) -> [Value; 8] {
        [
            self.steps_per_s.into(),
            self.collect_s.into(),
            self.env_s.into(),
            self.update_s.into(),
            self.policy_lag.into(),
            self.wall_s.into(),
            self.worker_restarts.into(),
            self.dropped_episodes.into(),
        ]
    }

    /// The progress line: the rollout's episodes, what the family shows, the speed.
    pub fn progress(&self, family: &str) -> String {
        let show = |v: Option<f64>, digits: usize| v.map_or("-".into(), |v| format!("{v:.digits$}"));
        let mut message = format!("return {} end step {}", show(self.return_mean, 2), show(self.end_step_mean, 1));
        if self.goal_diff_mean.is_some() {
            let win = self.success_rate.map(|r| 100.0 * r);
            message += &format!(" win {}% goal diff {}", show(win, 0), show(self.goal_diff_mean, 2));
        }
        message += family;
        if self.worker_restarts > 0 {
            message += &format!(" | {} worker restarts", self.worker_restarts);
        }
        message + &format!(" | {:.0} steps/s", self.steps_per_s)
    }
}

/// A run's `train.csv` in memory, written whole (atomically) after every update.
pub struct TrainLog {
    path: PathBuf,
    header: Vec<String>,
    rows: Vec<Vec<Value>>,
}

impl TrainLog {
    pub fn new(path: &Path) -> TrainLog {
        TrainLog { path: path.to_path_buf(), header: Vec::new(), rows: Vec::new() }
    }

    /// The rows a resumed run keeps: those up to `step` (the ones after its checkpoint are
    /// redone), as they were written.
    pub fn resume(path: &Path, step: u64) -> Result<TrainLog> {
        let mut log = TrainLog::new(path);
        if !path.exists() {
            return Ok(log);
        }
        let unreadable = || format!("unreadable {}", path.display());
        let mut reader = csv::Reader::from_path(path).with_context(unreadable)?;
        log.header = reader.headers().with_context(unreadable)?.iter().map(String::from).collect();
        let at = log
            .header
            .iter()
            .position(|c| c == "step")
            .with_context(|| format!("{} has no step column", path.display()))?;
        for record in reader.records() {
            let record = record.with_context(unreadable)?;
            let row_step: u64 = record.get(at).unwrap_or("").parse().with_context(unreadable)?;
            if row_step <= step {
                log.rows.push(record.iter().map(|field| Value::Text(field.to_string())).collect());
            }
        }
        Ok(log)
    }

    /// Adds a row and writes the file. Rows read back from a file written with other columns
    /// (a run begun by another build) take the new columns by name, empty where they had none.
    pub fn push(&mut self, common: &Common, metrics: &Metrics) -> Result<()> {
        let header: Vec<String> = HEAD.iter().copied().chain(metrics.names()).chain(TAIL).map(String::from).collect();
        if header != self.header {
            let old = std::mem::replace(&mut self.header, header);
            for row in &mut self.rows {
                let by_name = |name: &String| old.iter().position(|c| c == name).map(|i| row[i].clone());
                *row = self.header.iter().map(|name| by_name(name).unwrap_or(Value::Empty)).collect();
            }
        }
        self.rows.push(common.head().into_iter().chain(metrics.values().cloned()).chain(common.tail()).collect());
        self.write()
    }

    fn write(&self) -> Result<()> {
        let mut writer = csv::WriterBuilder::new().has_headers(false).from_writer(Vec::new());
        writer.write_record(&self.header)?;
        for row in &self.rows {
            writer.serialize(row)?;
        }
        crate::io::write_atomic(&self.path, &writer.into_inner()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics(loss: f64) -> Metrics {
        let mut m = Metrics::new();
        m.push_guarded("policy_loss", loss);
        m.push("group_shares", Some("0.5000 0.5000".to_string()));
        m
    }

    #[test]
    fn a_resumed_log_keeps_the_rows_up_to_its_checkpoint_as_they_were() {
        let dir = std::env::temp_dir().join(format!("cos-grf-train-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("train.csv");
        let mut log = TrainLog::new(&path);
        for update in 1..=3 {
            let common = Common { step: 100 * update, update, return_mean: Some(0.25), ..Common::default() };
            log.push(&common, &metrics(0.1 * update as f64)).unwrap();
        }
        let written = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = written.lines().collect();
        assert_eq!(lines[0], "step,update,episodes,return_mean,end_step_mean,success_rate,goal_diff_mean,policy_loss,group_shares,steps_per_s,collect_s,env_s,update_s,policy_lag,wall_s,worker_restarts,dropped_episodes");
        assert_eq!(lines[1], "100,1,0,0.25,,,,0.1,0.5000 0.5000,0.0,0.0,0.0,0.0,0,0.0,0,0");
        let mut resumed = TrainLog::resume(&path, 200).unwrap();
        resumed
            .push(&Common { step: 300, update: 3, return_mean: Some(0.25), ..Common::default() }, &metrics(0.1 * 3.0))
            .unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), written, "the same file again");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn rows_of_a_file_with_other_columns_take_the_new_ones_by_name() {
        let dir = std::env::temp_dir().join(format!("cos-grf-train-log-old-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("train.csv");
        std::fs::write(&path, "step,update,policy_loss,q_loss,wall_s\n100,1,0.5,,3.0\n").unwrap();
        let mut log = TrainLog::resume(&path, 100).unwrap();
        log.push(&Common { step: 200, update: 2, ..Common::default() }, &metrics(0.25)).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[1], "100,1,,,,,,0.5,,,,,,,3.0,,");
        assert_eq!(lines.len(), 3);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
