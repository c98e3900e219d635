//! Reading a file that a configuration or the command line names (a stack config, a map, a
//! scenario, a delay trace, a resume file): only a regular file, and only up to a size limit.
//!
//! A careless path must cost an error message, never the machine: `/dev/zero` would be read
//! until the kernel kills the reader, a FIFO blocks the opener for ever, a directory or a socket
//! makes no sense as a file. [`read_text`] opens without blocking (`O_NONBLOCK`, so a FIFO
//! without a writer cannot hang it), checks what it opened (`fstat` on the open descriptor, so
//! a path swapped after the check changes nothing), refuses anything but a regular file and any
//! file above the limit, and then reads at most the limit plus one byte (a file that grows while
//! it is read is refused too). Every error names the file, what is wrong and what to do.
//!
//! This module must never follow a file it refused, and never read more than its limit.

use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::Read;
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// Size limit of configuration files (stack and operator configs, resume files): 1 MiB, far
/// above any real one.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Size limit of data files (maps, scenarios, delay traces): 64 MiB, above the largest map the
/// format accepts (10 000 obstacles of each kind) and a day of delay samples at 10 Hz.
pub const MAX_DATA_BYTES: u64 = 64 << 20;

/// What a path names when it is not a regular file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    /// A directory.
    Directory,
    /// A named pipe.
    Fifo,
    /// A character device such as `/dev/zero` or a terminal.
    CharDevice,
    /// A block device such as a disk.
    BlockDevice,
    /// A Unix domain socket.
    Socket,
    /// Anything else that is not a regular file.
    Other,
}

impl fmt::Display for FileKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FileKind::Directory => "a directory",
            FileKind::Fifo => "a named pipe (FIFO)",
            FileKind::CharDevice => "a character device",
            FileKind::BlockDevice => "a block device",
            FileKind::Socket => "a socket",
            FileKind::Other => "not a regular file",
        })
    }
}

impl FileKind {
    fn of(t: std::fs::FileType) -> Option<Self> {
        Some(if t.is_file() {
            return None;
        } else if t.is_dir() {
            FileKind::Directory
        } else if t.is_fifo() {
            FileKind::Fifo
        } else if t.is_char_device() {
            FileKind::CharDevice
        } else if t.is_block_device() {
            FileKind::BlockDevice
        } else if t.is_socket() {
            FileKind::Socket
        } else {
            FileKind::Other
        })
    }
}

/// Why a named file could not be read. [`fmt::Display`] starts with the path;
/// [`ReadFileError::reason`] is the same without it, for messages that name the file already.
#[derive(Debug, thiserror::Error)]
pub enum ReadFileError {
    /// Nothing exists at the path.
    #[error("{}: {}", path.display(), self.reason())]
    NotFound {
        /// The path as given.
        path: PathBuf,
        /// What the file should be (`map`, `scenario`, ...).
        what: &'static str,
    },
    /// It exists but is not a regular file.
    #[error("{}: {}", path.display(), self.reason())]
    NotRegular {
        /// The path as given.
        path: PathBuf,
        /// What the file should be.
        what: &'static str,
        /// What it is.
        kind: FileKind,
    },
    /// It is larger than the limit (or grew past it while being read).
    #[error("{}: {}", path.display(), self.reason())]
    TooLarge {
        /// The path as given.
        path: PathBuf,
        /// What the file should be.
        what: &'static str,
        /// Its size, bytes, when the file system knows it (`None`: it grew past the limit while
        /// being read, or reports no size, like procfs).
        size: Option<u64>,
        /// The limit, bytes.
        limit: u64,
    },
    /// Its contents are not UTF-8 text.
    #[error("{}: {}", path.display(), self.reason())]
    NotText {
        /// The path as given.
        path: PathBuf,
        /// What the file should be.
        what: &'static str,
        /// Byte offset of the first invalid sequence.
        offset: usize,
    },
    /// Opening or reading failed otherwise (permissions, I/O error).
    #[error("{}: {}", path.display(), self.reason())]
    Io {
        /// The path as given.
        path: PathBuf,
        /// What the file should be.
        what: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
}

impl ReadFileError {
    /// The path the error is about.
    pub fn path(&self) -> &Path {
        match self {
            ReadFileError::NotFound { path, .. }
            | ReadFileError::NotRegular { path, .. }
            | ReadFileError::TooLarge { path, .. }
            | ReadFileError::NotText { path, .. }
            | ReadFileError::Io { path, .. } => path,
        }
    }

