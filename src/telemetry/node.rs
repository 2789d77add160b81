//! A live MAVLink component: one thread reads the link, records a tlog, feeds the [`Store`] and publishes
//! a [`Snapshot`] that real-time readers load without locking (`arc-swap`); the same thread sends our
//! HEARTBEAT (onboard controller) once a second and any queued STATUSTEXT. Other components living on the
//! same link (the video module's camera component) send through [`Node::send_as`] and read the frames they
//! care about through [`Node::subscribe`], so one process owns the link.

use super::frame::{self, Decoder};
use super::link::{self, Address};
use super::store::{LinkHealth, PoseError, Snapshot, Store, StoreConfig};
use super::tlog::TlogWriter;
use super::{host_now_us, TelemetryError};
use crate::geo::UavPose;
use arc_swap::ArcSwap;
use crossbeam_channel::{Receiver, Sender};
use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavMessage, MavModeFlag, MavSeverity, MavState, MavType, HEARTBEAT_DATA,
    STATUSTEXT_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// STATUSTEXTs kept while no peer is reachable.
const MAX_PENDING_TEXTS: usize = 64;

/// MAV_COMP_ID_ONBOARD_COMPUTER.
pub const COMP_ID_ONBOARD_COMPUTER: u8 = 191;

#[derive(Debug, Clone)]
pub struct NodeConfig {
    pub address: Address,
    pub store: StoreConfig,
    /// Record everything received to this tlog.
    pub record: Option<PathBuf>,
    /// Our system id (normally the vehicle's) and component id.
    pub sys_id: u8,
    pub comp_id: u8,
    pub heartbeat_period: Duration,
}

impl NodeConfig {
    pub fn new(address: Address) -> Self {
        Self {
            address,
            store: StoreConfig::default(),
            record: None,
            sys_id: 1,
            comp_id: COMP_ID_ONBOARD_COMPUTER,
            heartbeat_period: Duration::from_secs(1),
        }
    }
}

/// What a node did, returned when it stops.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeReport {
    pub health: LinkHealth,
    pub messages: std::collections::BTreeMap<String, u64>,
    pub recorded: u64,
    pub heartbeats_sent: u64,
    pub statustexts_sent: u64,
    /// Set if the reader thread stopped on an error.
    pub error: Option<String>,
}

/// Frames a subscriber wants (by message id) and where they go.
type Subscribers = std::sync::Mutex<Vec<(Vec<u32>, Sender<frame::Frame>)>>;

struct Shared {
    snapshot: ArcSwap<Snapshot>,
    store: RwLock<Store>,
    subscribers: Subscribers,
}

/// Frames kept per subscriber before new ones are dropped (the reader thread never waits on one).
const SUBSCRIBER_QUEUE: usize = 64;

pub struct Node {
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
    /// (component id to send as — `None`: the node's own — and the message).
    out: Sender<(Option<u8>, MavMessage)>,
    thread: Option<JoinHandle<NodeReport>>,
}

