//! The MCAP file writer every recording goes through (`yonder record`, `yonder run operator
//! --record`, `yonder experiment --record`): chunked, lz4-compressed, indexed MCAP via
//! Foxglove's `mcap` crate, with the channels registered once and repeated in every file, a
//! `yonder` metadata record that ties the file's monotonic times to the wall clock, and
//! rotation by size or duration.
//!
//! Crash safety: the `mcap` writer streams each chunk into the file as it compresses it and
//! writes the chunk's header when it closes the chunk, so after a SIGKILL every chunk closed
//! before it is complete on disk and readable (an MCAP reader that does not insist on the
//! footer, e.g. `mcap::sans_io::LinearReader` with `skip_end_magic` or Python's
//! `NonSeekingReader`, reads up to the torn chunk). Chunks close when they reach
//! [`WriterSettings::chunk_bytes`] or [`WriterSettings::chunk_ns`] after their first message,
//! so a crash loses at most that much.
//!
//! This module must never read the bus or a clock: callers hand it messages with their times.

use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// `message_encoding` of every Yonder channel.
pub const MESSAGE_ENCODING: &str = "json";
/// `schema.encoding` of every Yonder schema.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// The MCAP profile of Yonder files (no ROS profile applies).
pub const PROFILE: &str = "";
/// Name of the metadata record every file starts with.
pub const METADATA_NAME: &str = "yonder";

/// How files are cut into chunks and into files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterSettings {
    /// A chunk closes when its uncompressed size reaches this.
    pub chunk_bytes: u64,
    /// A chunk closes when a message arrives this long after the chunk's first one (log time).
    pub chunk_ns: i64,
    /// A new file starts when the current one reaches this size (bytes); `None` = never.
    pub rotate_bytes: Option<u64>,
    /// A new file starts when the current one spans this long (log time); `None` = never.
    pub rotate_ns: Option<i64>,
}

impl Default for WriterSettings {
    fn default() -> Self {
        Self {
            chunk_bytes: 256 * 1024,
            chunk_ns: 1_000_000_000,
            rotate_bytes: None,
            rotate_ns: None,
        }
    }
}

/// Failures of a [`RecordingWriter`].
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// Creating a file failed.
    #[error("{}: cannot create the recording: {source}", path.display())]
    Create {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The MCAP library failed (an I/O error underneath, usually a full disk).
    #[error("{}: writing the recording failed: {source}", path.display())]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The library's error.
        source: mcap::McapError,
    },
}

/// A channel as registered: topic, schema name and schema text.
#[derive(Debug, Clone)]
struct ChannelSpec {
    topic: String,
    schema_name: String,
    schema: Vec<u8>,
}

/// A registered channel, valid across rotations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ChannelId(usize);

impl ChannelId {
    /// Registration order, from 0.
    pub fn index(self) -> usize {
        self.0
    }

    pub(crate) fn from_index(i: usize) -> Self {
        Self(i)
    }
}

/// What one file holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FileSummary {
    /// The file.
    pub path: PathBuf,
    /// Messages in it.
    pub messages: u64,
}

struct OpenFile {
    writer: Writer<File>,
    /// The same file, for its size.
    probe: File,
    path: PathBuf,
    /// MCAP channel id of each registered channel, once added to this file.
    ids: Vec<Option<u16>>,
    first_log_ns: Option<u64>,
    chunk_first_ns: Option<u64>,
    chunk_bytes: u64,
    messages: u64,
}

/// Writes MCAP files: see the module documentation.
pub struct RecordingWriter {
    base: PathBuf,
    settings: WriterSettings,
    metadata: BTreeMap<String, String>,
    channels: Vec<ChannelSpec>,
    file: Option<OpenFile>,
    done: Vec<FileSummary>,
    /// Messages per registered channel, over every file.
    counts: Vec<u64>,
}

impl std::fmt::Debug for RecordingWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingWriter")
            .field("base", &self.base)
            .field("settings", &self.settings)
            .field("channels", &self.channels.len())
            .finish_non_exhaustive()
    }
}

