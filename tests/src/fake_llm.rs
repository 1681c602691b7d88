//! A tiny OpenAI-compatible Chat Completions server on 127.0.0.1 for the system tests.
//!
//! It reads the scene from the bridge's prompt (the `Ego vehicle:` and `- id N:` lines of
//! `prompts/lambda.txt`), computes the controller library's rules vector for it
//! (`controller::lambda::rules_lambda`) and answers, depending on its [`Mode`], with that
//! vector, with its opposite, or not at all (accepts the request and never answers).

use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

/// What the server answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The rules' vector for the prompt's scene.
    Rules,
    /// The opposite of the rules' vector (every value negated).
    Opposite,
    /// Reads the request and never answers (the connection stays open until drop).
    Hang,
}

/// A running fake LLM server; stops on drop.
pub struct FakeLlm {
    port: u16,
    stop: Arc<AtomicBool>,
    requests: Arc<AtomicU64>,
    answers: Arc<AtomicU64>,
    accept: Option<std::thread::JoinHandle<()>>,
}

/// One scene parsed from a prompt.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptScene {
    pub ego: controller::State,
    pub obstacles: Vec<controller::Obstacle>,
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
            obstacles.push(controller::Obstacle {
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
    p: &controller::Params,
    scene: &PromptScene,
) -> Option<Vec<(u32, i32)>> {
    let mut rules = vec![0i8; scene.obstacles.len()];
    controller::lambda::rules_lambda(p, &scene.ego, &scene.obstacles, &mut rules);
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
    pub fn start(mode: Mode, params: controller::Params) -> std::io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        let port = listener.local_addr()?.port();
        let stop = Arc::new(AtomicBool::new(false));
        let requests = Arc::new(AtomicU64::new(0));
        let answers = Arc::new(AtomicU64::new(0));
        let (s, r, a) = (stop.clone(), requests.clone(), answers.clone());
        let accept = std::thread::spawn(move || {
            for conn in listener.incoming() {
                if s.load(Ordering::Relaxed) {
                    break;
                }
                let Ok(conn) = conn else { continue };
                let (s, r, a, p) = (s.clone(), r.clone(), a.clone(), params);
                std::thread::spawn(move || serve(conn, mode, &p, &s, &r, &a));
            }
        });
        Ok(Self {
            port,
            stop,
            requests,
            answers,
            accept: Some(accept),
        })
    }

    /// `http://127.0.0.1:PORT/v1`, the provider's `base_url`.
    pub fn base_url(&self) -> String {
        format!("http://127.0.0.1:{}/v1", self.port)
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

impl Drop for FakeLlm {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Wake the accept loop.
        let _ = TcpStream::connect(("127.0.0.1", self.port));
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
    }
}

/// Reads one HTTP request (head and `Content-Length` body); `None` at end of stream.
fn read_request(r: &mut BufReader<TcpStream>) -> Option<(String, Vec<u8>)> {
    let mut head = String::new();
    let mut len = 0usize;
    loop {
        let mut line = String::new();
        if r.read_line(&mut line).ok()? == 0 {
            return None;
        }
        if line == "\r\n" || line == "\n" {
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
    Some((head, body))
}

fn serve(
    conn: TcpStream,
    mode: Mode,
    p: &controller::Params,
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
        let Some((_head, body)) = read_request(&mut r) else {
            return;
        };
        requests.fetch_add(1, Ordering::Relaxed);
        if mode == Mode::Hang {
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
            }
            return;
        }
        let (status, reply) = match reply_for(mode, p, &body) {
            Ok(v) => ("200 OK", v),
            Err(e) => ("400 Bad Request", json!({"error": {"message": e}})),
        };
        let text = reply.to_string();
        let msg = format!(
            "HTTP/1.1 {status}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{text}",
            text.len()
        );
        if out.write_all(msg.as_bytes()).is_err() {
            return;
        }
        answers.fetch_add(1, Ordering::Relaxed);
    }
}

/// The chat completion answering a request body.
fn reply_for(mode: Mode, p: &controller::Params, body: &[u8]) -> Result<Value, String> {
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
        let p = controller::Params::default();
        let half = (p.y_lo() + p.y_hi()) / 2.0;
        let scene = PromptScene {
            ego: [0.0, p.lane_centre(0), 20.0, 0.0],
            obstacles: vec![
                controller::Obstacle {
                    id: 1,
                    x: 60.0,
                    y: p.lane_centre(0),
                    vx: 10.0,
                    vy: 0.0,
                    ax: 0.0,
                },
                controller::Obstacle {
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
        let p = controller::Params::default();
        let srv = FakeLlm::start(Mode::Rules, p).unwrap();
        let mut s = TcpStream::connect(("127.0.0.1", srv.port)).unwrap();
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
