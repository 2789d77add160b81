//! STATUSTEXT to the ground station: alarms (severity mapped to MAV_SEVERITY) and each new finding, rate
//! limited, split into 50-byte chunks with MAVLink 2 `id`/`chunk_seq` when longer. Sent through whatever
//! owns the link ([`MavlinkOut`], normally the live [`crate::telemetry::Node`]); this sink never touches
//! the link itself.
//!
//! Rate limit: a token bucket on flight time (burst `burst`, one token per `refill_us`); critical alarms
//! bypass it (a pilot must never miss one) but the same text is not repeated within `repeat_us`. What was
//! held back is counted and announced in one line at the end.

use super::{Alarm, FindingEvent, PipelineError, Sink};
use crate::journal::Severity;
use crate::telemetry::node::statustext_messages;
use crate::telemetry::Node;
use mavlink::dialects::ardupilotmega::{MavMessage, MavSeverity};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

/// Where the texts go.
pub trait MavlinkOut: Send {
    fn send_message(&self, msg: MavMessage);
}

impl MavlinkOut for Arc<Node> {
    fn send_message(&self, msg: MavMessage) {
        // As the node's own component (the onboard computer), next to its HEARTBEAT.
        self.send(msg);
    }
}

/// A recorder (tests, dry runs).
impl MavlinkOut for crossbeam_channel::Sender<MavMessage> {
    fn send_message(&self, msg: MavMessage) {
        let _ = self.send(msg);
    }
}

pub fn mav_severity(s: Severity) -> MavSeverity {
    match s {
        Severity::Info => MavSeverity::MAV_SEVERITY_INFO,
        Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
        Severity::Critical => MavSeverity::MAV_SEVERITY_CRITICAL,
    }
}

#[derive(Debug, Clone)]
pub struct StatusTextConfig {
    pub burst: u32,
    pub refill_us: u64,
    pub repeat_us: u64,
    /// Prefix of every text (tells the pilot which component speaks).
    pub prefix: String,
}

impl Default for StatusTextConfig {
    fn default() -> Self {
        Self {
            burst: 5,
            refill_us: 2_000_000,
            repeat_us: 10_000_000,
            prefix: "LS ".into(),
        }
    }
}

pub struct StatusTextSink<O: MavlinkOut> {
    out: O,
    cfg: StatusTextConfig,
    tokens: f64,
    last_t_us: Option<u64>,
    next_id: u16,
    announced: BTreeSet<String>,
    last_sent: BTreeMap<String, u64>,
    /// Texts (not chunks) sent.
    pub sent: u64,
    /// Texts held back by the rate limit or as repeats.
    pub suppressed: u64,
}

impl<O: MavlinkOut> StatusTextSink<O> {
    pub fn new(out: O, cfg: StatusTextConfig) -> Self {
        Self {
            out,
            tokens: cfg.burst as f64,
            cfg,
            last_t_us: None,
            next_id: 1,
            announced: BTreeSet::new(),
            last_sent: BTreeMap::new(),
            sent: 0,
            suppressed: 0,
        }
    }

    fn refill(&mut self, t_us: u64) {
        if let Some(last) = self.last_t_us {
            let dt = t_us.saturating_sub(last) as f64;
            self.tokens =
                (self.tokens + dt / self.cfg.refill_us.max(1) as f64).min(self.cfg.burst as f64);
        }
        self.last_t_us = Some(self.last_t_us.map_or(t_us, |l| l.max(t_us)));
    }

    /// Sends one text unless limited; `force` bypasses the bucket (not the repeat rule).
    fn text(&mut self, t_us: u64, sev: MavSeverity, body: &str, force: bool) {
        self.refill(t_us);
        if self
            .last_sent
            .get(body)
            .is_some_and(|&t| t_us < t + self.cfg.repeat_us)
        {
            self.suppressed += 1;
            return;
        }
        if !force {
            if self.tokens < 1.0 {
                self.suppressed += 1;
                tracing::debug!("STATUSTEXT held back (rate limit): {body}");
                return;
            }
            self.tokens -= 1.0;
        }
        self.last_sent.insert(body.to_string(), t_us);
        let text = format!("{}{}", self.cfg.prefix, body);
        let id = self.next_id;
        // id 0 means "not chunked"; keep ids 1..=65535.
        self.next_id = self.next_id.checked_add(1).unwrap_or(1);
        for m in statustext_messages(sev, &text, id) {
            self.out.send_message(m);
        }
        self.sent += 1;
    }
}