impl RecordingWriter {
    /// A writer of `path` (with rotation: `{stem}-0001.mcap`, `{stem}-0002.mcap`, … beside
    /// it). `metadata` goes into each file's `yonder` metadata record. Nothing is created
    /// before the first message.
    pub fn new(path: &Path, settings: WriterSettings, metadata: BTreeMap<String, String>) -> Self {
        assert!(
            settings.chunk_bytes > 0 && settings.chunk_ns > 0,
            "chunk bounds must be positive"
        );
        Self {
            base: path.to_path_buf(),
            settings,
            metadata,
            channels: Vec::new(),
            file: None,
            done: Vec::new(),
            counts: Vec::new(),
        }
    }

    /// Registers a channel: `topic` carrying JSON of the schema `schema_name` (a JSON Schema).
    pub fn channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema: &serde_json::Value,
    ) -> ChannelId {
        self.channels.push(ChannelSpec {
            topic: topic.to_owned(),
            schema_name: schema_name.to_owned(),
            schema: serde_json::to_vec(schema).unwrap_or_default(),
        });
        self.counts.push(0);
        if let Some(f) = self.file.as_mut() {
            f.ids.push(None);
        }
        ChannelId(self.channels.len() - 1)
    }

    fn path_of(&self, index: usize) -> PathBuf {
        if self.settings.rotate_bytes.is_none() && self.settings.rotate_ns.is_none() {
            return self.base.clone();
        }
        let stem = self
            .base
            .file_stem()
            .map_or_else(|| "recording".into(), |s| s.to_string_lossy().into_owned());
        self.base
            .with_file_name(format!("{stem}-{:04}.mcap", index + 1))
    }

    fn open(&mut self, log_ns: u64) -> Result<(), WriteError> {
        let path = self.path_of(self.done.len());
        let create = |source| WriteError::Create {
            path: path.clone(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(create)?;
        }
        let file = File::create(&path).map_err(create)?;
        let probe = file.try_clone().map_err(create)?;
        let mcap_err = |source| WriteError::Mcap {
            path: path.clone(),
            source,
        };
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Lz4))
            .profile(PROFILE)
            .library(concat!("yonder ", env!("CARGO_PKG_VERSION")))
            // Chunks are closed here, by size or time (see `write`).
            .chunk_size(None)
            .create(file)
            .map_err(mcap_err)?;
        let mut metadata = self.metadata.clone();
        metadata.insert("file_index".into(), (self.done.len() + 1).to_string());
        metadata.insert("first_log_time_ns".into(), log_ns.to_string());
        writer
            .write_metadata(&Metadata {
                name: METADATA_NAME.into(),
                metadata,
            })
            .map_err(mcap_err)?;
        self.file = Some(OpenFile {
            writer,
            probe,
            path,
            ids: vec![None; self.channels.len()],
            first_log_ns: None,
            chunk_first_ns: None,
            chunk_bytes: 0,
            messages: 0,
        });
        Ok(())
    }

    /// Writes one message on `ch` with receive (log) and publish times, ns.
    pub fn write(
        &mut self,
        ch: ChannelId,
        sequence: u32,
        log_ns: u64,
        publish_ns: u64,
        data: &[u8],
    ) -> Result<(), WriteError> {
        self.rotate_if_due(log_ns)?;
        if self.file.is_none() {
            self.open(log_ns)?;
        }
        let spec = &self.channels[ch.0];
        let Some(f) = self.file.as_mut() else {
            unreachable!("opened above");
        };
        let mcap_err = |source| WriteError::Mcap {
            path: f.path.clone(),
            source,
        };
        let id = match f.ids[ch.0] {
            Some(id) => id,
            None => {
                let schema = f
                    .writer
                    .add_schema(&spec.schema_name, SCHEMA_ENCODING, &spec.schema)
                    .map_err(|source| WriteError::Mcap {
                        path: f.path.clone(),
                        source,
                    })?;
                let id = f
                    .writer
                    .add_channel(schema, &spec.topic, MESSAGE_ENCODING, &BTreeMap::new())
                    .map_err(|source| WriteError::Mcap {
                        path: f.path.clone(),
                        source,
                    })?;
                f.ids[ch.0] = Some(id);
                id
            }
        };
        // Time bound of the open chunk: checked before adding, so the chunk that closes holds
        // messages of at most chunk_ns.
        if let Some(first) = f.chunk_first_ns
            && stamp_diff(log_ns, first) >= self.settings.chunk_ns
        {
            f.writer.flush().map_err(mcap_err)?;
            f.chunk_first_ns = None;
            f.chunk_bytes = 0;
        }
        f.writer
            .write_to_known_channel(
                &MessageHeader {
                    channel_id: id,
                    sequence,
                    log_time: log_ns,
                    publish_time: publish_ns,
                },
                data,
            )
            .map_err(|source| WriteError::Mcap {
                path: f.path.clone(),
                source,
            })?;
        f.first_log_ns.get_or_insert(log_ns);
        f.chunk_first_ns.get_or_insert(log_ns);
        f.chunk_bytes += data.len() as u64 + 31;
        f.messages += 1;
        self.counts[ch.0] += 1;
        if f.chunk_bytes >= self.settings.chunk_bytes {
            f.writer.flush().map_err(|source| WriteError::Mcap {
                path: f.path.clone(),
                source,
            })?;
            f.chunk_first_ns = None;
            f.chunk_bytes = 0;
        }
        Ok(())
    }

    /// Closes the open chunk, if its first message is `chunk_ns` older than `now_log_ns`: for
    /// a quiet bus, so a crash still loses at most `chunk_ns` of what arrived.
    pub fn close_chunk_if_due(&mut self, now_log_ns: u64) -> Result<(), WriteError> {
        if let Some(f) = self.file.as_mut()
            && let Some(first) = f.chunk_first_ns
            && stamp_diff(now_log_ns, first) >= self.settings.chunk_ns
        {
            f.writer.flush().map_err(|source| WriteError::Mcap {
                path: f.path.clone(),
                source,
            })?;
            f.chunk_first_ns = None;
            f.chunk_bytes = 0;
        }
        Ok(())
    }

    fn rotate_if_due(&mut self, log_ns: u64) -> Result<(), WriteError> {
        let Some(f) = self.file.as_ref() else {
            return Ok(());
        };
        let by_time = match (self.settings.rotate_ns, f.first_log_ns) {
            (Some(limit), Some(first)) => stamp_diff(log_ns, first) >= limit,
            _ => false,
        };
        // The size on disk lags by the open chunk; it is counted as written.
        let by_size = self.settings.rotate_bytes.is_some_and(|limit| {
            f.probe.metadata().map_or(0, |m| m.len()) + f.chunk_bytes >= limit
        });
        if by_time || by_size {
            self.close_file()?;
        }
        Ok(())
    }

    fn close_file(&mut self) -> Result<(), WriteError> {
        if let Some(mut f) = self.file.take() {
            f.writer.finish().map_err(|source| WriteError::Mcap {
                path: f.path.clone(),
                source,
            })?;
            self.done.push(FileSummary {
                path: f.path,
                messages: f.messages,
            });
        }
        Ok(())
    }

    /// Messages written on `ch` so far, over every file.
    pub fn count(&self, ch: ChannelId) -> u64 {
        self.counts[ch.0]
    }

    /// Finishes the open file (summary, index, footer) and returns every file written.
    pub fn finish(mut self) -> Result<Vec<FileSummary>, WriteError> {
        self.close_file()?;
        Ok(std::mem::take(&mut self.done))
    }
}

