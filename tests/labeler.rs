//! The human labeler as a person's browser meets it, over HTTP:
//! a whole run answered on the page, through an expired query and a learner
//! killed mid-run, and exactly the answers given reach the learner and the
//! run log. (tests/browser.rs drives the same page in a real browser.)

use std::collections::BTreeMap;
use std::io::BufRead;
use std::time::{Duration, Instant};

use cdp_tests::{http, launch, run_python_json, signal, Launched};
use serde_json::{json, Value};

/// The page's `host:port`, once the launcher prints it (its stderr lines keep coming on the channel).
pub fn page_address(run: &mut Launched) -> (String, std::sync::mpsc::Receiver<String>) {
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = run.child.stderr.take().expect("the launcher's stderr is piped");
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    loop {
        let line = rx.recv_timeout(Duration::from_secs(90)).expect("the launcher never printed the page's address");
        if let Some(url) = line.strip_prefix("answer the preference queries at ") {
            return (url.trim_start_matches("http://").trim_end_matches('/').to_string(), rx);
        }
    }
}

/// The launcher's stderr lines still on the channel (waiting a little for the last ones).
pub fn rest_of(lines: &std::sync::mpsc::Receiver<String>) -> String {
    let mut text = Vec::new();
    while let Ok(line) = lines.recv_timeout(Duration::from_secs(2)) {
        text.push(line);
    }
    text.join("\n")
}

#[test]
fn a_run_answered_on_the_page_survives_expiry_and_a_learner_restart_with_exactly_those_labels() {
    // Queries expire 1000 exploration steps after they are asked; a checkpoint every 500.
    // Expiry counts env steps, and the smoke schedule steps 3000 a second on an idle
    // core, faster than this "person" answers: 8 SAC updates a step hold the run to
    // about 150 steps a second, so 1000 steps are seconds, not a third of one.
    let extra = [
        "--labeler", "human", "--labeler-bind", "127.0.0.1:0",
        "--set", "preference.expire_after=1000", "--set", "schedule.checkpoint_every=500", "--set", "schedule.updates_per_step=8",
    ];
    let mut run = launch("human", "nav2d_smoke.toml", &extra).unwrap();
    let (addr, lines) = page_address(&mut run);
    let (code, page) = http(&addr, "GET", "/", "").unwrap();
    assert!(code == 200 && page.contains("Left is better"), "{code}");

    // A "person": left for even ids, right for odd ones, each once; query 0 is
    // left until it expires. After 24 answers the learner is killed.
    let mut given: BTreeMap<u64, &str> = BTreeMap::new();
    let (mut expired_refused, mut killed) = (false, None);
    let start = Instant::now();
    while run.child.try_wait().unwrap().is_none() && start.elapsed() < Duration::from_secs(300) {
        let Ok((200, state)) = http(&addr, "GET", "/api/state", "") else { break };
        let state: Value = serde_json::from_str(&state).unwrap();
        let pending = state["pending"].as_array().unwrap();
        if !expired_refused && !pending.iter().any(|q| q["id"] == 0) && !given.is_empty() {
            let (code, body) = http(&addr, "POST", "/api/answer", r#"{"query": 0, "answer": "left"}"#).unwrap();
            assert!(code == 410 && body.contains("expired"), "an expired query: {code} {body}");
            expired_refused = true;
        }
        for q in pending.iter().filter(|q| q["id"] != 0) {
            let id = q["id"].as_u64().unwrap();
            assert!(!q["left"]["states"].as_array().unwrap().is_empty(), "a query without states to draw");
            let answer = if id % 2 == 0 { "left" } else { "right" };
            let (code, body) = http(&addr, "POST", "/api/answer", &json!({"query": id, "answer": answer}).to_string()).unwrap();
            assert_eq!(code, 200, "{body}");
            given.insert(id, answer);
            // A second answer to the same query changes nothing.
            let (code, body) = http(&addr, "POST", "/api/answer", &json!({"query": id, "answer": "skip"}).to_string()).unwrap();
            assert!(code == 409 && body.contains("answered already"), "{code} {body}");
        }
        if killed.is_none() && given.len() >= 24 && expired_refused {
            let pid = run.pid_of("learner", Duration::from_secs(5)).unwrap();
            signal(pid, libc::SIGKILL);
            killed = Some(given.len());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = run.out.clone();
    let (ok, _, _) = run.finish().unwrap();
    assert!(ok, "the run answered on the page failed:\n{}", rest_of(&lines));
    assert!(expired_refused && killed.is_some(), "expired {expired_refused}, killed {killed:?}");
    let procs = Launched::json(&out, "processes.json").unwrap();
    let learner = procs.as_array().unwrap().iter().find(|p| p["name"] == "learner").unwrap();
    assert_eq!(learner["restarts"], 1, "{learner}");
    let log = std::fs::read_to_string(out.join("logs/learner.log")).unwrap();
    assert!(log.contains("restarted from the checkpoint") && log.contains("took back the query journal"), "{log}");

    // The restarted learner counted every answer given, before and after the kill.
    assert!(given.len() > killed.unwrap() && (48..64).contains(&given.len()), "{} answers", given.len());
    let rt = Launched::json(&out, "runtime.json").unwrap();
    assert_eq!(rt["labels_used"], given.len(), "{rt}");
    // Its journal holds each of them once, with the answer given; query 0 expired.
    let journal = std::fs::read_to_string(out.join("queries.jsonl")).unwrap();
    let mut answered: BTreeMap<u64, String> = BTreeMap::new();
    let mut expired = Vec::new();
    for line in journal.lines() {
        let e: Value = serde_json::from_str(line).unwrap();
        if let Some(a) = e.get("answered") {
            let previous = answered.insert(a["query"].as_u64().unwrap(), a["answer"].as_str().unwrap().to_string());
            assert!(previous.is_none(), "query {} taken twice", a["query"]);
        }
        if let Some(x) = e.get("expired") {
            expired.push(x["query"].as_u64().unwrap());
        }
    }
    let given: BTreeMap<u64, String> = given.into_iter().map(|(k, v)| (k, v.to_string())).collect();
    assert_eq!(answered, given);
    assert_eq!(expired, [0]);
    // The run log holds exactly the answers given on the page, and the expiry.
    let log = run_python_json("python/read_run_log.py", &json!({"path": out.join("run.mcap"), "seeking": true})).unwrap();
    let recorded: BTreeMap<u64, String> = log["answers"].as_object().unwrap().iter().map(|(k, v)| (k.parse().unwrap(), v.as_str().unwrap().to_string())).collect();
    assert_eq!(recorded, given);
    assert!(log["counts"]["/events/expired"].as_u64().unwrap_or(0) >= 1, "{}", log["counts"]);
}