    /// What is wrong and what to do, without the path.
    pub fn reason(&self) -> String {
        match self {
            ReadFileError::NotFound { what, .. } => {
                format!("no such file: give the path of the {what} file")
            }
            ReadFileError::NotRegular { what, kind, .. } => {
                format!("is {kind}, not a regular file: give the path of the {what} file itself")
            }
            ReadFileError::TooLarge {
                what, size, limit, ..
            } => format!(
                "{}more than the {limit} bytes a {what} file may have: is this the right file?",
                size.map_or(String::new(), |s| format!("{s} bytes, "))
            ),
            ReadFileError::NotText { what, offset, .. } => {
                format!("not UTF-8 text (byte {offset}): a {what} file is TOML or CSV text")
            }
            ReadFileError::Io { source, .. } => format!("cannot read it: {source}"),
        }
    }
}

/// Opens `path` without blocking and checks that it is a regular file of at most `limit` bytes;
/// returns the open file and its size.
fn open_regular(path: &Path, what: &'static str, limit: u64) -> Result<(File, u64), ReadFileError> {
    let io = |source: std::io::Error| match source.kind() {
        std::io::ErrorKind::NotFound => ReadFileError::NotFound {
            path: path.to_path_buf(),
            what,
        },
        _ => ReadFileError::Io {
            path: path.to_path_buf(),
            what,
            source,
        },
    };
    let file = OpenOptions::new()
        .read(true)
        // A FIFO without a writer must not block the open; a terminal must not become ours.
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(path)
        .map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if let Some(kind) = FileKind::of(meta.file_type()) {
        return Err(ReadFileError::NotRegular {
            path: path.to_path_buf(),
            what,
            kind,
        });
    }
    if meta.len() > limit {
        return Err(ReadFileError::TooLarge {
            path: path.to_path_buf(),
            what,
            size: Some(meta.len()),
            limit,
        });
    }
    Ok((file, meta.len()))
}

/// Reads the regular file at `path` as UTF-8 text, refusing anything else and anything larger
/// than `limit` bytes (see the module documentation). `what` names the file in messages
/// (`"map"`, `"scenario"`, `"stack configuration"`).
pub fn read_text(path: &Path, what: &'static str, limit: u64) -> Result<String, ReadFileError> {
    let (file, size) = open_regular(path, what, limit)?;
    let mut bytes = Vec::with_capacity(usize::try_from(size).unwrap_or(0));
    file.take(limit.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|source| ReadFileError::Io {
            path: path.to_path_buf(),
            what,
            source,
        })?;
    if bytes.len() as u64 > limit {
        return Err(ReadFileError::TooLarge {
            path: path.to_path_buf(),
            what,
            size: None,
            limit,
        });
    }
    String::from_utf8(bytes).map_err(|e| ReadFileError::NotText {
        path: path.to_path_buf(),
        what,
        offset: e.utf8_error().valid_up_to(),
    })
}

/// Opens `path` for reading without blocking and checks that it is a regular file of at most
/// `limit` bytes, for a reader that parses the file itself (a recording); returns the file.
pub fn open_regular_file(
    path: &Path,
    what: &'static str,
    limit: u64,
) -> Result<File, ReadFileError> {
    open_regular(path, what, limit).map(|(file, _)| file)
}

/// Checks, without reading it, that `path` is a regular file of at most `limit` bytes (for a
/// file another component reads later, such as the gateway's key).
pub fn check_regular(path: &Path, what: &'static str, limit: u64) -> Result<(), ReadFileError> {
    open_regular(path, what, limit).map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;
    use std::sync::atomic::{AtomicU32, Ordering};

    /// A fresh directory, removed on drop.
    struct Dir(PathBuf);
    impl Dir {
        fn new(tag: &str) -> Self {
            static N: AtomicU32 = AtomicU32::new(0);
            let d = std::env::temp_dir().join(format!(
                "rt-config-files-{tag}-{}-{}",
                std::process::id(),
                N.fetch_add(1, Ordering::Relaxed)
            ));
            std::fs::create_dir_all(&d).unwrap();
            Dir(d)
        }
    }
    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    #[test]
    fn read_text_reads_a_regular_file() {
        let d = Dir::new("ok");
        let p = d.0.join("map.toml");
        std::fs::write(&p, "width-cm = 1.0\n").unwrap();
        assert_eq!(read_text(&p, "map", 100).unwrap(), "width-cm = 1.0\n");
        check_regular(&p, "map", 100).unwrap();
    }

    /// Issue 14, finding 2: `/dev/zero` is refused at once instead of read until the kernel kills
    /// the reader, with the kind of file named.
    #[test]
    fn read_text_refuses_a_device_at_once() {
        let e = read_text(Path::new("/dev/zero"), "map", MAX_DATA_BYTES).unwrap_err();
        assert!(matches!(
            e,
            ReadFileError::NotRegular {
                kind: FileKind::CharDevice,
                ..
            }
        ));
        assert_eq!(
            e.to_string(),
            "/dev/zero: is a character device, not a regular file: give the path of the map \
             file itself"
        );
    }

    /// A FIFO without a writer would block a plain open for ever; this returns at once.
    #[test]
    fn read_text_refuses_a_fifo_without_blocking() {
        let d = Dir::new("fifo");
        let p = d.0.join("pipe");
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path; mkfifo has no other preconditions.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = read_text(&p, "scenario", MAX_DATA_BYTES).unwrap_err();
        assert!(
            e.to_string()
                .ends_with("is a named pipe (FIFO), not a regular file: give the path of the scenario file itself"),
            "{e}"
        );
    }

    #[test]
    fn read_text_refuses_a_directory_and_names_what_to_give() {
        let d = Dir::new("dir");
        let e = check_regular(&d.0, "key", MAX_CONFIG_BYTES).unwrap_err();
        assert_eq!(
            e.reason(),
            "is a directory, not a regular file: give the path of the key file itself"
        );
        assert_eq!(e.path(), d.0.as_path());
    }

    #[test]
    fn read_text_refuses_an_oversize_file_and_names_the_limit() {
        let d = Dir::new("big");
        let p = d.0.join("big.toml");
        std::fs::write(&p, vec![b'#'; 101]).unwrap();
        let e = read_text(&p, "stack configuration", 100).unwrap_err();
        assert_eq!(
            e.reason(),
            "101 bytes, more than the 100 bytes a stack configuration file may have: is this \
             the right file?"
        );
        std::fs::write(&p, vec![b'#'; 100]).unwrap();
        assert_eq!(
            read_text(&p, "stack configuration", 100).unwrap().len(),
            100
        );
    }

    #[test]
    fn read_text_names_missing_unreadable_and_binary_files() {
        let d = Dir::new("misc");
        let missing = d.0.join("nope.toml");
        let e = read_text(&missing, "map", 100).unwrap_err();
        assert!(matches!(e, ReadFileError::NotFound { .. }), "{e:?}");
        assert_eq!(e.reason(), "no such file: give the path of the map file");
        let bin = d.0.join("bin");
        std::fs::write(&bin, b"ok\xff\xfe").unwrap();
        let e = read_text(&bin, "map", 100).unwrap_err();
        assert_eq!(
            e.reason(),
            "not UTF-8 text (byte 2): a map file is TOML or CSV text"
        );
        // Root reads a mode-000 file anyway, so only check the message shape when refused.
        std::fs::set_permissions(&bin, std::fs::Permissions::from_mode(0o000)).unwrap();
        if let Err(ReadFileError::Io { .. }) = read_text(&bin, "map", 100) {
            let e = read_text(&bin, "map", 100).unwrap_err();
            assert!(e.reason().starts_with("cannot read it: "), "{e}");
        }
    }

    /// A regular file whose size `fstat` does not know (procfs reports 0) is still bounded by
    /// what is read.
    #[test]
    fn read_text_bounds_what_it_reads_when_the_size_is_unknown() {
        let e = read_text(Path::new("/proc/self/maps"), "map", 10).unwrap_err();
        assert!(
            matches!(
                e,
                ReadFileError::TooLarge {
                    size: None,
                    limit: 10,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(
            e.reason().starts_with("more than the 10 bytes a map file"),
            "{e}"
        );
    }
}
