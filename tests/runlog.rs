//! Run logs: every `cdp run` leaves a run.mcap that the official
//! PyPI reader accepts and `cdp inspect` summarises; a recorder killed with
//! SIGKILL leaves a log still read up to its last flush; bad files get clear
//! errors.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use cdp_tests::{bin, config_file, launch, run_bin, run_files, run_python_json, scratch, signal, Launched, StatusWatch};
use serde_json::{json, Value};

const SMOKE: &str = "nav2d_smoke.toml";
/// Every channel a finished run writes to (`/log` only has messages when something warned).
const TOPICS: [&str; 14] = [
    "/transitions",
    "/policy",
    "/policy/weights",
    "/control",
    "/queries",
    "/labels",
    "/status/learner",
    "/status/actor",
    "/status/labeler",
    "/status/recorder",
    "/events/reward",
    "/events/discovery",
    "/events/region",
    "/events/evaluation",
];

fn official_reader(path: &Path, seeking: bool) -> Value {
    run_python_json("python/read_run_log.py", &json!({"path": path, "seeking": seeking})).unwrap()
}

fn official_reader_segments(paths: &[&Path]) -> Value {
    run_python_json("python/read_run_log.py", &json!({"paths": paths, "seeking": false})).unwrap()
}

fn inspect_json(path: &Path) -> (bool, Value, String) {
    let (ok, stdout, stderr) = run_bin("cdp", &["inspect", "--json", path.to_str().unwrap()]).unwrap();
    for crash in ["panicked", "memory allocation", "backtrace"] {
        assert!(!stderr.contains(crash), "cdp inspect crashed on {}: {stderr}", path.display());
    }
    (ok, if ok { serde_json::from_str(&stdout).unwrap() } else { Value::Null }, stderr)
}

fn counts_of(inspect: &Value) -> serde_json::Map<String, Value> {
    inspect["channels"].as_array().unwrap().iter().filter(|c| c["messages"].as_u64().unwrap() > 0).map(|c| (c["topic"].as_str().unwrap().to_string(), c["messages"].clone())).collect()
}

