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
                number(value),
                format!("must be between {} and {}", number(lo), number(hi)),
            );
        }
    }

    /// Requires `lo <= value <= hi` for an integer of any type; the value is reported as
    /// written, even when it does not fit an `i64` (`u64::MAX` stays 18446744073709551615).
    pub fn range_int<T>(&mut self, prefix: &str, key: &str, value: T, lo: i64, hi: i64)
    where
        T: TryInto<i64> + Copy + fmt::Display,
    {
        let inside = value.try_into().is_ok_and(|x: i64| (lo..=hi).contains(&x));
        if !inside {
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
                number(value),
                format!(
                    "must be greater than {} and at most {}",
                    number(lo),
                    number(hi)
                ),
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

/// A number as a message shows it: the shortest digits that read back as the same value, with
/// an exponent when it is very large or very small (`1e300`, not 301 digits; `2.5e-9`), so a
/// value written in a file is recognisable in its error.
pub fn number(x: f64) -> String {
    let a = x.abs();
    if x.is_finite() && a != 0.0 && !(1e-6..1e15).contains(&a) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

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

    /// Issue 14, finding 9: huge and tiny values print in a form a person recognises.
    #[test]
    fn huge_and_tiny_values_print_with_an_exponent() {
        let mut v = Violations::new();
        v.range("robot", "v-max-cm-s", 1e300, 0.1, 500.0);
        v.range("robot", "period-s", -2.5e-9, 0.001, 1.0);
        v.range_open_low("", "k", -1.7976931348623157e308, 0.0, 1.0);
        assert_eq!(
            v.to_string(),
            "robot.v-max-cm-s = 1e300: must be between 0.1 and 500\n\
             robot.period-s = -2.5e-9: must be between 0.001 and 1\n\
             k = -1.7976931348623157e308: must be greater than 0 and at most 1"
        );
        assert_eq!(number(0.0), "0");
        assert_eq!(number(123456.75), "123456.75");
        assert_eq!(number(f64::NAN), "NaN");
        assert_eq!(number(f64::INFINITY), "inf");
    }

    /// Issue 14, finding 9: an integer too large for `i64` is reported as written.
    #[test]
    fn integers_beyond_i64_are_reported_as_written() {
        let mut v = Violations::new();
        v.range_int("stack", "health-period-ms", u64::MAX, 10, 60_000);
        v.range_int("stack", "ok", 100u64, 10, 60_000);
        v.range_int("", "n", -5i64, 0, 3);
        assert_eq!(
            v.to_string(),
            "stack.health-period-ms = 18446744073709551615: must be between 10 and 60000\n\
             n = -5: must be between 0 and 3"
        );
    }

    #[test]
    fn nan_is_out_of_every_range() {
        let mut v = Violations::new();
        v.range("", "k", f64::NAN, 0.0, 1.0);
        assert_eq!(v.list[0].field, "k");
    }
}
