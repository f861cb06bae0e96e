//! The human labeler (issue 6) as a person's browser meets it, over HTTP:
//! a whole run answered on the page, and exactly those answers reach the
//! learner and the run log.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cdp_tests::{bin, config_file, http, run_python_json, scratch, Launched};
use serde_json::{json, Value};

#[test]
fn a_run_answered_on_the_page_gets_exactly_those_labels() {
    let out = scratch("human");
    let mut child = Command::new(bin("cdp").unwrap())
        .args(["run", "--config", config_file("nav2d_smoke.toml").to_str().unwrap(), "--out", out.to_str().unwrap()])
        .args(["--run-id", &format!("test-human-{}", std::process::id()), "--labeler", "human", "--labeler-bind", "127.0.0.1:0", "--progress-every", "1"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The launcher prints the page's address.
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let start = Instant::now();
    let addr = loop {
        let line = rx.recv_timeout(Duration::from_secs(60)).expect("the launcher never printed the page's address");
        if let Some(url) = line.strip_prefix("answer the preference queries at ") {
            break url.trim_start_matches("http://").trim_end_matches('/').to_string();
        }
    };
    let (code, page) = http(&addr, "GET", "/", "").unwrap();
    assert!(code == 200 && page.contains("Left is better"), "{code}");

    // A "person": left for even ids, right for odd ones, each once.
    let mut given: BTreeMap<u64, &str> = BTreeMap::new();
    while child.try_wait().unwrap().is_none() && start.elapsed() < Duration::from_secs(120) {
        let Ok((200, state)) = http(&addr, "GET", "/api/state", "") else { break };
        let state: Value = serde_json::from_str(&state).unwrap();
        for q in state["pending"].as_array().unwrap() {
            let id = q["id"].as_u64().unwrap();
            assert!(!q["left"]["states"].as_array().unwrap().is_empty(), "a query without states to draw");
            let answer = if id % 2 == 0 { "left" } else { "right" };
            let (code, body) = http(&addr, "POST", "/api/answer", &json!({"query": id, "answer": answer}).to_string()).unwrap();
            assert_eq!(code, 200, "{body}");
            given.insert(id, answer);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(child.wait().unwrap().success(), "the run answered on the page failed");
    assert_eq!(given.len(), 64, "the page did not show the whole budget of queries");
    let rt = Launched::json(&out, "runtime.json").unwrap();
    assert_eq!(rt["labels_used"], 64, "{rt}");
    // The run log holds exactly the answers given on the page.
    let log = run_python_json("python/read_run_log.py", &json!({"path": out.join("run.mcap"), "seeking": true})).unwrap();
    let recorded: BTreeMap<u64, String> = log["answers"].as_object().unwrap().iter().map(|(k, v)| (k.parse().unwrap(), v.as_str().unwrap().to_string())).collect();
    let given: BTreeMap<u64, String> = given.into_iter().map(|(k, v)| (k, v.to_string())).collect();
    assert_eq!(recorded, given);
}
