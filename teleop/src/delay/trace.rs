//! Delay traces for replay: samples of (time, one-way delay) as written inline in a scenario
//! (`samples = [{ t-s = 0.0, delay-ms = 12.0 }, ...]`) or parsed from CSV text by
//! [`parse_trace_csv`]. The caller reads the file; this module only parses text.

use super::spec::{MAX_DELAY_MS, MAX_TIME_S};
use serde::{Deserialize, Serialize};

/// One sample of a delay trace.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct TraceSample {
    /// Time of the sample since the start of the run (s).
    pub t_s: f64,
    /// One-way delay measured at that time (ms).
    pub delay_ms: f64,
}

/// Why a delay trace could not be parsed. Line numbers count from 1 and include blank and
/// comment lines, so they match an editor.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TraceError {
    /// The text holds no samples (only blank lines, comments or the header).
    #[error("trace has no samples: expected lines of `t_s,delay_ms`")]
    Empty,
    /// A line does not have exactly two comma-separated fields.
    #[error("line {line}: expected 2 comma-separated fields `t_s,delay_ms`, found {found}")]
    FieldCount { line: usize, found: usize },
    /// A field is not a decimal number (the only header accepted is `t_s,delay_ms`, on the
    /// first non-comment line).
    #[error("line {line}: {field} `{text}` is not a number")]
    NotANumber {
        line: usize,
        field: &'static str,
        text: String,
    },
    /// The time is NaN or infinite.
    #[error("line {line}: t_s = {t_s} must be a finite number of seconds")]
    NonFiniteTime { line: usize, t_s: f64 },
    /// The time is negative.
    #[error("line {line}: t_s = {t_s} must not be negative")]
    NegativeTime { line: usize, t_s: f64 },
    /// The time is beyond [`MAX_TIME_S`].
    #[error("line {line}: t_s = {t_s} must be at most {max} s", max = MAX_TIME_S)]
    TimeTooLarge { line: usize, t_s: f64 },
    /// The time is not greater than the previous sample's.
    #[error(
        "line {line}: t_s = {t_s} must be greater than the previous sample's t_s = {previous_t_s} (line {previous_line})"
    )]
    NonIncreasingTime {
        line: usize,
        t_s: f64,
        previous_t_s: f64,
        previous_line: usize,
    },
    /// The delay is NaN, infinite, negative or beyond [`MAX_DELAY_MS`].
    #[error("line {line}: delay_ms = {delay_ms} must be between 0 and {max}", max = MAX_DELAY_MS)]
    DelayOutOfRange { line: usize, delay_ms: f64 },
}

/// Parses a delay trace: one `t_s,delay_ms` pair per line, times strictly increasing.
///
/// An optional header `t_s,delay_ms` may stand on the first non-comment line; `#` starts a
/// comment (whole line or trailing); blank lines and spaces around fields are ignored.
pub fn parse_trace_csv(text: &str) -> Result<Vec<TraceSample>, TraceError> {
    let mut samples: Vec<TraceSample> = Vec::new();
    let mut previous_line = 0;
    let mut seen_content = false;
    for (n, raw) in text.lines().enumerate() {
        let line = n + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let first_content = !seen_content;
        seen_content = true;
        let fields: Vec<&str> = content.split(',').map(str::trim).collect();
        if fields.len() != 2 {
            return Err(TraceError::FieldCount {
                line,
                found: fields.len(),
            });
        }
        if first_content
            && fields[0].eq_ignore_ascii_case("t_s")
            && fields[1].eq_ignore_ascii_case("delay_ms")
        {
            continue;
        }
        let t_s = parse_field(fields[0], line, "t_s")?;
        let delay_ms = parse_field(fields[1], line, "delay_ms")?;
        if !t_s.is_finite() {
            return Err(TraceError::NonFiniteTime { line, t_s });
        }
        if t_s < 0.0 {
            return Err(TraceError::NegativeTime { line, t_s });
        }
        if t_s > MAX_TIME_S {
            return Err(TraceError::TimeTooLarge { line, t_s });
        }
        if let Some(prev) = samples.last()
            && t_s <= prev.t_s
        {
            return Err(TraceError::NonIncreasingTime {
                line,
                t_s,
                previous_t_s: prev.t_s,
                previous_line,
            });
        }
        if !(delay_ms.is_finite() && (0.0..=MAX_DELAY_MS).contains(&delay_ms)) {
            return Err(TraceError::DelayOutOfRange { line, delay_ms });
        }
        samples.push(TraceSample { t_s, delay_ms });
        previous_line = line;
    }
    if samples.is_empty() {
        return Err(TraceError::Empty);
    }
    Ok(samples)
}

