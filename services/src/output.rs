//! What the tools print for a person or a pipe (reports, tables, JSON, the operator's status
//! line), written so that a reader that goes away never costs a panic or an error: `yonder
//! experiment … | head` prints its first lines and still writes its files, a service whose
//! stderr reader closed keeps running.
//!
//! Rust ignores SIGPIPE, so a write to a closed pipe fails with `EPIPE`, and `println!` panics
//! on it (exit 101, "failed printing to stdout: Broken pipe"); `writeln!(stdout)?` turns it into
//! `Error: Broken pipe`. [`outln!`](crate::outln) and [`errln!`](crate::errln) write whole lines and, once
//! a stream's reader is gone, drop everything later written to that stream: the rest of the
//! output has no reader either. Another write error (a full disk behind a redirect) is reported
//! once through `tracing`, and the output is dropped the same way. Log lines go through
//! `tracing` (`crate::logging`), which drops them on its own.
//!
//! This module must never panic, block on a reader or exit the process.

use std::fmt;
use std::io::{self, Write};
use std::sync::atomic::{AtomicBool, Ordering};

/// Set once stdout's reader is gone (or writing failed): later output is dropped.
static STDOUT_GONE: AtomicBool = AtomicBool::new(false);
/// The same for stderr.
static STDERR_GONE: AtomicBool = AtomicBool::new(false);

/// Which standard stream to write to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Standard output: reports, tables, JSON.
    Stdout,
    /// Standard error: the status line and other output meant for the terminal.
    Stderr,
}

impl Stream {
    fn gone(self) -> &'static AtomicBool {
        match self {
            Stream::Stdout => &STDOUT_GONE,
            Stream::Stderr => &STDERR_GONE,
        }
    }

    /// True once this stream's reader went away (or a write failed): nothing more is written.
    pub fn is_gone(self) -> bool {
        self.gone().load(Ordering::Relaxed)
    }
}

/// Writes `args` to `stream` in one call, flushed; drops it when the stream is gone and marks
/// the stream gone when the write fails. Returns whether it was written.
pub fn write(stream: Stream, args: fmt::Arguments<'_>) -> bool {
    if stream.is_gone() {
        return false;
    }
    let result = match stream {
        Stream::Stdout => write_all(&mut io::stdout().lock(), args),
        Stream::Stderr => write_all(&mut io::stderr().lock(), args),
    };
    match result {
        Ok(()) => true,
        Err(e) => {
            stream.gone().store(true, Ordering::Relaxed);
            if e.kind() != io::ErrorKind::BrokenPipe {
                // Nothing to report for a reader that left; another failure is news.
                tracing::warn!("{stream:?}: write failed ({e}); the rest of the output is dropped");
            }
            false
        }
    }
}

fn write_all(w: &mut impl Write, args: fmt::Arguments<'_>) -> io::Result<()> {
    // One formatted buffer and one write, so that a line is never split with another.
    let text = fmt::format(args);
    w.write_all(text.as_bytes())?;
    w.flush()
}

/// `println!` that never fails the process: see the module documentation. Evaluates to
/// whether the line was written.
#[macro_export]
macro_rules! outln {
    () => {
        $crate::output::write($crate::output::Stream::Stdout, format_args!("\n"))
    };
    ($($arg:tt)*) => {
        $crate::output::write(
            $crate::output::Stream::Stdout,
            format_args!("{}\n", format_args!($($arg)*)),
        )
    };
}

/// `eprintln!` that never fails the process, for what is not a log line (the status line):
/// see the module documentation. Evaluates to whether the line was written.
#[macro_export]
macro_rules! errln {
    ($($arg:tt)*) => {
        $crate::output::write(
            $crate::output::Stream::Stderr,
            format_args!("{}\n", format_args!($($arg)*)),
        )
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A writer that behaves like a pipe whose reader closed.
    struct ClosedPipe;
    impl Write for ClosedPipe {
        fn write(&mut self, _: &[u8]) -> io::Result<usize> {
            Err(io::Error::from(io::ErrorKind::BrokenPipe))
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn write_all_reports_the_closed_pipe_instead_of_panicking() {
        let e = write_all(&mut ClosedPipe, format_args!("x = {}\n", 1)).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::BrokenPipe);
        let mut buf = Vec::new();
        write_all(&mut buf, format_args!("x = {}\n", 1)).unwrap();
        assert_eq!(buf, b"x = 1\n");
    }
}
