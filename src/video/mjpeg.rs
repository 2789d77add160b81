//! MJPEG over HTTP (std `TcpListener`, no HTTP crate): `/stream.mjpg` (`multipart/x-mixed-replace`, one
//! JPEG per part), `/snapshot.jpg` (the latest frame) and a tiny index page at `/`.
//!
//! Threads: one encoder (takes the latest frame, encodes it once, hands the bytes to every client), one
//! acceptor, one per connection. Each client has a one-deep drop-oldest queue: a client that reads slower
//! than the stream misses frames (counted) and always gets the newest one next, a client that stops reading is dropped after the write timeout; neither
//! ever holds up the encoder, let alone the pipeline.

use super::{spawn, OutputCounters, OutputStats, StatsHandle, VideoError};
use crate::overlay::VideoOut;
use crate::pipeline::{DropPolicy, Link, PipelineError};
use arc_swap::ArcSwapOption;
use crossbeam_channel::{Receiver, RecvTimeoutError};
use opencv::core::{Mat, Vector};
use opencv::imgcodecs;
use opencv::prelude::*;
use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

const BOUNDARY: &str = "linescoutframe";

#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct MjpegConfig {
    /// Address to listen on (`0.0.0.0:8080`: every interface; port 0 picks a free one).
    pub bind: String,
    /// JPEG quality 1..100.
    pub quality: i32,
    /// Connections served at once; more get 503.
    pub max_clients: usize,
    /// A client that accepts no bytes for this long is disconnected.
    pub write_timeout_ms: u64,
}

impl Default for MjpegConfig {
    fn default() -> Self {
        Self {
            bind: "0.0.0.0:8080".into(),
            quality: 80,
            max_clients: 8,
            write_timeout_ms: 5000,
        }
    }
}

struct Client {
    /// One-deep, drop-oldest: a client that is behind gets the newest frame, not a stale one.
    link: Link<Arc<Vec<u8>>>,
}

struct Shared {
    latest: ArcSwapOption<Vec<u8>>,
    clients: Mutex<Vec<Client>>,
    /// Open connections of any kind.
    connections: AtomicUsize,
    stop: AtomicBool,
    counters: Arc<OutputCounters>,
}

/// The MJPEG server. `push` never blocks (one-deep latest-frame slot to the encoder thread).
pub struct MjpegServer {
    slot: Option<Link<Arc<Mat>>>,
    dropped: Arc<AtomicU64>,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    addr: SocketAddr,
}

