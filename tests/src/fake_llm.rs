//! A tiny OpenAI-compatible Chat Completions server on 127.0.0.1 (a free port) for tests,
//! in two modes that share the HTTP reading and writing:
//!
//! - [`serve`]: a scripted sequence of [`Act`]s, one per connection (reply with a status,
//!   headers and body; hang; drip newlines), recording every request it saw ([`Seen`]).
//! - [`FakeLlm`]: reads the scene from the bridge's prompt (the `Ego vehicle:` and
//!   `- id N:` lines of `prompts/lambda.txt`), computes corra_core's rules vector for it
//!   (`corra_core::lambda::rules_lambda`) and answers, depending on its [`Mode`], with that
//!   vector, with its opposite, or not at all (accepts the request and never answers).

use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// One HTTP request: the request line and headers, and the `Content-Length` body.
#[derive(Debug, Clone)]
pub struct Request {
    pub head: String,
    pub body: Vec<u8>,
}

/// Reads one HTTP request; `None` at end of stream, on a read error or timeout.
fn read_request(r: &mut impl BufRead) -> Option<Request> {
    let mut head = String::new();
    let mut len = 0usize;
    loop {
        let mut line = String::new();
        if r.read_line(&mut line).ok()? == 0 {
            return None;
        }
        if line == "\r\n" || line == "\n" {
            head.push_str(&line);
            break;
        }
        if let Some((k, v)) = line.split_once(':')
            && k.trim().eq_ignore_ascii_case("content-length")
        {
            len = v.trim().parse().ok()?;
        }
        head.push_str(&line);
    }
    let mut body = vec![0u8; len];
    r.read_exact(&mut body).ok()?;
    Some(Request { head, body })
}

/// The reason phrase of an HTTP status code.
fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        429 => "Too Many Requests",
        500 => "Internal Server Error",
        502 => "Bad Gateway",
        503 => "Service Unavailable",
        _ => "Status",
    }
}

/// Writes a response head: status line, JSON content type, `headers`, blank line.
fn write_head(
    w: &mut impl Write,
    status: u16,
    headers: &[(String, String)],
) -> std::io::Result<()> {
    let mut out = format!(
        "HTTP/1.1 {status} {}\r\nContent-Type: application/json\r\n",
        reason(status)
    );
    for (k, v) in headers {
        out.push_str(&format!("{k}: {v}\r\n"));
    }
    out.push_str("\r\n");
    w.write_all(out.as_bytes())
}

/// Writes a whole response with its `Content-Length`; `close` adds `Connection: close`.
fn write_response(
    w: &mut impl Write,
    status: u16,
    headers: &[(String, String)],
    body: &[u8],
    close: bool,
) -> std::io::Result<()> {
    let mut all = vec![("Content-Length".to_string(), body.len().to_string())];
    if close {
        all.push(("Connection".to_string(), "close".to_string()));
    }
    all.extend_from_slice(headers);
    write_head(w, status, &all)?;
    w.write_all(body)?;
    w.flush()
}

/// A loopback listener whose accept loop hands each connection, with its index, to a
/// handler thread; stops accepting on drop.
struct Listener {
    port: u16,
    stop: Arc<AtomicBool>,
    accept: Option<std::thread::JoinHandle<()>>,
}

impl Listener {
    fn start(
        handle: impl Fn(usize, TcpStream, &Arc<AtomicBool>) + Clone + Send + 'static,
    ) -> std::io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        let port = listener.local_addr()?.port();
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let accept = std::thread::spawn(move || {
            for (i, conn) in listener.incoming().enumerate() {
                if s.load(Ordering::Relaxed) {
                    break;
                }
                let Ok(conn) = conn else { continue };
                let (handle, s) = (handle.clone(), s.clone());
                std::thread::spawn(move || handle(i, conn, &s));
            }
        });
        Ok(Self {
            port,
            stop,
            accept: Some(accept),
        })
    }

    /// `http://127.0.0.1:PORT/v1`, a provider's `base_url`.
    fn base_url(&self) -> String {
        format!("http://127.0.0.1:{}/v1", self.port)
    }
}

impl Drop for Listener {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Wake the accept loop.
        let _ = TcpStream::connect(("127.0.0.1", self.port));
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
    }
}

/// What the scripted server does with one connection.
#[derive(Debug, Clone)]
pub enum Act {
    /// Answer with a status, extra headers and a body, then close.
    Reply(u16, Vec<(String, String)>, Vec<u8>),
    /// Accept, read the request, never answer (hold the socket up to 30 s).
    Hang,
    /// Send 200 headers with no length, then a newline every 50 ms for up to 30 s.
    Drip,
}

