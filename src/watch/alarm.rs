//! Alarm delivery to the monitoring centre: an on-disk outbox and an HTTP/1.1 POST with timeout and retries.
//!
//! Every alarm is first written to `<out>/outbox/<id>.json` (+ `<id>.jpg`, the evidence) with a temporary
//! name renamed into place, so nothing is lost when the centre is unreachable or the process dies. A flush
//! POSTs each waiting alarm in name (= time) order; a delivered one moves to `outbox/sent/`. Plain `http://`
//! only (no TLS crate in the build: put an HTTPS-terminating proxy on the tower router if the link needs it).
//!
//! Wire format: `POST <path>` with `Content-Type: multipart/form-data`, two parts — `alarm`
//! (`application/json`, the [`AlarmRecord`]) and `evidence` (`image/jpeg`, filename `<id>.jpg`). Any 2xx
//! answer counts as delivered.

use serde::{Deserialize, Serialize};
use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum AlarmError {
    #[error("alarm outbox {path}: {source} — check the output folder is writable")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("monitoring-centre URL {url:?}: {reason}")]
    Url { url: String, reason: String },
    #[error("POST to {url}: {reason}")]
    Post { url: String, reason: String },
    #[error("outbox entry {path}: {reason}; moved aside to outbox/bad/")]
    BadEntry { path: PathBuf, reason: String },
}

/// What is sent to the monitoring centre (and kept in the outbox).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlarmRecord {
    /// Unique, sortable: `<t_us>-<site>-<seq>`.
    pub id: String,
    pub site: String,
    pub t_us: i64,
    pub frame: u64,
    pub severity: crate::journal::Severity,
    pub stage: String,
    pub text: String,
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
    pub alt_m: Option<f64>,
    /// Position in the field-calibrated ground frame (x, y, z up), metres.
    pub ground_m: Option<[f64; 3]>,
    pub finding_id: Option<String>,
    #[serde(default)]
    pub attrs: serde_json::Value,
    /// Evidence file name inside the outbox (`<id>.jpg`), when there is one.
    pub evidence: Option<String>,
}

/// A parsed `http://host[:port]/path` URL.
#[derive(Debug, Clone, PartialEq)]
pub struct HttpUrl {
    pub host: String,
    pub port: u16,
    pub path: String,
}

impl HttpUrl {
    pub fn parse(url: &str) -> Result<Self, AlarmError> {
        let bad = |reason: &str| AlarmError::Url {
            url: url.into(),
            reason: reason.into(),
        };
        let rest = url
            .strip_prefix("http://")
            .ok_or_else(|| bad("only http:// URLs are supported (see docs/fieldcal.md, watch)"))?;
        let (hostport, path) = match rest.find('/') {
            Some(i) => (&rest[..i], &rest[i..]),
            None => (rest, "/"),
        };
        let (host, port) = match hostport.rsplit_once(':') {
            Some((h, p)) => (
                h,
                p.parse::<u16>()
                    .map_err(|_| bad("the port is not a number"))?,
            ),
            None => (hostport, 80),
        };
        if host.is_empty() {
            return Err(bad("no host"));
        }
        Ok(Self {
            host: host.into(),
            port,
            path: path.into(),
        })
    }
}

/// Delivery settings.
#[derive(Debug, Clone)]
pub struct Delivery {
    pub url: String,
    pub timeout: Duration,
    /// Attempts per flush and alarm (≥ 1).
    pub attempts: u32,
    pub backoff: Duration,
}

/// One multipart POST; Ok on a 2xx status.
pub fn post_alarm(
    d: &Delivery,
    record_json: &[u8],
    jpeg: Option<(&str, &[u8])>,
) -> Result<u16, AlarmError> {
    let url = HttpUrl::parse(&d.url)?;
    let err = |reason: String| AlarmError::Post {
        url: d.url.clone(),
        reason,
    };
    let addr = (url.host.as_str(), url.port)
        .to_socket_addrs()
        .map_err(|e| err(format!("cannot resolve host: {e}")))?
        .next()
        .ok_or_else(|| err("host resolves to no address".into()))?;
    let mut s =
        TcpStream::connect_timeout(&addr, d.timeout).map_err(|e| err(format!("connect: {e}")))?;
    s.set_read_timeout(Some(d.timeout))
        .map_err(|e| err(e.to_string()))?;
    s.set_write_timeout(Some(d.timeout))
        .map_err(|e| err(e.to_string()))?;
    let boundary = "linescout-alarm-7d1f0c9a";
    let mut body = Vec::new();
    body.extend_from_slice(
        format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"alarm\"\r\nContent-Type: application/json\r\n\r\n"
        )
        .as_bytes(),
    );
    body.extend_from_slice(record_json);
    body.extend_from_slice(b"\r\n");
    if let Some((name, bytes)) = jpeg {
        body.extend_from_slice(
            format!(
                "--{boundary}\r\nContent-Disposition: form-data; name=\"evidence\"; filename=\"{name}\"\r\nContent-Type: image/jpeg\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    let head = format!(
        "POST {} HTTP/1.1\r\nHost: {}:{}\r\nUser-Agent: linescout/{}\r\nContent-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        url.path,
        url.host,
        url.port,
        env!("CARGO_PKG_VERSION"),
        body.len()
    );
    s.write_all(head.as_bytes())
        .and_then(|_| s.write_all(&body))
        .and_then(|_| s.flush())
        .map_err(|e| err(format!("send: {e}")))?;
    // Only the status line matters; read until it is complete (or the peer closes).
    let mut resp = Vec::new();
    let mut buf = [0u8; 512];
    while !resp.windows(2).any(|w| w == b"\r\n") && resp.len() < 8192 {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => resp.extend_from_slice(&buf[..n]),
            Err(e) => return Err(err(format!("no answer: {e}"))),
        }
    }
    let line = String::from_utf8_lossy(&resp);
    let status = line
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse::<u16>().ok())
        .ok_or_else(|| {
            err(format!(
                "not an HTTP answer: {:?}",
                line.lines().next().unwrap_or("")
            ))
        })?;
    if (200..300).contains(&status) {
        Ok(status)
    } else {
        Err(err(format!("the centre answered HTTP {status}")))
    }
}

