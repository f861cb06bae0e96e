//! `cdp inspect run.mcap`: what a run log holds: its channels with counts
//! and rates, its time range, the run's configuration and its final figures.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use serde::Serialize;

use super::read::{scan, LogEnd};
use super::{Topic, RUN_METADATA};

#[derive(Debug, Default, Serialize)]
pub struct ChannelReport {
    pub topic: String,
    pub schema: String,
    pub encoding: String,
    pub messages: u64,
    pub bytes: u64,
    /// Messages per second over the log's time range.
    pub rate_per_s: f64,
}

#[derive(Debug, Default, Serialize)]
pub struct Report {
    pub path: String,
    pub file_bytes: u64,
    pub complete: bool,
    pub warning: Option<String>,
    /// Files the log came in (`run.mcap`, `run.1.mcap`, ...: a recorder restarted).
    pub segments: usize,
    /// How each earlier segment ended, when its recorder was killed.
    pub segment_notes: Vec<String>,
    pub run: BTreeMap<String, String>,
    pub start_ns: u64,
    pub end_ns: u64,
    pub seconds: f64,
    pub messages: u64,
    pub channels: Vec<ChannelReport>,
    /// The last message of each status channel (JSON).
    pub last_status: BTreeMap<String, serde_json::Value>,
    /// The run's evaluation (eval.json's `eval`), if the log reached it.
    pub evaluation: Option<serde_json::Value>,
    /// Warnings and errors logged, by process.
    pub warnings: BTreeMap<String, u64>,
}

/// Read the whole log and summarise it.
pub fn report(path: &Path) -> Result<Report> {
    let mut counts: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let mut last_status = BTreeMap::new();
    let mut evaluation = None;
    let mut warnings: BTreeMap<String, u64> = BTreeMap::new();
    let (mut start, mut end) = (u64::MAX, 0u64);
    let log: LogEnd = scan(path, |m| {
        let c = counts.entry(m.topic.to_string()).or_default();
        c.0 += 1;
        c.1 += m.data.len() as u64;
        start = start.min(m.log_time);
        end = end.max(m.log_time);
        if m.topic.starts_with("/status/") {
            if let Ok(v) = serde_json::from_slice(m.data) {
                last_status.insert(m.topic.to_string(), v);
            }
        } else if m.topic == Topic::Evaluation.name() {
            evaluation = serde_json::from_slice::<serde_json::Value>(m.data).ok().map(|v| v["eval"].clone());
        } else if m.topic == Topic::Log.name() {
            let process = serde_json::from_slice::<serde_json::Value>(m.data).ok().and_then(|v| v["process"].as_str().map(String::from)).unwrap_or_default();
            *warnings.entry(process).or_default() += 1;
        }
        Ok(true)
    })?;
    let seconds = if end > start { (end - start) as f64 / 1e9 } else { 0.0 };
    let channels = log
        .channels
        .iter()
        .map(|(topic, (schema, encoding))| {
            let (messages, bytes) = counts.get(topic).copied().unwrap_or_default();
            ChannelReport { topic: topic.clone(), schema: schema.clone(), encoding: encoding.clone(), messages, bytes, rate_per_s: if seconds > 0.0 { messages as f64 / seconds } else { 0.0 } }
        })
        .collect();
    Ok(Report {
        path: path.display().to_string(),
        file_bytes: log.file_bytes,
        complete: log.complete,
        warning: log.warning(path),
        segments: log.segments,
        segment_notes: log.segment_notes.clone(),
        run: log.metadata.get(RUN_METADATA).cloned().unwrap_or_default(),
        start_ns: if log.messages > 0 { start } else { 0 },
        end_ns: end,
        seconds,
        messages: log.messages,
        channels,
        last_status,
        evaluation,
        warnings,
    })
}