/// A reply with this status and JSON body.
pub fn json_reply(status: u16, body: &Value) -> Act {
    Act::Reply(status, vec![], body.to_string().into_bytes())
}

/// A chat completion with this content and finish reason.
pub fn completion(content: Value, finish: &str) -> Value {
    json!({
        "id": "chatcmpl-1", "object": "chat.completion", "created": 1, "model": "recorded",
        "choices": [{"index": 0, "finish_reason": finish,
                     "message": {"role": "assistant", "content": content}}],
        "usage": {"prompt_tokens": 321, "completion_tokens": 45, "total_tokens": 366}
    })
}

/// One request the scripted server received.
#[derive(Debug, Clone)]
pub struct Seen {
    pub head: String,
    pub body: String,
    pub at: Instant,
}

/// A running scripted server; stops accepting on drop.
pub struct Server {
    pub base_url: String,
    pub seen: Arc<Mutex<Vec<Seen>>>,
    _listener: Listener,
}

/// Serves `script` one entry per connection (the last entry repeats).
pub fn serve(script: Vec<Act>) -> Server {
    assert!(!script.is_empty(), "a script needs at least one act");
    let seen = Arc::new(Mutex::new(Vec::new()));
    let (script, seen2) = (Arc::new(script), seen.clone());
    let listener = Listener::start(move |i, stream, _| {
        let act = script[i.min(script.len() - 1)].clone();
        act_on(stream, act, &seen2);
    })
    .expect("bind the scripted server");
    Server {
        base_url: listener.base_url(),
        seen,
        _listener: listener,
    }
}

