//! The MAVLink camera protocol, the part QGroundControl needs to find the video: a camera component
//! (MAV_COMP_ID_CAMERA, HEARTBEAT with MAV_TYPE_CAMERA at 1 Hz) on the vehicle link that answers
//! MAV_CMD_REQUEST_MESSAGE for CAMERA_INFORMATION (259), VIDEO_STREAM_INFORMATION (269) and
//! VIDEO_STREAM_STATUS (270), and the legacy MAV_CMD_REQUEST_CAMERA_INFORMATION /
//! MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION / MAV_CMD_REQUEST_VIDEO_STREAM_STATUS, each with a
//! COMMAND_ACK first (as mavlink-camera-manager does). Other commands addressed to the camera get
//! MAV_RESULT_UNSUPPORTED; broadcasts it has nothing to say to are left to the other components.

use super::{spawn, VideoError};
use crate::telemetry::frame::Frame;
use crate::telemetry::Node;
use mavlink::dialects::ardupilotmega::{
    CameraCapFlags, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavState, MavType,
    VideoStreamEncoding, VideoStreamStatusFlags, VideoStreamType, CAMERA_INFORMATION_DATA,
    COMMAND_ACK_DATA, HEARTBEAT_DATA, VIDEO_STREAM_INFORMATION_DATA, VIDEO_STREAM_STATUS_DATA,
};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// MAV_COMP_ID_CAMERA.
pub const COMP_ID_CAMERA: u8 = 100;
const MSG_COMMAND_INT: u32 = 75;
const MSG_COMMAND_LONG: u32 = 76;
const MSG_CAMERA_INFORMATION: u32 = 259;
const MSG_CAMERA_SETTINGS: u32 = 260;
const MSG_VIDEO_STREAM_INFORMATION: u32 = 269;
const MSG_VIDEO_STREAM_STATUS: u32 = 270;

/// What the camera component says about the stream.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StreamInfo {
    /// Our system id (the vehicle's).
    pub sys_id: u8,
    pub name: String,
    /// Where the GCS should listen, e.g. `udp://0.0.0.0:5600`.
    pub uri: String,
    pub width: u16,
    pub height: u16,
    pub fps: f32,
    pub bitrate_bps: u32,
    /// Horizontal field of view of the left camera, degrees.
    pub hfov_deg: u16,
    pub vendor: String,
    pub model: String,
}

impl StreamInfo {
    pub fn new(sys_id: u8, uri: String) -> Self {
        Self {
            sys_id,
            name: "linescout overlay".into(),
            uri,
            width: crate::overlay::WIDTH as u16,
            height: crate::overlay::HEIGHT as u16,
            fps: 10.0,
            bitrate_bps: 2_000_000,
            hfov_deg: 0,
            vendor: "linescout".into(),
            model: "stereo inspection overlay".into(),
        }
    }
}

pub fn camera_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_CAMERA,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        // Bitflags default to their first flag (ARMED): say "nothing" explicitly.
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn fixed<const N: usize>(s: &str) -> [u8; N] {
    let mut a = [0u8; N];
    let b = s.as_bytes();
    let n = b.len().min(N);
    a[..n].copy_from_slice(&b[..n]);
    a
}

fn camera_information(info: &StreamInfo, boot: Instant) -> MavMessage {
    MavMessage::CAMERA_INFORMATION(CAMERA_INFORMATION_DATA {
        time_boot_ms: boot.elapsed().as_millis() as u32,
        firmware_version: 0,
        focal_length: 0.0,
        sensor_size_h: 0.0,
        sensor_size_v: 0.0,
        flags: CameraCapFlags::CAMERA_CAP_FLAGS_CAPTURE_VIDEO
            | CameraCapFlags::CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM,
        resolution_h: info.width,
        resolution_v: info.height,
        cam_definition_version: 0,
        vendor_name: fixed(&info.vendor),
        model_name: fixed(&info.model),
        lens_id: 0,
        cam_definition_uri: "".into(),
        gimbal_device_id: 0,
        camera_device_id: 0,
    })
}

fn video_stream_information(info: &StreamInfo) -> MavMessage {
    MavMessage::VIDEO_STREAM_INFORMATION(VIDEO_STREAM_INFORMATION_DATA {
        framerate: info.fps,
        bitrate: info.bitrate_bps,
        flags: VideoStreamStatusFlags::VIDEO_STREAM_STATUS_FLAGS_RUNNING,
        resolution_h: info.width,
        resolution_v: info.height,
        rotation: 0,
        hfov: info.hfov_deg,
        stream_id: 1,
        count: 1,
        mavtype: VideoStreamType::VIDEO_STREAM_TYPE_RTPUDP,
        name: info.name.as_str().into(),
        uri: info.uri.as_str().into(),
        encoding: VideoStreamEncoding::VIDEO_STREAM_ENCODING_H264,
        camera_device_id: 0,
    })
}

