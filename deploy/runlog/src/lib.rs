//! Run logs: every stream of a run in one MCAP file (`OUT/run.mcap`).
//!
//! ```text
//! topic              encoding   one message per                      schema
//! /transitions       cdp-le     transition batch (every one)          BatchHeader fields + BATCH_COLUMNS
//! /policy            json       policy publish (version, checksum)    PolicyInfo
//! /policy/weights    cdp-le     kept publish (runtime.record_weights_every, first of a phase, last)
//! /control           json       control message (phase, stop)         Control
//! /queries           json       preference query                      Query
//! /labels            json       labeler message (hello, answer)       LabelerMsg
//! /status/learner    json       learner status                        LearnerStatus
//! /status/actor      json       actor status                          ActorStatus
//! /status/labeler    json       labeler status                        LabelerStatus
//! /status/recorder   json       recorder status                       RecorderStatus
//! /status/bridge     json       a bridge's actor owners (across hosts) BridgeStatus
//! /events/reward     json       reward-model fit (accuracy, labels)    RewardRound
//! /events/discovery  json       discriminator training                 DiscoveryRound
//! /events/region     json       buffer states with r_hat and skill     RegionSnapshot
//! /events/evaluation json       the run's eval.json                    (an object)
//! /events/expired    json       queries the learner stopped waiting for QueriesExpired
//! /log               json       a warning or error of any process      LogLine
//! metadata cdp.run              run id, protocol, cdp version, the whole configuration (TOML)
//! ```
//!
//! JSON channels carry a JSON Schema (generated from the wire types), so
//! Foxglove Studio decodes and plots them. The bulk channels carry their
//! layout as the schema (encoding `cdp-layout`, a JSON document): a
//! little-endian header (`wire::LogRecord::FIELDS`) then the `f32` payload
//! exactly as it travelled over shared memory.
//!
//! A run's log may come in segments: `run.mcap`, then `run.1.mcap`,
//! `run.2.mcap`, ... when `cdp run` restarted a recorder that died. Every
//! reader ([`read::scan`]) takes the segments of a run as one log, in order.
//!
//! - [`write`]: the log writer (channels, metadata, flushes, finish).
//! - [`read`]: reading a log back, also one whose recorder was killed.
//! - [`record`]: the recorder process.
//! - [`inspect`]: `cdp inspect`.
//!
//! The figures from a log (`cdp plot`) are in the figures crate
//! (`deploy/figures`); `cdp replay` is the launcher's (`deploy/launcher`).

pub mod inspect;
pub mod read;
pub mod record;
pub mod write;

use cdp_shared::wire::{self, ActorStatus, BatchHeader, BridgeStatus, Control, DiscoveryRound, LabelerMsg, LabelerStatus, LearnerStatus, LogLine, LogRecord, PolicyHeader, QueriesExpired, Query, RecorderStatus, RegionSnapshot, RewardRound};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Segment `n` of the log `base`: `base` itself for 0, else `STEM.n.EXT`
/// beside it (`run.mcap` -> `run.1.mcap`).
pub fn segment_path(base: &std::path::Path, n: u32) -> std::path::PathBuf {
    if n == 0 {
        return base.to_path_buf();
    }
    let stem = base.file_stem().map_or("run".into(), |s| s.to_string_lossy().to_string());
    let name = match base.extension() {
        Some(ext) => format!("{stem}.{n}.{}", ext.to_string_lossy()),
        None => format!("{stem}.{n}"),
    };
    base.with_file_name(name)
}

/// The segments of the log `base` that exist, in order: `base`, then
/// `STEM.1.EXT`, `STEM.2.EXT`, ... up to the first missing one.
pub fn segments(base: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![base.to_path_buf()];
    for n in 1.. {
        let next = segment_path(base, n);
        if !next.exists() {
            break;
        }
        out.push(next);
    }
    out
}

/// The MCAP profile of our logs.
pub const PROFILE: &str = "cdp";
/// Name of the metadata record that describes the run.
pub const RUN_METADATA: &str = "cdp.run";
/// Schema encoding of the bulk channels: a JSON layout document.
pub const LAYOUT_ENCODING: &str = "cdp-layout";
/// Message encoding of the bulk channels: `wire::LogRecord` bytes.
pub const RECORD_ENCODING: &str = "cdp-le";

