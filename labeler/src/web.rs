//! The human labeler: a web page on which a person answers the learner's
//! preference queries (an [`Answerer`] like the simulated teachers).
//!
//! ```text
//! GET  /             the page (web/page.html): the oldest pending query's two segments side by side,
//!                    buttons and keys (left / right / equal / skip), budget, queue, reward accuracy
//! GET  /api/state    JSON: pending queries with their segments' states, answered, budget, rounds
//! POST /api/answer   {"query": ID, "answer": "left" | "right" | "equal" | "skip"}
//!                    200 taken | 400 malformed (an array too) | 404 no such query | 409 answered already
//!                    | 410 expired (the learner stopped waiting for it)
//!                    | 413 a body over 64 KB | 408 a body not sent within 5 s
//! ```
//!
//! The server runs on its own tokio runtime; the labeler loop (`serve.rs`)
//! offers queries and takes answers through a shared board, so an answer
//! leaves for the learner on the loop's next turn (a few milliseconds).
//! Answers stay on the board: a reloaded page shows the same state.
//!
//! HalfCheetah segments come with their side view: for each state, the
//! model's capsules placed by MuJoCo's forward kinematics
//! (`cdp_shared::env::SideView`), computed here when the query arrives;
//! the page animates them.
//!
//! Bound to a loopback address the page is open; bound to any other address
//! every request needs the access token (`?token=` or `Authorization:
//! Bearer`), which is generated and printed with the address if none is given.

use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};