/// The smoke run's log: every channel with its schema, every transition batch
/// of every actor in order, weights intact, queries and answers complete,
/// the configuration as metadata; the official reader and `cdp inspect` agree.
#[test]
fn a_run_leaves_a_log_the_official_reader_accepts_with_every_stream() {
    let run = launch("runlog", SMOKE, &[]).unwrap();
    let out = run.out.clone();
    let (ok, _, stderr) = run.finish().unwrap();
    assert!(ok, "{stderr}");
    let log = out.join("run.mcap");
    let py = official_reader(&log, true);
    assert_eq!(py["ended_early"], Value::Null, "{py}");

    for topic in TOPICS {
        let c = &py["channels"][topic];
        assert!(c.is_object(), "channel {topic} missing or empty: {}", py["channels"]);
        let bulk = topic == "/transitions" || topic == "/policy/weights";
        assert_eq!(c["schema_encoding"], if bulk { "cdp-layout" } else { "jsonschema" }, "{topic}: {c}");
        assert_eq!(c["message_encoding"], if bulk { "cdp-le" } else { "json" }, "{topic}: {c}");
    }
    let total: u64 = py["counts"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(py["statistics_messages"], total, "the summary's statistics disagree with the messages read");
    let config = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert_eq!(py["metadata"]["cdp.run"]["config"], config.as_str());

    // Every batch the learner took was recorded, each actor's in sequence without a gap.
    let rt = Launched::json(&out, "runtime.json").unwrap();
    for seen in rt["actors_seen"].as_array().unwrap() {
        let key = format!("{}/{}", seen[0], seen[1]);
        let rec = &py["actors"][&key];
        assert_eq!(rec["contiguous"], true, "actor {key}: {rec}");
        assert!(rec["batches"].as_u64().unwrap() >= seen[2].as_u64().unwrap(), "actor {key}: recorded {rec}, learner took {}", seen[2]);
        assert_eq!(rec["transitions"].as_u64().unwrap(), 10 * rec["batches"].as_u64().unwrap(), "{rec}");
    }
    // Full weights: checksums hold, the last version is the learner's last publish.
    let weights = py["weights"].as_array().unwrap();
    assert!(weights.iter().all(|w| w["checksum_ok"] == true), "{weights:?}");
    assert_eq!(weights.last().unwrap()["version"], rt["policy_version"], "{weights:?} vs {rt}");
    assert_eq!(py["counts"]["/policy"], rt["policy_version"], "every publish has its /policy record");
    // Preferences: 64 queries, 64 answers (plus the labeler's hello), the stop.
    // A query goes out again when the labeler's hello arrives after it (the
    // labeler takes each id once), so the log holds the 64 ids, some twice.
    assert_eq!(py["query_ids"].as_array().unwrap().len(), 64, "{}", py["counts"]);
    assert!(py["counts"]["/queries"].as_u64().unwrap() >= 64, "{}", py["counts"]);
    assert!(py["counts"]["/labels"].as_u64().unwrap() >= 65, "{}", py["counts"]);
    assert_eq!(py["json"]["/control"]["last"]["stop"], true);
    assert_eq!(py["json"]["/status/learner"]["last"]["done"], true, "{}", py["json"]["/status/learner"]["last"]);
    assert_eq!(py["json"]["/status/recorder"]["last"]["batches_missed"], 0);
    // The learner's rounds, as eval.json lists them, each with a region snapshot; the evaluation itself.
    let eval = Launched::json(&out, "eval.json").unwrap();
    assert!(eval["machine"]["device"] == "Cpu" && eval["machine"]["cores"].as_u64() >= Some(1), "{}", eval["machine"]);
    let events = eval["events"].as_array().unwrap();
    let rounds = |kind: &str| events.iter().filter(|e| e["event"] == kind).count() as u64;
    assert_eq!(py["counts"]["/events/reward"], rounds("reward_fitted"), "{}", py["counts"]);
    assert_eq!(py["counts"]["/events/discovery"], rounds("discovered"));
    assert_eq!(py["counts"]["/events/region"], rounds("reward_fitted") + rounds("discovered"));
    let last_region = &py["json"]["/events/region"]["last"];
    let n = last_region["reward"].as_array().unwrap().len();
    assert!(n > 100 && last_region["skill"].as_array().unwrap().len() == n && last_region["obs"].as_array().unwrap().len() == 2 * n, "{last_region}");
    assert_eq!(py["json"]["/events/evaluation"]["last"]["eval"], eval["eval"]);
    let last_reward = &py["json"]["/events/reward"]["last"];
    let accuracy = last_reward["accuracy"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&accuracy));
    // Whether the last fit was guarded, and how many labels it held out, as eval.json has it.
    let last_fit = &events.iter().rev().find(|e| e["event"] == "reward_fitted").unwrap()["report"];
    assert_eq!(last_reward["held_out"], last_fit["held_out"], "{last_reward} vs {last_fit}");
    assert_eq!(last_reward["guarded"], last_fit["guarded"], "{last_reward} vs {last_fit}");

    let (ok, inspect, stderr) = inspect_json(&log);
    assert!(ok, "{stderr}");
    assert_eq!(inspect["complete"], true);
    assert_eq!(inspect["warning"], Value::Null);
    assert_eq!(inspect["messages"], total);
    assert_eq!(Value::Object(counts_of(&inspect)), py["counts"]);
    let (ok, text, _) = run_bin("cdp", &["inspect", log.to_str().unwrap()]).unwrap();
    assert!(ok && text.contains("/transitions") && text.contains("method cdp"), "{text}");

    // cdp run drew every figure from the log.
    let figures: Vec<String> = FIGURES.iter().map(|f| out.join("plots").join(f).display().to_string()).collect();
    let images = run_python_json("python/png_summary.py", &json!({"paths": figures})).unwrap();
    for (f, img) in FIGURES.iter().zip(images.as_array().unwrap()) {
        assert_eq!(img["size"], json!([900, 800]), "{f}: {img}");
        assert!(img["ink"].as_f64().unwrap() > 0.01, "{f} is nearly blank: {img}");
    }
}

const FIGURES: [&str; 5] = ["skills.png", "preferred_region.png", "discriminator.png", "exploration.png", "reward_accuracy.png"];