fn video_stream_status(info: &StreamInfo) -> MavMessage {
    MavMessage::VIDEO_STREAM_STATUS(VIDEO_STREAM_STATUS_DATA {
        framerate: info.fps,
        bitrate: info.bitrate_bps,
        flags: VideoStreamStatusFlags::VIDEO_STREAM_STATUS_FLAGS_RUNNING,
        resolution_h: info.width,
        resolution_v: info.height,
        rotation: 0,
        hfov: info.hfov_deg,
        stream_id: 1,
        camera_device_id: 0,
    })
}

fn ack(cmd: MavCmd, result: MavResult, to_sys: u8, to_comp: u8) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command: cmd,
        result,
        progress: 0,
        result_param2: 0,
        target_system: to_sys,
        target_component: to_comp,
    })
}

#[allow(deprecated)] // the legacy MAV_CMD_REQUEST_* commands are what older GCSs send
/// The replies to one received frame (empty when it is not for the camera). Pure: tested directly.
pub fn answer(info: &StreamInfo, f: &Frame, boot: Instant) -> Vec<MavMessage> {
    // COMMAND_INT carries the same request in its first two params.
    let (cmd, p1, p2, ts, tc) = match &f.msg {
        MavMessage::COMMAND_LONG(c) => (
            c.command,
            c.param1,
            c.param2,
            c.target_system,
            c.target_component,
        ),
        MavMessage::COMMAND_INT(c) => (
            c.command,
            c.param1,
            c.param2,
            c.target_system,
            c.target_component,
        ),
        _ => return Vec::new(),
    };
    if !f.decoded || (ts != info.sys_id && ts != 0) || (tc != COMP_ID_CAMERA && tc != 0) {
        return Vec::new();
    }
    let addressed = tc == COMP_ID_CAMERA;
    let reply = |msg: Option<MavMessage>| -> Vec<MavMessage> {
        match msg {
            Some(m) => vec![
                ack(cmd, MavResult::MAV_RESULT_ACCEPTED, f.sys_id, f.comp_id),
                m,
            ],
            None if addressed => vec![ack(
                cmd,
                MavResult::MAV_RESULT_UNSUPPORTED,
                f.sys_id,
                f.comp_id,
            )],
            None => Vec::new(),
        }
    };
    // Stream id 0 = all streams; we have one, id 1.
    let stream_ok = |id: f32| id == 0.0 || id == 1.0;
    match cmd {
        MavCmd::MAV_CMD_REQUEST_MESSAGE => match p1 as u32 {
            MSG_CAMERA_INFORMATION => reply(Some(camera_information(info, boot))),
            MSG_VIDEO_STREAM_INFORMATION if stream_ok(p2) => {
                reply(Some(video_stream_information(info)))
            }
            MSG_VIDEO_STREAM_STATUS if stream_ok(p2) => reply(Some(video_stream_status(info))),
            // A camera-addressed request for something we do not have (CAMERA_SETTINGS, STORAGE…).
            MSG_CAMERA_SETTINGS => reply(None),
            _ => reply(None),
        },
        MavCmd::MAV_CMD_REQUEST_CAMERA_INFORMATION if p1 != 0.0 => {
            reply(Some(camera_information(info, boot)))
        }
        MavCmd::MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION if stream_ok(p1) => {
            reply(Some(video_stream_information(info)))
        }
        MavCmd::MAV_CMD_REQUEST_VIDEO_STREAM_STATUS if stream_ok(p1) => {
            reply(Some(video_stream_status(info)))
        }
        _ => reply(None),
    }
}

/// The running camera component: a thread that sends its heartbeat and answers requests through the
/// node that owns the link.
pub struct CameraComponent {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    answered: Arc<AtomicU64>,
}