use anyhow::{Context, Result};
use axum::extract::{Query as UrlQuery, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use cdp_shared::env::half_cheetah::Limb;
use cdp_shared::env::SideView;
use cdp_shared::wire::{LearnerStatus, Query, RewardRound};
use cdp_shared::teacher::Answer;
use serde::{Deserialize, Serialize};

use crate::serve::Answerer;

const PAGE: &str = include_str!("web/page.html");

/// What the page needs to know of the environment to draw a segment.
#[derive(Debug, Clone, Serialize)]
pub struct EnvView {
    /// `nav2d` or `half_cheetah`.
    pub name: String,
    pub state_dim: usize,
    /// Seconds per env step (the animation's frame time).
    pub dt: f64,
    /// The side view's capsules (HalfCheetah; empty for other envs).
    pub limbs: Vec<Limb>,
}

/// Each limb's `[x0, z0, x1, z1]` per frame of a segment.
type Frames = Vec<Vec<[f32; 4]>>;

/// Everything the page shows, shared by the server and the labeler loop.
#[derive(Debug, Default)]
struct Board {
    env: Option<EnvView>,
    /// Queries waiting for a person, by id (oldest first).
    pending: BTreeMap<u64, Query>,
    /// The side view of each pending query's (left, right) segment.
    frames: HashMap<u64, (Frames, Frames)>,
    /// Every answer given, by query id.
    answered: HashMap<u64, Answer>,
    /// Queries the learner stopped waiting for: the exploration step they expired at.
    expired: HashMap<u64, u64>,
    /// Answers not yet sent to the learner.
    outbox: Vec<(u64, Answer)>,
    labels_used: usize,
    budget: usize,
    rounds: Vec<RewardRound>,
}

#[derive(Clone)]
struct App {
    board: Arc<Mutex<Board>>,
    token: Option<String>,
}

impl App {
    fn board(&self) -> MutexGuard<'_, Board> {
        self.board.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The web labeler: serves the page while the labeler loop runs.
pub struct Web {
    board: Arc<Mutex<Board>>,
    side_view: Option<SideView>,
    addr: SocketAddr,
    token: Option<String>,
    _runtime: tokio::runtime::Runtime,
}

/// Where the page is served and who may use it.
#[derive(Debug, Clone)]
pub struct WebConfig {
    pub bind: SocketAddr,
    /// Required from every request when set; generated for a non-loopback bind if absent.
    pub token: Option<String>,
}

impl Web {
    /// Start serving on `config.bind` (port 0: any free port); segments are
    /// drawn with `side_view` when given (its limbs must be `env.limbs`).
    pub fn start(config: WebConfig, env: EnvView, side_view: Option<SideView>) -> Result<Self> {
        let token = match config.token {
            Some(t) if t.is_empty() => anyhow::bail!("an empty access token protects nothing"),
            Some(t) => Some(t),
            None if config.bind.ip().is_loopback() => None,
            None => Some(random_token()?),
        };
        let board = Arc::new(Mutex::new(Board { env: Some(env), ..Board::default() }));
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).thread_name("cdp-web").enable_all().build().context("starting the web server's runtime")?;
        let listener = runtime.block_on(tokio::net::TcpListener::bind(config.bind)).with_context(|| format!("binding the web labeler to {}", config.bind))?;
        let addr = listener.local_addr().context("the web labeler's address")?;
        let app = App { board: board.clone(), token: token.clone() };
        let router = Router::new()
            .route("/", get(page))
            .route("/api/state", get(state))
            .route("/api/answer", post(answer))
            .layer(middleware::from_fn(read_body))
            .layer(middleware::from_fn_with_state(app.clone(), check_token))
            .with_state(app);
        runtime.spawn(async move {
            if let Err(e) = axum::serve(listener, router).await {
                tracing::error!("the web labeler stopped serving: {e}");
            }
        });
        Ok(Self { board, side_view, addr, token, _runtime: runtime })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The page's URL, with the token if one is needed.
    pub fn url(&self) -> String {
        match &self.token {
            Some(t) => format!("http://{}/?token={t}", self.addr()),
            None => format!("http://{}/", self.addr()),
        }
    }

    fn board(&self) -> MutexGuard<'_, Board> {
        self.board.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Answerer for Web {
    fn kind(&self) -> String {
        "human".into()
    }

    fn offer(&mut self, query: Query) {
        let frames = self.side_view.as_mut().map(|view| -> Result<(Frames, Frames)> {
            let side = |view: &mut SideView, states: &[f32], which: &str| view.frames(states).with_context(|| format!("the {which} segment of query {}", query.id));
            Ok((side(view, &query.left.states, "left")?, side(view, &query.right.states, "right")?))
        });
        let mut b = self.board();
        if !b.answered.contains_key(&query.id) && !b.expired.contains_key(&query.id) {
            match frames {
                Some(Ok(f)) => {
                    b.frames.insert(query.id, f);
                }
                Some(Err(e)) => tracing::error!("no side view: {e:#}"),
                None => {}
            }
            b.pending.insert(query.id, query);
        }
    }

    fn answers(&mut self) -> Vec<(u64, Answer)> {
        std::mem::take(&mut self.board().outbox)
    }

    fn waiting(&self) -> usize {
        self.board().pending.len()
    }

    fn expire(&mut self, ids: &[u64], at_step: u64) {
        let mut b = self.board();
        for id in ids {
            b.frames.remove(id);
            if b.pending.remove(id).is_some() {
                b.expired.insert(*id, at_step);
            }
        }
    }

    fn learner_status(&mut self, status: &LearnerStatus) {
        let mut b = self.board();
        (b.labels_used, b.budget) = (status.labels_used, status.budget);
    }

    fn reward_round(&mut self, round: &RewardRound) {
        self.board().rounds.push(round.clone());
    }

    fn url(&self) -> Option<String> {
        Some(Web::url(self))
    }
}

fn random_token() -> Result<String> {
    use std::io::Read;
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut bytes)).context("reading /dev/urandom for an access token")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// An error the page shows: a status and a message.
fn refuse(status: StatusCode, message: impl Into<String>) -> Response {
    (status, Json(serde_json::json!({ "error": message.into() }))).into_response()
}

#[derive(Deserialize)]
struct TokenParam {
    token: Option<String>,
}

async fn check_token(State(app): State<App>, UrlQuery(param): UrlQuery<TokenParam>, request: Request, next: Next) -> Response {
    let Some(expected) = &app.token else { return next.run(request).await };
    let bearer = request.headers().get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(|v| v.strip_prefix("Bearer ")).map(str::to_string);
    if param.token.as_ref() == Some(expected) || bearer.as_ref() == Some(expected) {
        next.run(request).await
    } else {
        refuse(StatusCode::UNAUTHORIZED, "this labeler needs its access token: open the address it printed (…/?token=…)")
    }
}

/// The largest request body the API takes (an answer is a few dozen bytes).
const BODY_LIMIT: usize = 64 * 1024;
/// How long a client may take to send the body it announced.
const BODY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);

/// Read a request's whole body first, within [`BODY_LIMIT`] and
/// [`BODY_TIMEOUT`]: a declared length over the limit gets 413 at once, a
/// body that does not arrive in time 408, so no client holds the server.
async fn read_body(request: Request, next: Next) -> Response {
    let declared = request.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > BODY_LIMIT as u64) {
        return refuse(StatusCode::PAYLOAD_TOO_LARGE, format!("a body of {} bytes; the API takes at most {BODY_LIMIT}", declared.unwrap_or(0)));
    }
    let (parts, body) = request.into_parts();
    let bytes = match tokio::time::timeout(BODY_TIMEOUT, axum::body::to_bytes(body, BODY_LIMIT)).await {
        Ok(Ok(bytes)) => bytes,
        Ok(Err(e)) => return refuse(StatusCode::PAYLOAD_TOO_LARGE, format!("the body could not be read within {BODY_LIMIT} bytes: {e}")),
        Err(_) => return refuse(StatusCode::REQUEST_TIMEOUT, format!("the body did not arrive within {} s", BODY_TIMEOUT.as_secs())),
    };
    next.run(Request::from_parts(parts, axum::body::Body::from(bytes))).await
}

