//! What an update measured, as named values: each family returns its own, and `train.csv`
//! holds the run loop's common columns around them (`docs/outputs.md`, `docs/families.md`).

use serde::{Serialize, Serializer};

/// One measured value, written as the training CSV writes it.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Number(f64),
    Count(u64),
    Flag(bool),
    /// Several numbers in one column (space-separated), or a value read back from a file.
    Text(String),
    /// Nothing to report in this update (an empty field).
    Empty,
}

impl Serialize for Value {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            Value::Number(v) => serializer.serialize_f64(*v),
            Value::Count(v) => serializer.serialize_u64(*v),
            Value::Flag(v) => serializer.serialize_bool(*v),
            Value::Text(v) => serializer.serialize_str(v),
            Value::Empty => serializer.serialize_none(),
        }
    }
}

impl From<f64> for Value {
    fn from(v: f64) -> Value {
        Value::Number(v)
    }
}

impl From<Option<f64>> for Value {
    fn from(v: Option<f64>) -> Value {
        v.map_or(Value::Empty, Value::Number)
    }
}

impl From<u64> for Value {
    fn from(v: u64) -> Value {
        Value::Count(v)
    }
}

impl From<bool> for Value {
    fn from(v: bool) -> Value {
        Value::Flag(v)
    }
}

impl From<Option<String>> for Value {
    fn from(v: Option<String>) -> Value {
        v.map_or(Value::Empty, Value::Text)
    }
}

/// A family's measures of one update, in the order of its columns. A family gives the same
/// names in every update of a run (a value it has nothing for is [`Value::Empty`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Metrics {
    values: Vec<(&'static str, Value)>,
    /// The names whose values must be finite for training to go on (the losses and gradients).
    guarded: Vec<&'static str>,
}

impl Metrics {
    pub fn new() -> Metrics {
        Metrics::default()
    }

    /// Adds a column.
    pub fn push(&mut self, name: &'static str, value: impl Into<Value>) {
        self.values.push((name, value.into()));
    }

    /// Adds a column whose value stops the run when it is not finite.
    pub fn push_guarded(&mut self, name: &'static str, value: impl Into<Value>) {
        self.guarded.push(name);
        self.push(name, value);
    }

    pub fn names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.values.iter().map(|(name, _)| *name)
    }

    pub fn values(&self) -> impl Iterator<Item = &Value> {
        self.values.iter().map(|(_, value)| value)
    }

    pub fn get(&self, name: &str) -> Option<&Value> {
        self.values.iter().find(|(n, _)| *n == name).map(|(_, value)| value)
    }

    /// The value of a number column (none when absent or empty).
    pub fn number(&self, name: &str) -> Option<f64> {
        match self.get(name) {
            Some(Value::Number(v)) => Some(*v),
            _ => None,
        }
    }

    /// The value of a count column (none when absent).
    pub fn count(&self, name: &str) -> Option<u64> {
        match self.get(name) {
            Some(Value::Count(v)) => Some(*v),
            _ => None,
        }
    }

    /// The first guarded column whose value is not finite, with its value.
    pub fn non_finite(&self) -> Option<(&'static str, f64)> {
        self.guarded.iter().find_map(|name| self.number(name).filter(|v| !v.is_finite()).map(|v| (*name, v)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_written_as_the_csv_writer_writes_their_types() {
        let mut writer = csv::Writer::from_writer(Vec::new());
        let row = vec![
            Value::Number(0.1),
            Value::Number(1.0),
            Value::Count(3),
            Value::Flag(true),
            Value::Text("0.5 0.5".into()),
            Value::Empty,
        ];
        writer.serialize(&row).unwrap();
        // The same fields as a struct of those types writes.
        #[derive(Serialize)]
        struct Typed(f64, f64, u64, bool, Option<String>, Option<f64>);
        writer.serialize(Typed(0.1, 1.0, 3, true, Some("0.5 0.5".into()), None)).unwrap();
        let text = String::from_utf8(writer.into_inner().unwrap()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], lines[1]);
        assert_eq!(lines[0], "0.1,1.0,3,true,0.5 0.5,");
    }

    #[test]
    fn only_guarded_columns_stop_a_run() {
        let mut metrics = Metrics::new();
        metrics.push("explained_variance", f64::NAN);
        metrics.push_guarded("policy_loss", 0.5);
        assert_eq!(metrics.non_finite(), None);
        metrics.push_guarded("value_loss", f64::INFINITY);
        assert_eq!(metrics.non_finite(), Some(("value_loss", f64::INFINITY)));
        assert_eq!((metrics.number("policy_loss"), metrics.count("policy_loss")), (Some(0.5), None));
        assert_eq!(metrics.names().collect::<Vec<_>>(), ["explained_variance", "policy_loss", "value_loss"]);
    }
}
