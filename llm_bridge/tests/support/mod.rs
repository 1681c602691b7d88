//! A tiny scripted HTTP/1.1 server on 127.0.0.1 (port 0) for provider tests.

#![allow(dead_code)]
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing,
    reason = "test helpers: a failed setup step fails the test"
)]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What the server does with one connection.
#[derive(Debug, Clone)]
pub enum Act {
    /// Answer with a status, extra headers and a body, then close.
    Reply(u16, Vec<(String, String)>, Vec<u8>),
    /// Accept, read the request, never answer (hold the socket up to 30 s).
    Hang,
    /// Send 200 headers with no length, then a newline every 50 ms for up to 30 s.
    Drip,
}

pub fn json_reply(status: u16, body: &serde_json::Value) -> Act {
    Act::Reply(status, vec![], body.to_string().into_bytes())
}

/// One received request.
#[derive(Debug, Clone)]
pub struct Seen {
    pub head: String,
    pub body: String,
    pub at: Instant,
}

pub struct Server {
    pub base_url: String,
    pub seen: Arc<Mutex<Vec<Seen>>>,
}

/// Serves `script` one entry per connection (the last entry repeats).
pub fn serve(script: Vec<Act>) -> Server {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let seen = Arc::new(Mutex::new(Vec::new()));
    let seen2 = seen.clone();
    std::thread::spawn(move || {
        let mut i = 0usize;
        for conn in listener.incoming() {
            let Ok(stream) = conn else { continue };
            let act = script[i.min(script.len() - 1)].clone();
            i += 1;
            let seen = seen2.clone();
            std::thread::spawn(move || handle(stream, act, seen));
        }
    });
    Server {
        base_url: format!("http://127.0.0.1:{port}/v1"),
        seen,
    }
}

fn read_request(s: &mut TcpStream) -> Option<(String, String)> {
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let head_end = loop {
        if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break p + 4;
        }
        let n = s.read(&mut chunk).ok()?;
        if n == 0 {
            return None;
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_string();
    let len = head
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.eq_ignore_ascii_case("content-length")
                .then(|| v.trim().parse::<usize>().ok())
                .flatten()
        })
        .unwrap_or(0);
    while buf.len() < head_end + len {
        let n = s.read(&mut chunk).ok()?;
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&chunk[..n]);
    }
    let body = String::from_utf8_lossy(&buf[head_end..]).to_string();
    Some((head, body))
}

fn handle(mut s: TcpStream, act: Act, seen: Arc<Mutex<Vec<Seen>>>) {
    let Some((head, body)) = read_request(&mut s) else {
        return;
    };
    seen.lock().unwrap().push(Seen {
        head,
        body,
        at: Instant::now(),
    });
    match act {
        Act::Reply(status, headers, body) => {
            let mut out = format!(
                "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n",
                body.len()
            );
            for (k, v) in headers {
                out.push_str(&format!("{k}: {v}\r\n"));
            }
            out.push_str("\r\n");
            let _ = s.write_all(out.as_bytes());
            let _ = s.write_all(&body);
            let _ = s.flush();
        }
        Act::Hang => std::thread::sleep(Duration::from_secs(30)),
        Act::Drip => {
            let _ = s.write_all(
                b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nConnection: close\r\n\r\n",
            );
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

/// A chat completion with this content and finish reason.
pub fn completion(content: serde_json::Value, finish: &str) -> serde_json::Value {
    serde_json::json!({
        "id": "chatcmpl-1", "object": "chat.completion", "created": 1, "model": "recorded",
        "choices": [{"index": 0, "finish_reason": finish,
                     "message": {"role": "assistant", "content": content}}],
        "usage": {"prompt_tokens": 321, "completion_tokens": 45, "total_tokens": 366}
    })
}

pub mod sandbox;