async fn page() -> Html<&'static str> {
    Html(PAGE)
}

/// A segment as the page draws it.
#[derive(Serialize)]
struct PageSegment<'a> {
    /// `len * state_dim` states.
    states: &'a [f32],
    /// The side view per state (HalfCheetah).
    #[serde(skip_serializing_if = "Option::is_none")]
    frames: Option<&'a Frames>,
}

#[derive(Serialize)]
struct PageQuery<'a> {
    id: u64,
    asked_at: u64,
    left: PageSegment<'a>,
    right: PageSegment<'a>,
}

#[derive(Serialize)]
struct PageState<'a> {
    env: &'a Option<EnvView>,
    pending: Vec<PageQuery<'a>>,
    answered: usize,
    labels_used: usize,
    budget: usize,
    rounds: &'a [RewardRound],
}

async fn state(State(app): State<App>) -> Response {
    let b = app.board();
    let pending = b
        .pending
        .values()
        .map(|q| {
            let frames = b.frames.get(&q.id);
            PageQuery {
                id: q.id,
                asked_at: q.asked_at,
                left: PageSegment { states: &q.left.states, frames: frames.map(|f| &f.0) },
                right: PageSegment { states: &q.right.states, frames: frames.map(|f| &f.1) },
            }
        })
        .collect();
    let body = PageState { env: &b.env, pending, answered: b.answered.len(), labels_used: b.labels_used, budget: b.budget, rounds: &b.rounds };
    Json(body).into_response()
}

fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Array(_) => "array",
        serde_json::Value::String(_) => "string",
        serde_json::Value::Number(_) => "number",
        serde_json::Value::Bool(_) => "boolean",
        serde_json::Value::Null => "null",
        serde_json::Value::Object(_) => "object",
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AnswerBody {
    query: u64,
    answer: Answer,
}

