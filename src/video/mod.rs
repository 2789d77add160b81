//! The video channel leaving the drone: the composited overlay frame as RTP/H.264 on UDP (for
//! QGroundControl and other ground screens) and as MJPEG over HTTP (for a browser), and the MAVLink camera
//! protocol component that tells a GCS where the stream is (as mavlink-camera-manager does).
//!
//! Owns: the encoders and servers behind [`crate::overlay::VideoOut`], their worker threads, and the camera
//! component's answers (HEARTBEAT as MAV_TYPE_CAMERA, VIDEO_STREAM_INFORMATION, CAMERA_INFORMATION,
//! COMMAND_ACK). Must not touch: the overlay's drawing (it receives finished frames), the telemetry link
//! itself (it sends and listens through [`crate::telemetry::Node`]), any algorithm.
//!
//! Every output hands frames to its own thread through a latest-frame slot (a one-deep drop-oldest
//! [`crate::pipeline::Link`]): the pipeline's output thread never waits for an encoder or a network peer;
//! a frame the encoder had no time for is replaced by the newer one and counted. See `docs/video.md`.

pub mod bench;
pub mod camera;
pub mod mjpeg;
pub mod rtp;

pub use camera::{CameraComponent, StreamInfo};
pub use mjpeg::{MjpegConfig, MjpegServer};
pub use rtp::{RtpConfig, RtpStream};

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("this OpenCV has no GStreamer video backend: install an OpenCV built with GStreamer (Debian's libopencv-videoio does) to stream RTP")]
    NoGstreamer,
    #[error("no H.264 encoder could be started for the RTP stream (tried: {tried}); install gstreamer1.0-plugins-ugly (x264enc), gstreamer1.0-plugins-bad (openh264enc) or gstreamer1.0-libav")]
    NoEncoder { tried: String },
    #[error("cannot listen on {addr}: {source} (is another program using the port? pick another in the config)")]
    Bind {
        addr: String,
        source: std::io::Error,
    },
    #[error("bad {what} {value:?}: {why}")]
    Config {
        what: &'static str,
        value: String,
        why: String,
    },
    #[error("cannot start the {0} thread: {1}")]
    Thread(&'static str, std::io::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("OpenCV: {0}")]
    Cv(#[from] opencv::Error),
}

/// Counters an output keeps (atomics: read from any thread, no lock).
#[derive(Debug, Default)]
pub struct OutputCounters {
    /// Frames handed over by the pipeline.
    pub offered: std::sync::atomic::AtomicU64,
    /// Frames encoded and sent.
    pub sent: std::sync::atomic::AtomicU64,
    /// Frames the worker failed on (logged).
    pub failed: std::sync::atomic::AtomicU64,
    /// MJPEG: frames slow clients missed (summed over clients).
    pub client_drops: std::sync::atomic::AtomicU64,
    pub clients_total: std::sync::atomic::AtomicU64,
}

/// A readable view of an output's counters that outlives handing the output to the overlay sink.
#[derive(Clone)]
pub struct StatsHandle {
    pub name: String,
    counters: std::sync::Arc<OutputCounters>,
    dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl StatsHandle {
    pub fn stats(&self) -> OutputStats {
        use std::sync::atomic::Ordering::Relaxed;
        let c = &self.counters;
        OutputStats {
            name: self.name.clone(),
            offered: c.offered.load(Relaxed),
            sent: c.sent.load(Relaxed),
            dropped: self.dropped.load(Relaxed),
            failed: c.failed.load(Relaxed),
            client_drops: c.client_drops.load(Relaxed),
            clients_total: c.clients_total.load(Relaxed),
        }
    }
}

/// What an output did, for logs and the fly summary.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct OutputStats {
    pub name: String,
    pub offered: u64,
    pub sent: u64,
    /// Replaced in the latest-frame slot before the worker took them.
    pub dropped: u64,
    pub failed: u64,
    /// MJPEG: frames a slow client missed (summed over clients).
    pub client_drops: u64,
    pub clients_total: u64,
}

fn spawn<F, T>(name: &'static str, f: F) -> Result<std::thread::JoinHandle<T>, VideoError>
where
    F: FnOnce() -> T + Send + 'static,
    T: Send + 'static,
{
    std::thread::Builder::new()
        .name(format!("video-{name}"))
        .spawn(f)
        .map_err(|e| VideoError::Thread(name, e))
}