impl CameraComponent {
    pub fn start(node: Arc<Node>, info: StreamInfo) -> Result<Self, VideoError> {
        let rx = node.subscribe(&[MSG_COMMAND_LONG, MSG_COMMAND_INT]);
        let stop = Arc::new(AtomicBool::new(false));
        let answered = Arc::new(AtomicU64::new(0));
        let thread = {
            let (stop, answered) = (stop.clone(), answered.clone());
            spawn("camera", move || {
                let boot = Instant::now();
                let mut last_hb: Option<Instant> = None;
                tracing::info!(uri = %info.uri, "MAVLink camera component {COMP_ID_CAMERA} up");
                while !stop.load(Ordering::SeqCst) {
                    if last_hb.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                        node.send_as(COMP_ID_CAMERA, camera_heartbeat());
                        last_hb = Some(Instant::now());
                    }
                    match rx.recv_timeout(Duration::from_millis(100)) {
                        Ok(f) => {
                            let replies = answer(&info, &f, boot);
                            if !replies.is_empty() {
                                answered.fetch_add(1, Ordering::Relaxed);
                                tracing::debug!(
                                    from_sys = f.sys_id,
                                    from_comp = f.comp_id,
                                    n = replies.len(),
                                    "camera request answered"
                                );
                            }
                            for m in replies {
                                node.send_as(COMP_ID_CAMERA, m);
                            }
                        }
                        Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
                        Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
                    }
                }
            })?
        };
        Ok(Self {
            stop,
            thread: Some(thread),
            answered,
        })
    }

    /// Requests answered so far.
    pub fn answered(&self) -> u64 {
        self.answered.load(Ordering::Relaxed)
    }

    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for CameraComponent {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::COMMAND_LONG_DATA;

    fn frame(msg: MavMessage) -> Frame {
        Frame {
            version: mavlink::MavlinkVersion::V2,
            seq: 0,
            sys_id: 255,
            comp_id: 190,
            msg_id: 76,
            raw: Vec::new(),
            msg,
            decoded: true,
        }
    }

    fn cmd(command: MavCmd, p1: f32, p2: f32, ts: u8, tc: u8) -> Frame {
        frame(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param2: p2,
            command,
            target_system: ts,
            target_component: tc,
            ..Default::default()
        }))
    }

    fn info() -> StreamInfo {
        StreamInfo::new(1, "udp://0.0.0.0:5600".into())
    }

    #[test]
    fn request_message_gets_ack_then_stream_info() {
        let r = answer(
            &info(),
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 269.0, 0.0, 1, 100),
            Instant::now(),
        );
        assert_eq!(r.len(), 2);
        match &r[0] {
            MavMessage::COMMAND_ACK(a) => {
                assert_eq!(a.command, MavCmd::MAV_CMD_REQUEST_MESSAGE);
                assert_eq!(a.result, MavResult::MAV_RESULT_ACCEPTED);
                assert_eq!((a.target_system, a.target_component), (255, 190));
            }
            m => panic!("expected an ACK first, got {m:?}"),
        }
        match &r[1] {
            MavMessage::VIDEO_STREAM_INFORMATION(v) => {
                assert_eq!(v.uri.to_str().ok(), Some("udp://0.0.0.0:5600"));
                assert_eq!(v.mavtype, VideoStreamType::VIDEO_STREAM_TYPE_RTPUDP);
                assert_eq!((v.resolution_h, v.resolution_v), (1280, 720));
            }
            m => panic!("expected VIDEO_STREAM_INFORMATION, got {m:?}"),
        }
    }

    #[test]
    #[allow(deprecated)] // the legacy commands are the point of this test
    fn legacy_and_camera_information() {
        let r = answer(
            &info(),
            &cmd(MavCmd::MAV_CMD_REQUEST_CAMERA_INFORMATION, 1.0, 0.0, 1, 100),
            Instant::now(),
        );
        assert!(matches!(r[1], MavMessage::CAMERA_INFORMATION(_)), "{r:?}");
        let r = answer(
            &info(),
            &cmd(
                MavCmd::MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION,
                0.0,
                0.0,
                0,
                0,
            ),
            Instant::now(),
        );
        assert!(
            matches!(r[1], MavMessage::VIDEO_STREAM_INFORMATION(_)),
            "{r:?}"
        );
    }

    #[test]
    fn others_commands_are_ignored_own_unknown_refused() {
        // For the autopilot (component 1): not ours.
        assert!(answer(
            &info(),
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 269.0, 0.0, 1, 1),
            Instant::now()
        )
        .is_empty());
        // Another system.
        assert!(answer(
            &info(),
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 269.0, 0.0, 7, 100),
            Instant::now()
        )
        .is_empty());
        // A broadcast we have nothing to say to: silence (the autopilot answers it).
        assert!(answer(
            &info(),
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0, 0.0, 0, 0),
            Instant::now()
        )
        .is_empty());
        // Addressed to us but not supported: UNSUPPORTED.
        let r = answer(
            &info(),
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 260.0, 0.0, 1, 100),
            Instant::now(),
        );
        match r.as_slice() {
            [MavMessage::COMMAND_ACK(a)] => assert_eq!(a.result, MavResult::MAV_RESULT_UNSUPPORTED),
            _ => panic!("{r:?}"),
        }
    }
}
