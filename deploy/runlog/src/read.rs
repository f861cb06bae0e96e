//! Reading a run log back, in file order, also when its writer never
//! finished it.
//!
//! The scan reads record by record (chunks decompressed; the CRCs of every
//! chunk, of the data section and of the summary checked)
//! and never needs the summary: what the summary's index would say (channels,
//! counts, time range) is rebuilt from the records themselves. A file that
//! ends inside a record (a killed recorder) or whose tail is damaged yields
//! every message before that point and says so in [`LogEnd::problem`]; a
//! file that is not MCAP, or holds no readable message at all, is an error
//! naming the file and what is wrong.
//!
//! A log in segments (`run.mcap`, `run.1.mcap`, ...: a recorder restarted)
//! is read as one: each segment in turn, the problems of all but the last
//! (the killed recorder's tail) kept as notes.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use anyhow::{bail, Context, Result};
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// The first bytes of every MCAP file.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Most bytes read at once.
const READ_PIECE: usize = 1 << 20;

/// One message as the scan hands it over.
#[derive(Debug, Clone, Copy)]
pub struct Msg<'a> {
    pub topic: &'a str,
    pub log_time: u64,
    pub data: &'a [u8],
}

/// How a scan ended, and what it saw besides messages.
#[derive(Debug, Clone, Default)]
pub struct LogEnd {
    /// The footer was reached: the writer finished the file.
    pub complete: bool,
    /// Why the scan stopped early, if it did (the messages before it were all read).
    pub problem: Option<String>,
    /// Messages read.
    pub messages: u64,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Channels by topic: (schema name, message encoding).
    pub channels: BTreeMap<String, (String, String)>,
    /// Bytes of the file (of every segment).
    pub file_bytes: u64,
    /// Segments read.
    pub segments: usize,
    /// How each earlier segment ended when not finished (its recorder was
    /// killed and a new one continued in the next segment).
    pub segment_notes: Vec<String>,
}

impl LogEnd {
    /// One line for a user when the file was not finished.
    pub fn warning(&self, path: &Path) -> Option<String> {
        if self.complete && self.problem.is_none() {
            return None;
        }
        Some(match &self.problem {
            Some(p) => format!("{} is damaged or unfinished ({p}); read the {} messages before that point", path.display(), self.messages),
            None => format!("{} has no summary (its writer did not finish); read all {} messages", path.display(), self.messages),
        })
    }
}

/// Read every message of the log `path` (all its segments) in file order,
/// calling `on` for each; metadata and channels are collected. `on` may stop
/// the scan early by returning `Ok(false)`.
pub fn scan(path: &Path, mut on: impl FnMut(Msg) -> Result<bool>) -> Result<LogEnd> {
    let files = super::segments(path);
    let mut total = LogEnd::default();
    for (i, file) in files.iter().enumerate() {
        let last = i + 1 == files.len();
        let mut stopped = false;
        let end = match scan_file(file, |m| {
            let go = on(m)?;
            stopped = !go;
            Ok(go)
        }) {
            Ok(end) => end,
            // A later segment whose recorder died at once: nothing of it to read.
            Err(e) if i > 0 => {
                total.segment_notes.push(format!("{e:#}"));
                continue;
            }
            Err(e) => return Err(e),
        };
        total.segments += 1;
        total.messages += end.messages;
        total.file_bytes += end.file_bytes;
        total.metadata.extend(end.metadata);
        total.channels.extend(end.channels);
        total.complete = end.complete;
        if last || stopped {
            total.problem = end.problem;
        } else if !end.complete || end.problem.is_some() {
            total.segment_notes.push(match end.problem {
                Some(p) => format!("{} ended early ({p}); the log continues in the next segment", file.display()),
                None => format!("{} has no summary; the log continues in the next segment", file.display()),
            });
        }
        if stopped {
            break;
        }
    }
    Ok(total)
}

/// Open `path` as an MCAP file (refused with what it starts with if it is
/// none) and a reader that checks every CRC and refuses a record longer
/// than the file; with the file's length.
fn open_log(path: &Path) -> Result<(File, u64, LinearReader)> {
    let mut file = File::open(path).with_context(|| format!("opening the run log {}", path.display()))?;
    let file_bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
    let mut head = [0u8; 8];
    let got = read_full(&mut file, &mut head).with_context(|| format!("reading {}", path.display()))?;
    if got < 8 || &head != MAGIC {
        bail!(
            "{} is not an MCAP file: it {} (an MCAP file starts with the bytes 89 4D 43 41 50 30 0D 0A)",
            path.display(),
            if got == 0 { "is empty".to_string() } else { format!("starts with {:02X?}", &head[..got]) }
        );
    }
    // The data section's CRC covers the magic: the reader reads it again.
    file.seek(SeekFrom::Start(0)).with_context(|| format!("reading {}", path.display()))?;
    let options = LinearReaderOptions::default()
        .with_validate_chunk_crcs(true).with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        // No record is longer than the file: a damaged length is refused, not allocated.
        .with_record_length_limit(usize::try_from(file_bytes).unwrap_or(usize::MAX));
    Ok((file, file_bytes, LinearReader::new_with_options(options)))
}

/// [`scan`] of one file.
fn scan_file(path: &Path, mut on: impl FnMut(Msg) -> Result<bool>) -> Result<LogEnd> {
    let (mut file, file_bytes, mut reader) = open_log(path)?;
    let mut end = LogEnd { file_bytes, ..LogEnd::default() };
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    let mut offset = 0u64;
    while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(e) => e,
            Err(e) => {
                // Everything was read and a record is still open: the file stops short.
                end.problem = Some(if offset >= file_bytes {
                    format!("it ends inside a record at byte {offset} of {file_bytes}: its writer was stopped before finishing it, or a record's length is damaged")
                } else {
                    format!("damaged near byte {offset} of {file_bytes}: {e}")
                });
                break;
            }
        };
        match event {
            LinearReadEvent::ReadRequest(n) => {
                // The request is a hint, sized by a length field that may be damaged: read in pieces.
                let got = file.read(reader.insert(n.min(READ_PIECE))).with_context(|| format!("reading {}", path.display()))?;
                offset += got as u64;
                reader.notify_read(got);
            }
            LinearReadEvent::Record { opcode, data } => {
                let record = match mcap::parse_record(opcode, data) {
                    Ok(r) => r,
                    Err(e) => {
                        end.problem = Some(format!("a damaged record near byte {offset} of {file_bytes}: {e}"));
                        break;
                    }
                };
                match record {
                    Record::Schema { header, .. } => {
                        schemas.insert(header.id, header.name);
                    }
                    Record::Channel(c) => {
                        let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                        end.channels.insert(c.topic.clone(), (schema, c.message_encoding));
                        topics.insert(c.id, c.topic);
                    }
                    Record::Message { header, data } => {
                        let Some(topic) = topics.get(&header.channel_id) else {
                            end.problem = Some(format!("a message near byte {offset} names channel {}, which the file never defined", header.channel_id));
                            break;
                        };
                        end.messages += 1;
                        if !on(Msg { topic, log_time: header.log_time, data: &data })? {
                            return Ok(end);
                        }
                    }
                    Record::Metadata(m) => {
                        end.metadata.insert(m.name, m.metadata);
                    }
                    Record::Footer(_) => end.complete = true,
                    _ => {}
                }
            }
        }
    }
    if end.messages == 0 && end.problem.is_some() {
        bail!("{} holds no readable message: {}", path.display(), end.problem.unwrap_or_default());
    }
    Ok(end)
}

fn read_full(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match file.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}