/// A recorder killed with SIGKILL mid-run is restarted: the log continues in
/// a next segment (run.1.mcap), the run completes, and every reader (ours
/// and the official streaming reader alike) takes the segments as one log,
/// missing at most what the dead recorder had not flushed and the restart.
#[test]
fn a_killed_recorder_is_restarted_and_the_log_continues_in_a_next_segment() {
    let run = launch("runlog-kill", SMOKE, &["--set", "schedule.explore_steps=20000", "--set", "schedule.skill_steps=3000"]).unwrap();
    let mut watch = StatusWatch::new(&run.run_id).unwrap();
    // Both actors running, then one flush (runtime.record_flush_every, 2 s)
    // more: each actor's first batches are in a closed chunk of the first
    // segment, so what the kill loses shows as a gap after a recorded batch.
    watch.until(Duration::from_secs(60), |l| l.explore_steps > 2500 && l.actors_seen.len() == 2 && l.actors_seen.iter().all(|a| a.2 >= 20)).unwrap();
    std::thread::sleep(Duration::from_secs(3));
    let pid = run.pid_of("recorder", Duration::from_secs(5)).unwrap();
    signal(pid, libc::SIGKILL);
    let out = run.out.clone();
    let (ok, stdout, stderr) = run.finish().unwrap();
    assert!(ok, "the run did not complete after its recorder was killed:\n{stderr}");
    assert!(stdout.contains("evaluation: cdp on nav2d"), "{stdout}");
    let procs = Launched::json(&out, "processes.json").unwrap();
    let recorder = procs.as_array().unwrap().iter().find(|p| p["name"] == "recorder").unwrap();
    assert_eq!(recorder["exits"], json!(["signal 9", "exit 0"]), "{recorder}");

    let log = out.join("run.mcap");
    let next = out.join("run.1.mcap");
    assert!(next.exists(), "no second segment");
    let (ok, inspect, stderr) = inspect_json(&log);
    assert!(ok, "{stderr}");
    assert_eq!(inspect["segments"], 2, "{inspect}");
    assert_eq!(inspect["complete"], true, "the last segment was not finished: {inspect}");
    assert!(inspect["segment_notes"][0].as_str().unwrap().contains("continues in the next segment"), "{inspect}");
    assert!(inspect["evaluation"]["discrim_acc"].is_number(), "the log did not reach the evaluation: {inspect}");
    let counts = counts_of(&inspect);
    let py = official_reader_segments(&[&log, &next]);
    assert_eq!(Value::Object(counts), py["counts"], "ours and the official reader read different messages");
    assert!(py["ended_early"].is_null(), "{}", py["ended_early"]);
    // Per actor at most one gap, the batches the dead recorder held unflushed
    // (runtime.record_flush_every, 2 s) and those of the restart.
    for (actor, a) in py["actors"].as_object().unwrap() {
        let gaps = a["gaps"].as_array().unwrap();
        assert!(gaps.len() <= 1, "actor {actor}: {gaps:?}");
        for g in gaps {
            let seconds = g["seconds"].as_f64().unwrap_or_else(|| panic!("actor {actor}: batches missing before its first recorded one: {g}"));
            assert!(seconds < 2.0 + 8.0, "actor {actor}: a gap of {seconds:.1} s in the log: {g}");
        }
    }
    // The figures of the whole log, evaluation included.
    let plots = out.join("plots-again");
    let (ok, listed, stderr) = run_bin("cdp", &["plot", log.to_str().unwrap(), "--out", plots.to_str().unwrap()]).unwrap();
    assert!(ok && listed.contains("skills.png") && listed.contains("exploration.png"), "{listed}\n{stderr}");
    // And a learner trains from both segments.
    let again = out.join("replayed");
    let (ok, table, stderr) = run_bin("cdp", &["replay", log.to_str().unwrap(), "--out", again.to_str().unwrap(), "--set", "schedule.explore_steps=2000", "--set", "schedule.skill_steps=0"]).unwrap();
    assert!(ok && table.contains("evaluation: cdp on nav2d"), "the replay of both segments failed:\n{table}\n{stderr}");
}