impl<O: MavlinkOut> Sink for StatusTextSink<O> {
    fn name(&self) -> &'static str {
        "statustext"
    }
    fn on_alarm(&mut self, a: &Alarm) -> Result<(), PipelineError> {
        let force = a.severity == Severity::Critical;
        self.text(a.t_us, mav_severity(a.severity), &a.text, force);
        Ok(())
    }
    fn on_finding(&mut self, f: &FindingEvent) -> Result<(), PipelineError> {
        // One text per finding, at its first sighting; later sightings only refine it (journal, overlay).
        if !self.announced.insert(f.finding_id.clone()) {
            return Ok(());
        }
        let s = &f.sighting;
        let body = format!(
            "new {} {:.6} {:.6} {:.0}m +-{:.1}m",
            f.finding_id, s.lat_deg, s.lon_deg, s.alt_m, s.sigma_h_m
        );
        self.text(
            s.t_us.max(0) as u64,
            MavSeverity::MAV_SEVERITY_NOTICE,
            &body,
            false,
        );
        Ok(())
    }
    fn on_landing(&mut self, t_us: u64) -> Result<(), PipelineError> {
        let body = format!(
            "landed: {} findings, report written on board",
            self.announced.len()
        );
        self.text(t_us, MavSeverity::MAV_SEVERITY_INFO, &body, true);
        Ok(())
    }
    fn finish(&mut self, reason: &str, t_us: u64) -> Result<(), PipelineError> {
        let mut body = format!("{reason}: {} findings", self.announced.len());
        if self.suppressed > 0 {
            body.push_str(&format!(", {} texts held back", self.suppressed));
        }
        self.text(t_us, MavSeverity::MAV_SEVERITY_INFO, &body, true);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn alarm(t_us: u64, severity: Severity, text: &str) -> Alarm {
        Alarm {
            t_us,
            severity,
            text: text.into(),
        }
    }

    fn texts(rx: &crossbeam_channel::Receiver<MavMessage>) -> Vec<(MavSeverity, String, u16, u8)> {
        rx.try_iter()
            .filter_map(|m| match m {
                MavMessage::STATUSTEXT(s) => Some((
                    s.severity,
                    String::from_utf8_lossy(s.text.as_ref())
                        .trim_end_matches('\0')
                        .to_string(),
                    s.id,
                    s.chunk_seq,
                )),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn severity_chunks_and_rate_limit() {
        let (tx, rx) = crossbeam_channel::unbounded();
        let mut s = StatusTextSink::new(tx, StatusTextConfig::default());
        let long = "GPS fix lost for 5 s: positions withheld until the fix is back (h_acc 12 m)";
        s.on_alarm(&alarm(0, Severity::Warning, long)).unwrap();
        let t = texts(&rx);
        assert_eq!(t.len(), 2, "{t:?}");
        assert_eq!(t[0].0, MavSeverity::MAV_SEVERITY_WARNING);
        assert!(
            t[0].2 != 0 && t[0].2 == t[1].2,
            "chunks share a non-zero id"
        );
        assert_eq!((t[0].3, t[1].3), (0, 1));
        assert_eq!(format!("{}{}", t[0].1, t[1].1), format!("LS {long}"));
        // A burst of distinct warnings at the same instant: 4 more tokens, then held back.
        for i in 0..10 {
            s.on_alarm(&alarm(1, Severity::Warning, &format!("w{i}")))
                .unwrap();
        }
        assert_eq!(texts(&rx).len(), 4);
        assert_eq!(s.suppressed, 6);
        // Critical bypasses the bucket, but not the repeat rule.
        s.on_alarm(&alarm(2, Severity::Critical, "battery critical"))
            .unwrap();
        s.on_alarm(&alarm(3, Severity::Critical, "battery critical"))
            .unwrap();
        let t = texts(&rx);
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].0, MavSeverity::MAV_SEVERITY_CRITICAL);
        // Tokens come back with flight time: 2 s later one more warning passes.
        s.on_alarm(&alarm(2_000_002, Severity::Warning, "later"))
            .unwrap();
        assert_eq!(texts(&rx).len(), 1);
        s.finish("stopped", 3_000_000).unwrap();
        let t = texts(&rx);
        assert!(t[0].1.contains("texts held back"), "{t:?}");
    }
}
