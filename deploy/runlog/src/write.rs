//! Writing a run log: one channel per [`Topic`], zstd chunks, a flush (a
//! closed chunk on disk) whenever the caller asks, the summary at the end.
//!
//! A log is readable up to its last flush even if the writer never finishes
//! (killed): every chunk is complete on disk when `flush` returns, and
//! [`super::read`] rebuilds what the missing summary would have said.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use mcap::records::{Metadata, MessageHeader};
use mcap::{Compression, WriteOptions};

use super::{Topic, PROFILE, RUN_METADATA};

/// Chunks close at this size even between flushes.
const CHUNK_BYTES: u64 = 4 << 20;

/// Nanoseconds since the Unix epoch.
pub fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

pub struct LogWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    channels: HashMap<Topic, u16>,
    sequence: HashMap<Topic, u32>,
    messages: u64,
    data_bytes: u64,
}

/// What the run's metadata record says (`cdp.run`).
#[derive(Debug, Clone, PartialEq)]
pub struct RunInfo {
    pub run_id: String,
    /// The whole configuration file (TOML).
    pub config: String,
}

impl RunInfo {
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("run_id".to_string(), self.run_id.clone()),
            ("protocol".to_string(), cdp_shared::wire::PROTOCOL_VERSION.to_string()),
            ("cdp_version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
            ("config".to_string(), self.config.clone()),
            ("started_unix_ns".to_string(), now_ns().to_string()),
        ])
    }
}

impl LogWriter {
    /// A new log at `path` (replacing any file there) with every channel and the run's metadata.
    pub fn create(path: &Path, run: &RunInfo) -> Result<Self> {
        let file = File::create(path).with_context(|| format!("creating the run log {}", path.display()))?;
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES))
            .profile(PROFILE)
            .library(concat!("cdp ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .with_context(|| format!("starting the run log {}", path.display()))?;
        let mut channels = HashMap::new();
        for topic in Topic::ALL {
            let (name, encoding, data) = topic.schema();
            let schema = writer.add_schema(name, encoding, &data).with_context(|| format!("adding schema {name} to {}", path.display()))?;
            let id = writer
                .add_channel(schema, topic.name(), topic.message_encoding(), &BTreeMap::new())
                .with_context(|| format!("adding channel {} to {}", topic.name(), path.display()))?;
            channels.insert(topic, id);
        }
        writer
            .write_metadata(&Metadata { name: RUN_METADATA.to_string(), metadata: run.to_metadata() })
            .with_context(|| format!("writing the run's metadata to {}", path.display()))?;
        let mut log = Self { path: path.to_path_buf(), writer, channels, sequence: HashMap::new(), messages: 0, data_bytes: 0 };
        log.flush()?;
        Ok(log)
    }

    /// Append one message to `topic`, stamped `log_time` (ns since the epoch).
    pub fn write(&mut self, topic: Topic, log_time: u64, data: &[u8]) -> Result<()> {
        let seq = self.sequence.entry(topic).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = MessageHeader { channel_id: self.channels[&topic], sequence: *seq, log_time, publish_time: log_time };
        self.writer
            .write_to_known_channel(&header, data)
            .with_context(|| format!("writing a {} message to {}", topic.name(), self.path.display()))?;
        self.messages += 1;
        self.data_bytes += data.len() as u64;
        Ok(())
    }

    /// Close the current chunk and hand it to the OS: a later kill loses nothing before this.
    pub fn flush(&mut self) -> Result<()> {
        self.writer.flush().with_context(|| format!("flushing the run log {}", self.path.display()))
    }

    /// Write the summary (indexes, statistics) and close the file.
    pub fn finish(mut self) -> Result<()> {
        self.writer.finish().with_context(|| format!("finishing the run log {}", self.path.display()))?;
        Ok(())
    }

    pub fn messages(&self) -> u64 {
        self.messages
    }

    pub fn data_bytes(&self) -> u64 {
        self.data_bytes
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}
