//! The web labeler in a real browser: headless Debian chromium,
//! driven over WebDriver (the fantoccini client) by chromedriver
//! (deploy/browser.sh installs both).
//! A whole Nav2D smoke run and a HalfCheetah smoke run are answered on the
//! page by clicks and keys only; the learners get exactly those labels; the
//! two query pages are saved as screenshots (test artifacts).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_tests::{launch, Launched};
use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use fantoccini::{Client, ClientBuilder, Locator};
use hyper_util::client::legacy::connect::HttpConnector;
use serde_json::{json, Value};

use crate::labeler::{page_address, rest_of};

/// Where the screenshots go: `$CDP_TEST_ARTIFACTS`, else `test-artifacts/` in the repository.
fn artifacts() -> PathBuf {
    let dir = std::env::var_os("CDP_TEST_ARTIFACTS").map(PathBuf::from).unwrap_or_else(|| cdp_tests::tests_file("../test-artifacts"));
    std::fs::create_dir_all(&dir).expect("creating the artifacts folder");
    dir
}

/// chromedriver and one headless chromium session, driven through the
/// fantoccini WebDriver client on a runtime of its own (the test is sync).
struct Browser {
    driver: Child,
    rt: tokio::runtime::Runtime,
    client: Option<Client>,
}

impl Browser {
    fn start() -> Result<Self> {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let driver = Command::new("chromedriver")
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .context("starting chromedriver (run deploy/browser.sh to install chromium and chromium-driver)")?;
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let mut b = Self { driver, rt, client: None };
        let caps = json!({"browserName": "chrome", "goog:chromeOptions": {
            "binary": "/usr/bin/chromium",
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1000,1000"]}});
        let Value::Object(caps) = caps else { unreachable!("a JSON object") };
        let url = format!("http://127.0.0.1:{port}");
        let start = Instant::now();
        // chromedriver takes a moment to listen; until then the session cannot start.
        let client = loop {
            match b.rt.block_on(ClientBuilder::new(HttpConnector::new()).capabilities(caps.clone()).connect(&url)) {
                Ok(c) => break c,
                Err(e) if start.elapsed() > Duration::from_secs(20) => bail!("no WebDriver session from chromedriver at {url} in 20 s: {e}"),
                Err(_) => std::thread::sleep(Duration::from_millis(100)),
            }
        };
        b.client = Some(client);
        Ok(b)
    }

    fn client(&self) -> &Client {
        self.client.as_ref().expect("a session (made in start)")
    }

    fn goto(&self, url: &str) -> Result<()> {
        self.rt.block_on(self.client().goto(url)).with_context(|| format!("opening {url}"))
    }

    fn click(&self, css: &str) -> Result<()> {
        self.rt.block_on(async { self.client().find(Locator::Css(css)).await?.click().await }).with_context(|| format!("clicking {css}"))
    }

    fn text(&self, css: &str) -> Result<String> {
        self.rt.block_on(async { self.client().find(Locator::Css(css)).await?.text().await }).with_context(|| format!("the text of {css}"))
    }

    /// Press and release `key` (a character or a WebDriver key code) on the page.
    fn key(&self, key: char) -> Result<()> {
        let press = KeyActions::new("keyboard".into()).then(KeyAction::Down { value: key }).then(KeyAction::Up { value: key });
        self.rt.block_on(self.client().perform_actions(press)).with_context(|| format!("pressing {key:?}"))
    }

    fn script(&self, js: &str) -> Result<Value> {
        self.rt.block_on(self.client().execute(js, vec![])).with_context(|| format!("running {js:?}"))
    }

    fn reload(&self) -> Result<()> {
        self.rt.block_on(self.client().refresh()).context("reloading the page")
    }

    fn screenshot(&self, path: &std::path::Path) -> Result<()> {
        let png = self.rt.block_on(self.client().screenshot()).context("a screenshot")?;
        std::fs::write(path, png).with_context(|| format!("writing {}", path.display()))
    }

    /// The id of the query the page shows, once one is shown and ready for
    /// an answer (its title names the query the buttons and keys answer).
    fn shown_query(&self, timeout: Duration) -> Result<Option<u64>> {
        let start = Instant::now();
        loop {
            let title = self.text("#query")?;
            let id = title.strip_prefix("Query ").and_then(|r| r.split(' ').next()).and_then(|n| n.parse::<u64>().ok());
            let ready = self.script("return current !== null && !busy ? current.id : null")?;
            if let Some(id) = id.filter(|id| ready.as_u64() == Some(*id)) {
                return Ok(Some(id));
            }
            if start.elapsed() > timeout {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if let Some(client) = self.client.take() {
            let _ = self.rt.block_on(client.close());
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// The ways a person answers, in turn: each button clicked, each key pressed,
/// and a button reached with Tab and pressed with Enter. (answer, how)
const WAYS: [(&str, &str); 10] = [
    ("left", "click #b-left"),
    ("right", "click #b-right"),
    ("equal", "click #b-equal"),
    ("skip", "click #b-skip"),
    ("left", "key a"),
    ("right", "key d"),
    ("left", "key ArrowLeft"),
    ("right", "key ArrowRight"),
    ("equal", "key e"),
    ("right", "tab to #b-right, Enter"),
];

fn answer_one(b: &Browser, way: &str) -> Result<()> {
    match way.split_once(' ').context("a way")? {
        ("click", css) => b.click(css),
        ("key", "ArrowLeft") => b.key(Key::Left.into()),
        ("key", "ArrowRight") => b.key(Key::Right.into()),
        ("key", k) => b.key(k.chars().next().context("a key")?),
        _ => {
            // Tab moves the focus through the page's controls until the right button has it.
            for _ in 0..8 {
                if b.script("return document.activeElement.id")? == "b-right" {
                    return b.key(Key::Enter.into());
                }
                b.key(Key::Tab.into())?;
            }
            bail!("eight Tabs never reached the right button");
        }
    }
}

/// Answer every query of a run on its page until the run ends: (query, answer)
/// in order. Screenshot the first query page (after `settle`) to `shot`; reload
/// the page once on the way, which must lose nothing.
fn answer_run_in_browser(run: &mut Launched, addr: &str, shot: &std::path::Path, settle: Duration) -> Result<BTreeMap<u64, String>> {
    let b = Browser::start()?;
    b.goto(&format!("http://{addr}/"))?;
    // Every control has a name a screen reader says, and says its key.
    for id in ["b-left", "b-right", "b-equal", "b-skip"] {
        let label = b.text(&format!("#{id}"))?;
        let keys = b.script(&format!("return document.getElementById('{id}').getAttribute('aria-keyshortcuts')"))?;
        assert!(!label.is_empty() && keys.as_str().is_some_and(|k| !k.is_empty()), "{id}: {label:?} {keys}");
    }
    let mut given = BTreeMap::new();
    let start = Instant::now();
    let mut reloaded = false;
    while run.child.try_wait()?.is_none() {
        if start.elapsed() > Duration::from_secs(300) {
            bail!("the run did not end in 300 s; {} answers given", given.len());
        }
        let Some(id) = b.shown_query(Duration::from_secs(2))? else { continue };
        if given.is_empty() {
            std::thread::sleep(settle);
            b.screenshot(shot)?;
        }
        if given.len() == 5 && !reloaded {
            // A reload shows the same query and the same count of answers.
            let before = b.text("#budget")?;
            b.reload()?;
            assert_eq!(b.shown_query(Duration::from_secs(5))?, Some(id), "the reload showed another query");
            let after = b.text("#budget")?;
            assert!(before.contains(&format!("({} answered here)", given.len())) && after.contains(&format!("({} answered here)", given.len())), "{before} / {after}");
            reloaded = true;
        }
        let (answer, way) = WAYS[given.len() % WAYS.len()];
        answer_one(&b, way).with_context(|| format!("answering query {id} by {way}"))?;
        // The page confirms it, and moves on.
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let message = b.text("#message")?;
            if message == format!("query {id}: {answer}") {
                break;
            }
            if Instant::now() > deadline {
                bail!("query {id}, answered by {way}: the page says {message:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        given.insert(id, answer.to_string());
    }
    Ok(given)
}

/// The answers a served learner took, from its journal (each at most once).
fn journal_answers(out: &std::path::Path) -> BTreeMap<u64, String> {
    let mut taken = BTreeMap::new();
    for line in std::fs::read_to_string(out.join("queries.jsonl")).unwrap().lines() {
        let e: Value = serde_json::from_str(line).unwrap();
        if let Some(a) = e.get("answered") {
            assert!(taken.insert(a["query"].as_u64().unwrap(), a["answer"].as_str().unwrap().to_string()).is_none(), "taken twice: {a}");
        }
    }
    taken
}

fn browser_run(tag: &str, config: &str, shot: &str, settle: Duration, budget: usize) {
    let mut run = launch(tag, config, &["--labeler", "human", "--labeler-bind", "127.0.0.1:0"]).unwrap();
    let path = artifacts().join(shot);
    let (addr, lines) = page_address(&mut run);
    let given = answer_run_in_browser(&mut run, &addr, &path, settle).unwrap();
    let out = run.out.clone();
    let (ok, _, _) = run.finish().unwrap();
    assert!(ok, "the run answered in the browser failed:\n{}", rest_of(&lines));
    assert_eq!(given.len(), budget, "{given:?}");
    assert_eq!(journal_answers(&out), given, "the learner took other labels than the browser gave");
    assert_eq!(Launched::json(&out, "runtime.json").unwrap()["labels_used"], budget);
    let png = std::fs::read(&path).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000, "{}: {} bytes", path.display(), png.len());
}

#[test]
fn a_nav2d_run_answered_in_a_real_browser_by_clicks_and_keys() {
    browser_run("browser-nav2d", "nav2d_smoke.toml", "labeler-nav2d.png", Duration::from_millis(200), 64);
}

#[test]
fn a_half_cheetah_run_answered_in_a_real_browser_on_the_animated_side_view() {
    // The screenshot is taken mid-animation.
    browser_run("browser-cheetah", "half_cheetah_smoke.toml", "labeler-half-cheetah.png", Duration::from_millis(700), 16);
}
