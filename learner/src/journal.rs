//! The query journal of a served run (`OUT/queries.jsonl`): every query as
//! it is handed to the labeler and every answer and expiry as it happens, one
//! JSON line each, flushed at once. A learner restarted after a crash takes
//! the journal back on top of its checkpoint (`Learner::replay_journal`), so
//! no answered label is lost and no query id is used twice.

use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use cdp_shared::teacher::Answer;
use cdp_shared::wire::Query;
use serde::{Deserialize, Serialize};

/// One line of the journal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Entry {
    Asked(Query),
    Answered { query: u64, answer: Answer },
    Expired { query: u64 },
}

/// The journal file, open for appending.
pub struct Journal {
    file: File,
    path: PathBuf,
}

impl Journal {
    /// A new, empty journal at `path` (an old one there is replaced).
    pub fn create(path: &Path) -> Result<Self> {
        let file = File::create(path).with_context(|| format!("creating the query journal {}", path.display()))?;
        Ok(Self { file, path: path.to_path_buf() })
    }

    /// Open the journal at `path` to go on writing it, with what it holds
    /// (none if there is no file). A last line cut short by a crash is
    /// dropped (and cut off the file); any other bad line is an error.
    pub fn reopen(path: &Path) -> Result<(Self, Vec<Entry>)> {
        if !path.exists() {
            return Ok((Self::create(path)?, Vec::new()));
        }
        let mut entries = Vec::new();
        let mut good_bytes = 0u64;
        let reader = BufReader::new(File::open(path).with_context(|| format!("opening the query journal {}", path.display()))?);
        let mut lines = reader.split(b'\n').peekable();
        let mut n = 0;
        while let Some(line) = lines.next() {
            n += 1;
            let line = line.with_context(|| format!("reading {}", path.display()))?;
            let last = lines.peek().is_none();
            match serde_json::from_slice::<Entry>(&line) {
                Ok(e) => {
                    entries.push(e);
                    good_bytes += line.len() as u64 + 1;
                }
                Err(e) if last => tracing::warn!(line = n, "dropped the torn last line of {}: {e}", path.display()),
                Err(e) => return Err(e).with_context(|| format!("line {n} of the query journal {}", path.display())),
            }
        }
        let file = File::options().write(true).open(path).with_context(|| format!("opening {} to append", path.display()))?;
        file.set_len(good_bytes).with_context(|| format!("cutting {} to its whole lines", path.display()))?;
        let mut journal = Self { file, path: path.to_path_buf() };
        use std::io::Seek;
        journal.file.seek(std::io::SeekFrom::End(0)).with_context(|| format!("seeking to the end of {}", path.display()))?;
        Ok((journal, entries))
    }

    /// Append `entry` and hand it to the OS (it survives this process dying).
    pub fn write(&mut self, entry: &Entry) -> Result<()> {
        let mut line = serde_json::to_vec(entry).expect("a journal entry serialises");
        line.push(b'\n');
        self.file.write_all(&line).with_context(|| format!("writing the query journal {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::wire::Segment;

    fn query(id: u64) -> Query {
        let seg = Segment { obs: vec![0.5, -0.5], states: vec![0.5, -0.5], true_rewards: vec![1.0] };
        Query { id, asked_at: 40, left: seg.clone(), right: seg }
    }

    #[test]
    fn entries_come_back_and_a_torn_line_is_dropped() {
        let dir = std::env::temp_dir().join(format!("cdp-journal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("queries.jsonl");
        let written = vec![Entry::Asked(query(3)), Entry::Answered { query: 3, answer: Answer::Left }, Entry::Expired { query: 4 }];
        let mut j = Journal::create(&path).unwrap();
        written.iter().for_each(|e| j.write(e).unwrap());
        drop(j);
        // A crash in the middle of a line.
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(b"{\"answered\": {\"que").unwrap();
        let (mut j, got) = Journal::reopen(&path).unwrap();
        assert_eq!(got, written);
        j.write(&Entry::Answered { query: 5, answer: Answer::Skip }).unwrap();
        drop(j);
        let (_, got) = Journal::reopen(&path).unwrap();
        assert_eq!(got.len(), 4, "{got:?}");
        assert_eq!(got[3], Entry::Answered { query: 5, answer: Answer::Skip });
        // A bad line that is not the last is damage, not a crash: an error naming it.
        std::fs::write(&path, "nonsense\n{\"expired\": {\"query\": 1}}\n").unwrap();
        let e = format!("{:#}", Journal::reopen(&path).err().unwrap());
        assert!(e.contains("line 1") && e.contains("queries.jsonl"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
