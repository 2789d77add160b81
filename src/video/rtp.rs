//! RTP/H.264 on UDP through OpenCV's GStreamer VideoWriter:
//! `appsrc ! videoconvert ! I420 ! <H.264 encoder> ! rtph264pay config-interval=1 pt=96 ! udpsink`.
//! The encoder is the first of x264enc, openh264enc, avenc_h264_omx that GStreamer can start (or the one
//! the config names). SPS/PPS go out with every key frame (`config-interval=1`) so a receiver that joins
//! late decodes from the next key frame.

use super::{spawn, OutputCounters, OutputStats, StatsHandle, VideoError};
use crate::overlay::VideoOut;
use crate::pipeline::{DropPolicy, Link, PipelineError};
use opencv::core::{Mat, Size};
use opencv::prelude::*;
use opencv::{imgproc, videoio};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;

#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct RtpConfig {
    /// Where the ground station listens (QGroundControl: any address, port 5600).
    pub host: String,
    pub port: u16,
    pub bitrate_kbps: u32,
    /// Nominal frame rate written into the stream's caps (the pipeline's real rate may be lower).
    pub fps: f64,
    /// Key frame every this many frames.
    pub key_int: u32,
    /// Force one encoder element (`x264enc`, `openh264enc`, `avenc_h264_omx`); empty = first that works.
    pub encoder: String,
    /// Frame size sent; frames of another size are resized.
    pub width: i32,
    pub height: i32,
}

impl Default for RtpConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 5600,
            bitrate_kbps: 2000,
            fps: 10.0,
            key_int: 10,
            encoder: String::new(),
            width: crate::overlay::WIDTH,
            height: crate::overlay::HEIGHT,
        }
    }
}

/// The encoder elements tried, in order, with their options.
pub(crate) fn encoder_candidates(c: &RtpConfig) -> Vec<(&'static str, String)> {
    let bps = c.bitrate_kbps as u64 * 1000;
    vec![
        (
            "x264enc",
            format!(
                "x264enc tune=zerolatency speed-preset=ultrafast bitrate={} key-int-max={} ! video/x-h264,profile=baseline",
                c.bitrate_kbps, c.key_int
            ),
        ),
        (
            "openh264enc",
            format!("openh264enc bitrate={bps} gop-size={}", c.key_int),
        ),
        ("avenc_h264_omx", format!("avenc_h264_omx bitrate={bps}")),
    ]
}

/// The whole GStreamer pipeline string for one encoder.
pub fn pipeline_string(c: &RtpConfig, encoder: &str) -> String {
    format!(
        "appsrc ! videoconvert ! video/x-raw,format=I420 ! {encoder} ! rtph264pay config-interval=1 pt=96 ! udpsink host={} port={} sync=false async=false",
        c.host, c.port
    )
}

fn check(c: &RtpConfig) -> Result<(), VideoError> {
    let bad = |what, value: String, why: &str| {
        Err(VideoError::Config {
            what,
            value,
            why: why.into(),
        })
    };
    // The host goes into a pipeline string: refuse anything that could splice in elements.
    if c.host.is_empty()
        || !c
            .host
            .chars()
            .all(|ch| ch.is_ascii_alphanumeric() || ".-:_".contains(ch))
    {
        return bad(
            "RTP host",
            c.host.clone(),
            "give an IP address or host name",
        );
    }
    if c.port == 0 {
        return bad("RTP port", c.port.to_string(), "give a port 1..65535");
    }
    if !(c.fps > 0.0 && c.fps <= 120.0) {
        return bad("RTP fps", c.fps.to_string(), "give 0 < fps <= 120");
    }
    if c.width < 16 || c.height < 16 || c.width % 2 != 0 || c.height % 2 != 0 {
        return bad(
            "RTP frame size",
            format!("{}x{}", c.width, c.height),
            "give even sizes of at least 16",
        );
    }
    if !c.encoder.is_empty() && !encoder_candidates(c).iter().any(|(n, _)| *n == c.encoder) {
        return bad(
            "RTP encoder",
            c.encoder.clone(),
            "use x264enc, openh264enc or avenc_h264_omx (or leave it empty)",
        );
    }
    Ok(())
}