/// The report as text for a terminal.
pub fn print(r: &Report, with_config: bool) {
    println!("{}: {:.1} MB, {} messages over {:.1} s{}", r.path, r.file_bytes as f64 / 1e6, r.messages, r.seconds, if r.complete { "" } else { " (not finished)" });
    if let Some(w) = &r.warning {
        println!("warning: {w}");
    }
    if r.segments > 1 {
        println!("in {} segments (the recorder was restarted {} times):", r.segments, r.segments - 1);
        for note in &r.segment_notes {
            println!("  {note}");
        }
    }
    let get = |k: &str| r.run.get(k).map_or("?", String::as_str);
    println!("run {} (protocol {}, cdp {}), started {}", get("run_id"), get("protocol"), get("cdp_version"), time_of(r.run.get("started_unix_ns")));
    if r.messages > 0 {
        println!("time range {} .. {}", time_of(Some(&r.start_ns.to_string())), time_of(Some(&r.end_ns.to_string())));
    }
    println!();
    println!("{:<19} {:<22} {:<8} {:>10} {:>12} {:>10}", "channel", "schema", "encoding", "messages", "MB", "per s");
    let mut rows: Vec<&ChannelReport> = r.channels.iter().collect();
    rows.sort_by_key(|c| Topic::from_name(&c.topic).map_or(usize::MAX, |t| Topic::ALL.iter().position(|x| *x == t).unwrap_or(usize::MAX)));
    for c in rows {
        println!("{:<19} {:<22} {:<8} {:>10} {:>12.3} {:>10.2}", c.topic, c.schema, c.encoding, c.messages, c.bytes as f64 / 1e6, c.rate_per_s);
    }
    if let Some(config) = r.run.get("config") {
        println!();
        print_config(config, with_config);
    }
    if let Some(l) = r.last_status.get(Topic::StatusLearner.name()) {
        println!();
        let n = |k: &str| l.get(k).map_or("-".to_string(), |v| v.to_string().trim_matches('"').to_string());
        println!(
            "final learner status: phase {}, env steps {} + {}, updates {}, labels {}/{} (queries resent {}, answers duplicated {}), policy v{}, batches lost {} refused {} duplicated {} fenced {}, done {}",
            n("phase"),
            n("explore_steps"),
            n("skill_steps"),
            n("updates"),
            n("labels_used"),
            n("budget"),
            n("queries_resent"),
            n("answers_duplicated"),
            n("policy_version"),
            n("batches_lost"),
            n("batches_refused"),
            n("batches_duplicated"),
            n("batches_fenced"),
            n("done")
        );
    }
    if let Some(e) = &r.evaluation {
        // The scalar figures of the report and of its env's section.
        let scalars = |v: &serde_json::Value| -> Vec<String> {
            v.as_object().map_or(Vec::new(), |o| o.iter().filter(|(_, x)| x.is_number()).map(|(k, x)| format!("{k} {}", fmt_number(x))).collect())
        };
        let mut parts = scalars(e);
        for env in ["nav2d", "half_cheetah"] {
            parts.extend(scalars(&e[env]));
        }
        println!("evaluation: {}", parts.join(", "));
    }
    if !r.warnings.is_empty() {
        let per: Vec<String> = r.warnings.iter().map(|(p, n)| format!("{p} {n}")).collect();
        println!("warnings and errors (channel /log): {}", per.join(", "));
    }
    if let Some(rec) = r.last_status.get(Topic::StatusRecorder.name()) {
        let n = |k: &str| rec.get(k).map_or("-".to_string(), |v| v.to_string());
        println!("recorder: {} messages, transition batches missed {}, undecodable {}", n("messages"), n("batches_missed"), n("undecodable"));
    }
}

/// The run's configuration: whole, or its main settings on one line.
fn print_config(config: &str, whole: bool) {
    if whole {
        println!("configuration:\n{config}");
    } else {
        let table: toml::Table = toml::from_str(config).unwrap_or_default();
        let pick = |path: &[&str]| -> String {
            let mut v: Option<&toml::Value> = None;
            for (i, k) in path.iter().enumerate() {
                v = if i == 0 { table.get(*k) } else { v.and_then(|t| t.get(*k)) };
            }
            v.map_or("-".into(), |v| v.to_string().trim_matches('"').to_string())
        };
        println!(
            "configuration: env {}, method {}, skills {}, seed {}, {} exploration + {} skill steps, {} actors (--config prints it whole)",
            pick(&["env", "name"]),
            pick(&["method"]),
            pick(&["skills"]),
            pick(&["seed"]),
            pick(&["schedule", "explore_steps"]),
            pick(&["schedule", "skill_steps"]),
            pick(&["runtime", "actors"])
        );
    }
}

fn fmt_number(v: &serde_json::Value) -> String {
    match v.as_f64() {
        Some(x) if v.is_f64() => format!("{x:.3}"),
        _ => v.to_string(),
    }
}

/// A Unix-nanosecond stamp as UTC date and time.
fn time_of(ns: Option<&String>) -> String {
    let Some(ns) = ns.and_then(|s| s.parse::<u64>().ok()) else { return "?".into() };
    let secs = ns / 1_000_000_000;
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    format!("{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}.{:03} UTC", rem / 3600, rem % 3600 / 60, rem % 60, ns / 1_000_000 % 1000)
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

#[cfg(test)]
mod tests {
    #[test]
    fn dates_from_unix_days() {
        assert_eq!(super::civil_from_days(0), (1970, 1, 1));
        assert_eq!(super::civil_from_days(20_435), (2025, 12, 13));
        assert_eq!(super::civil_from_days(11_016), (2000, 2, 29));
    }
}
