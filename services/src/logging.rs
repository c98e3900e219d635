//! Logging: one `tracing` subscriber per process, set up by `main` before anything else runs.
//!
//! A line reads `control: message` (`control: warning: …`, `control: error: …` above info), as
//! the launcher's `[control] ` prefix and a reader of `journalctl` expect. Under systemd, when
//! stderr is the journal's stream (`JOURNAL_STREAM` names our stderr, see systemd.exec(5)), each
//! line starts with its syslog priority (`<4>` for a warning, sd-daemon(3)), so `journalctl -p
//! warning` filters by it. `YONDER_LOG` = `error` | `warn` | `info` (default) | `debug` | `trace`
//! sets the level.
//!
//! Writing never fails a process: a closed stderr (its reader went away) drops the line and the
//! service keeps running. Real-time loops never log per tick: they count, and the service reports
//! at its health period or when it stops.

use std::fmt;
use std::os::unix::fs::MetadataExt as _;
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::Layer as _;
use tracing_subscriber::filter::LevelFilter;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::layer::SubscriberExt as _;
use tracing_subscriber::registry::LookupSpan;

/// The environment variable that sets the level.
pub const LEVEL_ENV: &str = "YONDER_LOG";

/// How a line is framed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct LineFormat {
    process: &'static str,
    /// Prefix each line with its sd-daemon(3) priority.
    journald: bool,
}

impl<S, N> FormatEvent<S, N> for LineFormat
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> fmt::Result {
        let level = *event.metadata().level();
        if self.journald {
            write!(writer, "<{}>", syslog_priority(level))?;
        }
        write!(writer, "{}: {}", self.process, level_word(level))?;
        ctx.field_format().format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}

/// The sd-daemon(3) priority of a level.
fn syslog_priority(level: Level) -> u8 {
    match level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        Level::DEBUG | Level::TRACE => 7,
    }
}

/// What follows the process name: nothing for info, the level otherwise.
fn level_word(level: Level) -> &'static str {
    match level {
        Level::ERROR => "error: ",
        Level::WARN => "warning: ",
        Level::INFO => "",
        Level::DEBUG => "debug: ",
        Level::TRACE => "trace: ",
    }
}

/// The level `value` names (case-insensitive), or `None`.
pub fn parse_level(value: &str) -> Option<LevelFilter> {
    match value.trim().to_ascii_lowercase().as_str() {
        "off" => Some(LevelFilter::OFF),
        "error" => Some(LevelFilter::ERROR),
        "warn" | "warning" => Some(LevelFilter::WARN),
        "info" => Some(LevelFilter::INFO),
        "debug" => Some(LevelFilter::DEBUG),
        "trace" => Some(LevelFilter::TRACE),
        _ => None,
    }
}

/// True when this process's stderr is the stream systemd connected to the journal.
fn stderr_is_journal() -> bool {
    let (Some(value), Ok(stderr)) = (
        std::env::var_os("JOURNAL_STREAM"),
        std::fs::metadata("/proc/self/fd/2"),
    ) else {
        return false;
    };
    names_stream(&value, &stderr)
}

/// `JOURNAL_STREAM` is `device:inode` of the journal's stream; a child that inherited the
/// variable but writes to a pipe must not use the journal's framing.
fn names_stream(value: &std::ffi::OsStr, stream: &std::fs::Metadata) -> bool {
    let Some((dev, ino)) = value.to_str().and_then(|v| v.split_once(':')) else {
        return false;
    };
    dev.parse::<u64>() == Ok(stream.dev()) && ino.parse::<u64>() == Ok(stream.ino())
}