/// Opens the writer with the first encoder that starts.
fn open_writer(c: &RtpConfig) -> Result<(videoio::VideoWriter, &'static str), VideoError> {
    if !videoio::has_backend(videoio::VideoCaptureAPIs::CAP_GSTREAMER)? {
        return Err(VideoError::NoGstreamer);
    }
    let mut tried = Vec::new();
    for (name, enc) in encoder_candidates(c) {
        if !c.encoder.is_empty() && c.encoder != name {
            continue;
        }
        let p = pipeline_string(c, &enc);
        let w = videoio::VideoWriter::new_with_backend(
            &p,
            videoio::CAP_GSTREAMER,
            0,
            c.fps,
            Size::new(c.width, c.height),
            true,
        );
        match w {
            Ok(w) if w.is_opened().unwrap_or(false) => {
                tracing::info!(encoder = name, pipeline = %p, "RTP stream open");
                return Ok((w, name));
            }
            Ok(_) => tried.push(format!("{name}: GStreamer could not start it")),
            Err(e) => tried.push(format!("{name}: {e}")),
        }
    }
    Err(VideoError::NoEncoder {
        tried: tried.join("; "),
    })
}

/// The RTP/H.264 output. `push` never blocks: the frame goes to a one-deep slot the encoder thread takes
/// from; a frame not yet taken is replaced by the newer one.
pub struct RtpStream {
    slot: Option<Link<Arc<Mat>>>,
    thread: Option<JoinHandle<()>>,
    counters: Arc<OutputCounters>,
    dropped: Arc<std::sync::atomic::AtomicU64>,
    /// The encoder element in use.
    pub encoder: &'static str,
    pub config: RtpConfig,
}

impl RtpStream {
    /// Starts the encoder thread; fails (naming what to install) if no H.264 encoder starts.
    pub fn start(config: RtpConfig) -> Result<Self, VideoError> {
        check(&config)?;
        let (slot, rx) = Link::<Arc<Mat>>::new(1, DropPolicy::DropOldest);
        let counters = Arc::new(OutputCounters::default());
        // The writer is opened on its own thread (OpenCV objects stay on the thread that made them) and
        // the result comes back before `start` returns, so a missing encoder is a start-up error.
        let (ready_tx, ready_rx) = crossbeam_channel::bounded(1);
        let thread = {
            let (c, counters) = (config.clone(), counters.clone());
            spawn("rtp", move || {
                let mut w = match open_writer(&c) {
                    Ok((w, name)) => {
                        let _ = ready_tx.send(Ok(name));
                        w
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                let size = Size::new(c.width, c.height);
                for frame in rx {
                    let r = if frame.size().is_ok_and(|s| s == size) {
                        w.write(&*frame)
                    } else {
                        let mut resized = Mat::default();
                        imgproc::resize(&*frame, &mut resized, size, 0.0, 0.0, imgproc::INTER_AREA)
                            .and_then(|_| w.write(&resized))
                    };
                    match r {
                        Ok(()) => counters.sent.fetch_add(1, Ordering::Relaxed),
                        Err(e) => {
                            tracing::warn!("RTP frame not sent: {e}");
                            counters.failed.fetch_add(1, Ordering::Relaxed)
                        }
                    };
                }
                // Sends EOS through the pipeline and closes the socket.
                let _ = w.release();
            })?
        };
        let encoder = match ready_rx.recv() {
            Ok(Ok(name)) => name,
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(e);
            }
            Err(_) => {
                let _ = thread.join();
                return Err(VideoError::NoEncoder {
                    tried: "the encoder thread ended before opening".into(),
                });
            }
        };
        Ok(Self {
            dropped: slot.dropped(),
            slot: Some(slot),
            thread: Some(thread),
            counters,
            encoder,
            config,
        })
    }

    /// `udp://0.0.0.0:<port>`: what a GCS listening for this stream opens.
    pub fn uri(&self) -> String {
        format!("udp://0.0.0.0:{}", self.config.port)
    }

    /// Counters that stay readable after the overlay sink took the stream.
    pub fn stats_handle(&self) -> StatsHandle {
        StatsHandle {
            name: format!(
                "rtp {}:{} ({})",
                self.config.host, self.config.port, self.encoder
            ),
            counters: self.counters.clone(),
            dropped: self.dropped.clone(),
        }
    }

    pub fn stats(&self) -> OutputStats {
        self.stats_handle().stats()
    }

    /// Stops the encoder thread after the frame in hand (the stream gets an EOS).
    pub fn close(&mut self) {
        self.slot = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for RtpStream {
    fn drop(&mut self) {
        self.close();
    }
}

impl VideoOut for RtpStream {
    fn name(&self) -> &'static str {
        "rtp"
    }
    fn push(&mut self, frame: &Arc<Mat>, _index: u64, _t_us: u64) -> Result<(), PipelineError> {
        self.counters.offered.fetch_add(1, Ordering::Relaxed);
        match &self.slot {
            Some(s) if s.send(frame.clone()) => Ok(()),
            _ => Err(PipelineError::SinkClosed("rtp")),
        }
    }
}