/// `a − b` for two log times, ns, saturating.
fn stamp_diff(a: u64, b: u64) -> i64 {
    i64::try_from(a.saturating_sub(b)).unwrap_or(i64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "yonder-writer-{tag}-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn messages(path: &Path) -> Vec<(String, u64, Vec<u8>)> {
        let bytes = std::fs::read(path).unwrap();
        mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (m.channel.topic.clone(), m.log_time, m.data.into_owned())
            })
            .collect()
    }

    #[test]
    fn messages_come_back_in_order_with_channels_and_metadata() {
        let d = tmp("basic");
        let path = d.join("run.mcap");
        let meta = BTreeMap::from([("stack".to_owned(), "t".to_owned())]);
        let mut w = RecordingWriter::new(&path, WriterSettings::default(), meta);
        let a = w.channel("a", "yonder.v1.A", &serde_json::json!({"type": "object"}));
        let b = w.channel("b", "yonder.v1.B", &serde_json::json!({"type": "object"}));
        for k in 0..100u64 {
            w.write(
                if k % 2 == 0 { a } else { b },
                k as u32,
                1000 + k,
                999 + k,
                b"{}",
            )
            .unwrap();
        }
        assert_eq!((w.count(a), w.count(b)), (50, 50));
        let files = w.finish().unwrap();
        assert_eq!(
            files,
            vec![FileSummary {
                path: path.clone(),
                messages: 100
            }]
        );
        let got = messages(&path);
        assert_eq!(got.len(), 100);
        assert_eq!(got[0].0, "a");
        assert_eq!(got[1].0, "b");
        assert!(got.windows(2).all(|w| w[0].1 < w[1].1));
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.stats.unwrap().message_count, 100);
        assert!(!summary.chunk_indexes.is_empty());
        assert_eq!(summary.chunk_indexes[0].compression, "lz4");
        std::fs::remove_dir_all(d).unwrap();
    }

    #[test]
    fn chunks_close_by_time_and_a_torn_tail_keeps_the_closed_chunks() {
        let d = tmp("torn");
        let path = d.join("run.mcap");
        let settings = WriterSettings {
            chunk_ns: 10,
            ..WriterSettings::default()
        };
        let mut w = RecordingWriter::new(&path, settings, BTreeMap::new());
        let a = w.channel("a", "yonder.v1.A", &serde_json::json!({}));
        for k in 0..95u64 {
            w.write(a, k as u32, k, k, format!("{{\"k\":{k}}}").as_bytes())
                .unwrap();
        }
        // As after a SIGKILL: the open chunk's header and the footer never reach the file.
        std::mem::forget(w);
        let read = super::super::reader::read_file(&path).unwrap();
        let n = read.messages.len();
        assert!(read.torn.is_some(), "the open chunk is torn");
        // 9 closed chunks of 10 messages each; the 5 of the open chunk are lost.
        assert_eq!(n, 90);
        std::fs::remove_dir_all(d).unwrap();
    }

    #[test]
    fn rotation_by_duration_starts_numbered_self_contained_files() {
        let d = tmp("rotate");
        let path = d.join("run.mcap");
        let settings = WriterSettings {
            rotate_ns: Some(1_000),
            ..WriterSettings::default()
        };
        let mut w = RecordingWriter::new(&path, settings, BTreeMap::new());
        let a = w.channel("a", "yonder.v1.A", &serde_json::json!({}));
        for k in 0..25u64 {
            w.write(a, k as u32, k * 100, k * 100, b"{}").unwrap();
        }
        let files = w.finish().unwrap();
        let names: Vec<String> = files
            .iter()
            .map(|f| f.path.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["run-0001.mcap", "run-0002.mcap", "run-0003.mcap"]);
        assert_eq!(
            files.iter().map(|f| f.messages).collect::<Vec<_>>(),
            [10, 10, 5]
        );
        for f in &files {
            let got = messages(&f.path);
            assert_eq!(got.len() as u64, f.messages);
            assert!(
                got.iter().all(|m| m.0 == "a"),
                "each file names its channels"
            );
        }
        std::fs::remove_dir_all(d).unwrap();
    }

    #[test]
    fn rotation_by_size_keeps_every_file_under_the_limit_plus_one_chunk() {
        let d = tmp("size");
        let path = d.join("big.mcap");
        let settings = WriterSettings {
            chunk_bytes: 4096,
            rotate_bytes: Some(20_000),
            ..WriterSettings::default()
        };
        let mut w = RecordingWriter::new(&path, settings, BTreeMap::new());
        let a = w.channel("a", "yonder.v1.A", &serde_json::json!({}));
        // Incompressible payloads, so the size on disk grows with what is written.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for k in 0..400u64 {
            let payload: String = (0..20)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    format!("{:016x}", x)
                })
                .collect();
            w.write(a, k as u32, k, k, payload.as_bytes()).unwrap();
        }
        let files = w.finish().unwrap();
        assert!(files.len() >= 5, "{files:?}");
        assert_eq!(files.iter().map(|f| f.messages).sum::<u64>(), 400);
        for f in &files {
            let len = std::fs::metadata(&f.path).unwrap().len();
            assert!(
                len < 20_000 + 4096 + 8192,
                "{} is {len} bytes",
                f.path.display()
            );
        }
        std::fs::remove_dir_all(d).unwrap();
    }
}
