//! Range validation shared by every parameter set, so that a bad value in any file is reported
//! the same way: the field path, the value, and the allowed range.

use std::fmt;

/// One rule broken by one field.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    /// Dotted TOML path of the field, e.g. `robot.v-max-cm-s`.
    pub field: String,
    /// The offending value as written.
    pub value: String,
    /// What the value must satisfy, e.g. `must be between 0.1 and 500`.
    pub rule: String,
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {}: {}", self.field, self.value, self.rule)
    }
}

/// Collects every violation of one document instead of stopping at the first.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Violations {
    pub list: Vec<Violation>,
}

impl Violations {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    pub fn push(
        &mut self,
        field: impl Into<String>,
        value: impl fmt::Display,
        rule: impl Into<String>,
    ) {
        self.list.push(Violation {
            field: field.into(),
            value: value.to_string(),
            rule: rule.into(),
        });
    }

    /// Requires `lo <= value <= hi` (and finite).
    pub fn range(&mut self, prefix: &str, key: &str, value: f64, lo: f64, hi: f64) {
        if !(value.is_finite() && value >= lo && value <= hi) {
            self.push(
                join(prefix, key),
                value,
                format!("must be between {lo} and {hi}"),
            );
        }
    }

    /// Requires `lo <= value <= hi` for an integer.
    pub fn range_int(&mut self, prefix: &str, key: &str, value: i64, lo: i64, hi: i64) {
        if !(lo..=hi).contains(&value) {
            self.push(
                join(prefix, key),
                value,
                format!("must be between {lo} and {hi}"),
            );
        }
    }

    /// Requires `lo < value <= hi` (open below), e.g. gains that must be positive.
    pub fn range_open_low(&mut self, prefix: &str, key: &str, value: f64, lo: f64, hi: f64) {
        if !(value.is_finite() && value > lo && value <= hi) {
            self.push(
                join(prefix, key),
                value,
                format!("must be greater than {lo} and at most {hi}"),
            );
        }
    }

    /// Turns the collected violations into a result.
    pub fn into_result(self) -> Result<(), Violations> {
        if self.list.is_empty() {
            Ok(())
        } else {
            Err(self)
        }
    }
}

impl fmt::Display for Violations {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (n, v) in self.list.iter().enumerate() {
            if n > 0 {
                writeln!(f)?;
            }
            write!(f, "{v}")?;
        }
        Ok(())
    }
}

impl std::error::Error for Violations {}

/// `prefix.key`, or `key` when the prefix is empty.
pub fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_violation_names_field_value_and_range() {
        let mut v = Violations::new();
        v.range("robot", "v-max-cm-s", -3.0, 0.1, 500.0);
        v.range("robot", "t-r-s", 0.05, 0.001, 1.0);
        assert_eq!(v.list.len(), 1);
        assert_eq!(
            v.to_string(),
            "robot.v-max-cm-s = -3: must be between 0.1 and 500"
        );
    }

    #[test]
    fn nan_is_out_of_every_range() {
        let mut v = Violations::new();
        v.range("", "k", f64::NAN, 0.0, 1.0);
        assert_eq!(v.list[0].field, "k");
    }
}