fn parse_field(text: &str, line: usize, field: &'static str) -> Result<f64, TraceError> {
    text.parse::<f64>().map_err(|_| TraceError::NotANumber {
        line,
        field,
        text: text.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_trace_csv_header_comments_blank_lines_ok() {
        let text = "# probe trace, 0.5 s interval\n\
                    t_s, delay_ms\n\
                    \n\
                    0.0, 12.5\n\
                    0.5,30   # congested\n\
                    1.0,8\n";
        let s = parse_trace_csv(text).unwrap();
        assert_eq!(
            s,
            vec![
                TraceSample {
                    t_s: 0.0,
                    delay_ms: 12.5
                },
                TraceSample {
                    t_s: 0.5,
                    delay_ms: 30.0
                },
                TraceSample {
                    t_s: 1.0,
                    delay_ms: 8.0
                },
            ]
        );
    }

    #[test]
    fn parse_trace_csv_without_header_ok() {
        let s = parse_trace_csv("1,2\n3,4").unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(
            s[1],
            TraceSample {
                t_s: 3.0,
                delay_ms: 4.0
            }
        );
    }

    #[test]
    fn parse_trace_csv_bad_number_names_line_and_field() {
        let e = parse_trace_csv("t_s,delay_ms\n0,1\n0.5,fast\n").unwrap_err();
        assert_eq!(
            e,
            TraceError::NotANumber {
                line: 3,
                field: "delay_ms",
                text: "fast".into()
            }
        );
        assert_eq!(e.to_string(), "line 3: delay_ms `fast` is not a number");
    }

    #[test]
    fn parse_trace_csv_header_only_on_first_line() {
        let e = parse_trace_csv("0,1\nt_s,delay_ms\n").unwrap_err();
        assert!(matches!(
            e,
            TraceError::NotANumber {
                line: 2,
                field: "t_s",
                ..
            }
        ));
    }

    #[test]
    fn parse_trace_csv_rejects_bad_times_with_line_numbers() {
        assert_eq!(
            parse_trace_csv("0,1\n-1,2").unwrap_err(),
            TraceError::NegativeTime { line: 2, t_s: -1.0 }
        );
        assert!(matches!(
            parse_trace_csv("# c\ninf,2").unwrap_err(),
            TraceError::NonFiniteTime { line: 2, .. }
        ));
        assert!(matches!(
            parse_trace_csv("NaN,2").unwrap_err(),
            TraceError::NonFiniteTime { line: 1, .. }
        ));
        let e = parse_trace_csv("0,1\n\n2,1\n2,5\n").unwrap_err();
        assert_eq!(
            e,
            TraceError::NonIncreasingTime {
                line: 4,
                t_s: 2.0,
                previous_t_s: 2.0,
                previous_line: 3
            }
        );
        assert_eq!(
            e.to_string(),
            "line 4: t_s = 2 must be greater than the previous sample's t_s = 2 (line 3)"
        );
        assert!(matches!(
            parse_trace_csv("1e9,1").unwrap_err(),
            TraceError::TimeTooLarge { line: 1, .. }
        ));
    }

    #[test]
    fn parse_trace_csv_rejects_bad_delays_and_shapes() {
        assert_eq!(
            parse_trace_csv("0,-3").unwrap_err(),
            TraceError::DelayOutOfRange {
                line: 1,
                delay_ms: -3.0
            }
        );
        assert!(matches!(
            parse_trace_csv("0,inf").unwrap_err(),
            TraceError::DelayOutOfRange { line: 1, .. }
        ));
        assert_eq!(
            parse_trace_csv("0,1,2").unwrap_err(),
            TraceError::FieldCount { line: 1, found: 3 }
        );
        assert_eq!(
            parse_trace_csv("0").unwrap_err(),
            TraceError::FieldCount { line: 1, found: 1 }
        );
        assert_eq!(
            parse_trace_csv("# nothing\n\nt_s,delay_ms\n").unwrap_err(),
            TraceError::Empty
        );
        assert_eq!(parse_trace_csv("").unwrap_err(), TraceError::Empty);
    }
}