/// `cdp record` alone (no run around it) writes a finished log on SIGTERM
/// and, the run's last process, removes the run's iceoryx2 files; truncated, damaged, empty and foreign files get clear errors or warnings, never a panic.
#[test]
fn the_recorder_runs_alone_and_bad_logs_get_clear_errors() {
    let dir = scratch("runlog-bad");
    let log = dir.join("alone.mcap");
    let run_id = format!("test-alone-{}", std::process::id());
    let _files = cdp_shared::ipc::RunFilesGuard(run_id.clone());
    let mut child = Command::new(bin("cdp").unwrap())
        .args(["record", "--config", config_file(SMOKE).to_str().unwrap(), "--run-id", &run_id, "--out", log.to_str().unwrap()])
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // A message of another protocol version on its status stream: the
    // recorder refuses it with a warning, and the warning itself lands in /log.
    let ipc = cdp_shared::ipc::RunIpc::new(&run_id).unwrap();
    let node = ipc.node("test-foreign").unwrap();
    let qos = cdp_shared::runtime::RuntimeConfig::default().qos(0, 0);
    use cdp_shared::ipc::Stream;
    use cdp_shared::wire::{Event, Status};
    // Raw bytes: a typed publisher could not write a foreign message.
    let status = ipc.message_publisher(&ipc.messages(&node, Stream::Status, &qos).unwrap()).unwrap();
    let status_in = ipc.subscribe::<Status>(&node, &qos).unwrap();
    let events_in = ipc.subscribe::<Event>(&node, &qos).unwrap();
    // Once the recorder reports (it listens), the foreign message; then its warning on the events stream.
    let heard = |want: &dyn Fn() -> bool| assert!(cdp_shared::ipc::wait_for(Duration::from_secs(60), want), "the recorder never answered");
    heard(&|| std::iter::from_fn(|| status_in.next().unwrap()).any(|s| matches!(s, Ok(Status::Recorder(_)))));
    cdp_shared::ipc::send_bytes(&status, &[99, 0, 0, 0]).unwrap();
    heard(&|| std::iter::from_fn(|| events_in.next().unwrap()).any(|e| matches!(e, Ok(Event::Log(_)))));
    // Two more statuses, so the log holds its warning (written on its way back) for sure.
    for _ in 0..2 {
        heard(&|| std::iter::from_fn(|| status_in.next().unwrap()).any(|s| matches!(s, Ok(Status::Recorder(_)))));
    }
    // The test's node gone, the recorder is the run's last.
    drop((status, status_in, events_in, node, ipc));
    signal(child.id(), libc::SIGTERM);
    assert!(child.wait().unwrap().success());
    assert_eq!(run_files(&run_id), Vec::<String>::new(), "the recorder left the run's iceoryx2 files behind");
    let (ok, inspect, stderr) = inspect_json(&log);
    assert!(ok && inspect["complete"] == true, "{stderr} {inspect}");
    assert!(counts_of(&inspect)["/status/recorder"].as_u64().unwrap() >= 2, "{inspect}");
    assert_eq!(inspect["warnings"]["recorder"], 1, "the refused message's warning is not in /log: {inspect}");
    let py = official_reader(&log, true);
    let line = &py["json"]["/log"]["last"];
    assert!(line["level"] == "WARN" && line["message"].as_str().unwrap().contains("protocol version 99"), "{line}");

    let bytes = std::fs::read(&log).unwrap();
    let write = |name: &str, b: &[u8]| {
        let p = dir.join(name);
        std::fs::write(&p, b).unwrap();
        p
    };
    // Cut inside the data: a warning, the earlier messages kept.
    let half = write("half.mcap", &bytes[..bytes.len() * 2 / 3]);
    let (ok, cut, stderr) = inspect_json(&half);
    assert!(ok, "{stderr}");
    assert_eq!(cut["complete"], false);
    assert!(cut["warning"].is_string(), "{cut}");
    // Not MCAP at all, empty, only the magic, missing: errors that say so.
    for (name, content, expect) in [
        ("text.mcap", &b"hello, this is not a log"[..], "is not an MCAP file"),
        ("empty.mcap", &b""[..], "is empty"),
        ("magic.mcap", &bytes[..8], "holds no readable message"),
    ] {
        let p = write(name, content);
        let (ok, _, stderr) = inspect_json(&p);
        assert!(!ok && stderr.contains(expect), "{name}: {stderr}");
    }
    let (ok, _, stderr) = run_bin("cdp", &["plot", dir.join("text.mcap").to_str().unwrap(), "--out", dir.join("plots").to_str().unwrap()]).unwrap();
    assert!(!ok && stderr.contains("is not an MCAP file") && !stderr.contains("panicked"), "{stderr}");
    let (ok, _, stderr) = inspect_json(&dir.join("missing.mcap"));
    assert!(!ok && stderr.contains("opening the run log"), "{stderr}");
    // Bytes flipped in the data (inside a chunk) or in the summary: a CRC
    // fails, and the error or the warning names the damage.
    let data_end = inspect["last_status"]["/status/recorder"]["file_bytes"].as_u64().unwrap() as usize;
    for (name, at) in [("flipped-data.mcap", data_end / 2), ("flipped-summary.mcap", bytes.len() - 200)] {
        let mut bad = bytes.clone();
        for b in &mut bad[at..at + 16] {
            *b ^= 0x5a;
        }
        let p = write(name, &bad);
        let (ok, damaged, stderr) = inspect_json(&p);
        let named = damaged["warning"].as_str().is_some_and(|w| w.contains("damaged") || w.contains("CRC"));
        assert!((!ok && stderr.contains("error:")) || named, "{name}: {stderr} {damaged}");
    }
}

