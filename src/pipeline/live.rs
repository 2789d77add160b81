//! Live telemetry for the frame path: a running `telemetry::Node` (MAVLink over UDP/serial/TCP) behind
//! [`TelemetrySource`]. The node's reader thread feeds the store; the frame path reads it under the node's
//! short read lock (pose history) and its lock-free snapshot (link state). A watcher thread notes the
//! landing (EXTENDED_SYS_STATE ON_GROUND after IN_AIR) as it happens.
//!
//! Owns only the adaptation; MAVLink parsing, time sync and pose interpolation stay in `telemetry`.

use super::telemetry::{TelemetrySource, TelemetryStrip};
use crate::geo::UavPose;
use crate::telemetry::node::NodeReport;
use crate::telemetry::{host_now_us, Node, PoseError, Store};
use mavlink::dialects::ardupilotmega::MavMessage;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const ON_GROUND: u8 = 1;
const IN_AIR: u8 = 2;

pub struct LiveTelemetry {
    node: Arc<Node>,
    /// Host µs of the landing, 0 = none yet.
    landing_us: Arc<AtomicU64>,
    watcher_stop: Arc<AtomicBool>,
    watcher: Option<JoinHandle<()>>,
    /// How long a pose query waits for the telemetry that brackets the frame's instant.
    pub max_wait: Duration,
}

impl LiveTelemetry {
    pub fn new(node: Node) -> Self {
        let node = Arc::new(node);
        let landing_us = Arc::new(AtomicU64::new(0));
        let watcher_stop = Arc::new(AtomicBool::new(false));
        let watcher = {
            // A weak handle: the watcher never keeps the node (and its socket) alive on its own.
            let (node, landing_us, stop) = (
                Arc::downgrade(&node),
                landing_us.clone(),
                watcher_stop.clone(),
            );
            std::thread::Builder::new()
                .name("landing-watch".into())
                .spawn(move || {
                    let mut was_in_air = false;
                    while !stop.load(Ordering::Acquire) && landing_us.load(Ordering::Acquire) == 0 {
                        let Some(node) = node.upgrade() else { break };
                        let (state, at) = node.with_store(|s| {
                            (
                                s.landed_state,
                                s.messages.get("EXTENDED_SYS_STATE").map(|m| m.last_host_us),
                            )
                        });
                        match state {
                            Some(IN_AIR) => was_in_air = true,
                            Some(ON_GROUND) if was_in_air => {
                                let t = at.unwrap_or_else(host_now_us).max(1);
                                tracing::info!(t_us = t, "landing seen on the live link");
                                landing_us.store(t, Ordering::Release);
                            }
                            _ => {}
                        }
                        drop(node);
                        std::thread::sleep(Duration::from_millis(20));
                    }
                })
                .ok()
        };
        if watcher.is_none() {
            tracing::warn!(
                "cannot start the landing watcher: the report is written at the end instead"
            );
        }
        Self {
            node,
            landing_us,
            watcher_stop,
            watcher,
            max_wait: Duration::from_secs(2),
        }
    }

    pub fn node(&self) -> &Node {
        &self.node
    }

    /// Stop the watcher and the node; the node's counters (messages, loss, heartbeats sent).
    /// `None` if the node is still shared (a pipeline still running).
    pub fn finish(self) -> Option<NodeReport> {
        let LiveTelemetry {
            node,
            watcher_stop,
            watcher,
            ..
        } = self;
        watcher_stop.store(true, Ordering::Release);
        if let Some(w) = watcher {
            let _ = w.join();
        }
        Arc::try_unwrap(node).ok().map(Node::stop)
    }

    /// Wait (bounded) until the store holds position and attitude at or after `t_us`, so the pose is
    /// interpolated rather than extrapolated. Returns at once when the link has gone quiet.
    fn wait_covered(&self, t_us: u64) {
        let t0 = Instant::now();
        while t0.elapsed() < self.max_wait {
            let snap = self.node.snapshot();
            if snap
                .last_rx_host_us
                .is_none_or(|r| host_now_us().saturating_sub(r) > 3_000_000)
            {
                return;
            }
            let covered = self.node.with_store(|s| {
                s.boot_from_host(t_us).is_some_and(|b| {
                    s.positions.back().is_some_and(|p| p.boot_us >= b)
                        && s.attitudes.back().is_some_and(|a| a.boot_us >= b)
                })
            });
            if covered {
                return;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// The pilot's strip from a store (shared with nothing else: the replay builds it from slices).
pub fn strip_from_store(s: &Store, t_us: u64, pose: &Result<UavPose, PoseError>) -> TelemetryStrip {
    let mut st = TelemetryStrip {
        t_us,
        ..Default::default()
    };
    if let Some(boot) = s.boot_from_host(t_us) {
        let i = s.positions.partition_point(|p| p.boot_us <= boot);
        if let Some(p) = i.checked_sub(1).and_then(|i| s.positions.get(i)) {
            st.lat_deg = Some(p.lat_deg);
            st.lon_deg = Some(p.lon_deg);
            st.alt_m = Some(p.alt_m);
            st.rel_alt_m = Some(p.rel_alt_m);
            st.ground_speed_mps = Some(p.vel_ned_mps[0].hypot(p.vel_ned_mps[1]));
        }
    }
    let i = s.gps.partition_point(|g| g.host_us <= t_us);
    if let Some(g) = i.checked_sub(1).and_then(|i| s.gps.get(i)) {
        st.gps_fix = Some(g.fix_type);
        st.satellites = Some(g.satellites);
        st.h_acc_m = g.h_acc_m;
    }
    if let Some(MavMessage::BATTERY_STATUS(b)) = s.messages.get("BATTERY_STATUS").map(|m| &m.last) {
        let mv: f64 = b
            .voltages
            .iter()
            .filter(|&&v| v != u16::MAX)
            .map(|&v| v as f64)
            .sum();
        st.battery_v = Some(mv / 1000.0);
        st.battery_pct = Some(b.battery_remaining);
    }
    st.link_loss = s.health.loss_ratio();
    st.set_pose(pose);
    st
}

impl TelemetrySource for LiveTelemetry {
    fn pose_at_host_us(&self, t_us: u64) -> Result<UavPose, PoseError> {
        self.wait_covered(t_us);
        self.node.pose_at_host_us(t_us, 0.0)
    }

    fn strip_at(&self, t_us: u64) -> TelemetryStrip {
        self.wait_covered(t_us);
        self.node.with_store(|s| {
            let pose = s.pose_at_host_us(t_us, 0.0);
            strip_from_store(s, t_us, &pose)
        })
    }

    fn landing_t_us(&self) -> Option<u64> {
        match self.landing_us.load(Ordering::Acquire) {
            0 => None,
            t => Some(t),
        }
    }

    fn landing_has_happened(&self) -> bool {
        self.landing_t_us().is_some()
    }
}
