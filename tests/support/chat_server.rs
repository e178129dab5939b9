//! A local OpenAI-compatible chat-completions endpoint for the tests of the clients that talk to
//! one (the `llm` plan policy in `scheduler/`, the design agent's `--generator llm` through the
//! runner). One file, included by each test crate with `#[path]`: the test crates cannot share a
//! library without a dependency cycle (`drivingagent-tests` depends on the scheduler).

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// One request as the endpoint read it: the request line and headers (up to the blank line),
/// and the body (`Content-Length` bytes).
#[derive(Clone, Debug)]
pub struct Request {
    pub head: String,
    pub body: String,
}

/// Read one HTTP/1.1 request; None when the client closed the connection before its headers
/// ended.
pub fn read_request(s: &TcpStream) -> Option<Request> {
    let mut r = BufReader::new(s.try_clone().ok()?);
    let mut len = 0usize;
    let mut head = String::new();
    loop {
        let mut line = String::new();
        if r.read_line(&mut line).ok()? == 0 {
            return None;
        }
        if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
            len = v.trim().parse().ok()?;
        }
        head.push_str(&line);
        if line == "\r\n" {
            break;
        }
    }
    let mut body = vec![0u8; len];
    r.read_exact(&mut body).ok()?;
    Some(Request { head, body: String::from_utf8_lossy(&body).into_owned() })
}

/// Serve one canned chat-completions answer (`choices[0].message.content`) per connection, in
/// order, each after its delay; record the requests. Returns the base URL (`http://…/v1`).
pub fn serve(answers: Vec<(Duration, String)>) -> (String, Arc<Mutex<Vec<Request>>>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let seen = Arc::new(Mutex::new(Vec::new()));
    let log = seen.clone();
    std::thread::spawn(move || {
        for (delay, content) in answers {
            let Ok((mut s, _)) = listener.accept() else { return };
            let Some(req) = read_request(&s) else { continue };
            log.lock().unwrap().push(req);
            std::thread::sleep(delay);
            let reply =
                serde_json::json!({"choices": [{"message": {"role": "assistant", "content": content}}]}).to_string();
            let _ = write!(
                s,
                "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{reply}",
                reply.len()
            );
        }
    });
    (url, seen)
}

/// One raw HTTP reply, written after `delay` to the first connection (the test writes the bytes
/// itself: chunked encodings, bad statuses). Returns the full URL (`…/v1/chat/completions`).
pub fn serve_raw(reply: Vec<u8>, delay: Duration) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1/chat/completions", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        let Ok((mut s, _)) = listener.accept() else { return };
        if read_request(&s).is_none() {
            return;
        }
        std::thread::sleep(delay);
        let _ = s.write_all(&reply);
    });
    url
}