/// The on-disk outbox.
pub struct Outbox {
    dir: PathBuf,
    delivery: Option<Delivery>,
}

/// Result of a flush.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FlushReport {
    pub delivered: usize,
    pub waiting: usize,
    pub last_error: Option<String>,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), AlarmError> {
    let io = |source| AlarmError::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_data().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

impl Outbox {
    /// `delivery` None: alarms are only kept (no centre configured).
    pub fn open(dir: &Path, delivery: Option<Delivery>) -> Result<Self, AlarmError> {
        for d in [dir.to_path_buf(), dir.join("sent")] {
            std::fs::create_dir_all(&d).map_err(|source| AlarmError::Io {
                path: d.clone(),
                source,
            })?;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            delivery,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Keep an alarm (and its evidence) durably; `record.evidence` is set here.
    pub fn put(
        &self,
        mut record: AlarmRecord,
        jpeg: Option<&[u8]>,
    ) -> Result<AlarmRecord, AlarmError> {
        // Never overwrite a kept or sent alarm: make the id unique within the outbox.
        let base = record.id.clone();
        let mut n = 1;
        while self.dir.join(format!("{}.json", record.id)).exists()
            || self
                .dir
                .join("sent")
                .join(format!("{}.json", record.id))
                .exists()
        {
            n += 1;
            record.id = format!("{base}-{n}");
        }
        if let Some(j) = jpeg {
            let name = format!("{}.jpg", record.id);
            write_atomic(&self.dir.join(&name), j)?;
            record.evidence = Some(name);
        }
        let json = serde_json::to_vec_pretty(&record).map_err(|e| AlarmError::Io {
            path: self.dir.clone(),
            source: std::io::Error::other(e),
        })?;
        write_atomic(&self.dir.join(format!("{}.json", record.id)), &json)?;
        Ok(record)
    }

    /// Alarms still waiting, oldest first.
    pub fn waiting(&self) -> Result<Vec<PathBuf>, AlarmError> {
        let rd = std::fs::read_dir(&self.dir).map_err(|source| AlarmError::Io {
            path: self.dir.clone(),
            source,
        })?;
        let mut v: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "json"))
            .collect();
        v.sort();
        Ok(v)
    }

    /// Try to deliver every waiting alarm; stops at the first one that cannot be delivered (the centre is
    /// down: later ones would fail too, and order is kept).
    pub fn flush(&self) -> FlushReport {
        let mut rep = FlushReport::default();
        let waiting = match self.waiting() {
            Ok(w) => w,
            Err(e) => {
                rep.last_error = Some(e.to_string());
                return rep;
            }
        };
        rep.waiting = waiting.len();
        let Some(d) = &self.delivery else {
            return rep;
        };
        for path in waiting {
            match self.deliver_one(d, &path) {
                Ok(()) => {
                    rep.delivered += 1;
                    rep.waiting -= 1;
                }
                Err(AlarmError::BadEntry { path, reason }) => {
                    tracing::error!(path = %path.display(), %reason, "unreadable outbox entry moved to outbox/bad/");
                    rep.waiting -= 1;
                }
                Err(e) => {
                    tracing::warn!(error = %e, waiting = rep.waiting, "alarm not delivered; kept in the outbox");
                    rep.last_error = Some(e.to_string());
                    break;
                }
            }
        }
        rep
    }

    fn deliver_one(&self, d: &Delivery, json_path: &Path) -> Result<(), AlarmError> {
        let io = |source| AlarmError::Io {
            path: json_path.to_path_buf(),
            source,
        };
        let json = std::fs::read(json_path).map_err(io)?;
        let record: AlarmRecord = match serde_json::from_slice(&json) {
            Ok(r) => r,
            Err(e) => {
                let bad = self.dir.join("bad");
                let _ = std::fs::create_dir_all(&bad);
                if let Some(name) = json_path.file_name() {
                    let _ = std::fs::rename(json_path, bad.join(name));
                }
                return Err(AlarmError::BadEntry {
                    path: json_path.to_path_buf(),
                    reason: e.to_string(),
                });
            }
        };
        let jpeg = match &record.evidence {
            Some(name) => Some((
                name.clone(),
                std::fs::read(self.dir.join(name)).map_err(io)?,
            )),
            None => None,
        };
        let mut last = None;
        for attempt in 0..d.attempts.max(1) {
            if attempt > 0 {
                std::thread::sleep(d.backoff * attempt);
            }
            match post_alarm(
                d,
                &json,
                jpeg.as_ref().map(|(n, b)| (n.as_str(), b.as_slice())),
            ) {
                Ok(status) => {
                    tracing::info!(id = %record.id, status, "alarm delivered to the monitoring centre");
                    let sent = self.dir.join("sent");
                    if let Some((name, _)) = &jpeg {
                        std::fs::rename(self.dir.join(name), sent.join(name)).map_err(io)?;
                    }
                    let name = json_path.file_name().unwrap_or_default();
                    std::fs::rename(json_path, sent.join(name)).map_err(io)?;
                    return Ok(());
                }
                Err(e) => last = Some(e),
            }
        }
        Err(last.unwrap_or_else(|| AlarmError::Post {
            url: d.url.clone(),
            reason: "no attempt made".into(),
        }))
    }
}