impl MjpegServer {
    /// Binds and starts serving; port 0 picks a free port (see [`MjpegServer::local_addr`]).
    pub fn start(config: MjpegConfig) -> Result<Self, VideoError> {
        if !(1..=100).contains(&config.quality) {
            return Err(VideoError::Config {
                what: "MJPEG quality",
                value: config.quality.to_string(),
                why: "give 1..100".into(),
            });
        }
        let listener = TcpListener::bind(&config.bind).map_err(|source| VideoError::Bind {
            addr: config.bind.clone(),
            source,
        })?;
        let io = |source| VideoError::Bind {
            addr: config.bind.clone(),
            source,
        };
        let addr = listener.local_addr().map_err(io)?;
        // Non-blocking accept so the acceptor notices a stop request.
        listener.set_nonblocking(true).map_err(io)?;
        let shared = Arc::new(Shared {
            latest: ArcSwapOption::empty(),
            clients: Mutex::new(Vec::new()),
            connections: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
            counters: Arc::new(OutputCounters::default()),
        });
        let (slot, rx) = Link::<Arc<Mat>>::new(1, DropPolicy::DropOldest);
        let enc = {
            let (sh, q) = (shared.clone(), config.quality);
            spawn("mjpeg-enc", move || encoder(rx, sh, q))?
        };
        let acc = {
            let sh = shared.clone();
            spawn("mjpeg-accept", move || acceptor(listener, sh, config))?
        };
        tracing::info!(%addr, "MJPEG server: http://{addr}/ (stream /stream.mjpg, /snapshot.jpg)");
        Ok(Self {
            dropped: slot.dropped(),
            slot: Some(slot),
            shared,
            threads: vec![enc, acc],
            addr,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn stats_handle(&self) -> StatsHandle {
        StatsHandle {
            name: format!("mjpeg http://{}/", self.addr),
            counters: self.shared.counters.clone(),
            dropped: self.dropped.clone(),
        }
    }

    pub fn stats(&self) -> OutputStats {
        self.stats_handle().stats()
    }

    /// Clients currently receiving the stream.
    pub fn stream_clients(&self) -> usize {
        self.shared
            .clients
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .len()
    }

    /// Stops accepting, ends every stream, joins the threads.
    pub fn close(&mut self) {
        self.slot = None;
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared
            .clients
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clear();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for MjpegServer {
    fn drop(&mut self) {
        self.close();
    }
}

impl VideoOut for MjpegServer {
    fn name(&self) -> &'static str {
        "mjpeg"
    }
    fn push(&mut self, frame: &Arc<Mat>, _index: u64, _t_us: u64) -> Result<(), PipelineError> {
        self.shared.counters.offered.fetch_add(1, Ordering::Relaxed);
        match &self.slot {
            Some(s) if s.send(frame.clone()) => Ok(()),
            _ => Err(PipelineError::SinkClosed("mjpeg")),
        }
    }
}

fn encoder(rx: Receiver<Arc<Mat>>, sh: Arc<Shared>, quality: i32) {
    let params = Vector::<i32>::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, quality]);
    for frame in rx {
        let mut buf = Vector::<u8>::new();
        match imgcodecs::imencode(".jpg", &*frame, &mut buf, &params) {
            Ok(true) => {}
            Ok(false) | Err(_) => {
                sh.counters.failed.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("MJPEG: frame could not be encoded");
                continue;
            }
        }
        let jpeg = Arc::new(buf.to_vec());
        sh.latest.store(Some(jpeg.clone()));
        sh.counters.sent.fetch_add(1, Ordering::Relaxed);
        let mut clients = sh.clients.lock().unwrap_or_else(|p| p.into_inner());
        clients.retain(|c| {
            if !c.link.is_empty() {
                // The client has not taken the previous frame yet: it misses that one.
                sh.counters.client_drops.fetch_add(1, Ordering::Relaxed);
            }
            c.link.send(jpeg.clone())
        });
    }
}

fn acceptor(listener: TcpListener, sh: Arc<Shared>, cfg: MjpegConfig) {
    while !sh.stop.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, peer)) => {
                if sh.connections.load(Ordering::SeqCst) >= cfg.max_clients {
                    let mut s = stream;
                    let _ = s.set_write_timeout(Some(Duration::from_secs(1)));
                    let _ = respond(
                        &mut s,
                        "503 Service Unavailable",
                        "text/plain",
                        b"too many clients\n",
                    );
                    tracing::warn!(%peer, "MJPEG: client refused (max_clients {})", cfg.max_clients);
                    continue;
                }
                sh.connections.fetch_add(1, Ordering::SeqCst);
                let sh2 = sh.clone();
                let timeout = Duration::from_millis(cfg.write_timeout_ms.max(1));
                let r = spawn("mjpeg-client", move || {
                    if let Err(e) = serve(stream, &sh2, timeout) {
                        tracing::debug!(%peer, "MJPEG client gone: {e}");
                    }
                    sh2.connections.fetch_sub(1, Ordering::SeqCst);
                });
                if let Err(e) = r {
                    tracing::warn!("MJPEG: {e}");
                    sh.connections.fetch_sub(1, Ordering::SeqCst);
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => {
                tracing::warn!("MJPEG accept failed: {e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

fn respond(s: &mut TcpStream, status: &str, ctype: &str, body: &[u8]) -> std::io::Result<()> {
    write!(
        s,
        "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n",
        body.len()
    )?;
    s.write_all(body)?;
    s.flush()
}

const INDEX: &str = "<!doctype html><html><head><meta charset=\"utf-8\"><title>linescout overlay</title>\
<style>body{margin:0;background:#111;color:#ccc;font-family:sans-serif}img{width:100%;max-width:1280px;display:block;margin:auto}p{text-align:center}</style>\
</head><body><img src=\"/stream.mjpg\" alt=\"linescout overlay stream\"><p>linescout pilot overlay &middot; \
<a href=\"/snapshot.jpg\">snapshot</a> &middot; <a href=\"/stream.mjpg\">stream</a></p></body></html>\n";

fn serve(stream: TcpStream, sh: &Shared, write_timeout: Duration) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    stream.set_write_timeout(Some(write_timeout))?;
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    // Read (and ignore) the headers up to the blank line.
    let mut h = String::new();
    while reader.read_line(&mut h)? > 2 {
        h.clear();
    }
    let mut s = stream;
    let mut parts = line.split_whitespace();
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    if method != "GET" && method != "HEAD" {
        return respond(
            &mut s,
            "405 Method Not Allowed",
            "text/plain",
            b"GET only\n",
        );
    }
    let path = path.split('?').next().unwrap_or("");
    match path {
        "/" | "/index.html" => respond(
            &mut s,
            "200 OK",
            "text/html; charset=utf-8",
            INDEX.as_bytes(),
        ),
        "/snapshot.jpg" => match sh.latest.load_full() {
            Some(j) => respond(&mut s, "200 OK", "image/jpeg", &j),
            None => respond(
                &mut s,
                "503 Service Unavailable",
                "text/plain",
                b"no frame yet: the pipeline has not produced an overlay frame\n",
            ),
        },
        "/stream.mjpg" | "/stream" => stream_to(s, sh),
        _ => respond(
            &mut s,
            "404 Not Found",
            "text/plain",
            b"not found: try /, /stream.mjpg or /snapshot.jpg\n",
        ),
    }
}

fn stream_to(mut s: TcpStream, sh: &Shared) -> std::io::Result<()> {
    let (link, rx) = Link::<Arc<Vec<u8>>>::new(1, DropPolicy::DropOldest);
    // The latest frame first, so a new viewer sees something at once.
    if let Some(j) = sh.latest.load_full() {
        link.send(j);
    }
    sh.clients
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .push(Client { link });
    sh.counters.clients_total.fetch_add(1, Ordering::Relaxed);
    write!(
        s,
        "HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary={BOUNDARY}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n"
    )?;
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(j) => {
                write!(
                    s,
                    "--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n",
                    j.len()
                )?;
                s.write_all(&j)?;
                s.write_all(b"\r\n")?;
                s.flush()?;
            }
            Err(RecvTimeoutError::Timeout) => {
                if sh.stop.load(Ordering::SeqCst) {
                    return Ok(());
                }
            }
            // The server dropped this client (closing).
            Err(RecvTimeoutError::Disconnected) => return Ok(()),
        }
    }
}
