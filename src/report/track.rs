//! What the report takes from the flight's telemetry log: the flown track, GPS fix and h_acc over time,
//! vehicle and autopilot identity, and the log summary (flight time, distance, link loss).

use crate::telemetry::info::{summarize, LogSummary};
use crate::telemetry::tlog::read_tlog;
use crate::telemetry::TelemetryError;
use mavlink::dialects::ardupilotmega::{MavAutopilot, MavMessage, MavType};
use std::path::Path;

/// One track point (autopilot GLOBAL_POSITION_INT).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TrackPoint {
    pub t_us: u64,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
}

/// One GPS_RAW_INT sample.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GpsPoint {
    pub t_us: u64,
    pub fix_type: u8,
    pub satellites: u8,
    pub h_acc_m: Option<f64>,
}

#[derive(Debug, Clone)]
pub struct FlightTrack {
    pub points: Vec<TrackPoint>,
    pub gps: Vec<GpsPoint>,
    pub vehicle: Option<String>,
    pub autopilot: Option<String>,
    pub summary: LogSummary,
}

/// Points closer than this to the last kept one are dropped (the map needs shape, not 10 Hz).
const MIN_STEP_M: f64 = 0.5;

fn enum_words(debug: &str, prefix: &str) -> String {
    debug
        .strip_prefix(prefix)
        .unwrap_or(debug)
        .replace('_', " ")
        .to_lowercase()
}

fn autopilot_name(a: MavAutopilot) -> String {
    match a {
        MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => "ArduPilot".into(),
        MavAutopilot::MAV_AUTOPILOT_PX4 => "PX4".into(),
        other => enum_words(&format!("{other:?}"), "MAV_AUTOPILOT_"),
    }
}

impl FlightTrack {
    pub fn read(tlog: &Path) -> Result<Self, TelemetryError> {
        let summary = summarize(tlog)?;
        let (records, _) = read_tlog(tlog)?;
        let mut autopilot_sys: Option<u8> = None;
        let (mut vehicle, mut autopilot, mut version) = (None, None, None::<String>);
        let mut points: Vec<TrackPoint> = Vec::new();
        let mut gps = Vec::new();
        for r in &records {
            match &r.frame.msg {
                MavMessage::HEARTBEAT(h)
                    if h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
                        && !matches!(
                            h.mavtype,
                            MavType::MAV_TYPE_GCS
                                | MavType::MAV_TYPE_ONBOARD_CONTROLLER
                                | MavType::MAV_TYPE_GIMBAL
                                | MavType::MAV_TYPE_CAMERA
                                | MavType::MAV_TYPE_ADSB
                        )
                        && autopilot_sys.is_none() =>
                {
                    autopilot_sys = Some(r.frame.sys_id);
                    vehicle = Some(format!(
                        "{} (MAVLink system {})",
                        enum_words(&format!("{:?}", h.mavtype), "MAV_TYPE_"),
                        r.frame.sys_id
                    ));
                    autopilot = Some(autopilot_name(h.autopilot));
                }
                MavMessage::AUTOPILOT_VERSION(v) if version.is_none() => {
                    let s = v.flight_sw_version;
                    version = Some(format!(
                        "{}.{}.{}",
                        s >> 24,
                        (s >> 16) & 0xff,
                        (s >> 8) & 0xff
                    ));
                }
                MavMessage::GLOBAL_POSITION_INT(p)
                    if autopilot_sys.is_none_or(|s| s == r.frame.sys_id)
                        && (p.lat != 0 || p.lon != 0) =>
                {
                    let tp = TrackPoint {
                        t_us: r.t_us,
                        lat_deg: p.lat as f64 * 1e-7,
                        lon_deg: p.lon as f64 * 1e-7,
                        alt_m: p.alt as f64 / 1e3,
                    };
                    let far = points.last().is_none_or(|l| {
                        let (mlat, mlon) = crate::journal::metres_per_degree(l.lat_deg);
                        ((tp.lat_deg - l.lat_deg) * mlat).hypot((tp.lon_deg - l.lon_deg) * mlon)
                            >= MIN_STEP_M
                    });
                    if far {
                        points.push(tp);
                    }
                }
                MavMessage::GPS_RAW_INT(g) => gps.push(GpsPoint {
                    t_us: r.t_us,
                    fix_type: g.fix_type as u8,
                    satellites: g.satellites_visible,
                    h_acc_m: (g.h_acc > 0).then(|| g.h_acc as f64 / 1e3),
                }),
                _ => {}
            }
        }
        if let (Some(a), Some(v)) = (&mut autopilot, &version) {
            *a = format!("{a} {v}");
        }
        Ok(Self {
            points,
            gps,
            vehicle,
            autopilot,
            summary,
        })
    }
}