fn act_on(stream: TcpStream, act: Act, seen: &Mutex<Vec<Seen>>) {
    if stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .is_err()
    {
        return;
    }
    let Ok(mut s) = stream.try_clone() else {
        return;
    };
    let Some(req) = read_request(&mut BufReader::new(stream)) else {
        return;
    };
    seen.lock().expect("seen lock").push(Seen {
        head: req.head,
        body: String::from_utf8_lossy(&req.body).to_string(),
        at: Instant::now(),
    });
    match act {
        Act::Reply(status, headers, body) => {
            let _ = write_response(&mut s, status, &headers, &body, true);
        }
        Act::Hang => std::thread::sleep(Duration::from_secs(30)),
        Act::Drip => {
            let close = [("Connection".to_string(), "close".to_string())];
            if write_head(&mut s, 200, &close).is_err() {
                return;
            }
            let end = Instant::now() + Duration::from_secs(30);
            while Instant::now() < end {
                if s.write_all(b"\n").is_err() || s.flush().is_err() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

/// What the rules-vector server answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The rules' vector for the prompt's scene.
    Rules,
    /// The opposite of the rules' vector (every value negated).
    Opposite,
    /// Reads the request and never answers (the connection stays open until drop).
    Hang,
}

/// A running rules-vector server; stops on drop.
pub struct FakeLlm {
    requests: Arc<AtomicU64>,
    answers: Arc<AtomicU64>,
    listener: Listener,
}

/// One scene parsed from a prompt.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptScene {
    pub ego: corra_core::State,
    pub obstacles: Vec<corra_core::Obstacle>,
}

/// Parses `x = 1.00, y = 2.00, vx = ..., vy = ..., ax = ..., ay = ...`.
fn parse_vehicle(text: &str) -> Option<[f64; 6]> {
    let mut out = [0.0; 6];
    let keys = ["x", "y", "vx", "vy", "ax", "ay"];
    for (slot, key) in out.iter_mut().zip(keys) {
        let v = text.split(',').find_map(|part| {
            let (k, v) = part.split_once('=')?;
            (k.trim() == key).then(|| v.trim().parse::<f64>().ok())?
        })?;
        *slot = v;
    }
    Some(out)
}

/// The scene of a bridge prompt, or `None` when the prompt does not have the expected
/// lines.
pub fn parse_prompt(prompt: &str) -> Option<PromptScene> {
    let mut ego = None;
    let mut obstacles = Vec::new();
    for line in prompt.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix("Ego vehicle:") {
            let v = parse_vehicle(rest)?;
            ego = Some([v[0], v[1], v[2], v[3]]);
        } else if let Some(rest) = line.strip_prefix("- id ") {
            let (id, rest) = rest.split_once(':')?;
            let v = parse_vehicle(rest)?;
            obstacles.push(corra_core::Obstacle {
                id: id.trim().parse().ok()?,
                x: v[0],
                y: v[1],
                vx: v[2],
                vy: v[3],
                ax: v[4],
            });
        }
    }
    Some(PromptScene {
        ego: ego?,
        obstacles,
    })
}

/// The `(id, lambda)` answer of `mode` for `scene` (None for `Hang`).
pub fn answer_for(
    mode: Mode,
    p: &corra_core::Params,
    scene: &PromptScene,
) -> Option<Vec<(u32, i32)>> {
    let mut rules = vec![0i8; scene.obstacles.len()];
    corra_core::lambda::rules_lambda(p, &scene.ego, &scene.obstacles, &mut rules);
    let sign = match mode {
        Mode::Rules => 1,
        Mode::Opposite => -1,
        Mode::Hang => return None,
    };
    Some(
        scene
            .obstacles
            .iter()
            .zip(rules)
            .map(|(o, l)| (o.id, sign * i32::from(l)))
            .collect(),
    )
}

impl FakeLlm {
    /// Starts the server on a free loopback port. `params` are the problem parameters of
    /// the sandbox config (the rules need the road and vehicle sizes).
    pub fn start(mode: Mode, params: corra_core::Params) -> std::io::Result<Self> {
        let requests = Arc::new(AtomicU64::new(0));
        let answers = Arc::new(AtomicU64::new(0));
        let (r, a) = (requests.clone(), answers.clone());
        let listener =
            Listener::start(move |_, conn, stop| answer_on(conn, mode, &params, stop, &r, &a))?;
        Ok(Self {
            requests,
            answers,
            listener,
        })
    }

    /// `http://127.0.0.1:PORT/v1`, the provider's `base_url`.
    pub fn base_url(&self) -> String {
        self.listener.base_url()
    }

    /// Requests received so far.
    pub fn requests(&self) -> u64 {
        self.requests.load(Ordering::Relaxed)
    }

    /// Answers sent so far.
    pub fn answers(&self) -> u64 {
        self.answers.load(Ordering::Relaxed)
    }

    /// A `[llm]` config table using this server as provider `fake` (json_object output,
    /// no key).
    pub fn config_toml(&self, deadline_ms: u64) -> String {
        format!(
            "[llm]\nprovider = \"fake\"\nmin_period_ms = 200\ndeadline_ms = {deadline_ms}\nmax_retries = 0\n\
             [llm.providers.fake]\nbase_url = \"{}\"\nmodel = \"fake\"\noutput = \"json_object\"\n",
            self.base_url()
        )
    }
}

/// Answers the requests of one connection (kept alive) until the client closes or the
/// server stops.
fn answer_on(
    conn: TcpStream,
    mode: Mode,
    p: &corra_core::Params,
    stop: &AtomicBool,
    requests: &AtomicU64,
    answers: &AtomicU64,
) {
    let Ok(mut out) = conn.try_clone() else {
        return;
    };
    let mut r = BufReader::new(conn);
    while !stop.load(Ordering::Relaxed) {
        // Blocks until the next request; the client closing (or being killed) ends it.
        let Some(req) = read_request(&mut r) else {
            return;
        };
        requests.fetch_add(1, Ordering::Relaxed);
        if mode == Mode::Hang {
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
            }
            return;
        }
        let (status, reply) = match reply_for(mode, p, &req.body) {
            Ok(v) => (200, v),
            Err(e) => (400, json!({"error": {"message": e}})),
        };
        if write_response(&mut out, status, &[], reply.to_string().as_bytes(), false).is_err() {
            return;
        }
        answers.fetch_add(1, Ordering::Relaxed);
    }
}