/// Every channel of a run log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    Transitions,
    Policy,
    PolicyWeights,
    Control,
    Queries,
    Labels,
    StatusLearner,
    StatusActor,
    StatusLabeler,
    StatusRecorder,
    StatusBridge,
    RewardRound,
    Discovery,
    Region,
    Evaluation,
    Expired,
    Log,
}

/// One policy publish, as `/policy` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PolicyInfo {
    pub version: u64,
    /// The phase the weights act in (null for a code this build does not know).
    pub phase: Option<wire::Phase>,
    /// FNV-1a of the weights, hex (a u64 does not fit a JSON number exactly).
    pub checksum: String,
    /// f32 words of the weights.
    pub words: usize,
    /// Layer sizes, input to output.
    pub dims: Vec<u32>,
    pub act_dim: u32,
    /// Whether `/policy/weights` holds this version's weights.
    pub weights_kept: bool,
}

impl PolicyInfo {
    pub fn of(header: &PolicyHeader, words: usize, weights_kept: bool) -> Self {
        Self {
            version: header.version,
            phase: wire::Phase::from_code(header.phase).ok(),
            checksum: format!("{:#018x}", header.checksum),
            words,
            dims: header.dims[..(header.dims_len as usize).min(header.dims.len())].to_vec(),
            act_dim: header.act_dim,
            weights_kept,
        }
    }
}

impl Topic {
    pub const ALL: [Topic; 17] = [
        Topic::Transitions,
        Topic::Policy,
        Topic::PolicyWeights,
        Topic::Control,
        Topic::Queries,
        Topic::Labels,
        Topic::StatusLearner,
        Topic::StatusActor,
        Topic::StatusLabeler,
        Topic::StatusRecorder,
        Topic::StatusBridge,
        Topic::RewardRound,
        Topic::Discovery,
        Topic::Region,
        Topic::Evaluation,
        Topic::Expired,
        Topic::Log,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Topic::Transitions => "/transitions",
            Topic::Policy => "/policy",
            Topic::PolicyWeights => "/policy/weights",
            Topic::Control => "/control",
            Topic::Queries => "/queries",
            Topic::Labels => "/labels",
            Topic::StatusLearner => "/status/learner",
            Topic::StatusActor => "/status/actor",
            Topic::StatusLabeler => "/status/labeler",
            Topic::StatusRecorder => "/status/recorder",
            Topic::StatusBridge => "/status/bridge",
            Topic::RewardRound => "/events/reward",
            Topic::Discovery => "/events/discovery",
            Topic::Region => "/events/region",
            Topic::Evaluation => "/events/evaluation",
            Topic::Expired => "/events/expired",
            Topic::Log => "/log",
        }
    }

    pub fn from_name(name: &str) -> Option<Topic> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }

    pub fn is_json(self) -> bool {
        !matches!(self, Topic::Transitions | Topic::PolicyWeights)
    }

    pub fn message_encoding(self) -> &'static str {
        if self.is_json() {
            "json"
        } else {
            RECORD_ENCODING
        }
    }

    /// (schema name, schema encoding, schema data) of the channel.
    pub fn schema(self) -> (&'static str, &'static str, Vec<u8>) {
        fn json<T: JsonSchema>() -> Vec<u8> {
            serde_json::to_vec_pretty(&schemars::schema_for!(T)).expect("a schema serialises")
        }
        match self {
            Topic::Transitions => ("cdp.TransitionBatch", LAYOUT_ENCODING, layout::<BatchHeader>("one transition batch of n = count transitions", wire::BATCH_COLUMNS)),
            Topic::PolicyWeights => ("cdp.PolicyWeights", LAYOUT_ENCODING, layout::<PolicyHeader>("the actor network's flat weights", POLICY_COLUMNS)),
            Topic::Policy => ("cdp.PolicyInfo", "jsonschema", json::<PolicyInfo>()),
            Topic::Control => ("cdp.Control", "jsonschema", json::<Control>()),
            Topic::Queries => ("cdp.Query", "jsonschema", json::<Query>()),
            Topic::Labels => ("cdp.LabelerMsg", "jsonschema", json::<LabelerMsg>()),
            Topic::StatusLearner => ("cdp.LearnerStatus", "jsonschema", json::<LearnerStatus>()),
            Topic::StatusActor => ("cdp.ActorStatus", "jsonschema", json::<ActorStatus>()),
            Topic::StatusLabeler => ("cdp.LabelerStatus", "jsonschema", json::<LabelerStatus>()),
            Topic::StatusRecorder => ("cdp.RecorderStatus", "jsonschema", json::<RecorderStatus>()),
            Topic::StatusBridge => ("cdp.BridgeStatus", "jsonschema", json::<BridgeStatus>()),
            Topic::RewardRound => ("cdp.RewardRound", "jsonschema", json::<RewardRound>()),
            Topic::Discovery => ("cdp.DiscoveryRound", "jsonschema", json::<DiscoveryRound>()),
            Topic::Region => ("cdp.RegionSnapshot", "jsonschema", json::<RegionSnapshot>()),
            Topic::Evaluation => ("cdp.Evaluation", "jsonschema", EVALUATION_SCHEMA.as_bytes().to_vec()),
            Topic::Expired => ("cdp.QueriesExpired", "jsonschema", json::<QueriesExpired>()),
            Topic::Log => ("cdp.LogLine", "jsonschema", json::<LogLine>()),
        }
    }
}