async fn answer(State(app): State<App>, body: Result<Json<serde_json::Value>, axum::extract::rejection::JsonRejection>) -> Response {
    const SEND: &str = "send {\"query\": ID, \"answer\": \"left\" | \"right\" | \"equal\" | \"skip\"}";
    // Only the documented object: serde would also take a struct as an array ([15, "skip"]).
    let body = match body {
        Ok(Json(v @ serde_json::Value::Object(_))) => serde_json::from_value::<AnswerBody>(v),
        Ok(Json(other)) => return refuse(StatusCode::BAD_REQUEST, format!("a JSON {}, not an object; {SEND}", json_kind(&other))),
        Err(e) => return refuse(StatusCode::BAD_REQUEST, format!("{e}; {SEND}")),
    };
    let body = match body {
        Ok(b) => b,
        Err(e) => return refuse(StatusCode::BAD_REQUEST, format!("{e}; {SEND}")),
    };
    let mut b = app.board();
    if let Some(previous) = b.answered.get(&body.query) {
        return refuse(StatusCode::CONFLICT, format!("query {} was answered already ({previous:?})", body.query));
    }
    if let Some(step) = b.expired.get(&body.query) {
        return refuse(StatusCode::GONE, format!("query {} expired: the learner stopped waiting for it at exploration step {step}", body.query));
    }
    if b.pending.remove(&body.query).is_none() {
        return refuse(StatusCode::NOT_FOUND, format!("no pending query {}", body.query));
    }
    b.frames.remove(&body.query);
    b.answered.insert(body.query, body.answer);
    b.outbox.push((body.query, body.answer));
    tracing::info!(query = body.query, answer = ?body.answer, "answered on the page");
    Json(serde_json::json!({ "ok": true, "waiting": b.pending.len() })).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::wire::Segment;
    use std::io::{Read, Write};

    fn query(id: u64) -> Query {
        let seg = |x: f32| Segment { obs: vec![x, x], states: vec![x, x, x + 0.1, x], true_rewards: vec![0.0, 0.0] };
        Query { id, asked_at: 100, left: seg(0.1), right: seg(-0.5) }
    }

    /// One HTTP/1.1 request over a real socket: (status, body).
    fn http(addr: SocketAddr, method: &str, path: &str, body: &str, auth: Option<&str>) -> (u16, String) {
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        let auth = auth.map_or(String::new(), |t| format!("Authorization: Bearer {t}\r\n"));
        write!(s, "{method} {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/json\r\n{auth}Content-Length: {}\r\n\r\n{body}", body.len()).unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        let status = out[9..12].parse().unwrap();
        (status, out.split("\r\n\r\n").nth(1).unwrap_or_default().to_string())
    }

    fn start(bind: &str, token: Option<&str>) -> Web {
        let env = EnvView { name: "nav2d".into(), state_dim: 2, dt: 0.1, limbs: Vec::new() };
        Web::start(WebConfig { bind: bind.parse().unwrap(), token: token.map(String::from) }, env, None).unwrap()
    }

    #[test]
    fn answers_are_taken_once_and_bad_ones_change_nothing() {
        let mut web = start("127.0.0.1:0", None);
        web.offer(query(7));
        web.offer(query(8));
        let (code, page) = http(web.addr(), "GET", "/", "", None);
        assert_eq!(code, 200);
        assert!(page.contains("<button"), "{page}");
        let (code, state) = http(web.addr(), "GET", "/api/state", "", None);
        assert_eq!(code, 200);
        let v: serde_json::Value = serde_json::from_str(&state).unwrap();
        assert_eq!(v["pending"].as_array().unwrap().len(), 2, "{v}");
        assert_eq!(v["pending"][0]["left"]["states"].as_array().unwrap().len(), 4);

        for (body, code, says) in [
            ("{\"query\": 7}", 400, "answer"),
            ("{\"query\": 7, \"answer\": \"maybe\"}", 400, "unknown variant"),
            ("not json", 400, "send {"),
            // serde's sequence form of a struct: not the documented object, and no label spent.
            ("[7, \"skip\"]", 400, "not an object"),
            ("{\"query\": 99, \"answer\": \"left\"}", 404, "no pending query 99"),
        ] {
            let (got, text) = http(web.addr(), "POST", "/api/answer", body, None);
            assert_eq!(got, code, "{body}: {text}");
            assert!(text.contains(says), "{body}: {text}");
        }
        assert!(web.answers().is_empty(), "a refused answer reached the learner");
        assert_eq!(web.waiting(), 2);

        // A body declared far larger than sent: 413 at once, not a hung connection.
        let mut s = std::net::TcpStream::connect(web.addr()).unwrap();
        s.set_read_timeout(Some(std::time::Duration::from_secs(20))).unwrap();
        write!(s, "POST /api/answer HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 10000000000\r\n\r\n{{\"query\": 7, \"answer\": \"left\"}}").unwrap();
        let mut reply = [0u8; 12];
        s.read_exact(&mut reply).unwrap();
        assert_eq!(&reply[9..12], b"413", "{}", String::from_utf8_lossy(&reply));
        // A short declared length whose body never comes: 408 after the read timeout.
        let mut s = std::net::TcpStream::connect(web.addr()).unwrap();
        s.set_read_timeout(Some(std::time::Duration::from_secs(20))).unwrap();
        write!(s, "POST /api/answer HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 40\r\n\r\n{{\"query\"").unwrap();
        s.read_exact(&mut reply).unwrap();
        assert_eq!(&reply[9..12], b"408", "{}", String::from_utf8_lossy(&reply));
        assert_eq!(web.waiting(), 2, "a refused request took a query");

        assert_eq!(http(web.addr(), "POST", "/api/answer", "{\"query\": 8, \"answer\": \"right\"}", None).0, 200);
        let (code, text) = http(web.addr(), "POST", "/api/answer", "{\"query\": 8, \"answer\": \"left\"}", None);
        assert!(code == 409 && text.contains("answered already"), "{code} {text}");
        assert_eq!(web.answers(), vec![(8, Answer::Right)]);
        assert!(web.answers().is_empty());
        // Sent again after a labeler Hello: an answered query is not shown again.
        web.offer(query(8));
        assert_eq!(web.waiting(), 1);

        // The learner stops waiting for query 7: it leaves the page and its answer is refused.
        web.expire(&[7], 1234);
        assert_eq!(web.waiting(), 0);
        let (code, text) = http(web.addr(), "POST", "/api/answer", "{\"query\": 7, \"answer\": \"left\"}", None);
        assert!(code == 410 && text.contains("expired") && text.contains("1234"), "{code} {text}");
        assert!(web.answers().is_empty());
        web.offer(query(7));
        assert_eq!(web.waiting(), 0, "an expired query came back");
    }

    #[test]
    fn a_non_loopback_bind_needs_the_token() {
        let web = start("0.0.0.0:0", None);
        let url = web.url();
        let token = url.split("token=").nth(1).expect("a generated token in the URL").to_string();
        assert_eq!(token.len(), 32);
        let local: SocketAddr = format!("127.0.0.1:{}", web.addr().port()).parse().unwrap();
        let (code, text) = http(local, "GET", "/api/state", "", None);
        assert!(code == 401 && text.contains("access token"), "{code} {text}");
        assert_eq!(http(local, "GET", "/api/state", "", Some("wrong")).0, 401);
        assert_eq!(http(local, "GET", "/api/state", "", Some(&token)).0, 200);
        assert_eq!(http(local, "GET", &format!("/?token={token}"), "", None).0, 200);
    }
}