impl Node {
    /// Opens the link (and the tlog) and starts the reader thread.
    pub fn start(cfg: NodeConfig) -> Result<Self, TelemetryError> {
        let link = link::open(&cfg.address)?;
        let rec = cfg.record.as_deref().map(TlogWriter::create).transpose()?;
        let shared = Arc::new(Shared {
            snapshot: ArcSwap::from_pointee(Snapshot::default()),
            store: RwLock::new(Store::new(cfg.store)),
            subscribers: Default::default(),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = crossbeam_channel::unbounded();
        let th = {
            let (shared, stop) = (shared.clone(), stop.clone());
            std::thread::Builder::new()
                .name("mavlink-rx".into())
                .spawn(move || run(cfg, link, rec, shared, stop, rx))
                .map_err(|e| TelemetryError::Invalid(format!("cannot start thread: {e}")))?
        };
        Ok(Self {
            shared,
            stop,
            out: tx,
            thread: Some(th),
        })
    }

    /// The latest state, without taking a lock.
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.shared.snapshot.load_full()
    }

    /// Runs `f` on the store under a short read lock (pose history queries).
    pub fn with_store<R>(&self, f: impl FnOnce(&Store) -> R) -> R {
        let g = self
            .shared
            .store
            .read()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        f(&g)
    }

    pub fn pose_at_host_us(&self, host_us: u64, time_sigma_us: f64) -> Result<UavPose, PoseError> {
        self.with_store(|s| s.pose_at_host_us(host_us, time_sigma_us))
    }

    /// Queues a STATUSTEXT (split into 50-byte chunks with MAVLink 2 chunk ids when longer).
    pub fn send_statustext(&self, severity: MavSeverity, text: &str) {
        for m in statustext_messages(severity, text, rand_id()) {
            let _ = self.out.send((None, m));
        }
    }

    /// Queues a message sent as the node's own component.
    pub fn send(&self, msg: MavMessage) {
        let _ = self.out.send((None, msg));
    }

    /// Queues a message sent as another component of our system (e.g. MAV_COMP_ID_CAMERA), with that
    /// component's own sequence numbers.
    pub fn send_as(&self, comp_id: u8, msg: MavMessage) {
        let _ = self.out.send((Some(comp_id), msg));
    }

    /// Every received frame whose message id is in `msg_ids` (all when empty). The queue is bounded:
    /// a subscriber that does not keep up loses frames, the reader thread never waits for it.
    pub fn subscribe(&self, msg_ids: &[u32]) -> Receiver<frame::Frame> {
        let (tx, rx) = crossbeam_channel::bounded(SUBSCRIBER_QUEUE);
        self.shared
            .subscribers
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .push((msg_ids.to_vec(), tx));
        rx
    }

    pub fn stop(mut self) -> NodeReport {
        self.stop.store(true, Ordering::SeqCst);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_else(|| NodeReport {
                health: LinkHealth::default(),
                messages: Default::default(),
                recorded: 0,
                heartbeats_sent: 0,
                statustexts_sent: 0,
                error: Some("reader thread panicked".into()),
            })
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn rand_id() -> u16 {
    (host_now_us() % 65_535) as u16 + 1
}

/// STATUSTEXT frames for a text of any length.
pub fn statustext_messages(severity: MavSeverity, text: &str, id: u16) -> Vec<MavMessage> {
    let bytes = text.as_bytes();
    if bytes.len() <= 50 {
        return vec![MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: text.into(),
            id: 0,
            chunk_seq: 0,
        })];
    }
    bytes
        .chunks(50)
        .enumerate()
        .map(|(i, c)| {
            let mut a = [0u8; 50];
            a[..c.len()].copy_from_slice(c);
            MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity,
                text: a.into(),
                id,
                chunk_seq: i as u8,
            })
        })
        .collect()
}

pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        // Bitflags default to their first flag (ARMED): say "nothing" explicitly.
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn run(
    cfg: NodeConfig,
    mut link: Box<dyn link::Link>,
    mut rec: Option<TlogWriter>,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
    out: Receiver<(Option<u8>, MavMessage)>,
) -> NodeReport {
    let mut dec = Decoder::new();
    let mut buf = vec![0u8; 4096];
    // MAVLink sequence numbers count per sending component (receivers measure loss with them).
    let mut seqs: std::collections::HashMap<u8, u8> = Default::default();
    let mut last_hb: Option<Instant> = None;
    let mut last_pub = Instant::now();
    let (mut hb_sent, mut st_sent) = (0u64, 0u64);
    let mut error = None;
    let mut recorded = 0u64;
    let mut pending: std::collections::VecDeque<(Option<u8>, MavMessage)> = Default::default();
    let send = |link: &mut Box<dyn link::Link>,
                comp: Option<u8>,
                m: &MavMessage,
                seqs: &mut std::collections::HashMap<u8, u8>|
     -> bool {
        let comp = comp.unwrap_or(cfg.comp_id);
        let seq = seqs.entry(comp).or_insert(0);
        let h = MavHeader {
            system_id: cfg.sys_id as u32,
            component_id: comp,
            sequence: *seq,
        };
        *seq = seq.wrapping_add(1);
        match link.write(&frame::encode(MavlinkVersion::V2, h, m)) {
            Ok(sent) => sent,
            Err(e) => {
                tracing::warn!("telemetry send failed: {e}");
                false
            }
        }
    };
    while !stop.load(Ordering::SeqCst) {
        if last_hb.is_none_or(|t| t.elapsed() >= cfg.heartbeat_period)
            && send(&mut link, None, &heartbeat(), &mut seqs)
        {
            hb_sent += 1;
            last_hb = Some(Instant::now());
        } else if last_hb.is_none() {
            // Nobody to send to yet (UDP-in before the first packet): try again next loop.
        }
        // Texts queued before anyone is listening (UDP-in with no peer yet) wait, bounded, instead of
        // being lost: alarms matter most right when a link comes up.
        while let Ok(m) = out.try_recv() {
            if pending.len() >= MAX_PENDING_TEXTS {
                pending.pop_front();
                tracing::warn!("outgoing MAVLink queue full: oldest message dropped");
            }
            pending.push_back(m);
        }
        while let Some((comp, m)) = pending.front() {
            if !send(&mut link, *comp, m, &mut seqs) {
                // A heartbeat nobody heard is stale by the next one: never keep it waiting.
                if matches!(m, MavMessage::HEARTBEAT(_)) {
                    pending.pop_front();
                    continue;
                }
                break;
            }
            if matches!(m, MavMessage::STATUSTEXT(_)) {
                st_sent += 1;
            }
            pending.pop_front();
        }
        let n = match link.read(&mut buf, Duration::from_millis(20)) {
            Ok(n) => n,
            Err(e) => {
                tracing::error!("telemetry link {} failed: {e}", cfg.address);
                error = Some(format!("link {}: {e}", cfg.address));
                break;
            }
        };
        let mut got = false;
        if n > 0 {
            let host_us = host_now_us();
            dec.push(&buf[..n]);
            let mut frames = Vec::new();
            while let Some(f) = dec.next_frame() {
                frames.push(f);
            }
            if let Some(r) = rec.as_mut() {
                for f in &frames {
                    if let Err(e) = r.write(host_us, &f.raw) {
                        tracing::error!("tlog recording stopped: {e}");
                        rec = None;
                        break;
                    }
                    recorded += 1;
                }
            }
            let mut st = shared
                .store
                .write()
                .unwrap_or_else(|poisoned| poisoned.into_inner());
            for f in &frames {
                st.ingest(host_us, f);
            }
            st.health.decoder = dec.stats;
            drop(st);
            let mut subs = shared
                .subscribers
                .lock()
                .unwrap_or_else(|poisoned| poisoned.into_inner());
            // A subscriber whose receiver is gone is forgotten; a full one loses this frame.
            subs.retain(|(ids, tx)| {
                frames
                    .iter()
                    .filter(|f| ids.is_empty() || ids.contains(&f.msg_id))
                    .all(|f| {
                        !matches!(
                            tx.try_send(f.clone()),
                            Err(crossbeam_channel::TrySendError::Disconnected(_))
                        )
                    })
            });
            got = !frames.is_empty();
        }
        if got || last_pub.elapsed() > Duration::from_millis(100) {
            let snap = shared
                .store
                .read()
                .unwrap_or_else(|poisoned| poisoned.into_inner())
                .snapshot(host_now_us());
            shared.snapshot.store(Arc::new(snap));
            last_pub = Instant::now();
        }
    }
    if let Some(mut r) = rec {
        let _ = r.flush();
    }
    let st = shared
        .store
        .read()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    NodeReport {
        health: st.health.clone(),
        messages: st
            .messages
            .iter()
            .map(|(k, v)| (k.to_string(), v.count))
            .collect(),
        recorded,
        heartbeats_sent: hb_sent,
        statustexts_sent: st_sent,
        error,
    }
}