/// Sets up the process's subscriber, writing to stderr as `process`; a `YONDER_LOG` that names
/// no level is reported and logging stays at info. Calling it twice keeps the first subscriber.
pub fn init(process: &'static str) {
    let (filter, bad) = match std::env::var(LEVEL_ENV) {
        Ok(v) => match parse_level(&v) {
            Some(f) => (f, None),
            None => (LevelFilter::INFO, Some(v)),
        },
        Err(_) => (LevelFilter::INFO, None),
    };
    let format = LineFormat {
        process,
        journald: stderr_is_journal(),
    };
    let layer = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .event_format(format)
        // The default reports a failed write with eprintln!, which panics on a closed stderr.
        .log_internal_errors(false)
        .with_filter(filter);
    let subscriber = tracing_subscriber::registry().with(layer);
    if tracing::subscriber::set_global_default(subscriber).is_ok()
        && let Some(v) = bad
    {
        tracing::warn!(
            "{LEVEL_ENV}={v:?} is not a level (error, warn, info, debug, trace); logging at info"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::sync::{Arc, Mutex};
    use tracing_subscriber::fmt::MakeWriter;

    #[derive(Clone, Default)]
    struct Captured(Arc<Mutex<Vec<u8>>>);

    impl Write for Captured {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl<'a> MakeWriter<'a> for Captured {
        type Writer = Captured;
        fn make_writer(&'a self) -> Self::Writer {
            self.clone()
        }
    }

    fn capture(journald: bool, f: impl FnOnce()) -> String {
        let out = Captured::default();
        let subscriber = tracing_subscriber::fmt()
            .with_max_level(LevelFilter::DEBUG)
            .with_writer(out.clone())
            .event_format(LineFormat {
                process: "control",
                journald,
            })
            .finish();
        tracing::subscriber::with_default(subscriber, f);
        String::from_utf8(out.0.lock().unwrap().clone()).unwrap()
    }

    #[test]
    fn lines_name_the_process_and_levels_above_info() {
        let text = capture(false, || {
            tracing::info!("stack sim: {} ticks", 3);
            tracing::warn!("no pose");
            tracing::error!("publishing robot/wheel_cmd: full");
            tracing::debug!(tick = 4, "late");
        });
        assert_eq!(
            text,
            "control: stack sim: 3 ticks\ncontrol: warning: no pose\n\
             control: error: publishing robot/wheel_cmd: full\ncontrol: debug: late tick=4\n"
        );
    }

    #[test]
    fn journal_lines_carry_the_syslog_priority() {
        let text = capture(true, || {
            tracing::info!("up");
            tracing::warn!("slow");
            tracing::error!("down");
        });
        assert_eq!(
            text,
            "<6>control: up\n<4>control: warning: slow\n<3>control: error: down\n"
        );
    }

    #[test]
    fn levels_parse_case_insensitively_and_refuse_garbage() {
        assert_eq!(parse_level("WARN"), Some(LevelFilter::WARN));
        assert_eq!(parse_level(" debug "), Some(LevelFilter::DEBUG));
        assert_eq!(parse_level("warning"), Some(LevelFilter::WARN));
        assert_eq!(parse_level("loud"), None);
    }

    #[test]
    fn journal_stream_must_name_this_very_file() {
        let dir = std::env::temp_dir();
        let a = tempfile_in(&dir, "a");
        let b = tempfile_in(&dir, "b");
        let (ma, mb) = (
            std::fs::metadata(&a).unwrap(),
            std::fs::metadata(&b).unwrap(),
        );
        let value = format!("{}:{}", ma.dev(), ma.ino());
        assert!(names_stream(value.as_ref(), &ma));
        assert!(
            !names_stream(value.as_ref(), &mb),
            "another file, same variable"
        );
        assert!(!names_stream("garbage".as_ref(), &ma));
        assert!(!names_stream(format!("{}:", ma.dev()).as_ref(), &ma));
        let _ = std::fs::remove_file(a);
        let _ = std::fs::remove_file(b);
    }

    fn tempfile_in(dir: &std::path::Path, tag: &str) -> std::path::PathBuf {
        let p = dir.join(format!("yonder-logging-{}-{tag}", std::process::id()));
        std::fs::write(&p, b"").unwrap();
        p
    }
}