/// The chat completion answering a request body.
fn reply_for(mode: Mode, p: &corra_core::Params, body: &[u8]) -> Result<Value, String> {
    let req: Value = serde_json::from_slice(body).map_err(|e| format!("bad json: {e}"))?;
    let prompt: String = req["messages"]
        .as_array()
        .ok_or("no messages")?
        .iter()
        .filter_map(|m| m["content"].as_str())
        .collect::<Vec<_>>()
        .join("\n");
    let scene = parse_prompt(&prompt).ok_or("prompt without the expected scene lines")?;
    let lambdas = answer_for(mode, p, &scene).ok_or("no answer in this mode")?;
    let content = json!({
        "lambdas": lambdas.iter().map(|(id, l)| json!({"id": id, "lambda": l})).collect::<Vec<_>>(),
        "reasoning": "fake test server",
    })
    .to_string();
    Ok(json!({
        "id": "chatcmpl-fake",
        "object": "chat.completion",
        "model": "fake",
        "choices": [{
            "index": 0,
            "message": {"role": "assistant", "content": content},
            "finish_reason": "stop"
        }],
        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2}
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    #[test]
    fn parses_the_bridge_prompt_lines() {
        let prompt = "Speed limit: 30.00 m/s.\n\nEgo vehicle: x = 1.50, y = 2.00, vx = 20.00, vy = 0.00, ax = 0.00, ay = 0.00\n\
                      Obstacle vehicles (2):\n- id 3: x = 100.00, y = 2.00, vx = 11.00, vy = 0.00, ax = 0.00, ay = 0.00\n\
                      - id 7: x = 150.25, y = 6.00, vx = -1.00, vy = 0.50, ax = 0.10, ay = 0.00\n";
        let s = parse_prompt(prompt).unwrap();
        assert_eq!(s.ego, [1.5, 2.0, 20.0, 0.0]);
        assert_eq!(s.obstacles.len(), 2);
        assert_eq!(s.obstacles[1].id, 7);
        assert_eq!(
            (s.obstacles[1].x, s.obstacles[1].vx, s.obstacles[1].ax),
            (150.25, -1.0, 0.1)
        );
        assert!(parse_prompt("no scene here").is_none());
    }

    #[test]
    fn opposite_is_the_negated_rules_vector_and_matches_the_static_rule_on_two_lanes() {
        let p = corra_core::Params::default();
        let half = (p.y_lo() + p.y_hi()) / 2.0;
        let scene = PromptScene {
            ego: [0.0, p.lane_centre(0), 20.0, 0.0],
            obstacles: vec![
                corra_core::Obstacle {
                    id: 1,
                    x: 60.0,
                    y: p.lane_centre(0),
                    vx: 10.0,
                    vy: 0.0,
                    ax: 0.0,
                },
                corra_core::Obstacle {
                    id: 2,
                    x: 90.0,
                    y: p.y_hi() - 0.5,
                    vx: 10.0,
                    vy: 0.0,
                    ax: 0.0,
                },
            ],
        };
        let rules = answer_for(Mode::Rules, &p, &scene).unwrap();
        let opp = answer_for(Mode::Opposite, &p, &scene).unwrap();
        assert_eq!(answer_for(Mode::Hang, &p, &scene), None);
        for ((id, l), (id2, l2)) in rules.iter().zip(&opp) {
            assert_eq!(id, id2);
            assert_eq!(*l, -*l2);
        }
        // Static rule (paper): y >= half road width -> +1, else -1.
        let expect: Vec<(u32, i32)> = scene
            .obstacles
            .iter()
            .map(|o| (o.id, if o.y >= half { 1 } else { -1 }))
            .collect();
        assert_eq!(rules, expect, "half = {half}");
    }

    #[test]
    fn server_answers_a_chat_completion_with_the_rules_vector() {
        let p = corra_core::Params::default();
        let srv = FakeLlm::start(Mode::Rules, p).unwrap();
        let mut s = TcpStream::connect(("127.0.0.1", srv.listener.port)).unwrap();
        let body = json!({"model": "fake", "messages": [{"role": "user", "content":
            "Ego vehicle: x = 0.00, y = 2.00, vx = 20.00, vy = 0.00, ax = 0.00, ay = 0.00\n- id 4: x = 50.00, y = 2.00, vx = 10.00, vy = 0.00, ax = 0.00, ay = 0.00"}]})
        .to_string();
        write!(
            s,
            "POST /v1/chat/completions HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        )
        .unwrap();
        let mut r = BufReader::new(s);
        let mut status = String::new();
        r.read_line(&mut status).unwrap();
        assert!(status.starts_with("HTTP/1.1 200"), "{status}");
        let mut len = 0;
        loop {
            let mut l = String::new();
            r.read_line(&mut l).unwrap();
            if l == "\r\n" {
                break;
            }
            if let Some(v) = l.strip_prefix("Content-Length: ") {
                len = v.trim().parse().unwrap();
            }
        }
        let mut b = vec![0; len];
        r.read_exact(&mut b).unwrap();
        let v: Value = serde_json::from_slice(&b).unwrap();
        let content: Value =
            serde_json::from_str(v["choices"][0]["message"]["content"].as_str().unwrap()).unwrap();
        assert_eq!(content["lambdas"], json!([{"id": 4, "lambda": -1}]));
        assert_eq!(srv.requests(), 1);
    }
}
