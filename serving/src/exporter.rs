//! A Prometheus scrape endpoint: a small HTTP/1.1 responder on its own thread that answers
//! `GET /metrics` with the text a closure renders (prometheus-client's encoding), and 404
//! to anything else. Bound where `--metrics-addr` says.

use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener};
use std::sync::Arc;

use anyhow::Context;

pub type Render = Arc<dyn Fn() -> String + Send + Sync>;

/// Serves `render()` at `http://ADDR/metrics`; returns the bound address.
pub fn serve(addr: SocketAddr, render: Render) -> anyhow::Result<SocketAddr> {
    let listener = TcpListener::bind(addr).with_context(|| format!("--metrics-addr {addr}"))?;
    let bound = listener.local_addr()?;
    std::thread::Builder::new()
        .name("metrics".into())
        .spawn(move || {
            for stream in listener.incoming() {
                let Ok(mut stream) = stream else { continue };
                let _ = stream.set_read_timeout(Some(std::time::Duration::from_secs(2)));
                let mut request_line = String::new();
                let mut reader = BufReader::new(match stream.try_clone() {
                    Ok(s) => s,
                    Err(_) => continue,
                });
                if reader.read_line(&mut request_line).is_err() {
                    continue;
                }
                // The rest of the request head.
                let mut line = String::new();
                while reader.read_line(&mut line).is_ok_and(|n| n > 2) {
                    line.clear();
                }
                let path = request_line.split_whitespace().nth(1).unwrap_or("");
                let (status, body, kind) = if path == "/metrics" || path.starts_with("/metrics?") {
                    ("200 OK", render(), "application/openmetrics-text; version=1.0.0; charset=utf-8")
                } else {
                    ("404 Not Found", "try /metrics\n".to_owned(), "text/plain")
                };
                let _ = write!(
                    stream,
                    "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                    body.len()
                );
            }
        })?;
    tracing::info!("metrics on http://{bound}/metrics");
    Ok(bound)
}