/// The final reward-model accuracy of a run, from its eval.json.
fn final_accuracy(out: &Path) -> f64 {
    let eval = Launched::json(out, "eval.json").unwrap();
    let fits: Vec<f64> = eval["events"].as_array().unwrap().iter().filter(|e| e["event"] == "reward_fitted").map(|e| e["report"]["accuracy"].as_f64().unwrap()).collect();
    *fits.last().expect("no reward round")
}

/// `cdp replay` trains a new learner from a recorded run, answering its
/// queries from the recorded labels, to the same reward-model accuracy
/// within noise; a learner of another env or skill count is refused before
/// anything starts; a file that is not a log is refused.
#[test]
fn a_replayed_log_trains_a_new_learner_to_the_same_reward_accuracy() {
    let run = launch("replay-src", SMOKE, &[]).unwrap();
    let src = run.out.clone();
    let (ok, _, stderr) = run.finish().unwrap();
    assert!(ok, "{stderr}");
    let log = src.join("run.mcap");
    let out = scratch("replay-dst");
    let (ok, table, stderr) = run_bin("cdp", &["replay", log.to_str().unwrap(), "--out", out.to_str().unwrap()]).unwrap();
    assert!(ok, "{stderr}");
    assert!(table.contains("evaluation: cdp on nav2d"), "{table}");
    assert!(stderr.contains("queries answered from the log"), "{stderr}");
    let rt = Launched::json(&out, "runtime.json").unwrap();
    assert_eq!(rt["labels_used"], 64, "the replayed learner did not get its labels: {rt}");
    let (a, b) = (final_accuracy(&src), final_accuracy(&out));
    // 64 labels: one label is 1.6 points of train accuracy, and the replayed
    // learner's queries match the recorded ones only nearly (runs measured
    // 0.03-0.12 apart), so the margin is 0.2, and the replayed model must
    // still fit three in four of its labels.
    assert!((a - b).abs() < 0.2, "reward-model accuracy: recorded run {a:.3}, replayed {b:.3}");
    assert!(b > 0.75, "the replayed reward model did not learn: {b:.3}");

    for (set, named) in [("env.goal=[-0.75, 0.75]", "env.goal: recorded [0.75, 0.75], learner [-0.75, 0.75]"), ("skills=5", "skills: recorded 4, learner 5")] {
        let refused = scratch("replay-refused");
        let (ok, _, stderr) = run_bin("cdp", &["replay", log.to_str().unwrap(), "--out", refused.to_str().unwrap(), "--set", set]).unwrap();
        assert!(!ok && stderr.contains(named), "{set}: {stderr}");
        assert!(!refused.join("logs/learner.log").exists(), "a learner was started for an incompatible configuration");
    }
    let text = scratch("replay-text").join("x.mcap");
    std::fs::write(&text, "not a log").unwrap();
    let (ok, _, stderr) = run_bin("cdp", &["replay", text.to_str().unwrap(), "--out", scratch("replay-text-out").to_str().unwrap()]).unwrap();
    assert!(!ok && stderr.contains("is not an MCAP file"), "{stderr}");
}