/// eval.json is the learner's own report (`RunSummary`); its schema is an open object.
const EVALUATION_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "cdp.Evaluation",
  "description": "The run's eval.json: eval (the metrics of learner/src/eval/, per skill), progress, events, wall_seconds, config, machine.",
  "type": "object",
  "properties": {"eval": {"type": "object"}, "progress": {"type": "object"}, "events": {"type": "array"}, "wall_seconds": {"type": "number"}, "config": {"type": ["string", "null"]}, "machine": {"type": ["object", "null"]}}
}"#;

const POLICY_COLUMNS: &[(&str, &str)] = &[(
    "weights",
    "f32 words: for each layer dims[i] -> dims[i+1] the weight [in, out] row-major, then the bias [out]; the last layer's output is the mean and the raw log std of a tanh-Gaussian",
)];

/// The layout document of a bulk channel.
fn layout<H: LogRecord>(what: &str, columns: &[(&str, &str)]) -> Vec<u8> {
    let mut offset = 0;
    let header: Vec<serde_json::Value> = H::FIELDS
        .iter()
        .map(|(name, ty)| {
            let v = serde_json::json!({"name": name, "type": ty, "offset": offset});
            offset += wire::log_field_bytes(ty);
            v
        })
        .collect();
    serde_json::to_vec_pretty(&serde_json::json!({
        "message": what,
        "byte_order": "little-endian",
        "header": header,
        "header_bytes": H::BYTES,
        "payload": "f32 words after the header, in these columns:",
        "columns": columns.iter().map(|(n, d)| serde_json::json!({"name": n, "layout": d})).collect::<Vec<_>>(),
    }))
    .expect("a layout serialises")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_topic_has_a_unique_name_and_a_schema() {
        let mut names: Vec<&str> = Topic::ALL.iter().map(|t| t.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Topic::ALL.len());
        for t in Topic::ALL {
            assert_eq!(Topic::from_name(t.name()), Some(t));
            let (name, encoding, data) = t.schema();
            assert!(name.starts_with("cdp."));
            let doc: serde_json::Value = serde_json::from_slice(&data).unwrap();
            if t.is_json() {
                assert_eq!(encoding, "jsonschema");
                assert!(doc.get("$schema").is_some() || doc.get("type").is_some(), "{name}: {doc}");
            } else {
                // The layout's offsets add up to the header size.
                let fields = doc["header"].as_array().unwrap();
                let last = fields.last().unwrap();
                let width = wire::log_field_bytes(last["type"].as_str().unwrap()) as u64;
                assert_eq!(last["offset"].as_u64().unwrap() + width, doc["header_bytes"].as_u64().unwrap());
            }
        }
    }
}

#[cfg(test)]
mod segment_tests {
    use super::*;

    #[test]
    fn segments_are_named_after_the_base_and_found_in_order() {
        let dir = std::env::temp_dir().join(format!("cdp-segments-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let base = dir.join("run.mcap");
        assert_eq!(segment_path(&base, 0), base);
        assert_eq!(segment_path(&base, 2), dir.join("run.2.mcap"));
        for p in [&base, &dir.join("run.1.mcap"), &dir.join("run.2.mcap"), &dir.join("run.4.mcap")] {
            std::fs::write(p, b"").unwrap();
        }
        // run.4 follows a missing run.3: not a segment of this log.
        assert_eq!(segments(&base), vec![base.clone(), dir.join("run.1.mcap"), dir.join("run.2.mcap")]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
