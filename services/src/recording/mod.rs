//! Recording, replay and live viewing in the tools robotics engineers already use: MCAP files
//! (`docs/recording.md`) that Foxglove, Lichtblick or Python's `mcap` open as they are, and a
//! live Foxglove WebSocket view of the same channels.
//!
//! - [`codec`]: the lossless JSON form of every bus message, with its JSON Schema;
//! - [`views`]: Foxglove well-known schemas (poses, transforms, scenes) and flat plot records;
//! - [`writer`]: chunked, compressed, indexed, rotating MCAP files that survive a SIGKILL up to
//!   the last closed chunk; [`reader`]: reading them back, torn or whole;
//! - [`foxglove`]: the read-only live server;
//! - [`record`]: `yonder record` and the `record` service on the robot PC's bus;
//! - [`replay`]: `yonder replay` onto an isolated bus;
//! - [`site`]: the operator's and the simulation's recordings, in one schema;
//! - [`operator`]: `yonder run operator --record` and `--foxglove`, off the operator's loop.
//!
//! [`Outputs`] sends every channel and message to both sinks, so the file and the live view
//! carry the same channels by construction.

pub mod codec;
pub mod foxglove;
pub mod operator;
pub mod reader;
pub mod record;
pub mod replay;
pub mod site;
pub mod views;
pub mod writer;

use serde_json::Value;
use writer::{ChannelId, RecordingWriter, WriteError};

/// A recording file, a live view, or both; see the module documentation.
#[derive(Debug)]
pub struct Outputs {
    file: Option<RecordingWriter>,
    live: Option<foxglove::Broadcaster>,
    /// Channels registered without a file (live only): their topics.
    topics: Vec<String>,
}

impl Outputs {
    /// Sends to `file` and/or `live`.
    pub fn new(file: Option<RecordingWriter>, live: Option<foxglove::Broadcaster>) -> Self {
        Self {
            file,
            live,
            topics: Vec::new(),
        }
    }

    /// Registers a channel in both sinks.
    pub fn channel(&mut self, topic: &str, schema_name: &str, schema: &Value) -> ChannelId {
        let id = match self.file.as_mut() {
            Some(f) => f.channel(topic, schema_name, schema),
            None => {
                self.topics.push(topic.to_owned());
                writer::ChannelId::from_index(self.topics.len() - 1)
            }
        };
        if let Some(l) = &self.live {
            l.add_channel(live_id(id), topic, schema_name, schema);
        }
        id
    }

    /// A registered channel for one of [`views`]'s schemas.
    pub fn view_channel(&mut self, topic: &str, schema_name: &str) -> ChannelId {
        let schema =
            views::schema(schema_name).unwrap_or_else(|| Value::Object(Default::default()));
        self.channel(topic, schema_name, &schema)
    }

    /// Writes one message to both sinks.
    pub fn write(
        &mut self,
        ch: ChannelId,
        sequence: u32,
        log_ns: u64,
        publish_ns: u64,
        data: &[u8],
    ) -> Result<(), WriteError> {
        if let Some(l) = &self.live {
            l.send(live_id(ch), log_ns, data);
        }
        match self.file.as_mut() {
            Some(f) => f.write(ch, sequence, log_ns, publish_ns, data),
            None => Ok(()),
        }
    }

    /// [`Outputs::write`] of a JSON value.
    pub fn write_json(
        &mut self,
        ch: ChannelId,
        sequence: u32,
        log_ns: u64,
        v: &Value,
    ) -> Result<(), WriteError> {
        let bytes = serde_json::to_vec(v).unwrap_or_default();
        self.write(ch, sequence, log_ns, log_ns, &bytes)
    }

    /// See [`RecordingWriter::close_chunk_if_due`].
    pub fn close_chunk_if_due(&mut self, now_log_ns: u64) -> Result<(), WriteError> {
        match self.file.as_mut() {
            Some(f) => f.close_chunk_if_due(now_log_ns),
            None => Ok(()),
        }
    }

    /// The live view, if any.
    pub fn live(&self) -> Option<&foxglove::Broadcaster> {
        self.live.as_ref()
    }

    /// Finishes the file; returns what was written (empty without a file).
    pub fn finish(self) -> Result<Vec<writer::FileSummary>, WriteError> {
        match self.file {
            Some(f) => f.finish(),
            None => Ok(Vec::new()),
        }
    }
}

/// The live server's channel id of a registered channel (ids start at 1).
fn live_id(ch: ChannelId) -> u32 {
    u32::try_from(ch.index() + 1).unwrap_or(u32::MAX)
}
