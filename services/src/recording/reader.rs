//! Reading a recording back, whole or torn: every message up to the end of the file, or up to
//! the first record that cannot be read (a recorder that was killed leaves a chunk without
//! its header, and no footer), with the reason it stopped. Used by `yonder replay` and the
//! tests; any MCAP file can be read, not only Yonder's.
//!
//! This module must never write.

use mcap::sans_io::LinearReaderOptions;
use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::Path;

/// One message as read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadMessage {
    /// Channel topic.
    pub topic: String,
    /// The channel's schema name ("" without a schema).
    pub schema_name: String,
    /// The channel's message encoding.
    pub encoding: String,
    /// Publisher sequence number as recorded.
    pub sequence: u32,
    /// Log (receive) time, ns.
    pub log_ns: u64,
    /// Publish time, ns.
    pub publish_ns: u64,
    /// The payload.
    pub data: Vec<u8>,
}

/// What [`read_file`] found.
#[derive(Debug, Clone, Default)]
pub struct ReadOutcome {
    /// Every message, in file order.
    pub messages: Vec<ReadMessage>,
    /// Why reading stopped before a regular end (a torn last chunk, a missing footer); `None`
    /// for a complete file.
    pub torn: Option<String>,
    /// The `yonder` metadata record of the file, if any.
    pub metadata: BTreeMap<String, String>,
}

impl ReadOutcome {
    /// Messages per topic.
    pub fn counts(&self) -> BTreeMap<&str, u64> {
        let mut c = BTreeMap::new();
        for m in &self.messages {
            *c.entry(m.topic.as_str()).or_default() += 1;
        }
        c
    }
}

/// Failures of [`read_file`] before a single record could be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be opened, or is not a regular file (a directory, a FIFO,
    /// `/dev/zero`).
    #[error("{0}")]
    Open(#[from] rt_config::files::ReadFileError),
    /// Not an MCAP file at all.
    #[error("{}: not an MCAP file: {detail}", path.display())]
    NotMcap {
        /// The file.
        path: std::path::PathBuf,
        /// The reader's message.
        detail: String,
    },
}

/// Reads every message of `path` (see the module documentation). At most `limit` messages
/// are kept, bounding memory for a file that is larger than expected.
pub fn read_file_limited(path: &Path, limit: usize) -> Result<ReadOutcome, ReadError> {
    // A recording has no size limit of its own (`limit` bounds what is kept); what matters
    // is that it is a regular file: a FIFO must not hang the reader, a device not feed it.
    let file = rt_config::files::open_regular_file(path, "recording", u64::MAX)?;
    let mut out = ReadOutcome::default();
    let reader = mcap::io::MessageReader::new_with_options(
        BufReader::new(file),
        LinearReaderOptions::default().with_skip_end_magic(true),
    );
    for m in reader {
        match m {
            Ok(m) => {
                if out.messages.len() == limit {
                    out.torn = Some(format!("stopped after {limit} messages (the limit)"));
                    break;
                }
                out.messages.push(ReadMessage {
                    topic: m.channel.topic.clone(),
                    schema_name: m
                        .channel
                        .schema
                        .as_ref()
                        .map_or_else(String::new, |s| s.name.clone()),
                    encoding: m.channel.message_encoding.clone(),
                    sequence: m.sequence,
                    log_ns: m.log_time,
                    publish_ns: m.publish_time,
                    data: m.data.into_owned(),
                });
            }
            Err(e) => {
                if out.messages.is_empty() && matches!(e, mcap::McapError::BadMagic) {
                    return Err(ReadError::NotMcap {
                        path: path.to_path_buf(),
                        detail: e.to_string(),
                    });
                }
                out.torn = Some(e.to_string());
                break;
            }
        }
    }
    if out.torn.is_none() && !has_footer(path) {
        out.torn = Some("no footer: the writer did not finish the file".into());
    }
    out.metadata = read_metadata(path);
    Ok(out)
}

/// [`read_file_limited`] with a limit of 50 million messages (a week of the whole stack).
pub fn read_file(path: &Path) -> Result<ReadOutcome, ReadError> {
    read_file_limited(path, 50_000_000)
}

/// Whether the file ends with the MCAP magic.
fn has_footer(path: &Path) -> bool {
    use std::io::{Read, Seek, SeekFrom};
    let Ok(mut f) = std::fs::File::open(path) else {
        return false;
    };
    let mut tail = [0u8; 8];
    f.seek(SeekFrom::End(-8)).is_ok() && f.read_exact(&mut tail).is_ok() && tail == *mcap::MAGIC
}

/// The `yonder` metadata record. The writer puts it before the first chunk, so the file's
/// first MiB is enough.
fn read_metadata(path: &Path) -> BTreeMap<String, String> {
    use std::io::Read;
    let mut bytes = Vec::with_capacity(1 << 20);
    let Ok(f) = std::fs::File::open(path) else {
        return BTreeMap::new();
    };
    if f.take(1 << 20).read_to_end(&mut bytes).is_err() {
        return BTreeMap::new();
    }
    let Ok(records) = mcap::read::LinearReader::new_with_options(
        &bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    ) else {
        return BTreeMap::new();
    };
    for r in records {
        match r {
            Ok(mcap::records::Record::Metadata(m)) if m.name == super::writer::METADATA_NAME => {
                return m.metadata;
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    BTreeMap::new()
}
