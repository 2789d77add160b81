//! Telemetry for a live flight: the pipeline reads a running [`Node`] (the store under its short read lock
//! for poses, the arc-swapped snapshot for the rest) and watches the landed state to trigger the report.
//!
//! Landing: EXTENDED_SYS_STATE back to ON_GROUND after IN_AIR, or a disarm after having been in the air
//! (autopilots without EXTENDED_SYS_STATE); the instant is the snapshot's host time when it was seen.

use super::telemetry::{TelemetrySource, TelemetryStrip};
use crate::geo::UavPose;
use crate::telemetry::{Node, PoseError};
use mavlink::dialects::ardupilotmega::MavMessage;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

const MAV_LANDED_STATE_ON_GROUND: u8 = 1;
const MAV_LANDED_STATE_IN_AIR: u8 = 2;

pub struct LiveTelemetry {
    node: Arc<Node>,
    in_air: AtomicBool,
    /// 0 = not landed yet.
    landing_t_us: AtomicU64,
}

impl LiveTelemetry {
    pub fn new(node: Arc<Node>) -> Self {
        Self {
            node,
            in_air: AtomicBool::new(false),
            landing_t_us: AtomicU64::new(0),
        }
    }

    pub fn node(&self) -> &Arc<Node> {
        &self.node
    }

    /// Looks at the latest snapshot for the in-air → on-ground transition.
    fn watch_landing(&self) {
        if self.landing_t_us.load(Ordering::Acquire) != 0 {
            return;
        }
        let s = self.node.snapshot();
        let airborne = s.landed_state == Some(MAV_LANDED_STATE_IN_AIR)
            || (s.landed_state.is_none() && s.armed);
        if airborne {
            self.in_air.store(true, Ordering::Release);
        } else if self.in_air.load(Ordering::Acquire)
            && (s.landed_state == Some(MAV_LANDED_STATE_ON_GROUND) || !s.armed)
        {
            self.landing_t_us.store(s.host_us.max(1), Ordering::Release);
            tracing::info!(t_us = s.host_us, "landing seen in telemetry");
        }
    }
}

impl TelemetrySource for LiveTelemetry {
    fn pose_at_host_us(&self, t_us: u64) -> Result<UavPose, PoseError> {
        self.node.pose_at_host_us(t_us, 0.0)
    }

    fn strip_at(&self, t_us: u64) -> TelemetryStrip {
        self.watch_landing();
        let snap = self.node.snapshot();
        let mut s = TelemetryStrip {
            t_us,
            ..Default::default()
        };
        if let Some(p) = snap.position {
            s.lat_deg = Some(p.lat_deg);
            s.lon_deg = Some(p.lon_deg);
            s.alt_m = Some(p.alt_m);
            s.rel_alt_m = Some(p.rel_alt_m);
            s.ground_speed_mps = Some(p.vel_ned_mps[0].hypot(p.vel_ned_mps[1]));
        }
        if let Some(g) = snap.gps {
            s.gps_fix = Some(g.fix_type);
            s.satellites = Some(g.satellites);
            s.h_acc_m = g.h_acc_m;
        }
        let (battery, loss, pose) = self.node.with_store(|st| {
            let battery = match st.messages.get("BATTERY_STATUS").map(|e| &e.last) {
                Some(MavMessage::BATTERY_STATUS(b)) => {
                    let mv: f64 = b
                        .voltages
                        .iter()
                        .filter(|&&v| v != u16::MAX)
                        .map(|&v| v as f64)
                        .sum();
                    Some((mv / 1000.0, b.battery_remaining))
                }
                _ => match st.messages.get("SYS_STATUS").map(|e| &e.last) {
                    Some(MavMessage::SYS_STATUS(x)) if x.voltage_battery != u16::MAX => {
                        Some((x.voltage_battery as f64 / 1000.0, x.battery_remaining))
                    }
                    _ => None,
                },
            };
            (
                battery,
                st.health.loss_ratio(),
                st.pose_at_host_us(t_us, 0.0),
            )
        });
        if let Some((v, pct)) = battery {
            s.battery_v = Some(v);
            s.battery_pct = Some(pct);
        }
        s.link_loss = loss;
        s.set_pose(&pose);
        s
    }

    fn landing_t_us(&self) -> Option<u64> {
        self.watch_landing();
        match self.landing_t_us.load(Ordering::Acquire) {
            0 => None,
            t => Some(t),
        }
    }
}
