//! `linescout bench video`: what each output costs the pipeline's output thread (`push`, which only fills
//! the latest-frame slot) against the peer — encoding the same frame inline on that thread (JPEG with
//! `imencode`; H.264 by writing to the GStreamer VideoWriter directly) — and how many frames per second
//! each worker really encodes and sends when offered frames at `offer_hz`.

use super::{MjpegConfig, MjpegServer, RtpConfig, RtpStream, VideoError};
use crate::overlay::VideoOut;
use crate::pipeline::percentiles;
use opencv::core::{Mat, Size, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc, videoio};
use serde::Serialize;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Serialize)]
pub struct OutputBench {
    pub name: String,
    pub frames: usize,
    pub offer_hz: f64,
    /// Cost of `push` on the output thread, µs.
    pub push_us_p50: f64,
    pub push_us_p99: f64,
    /// The peer: encoding the same frame inline, ms.
    pub inline_ms_p50: f64,
    pub inline_ms_p95: f64,
    /// inline p50 / push p50.
    pub inline_vs_push: f64,
    /// Frames the worker encoded and sent per second of the run.
    pub sent_fps: f64,
    pub sent: u64,
    /// Replaced in the slot before the worker took them.
    pub dropped: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct VideoBench {
    pub data: PathBuf,
    pub width: i32,
    pub height: i32,
    pub note: &'static str,
    pub outputs: Vec<OutputBench>,
}

/// Frames from a folder of JPEG/PNG images (sorted by name), resized to the overlay size.
pub fn load_frames(dir: &Path, max: usize) -> Result<Vec<Arc<Mat>>, VideoError> {
    let io = |source| VideoError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| matches!(x.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
        })
        .collect();
    files.sort();
    let size = Size::new(crate::overlay::WIDTH, crate::overlay::HEIGHT);
    let mut out = Vec::new();
    for f in files.iter().take(max) {
        let m = imgcodecs::imread(f, imgcodecs::IMREAD_COLOR)?;
        if m.empty() {
            tracing::warn!(path = %f.display(), "not a readable image; skipped");
            continue;
        }
        let mut r = Mat::default();
        imgproc::resize(&m, &mut r, size, 0.0, 0.0, imgproc::INTER_AREA)?;
        out.push(Arc::new(r));
    }
    if out.is_empty() {
        return Err(VideoError::Io {
            path: dir.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "no JPEG/PNG images: give a folder of frames (e.g. a replay's run/overlay/ or a flight's left/)",
            ),
        });
    }
    Ok(out)
}

fn run_output(
    out: &mut dyn VideoOut,
    frames: &[Arc<Mat>],
    n: usize,
    offer_hz: f64,
) -> Result<Vec<f64>, VideoError> {
    let period = Duration::from_secs_f64(1.0 / offer_hz.max(0.1));
    let mut push_us = Vec::with_capacity(n);
    let t0 = Instant::now();
    for i in 0..n {
        let f = &frames[i % frames.len()];
        let t = Instant::now();
        if let Err(e) = out.push(f, i as u64, 0) {
            tracing::warn!("push failed: {e}");
        }
        push_us.push(t.elapsed().as_secs_f64() * 1e6);
        let due = t0 + period * (i as u32 + 1);
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
    }
    Ok(push_us)
}

/// Runs both outputs on `frames` (`n` pushes each at `offer_hz`) and their inline peers.
pub fn bench(
    data: &Path,
    frames: &[Arc<Mat>],
    n: usize,
    offer_hz: f64,
) -> Result<VideoBench, VideoError> {
    let mut outputs = Vec::new();

    // RTP to a local port nobody reads (udpsink does not care); the peer writes to its own VideoWriter.
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .map_err(|source| VideoError::Io {
            path: "udp".into(),
            source,
        })?;
    let cfg = RtpConfig {
        port,
        ..RtpConfig::default()
    };
    let mut rtp = RtpStream::start(cfg.clone())?;
    let encoder = rtp.encoder;
    let t = Instant::now();
    let push = run_output(&mut rtp, frames, n, offer_hz)?;
    let st = rtp.stats();
    rtp.close();
    let wall = t.elapsed().as_secs_f64();
    let mut inline = Vec::new();
    {
        let p = super::rtp::pipeline_string(
            &cfg,
            &super::rtp::encoder_candidates(&cfg)
                .into_iter()
                .find(|(name, _)| *name == encoder)
                .map(|(_, e)| e)
                .unwrap_or_default(),
        );
        let mut w = videoio::VideoWriter::new_with_backend(
            &p,
            videoio::CAP_GSTREAMER,
            0,
            cfg.fps,
            Size::new(cfg.width, cfg.height),
            true,
        )?;
        for i in 0..n.min(60) {
            let t = Instant::now();
            w.write(&*frames[i % frames.len()])?;
            inline.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let _ = w.release();
    }
    outputs.push(row(
        format!("rtp ({encoder})"),
        n,
        offer_hz,
        &push,
        &inline,
        st.sent,
        st.dropped,
        wall,
    ));

    // MJPEG with one local client reading the stream as fast as it can.
    let mut srv = MjpegServer::start(MjpegConfig {
        bind: "127.0.0.1:0".into(),
        ..MjpegConfig::default()
    })?;
    let addr = srv.local_addr();
    let reader = std::thread::spawn(move || -> u64 {
        let Ok(mut s) = std::net::TcpStream::connect(addr) else {
            return 0;
        };
        let _ = s.set_read_timeout(Some(Duration::from_secs(3)));
        let _ = write!(s, "GET /stream.mjpg HTTP/1.1\r\n\r\n");
        let mut buf = vec![0u8; 1 << 16];
        let mut total = 0u64;
        while let Ok(k) = s.read(&mut buf) {
            if k == 0 {
                break;
            }
            total += k as u64;
        }
        total
    });
    let t = Instant::now();
    while srv.stream_clients() == 0 && t.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let t = Instant::now();
    let push = run_output(&mut srv, frames, n, offer_hz)?;
    std::thread::sleep(Duration::from_millis(200));
    let st = srv.stats();
    let wall = t.elapsed().as_secs_f64();
    srv.close();
    let bytes = reader.join().unwrap_or(0);
    tracing::info!(bytes, "MJPEG client received");
    let params = Vector::<i32>::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, 80]);
    let mut inline = Vec::new();
    for i in 0..n.min(60) {
        let mut buf = Vector::<u8>::new();
        let t = Instant::now();
        imgcodecs::imencode(".jpg", &*frames[i % frames.len()], &mut buf, &params)?;
        inline.push(t.elapsed().as_secs_f64() * 1e3);
    }
    outputs.push(row(
        "mjpeg (1 client)".into(),
        n,
        offer_hz,
        &push,
        &inline,
        st.sent,
        st.dropped,
        wall,
    ));
    Ok(VideoBench {
        data: data.to_path_buf(),
        width: crate::overlay::WIDTH,
        height: crate::overlay::HEIGHT,
        note: "wall-clock figures from a machine shared with other jobs; compare ratios within one run",
        outputs,
    })
}

#[allow(clippy::too_many_arguments)]
fn row(
    name: String,
    n: usize,
    offer_hz: f64,
    push_us: &[f64],
    inline_ms: &[f64],
    sent: u64,
    dropped: u64,
    wall_s: f64,
) -> OutputBench {
    let p = percentiles(push_us);
    let mut s: Vec<f64> = push_us.to_vec();
    s.sort_by(f64::total_cmp);
    let p99 = s
        .get(((s.len() as f64 - 1.0) * 0.99).round() as usize)
        .copied()
        .unwrap_or(f64::NAN);
    let i = percentiles(inline_ms);
    OutputBench {
        name,
        frames: n,
        offer_hz,
        push_us_p50: p.p50_ms,
        push_us_p99: p99,
        inline_ms_p50: i.p50_ms,
        inline_ms_p95: i.p95_ms,
        inline_vs_push: i.p50_ms * 1e3 / p.p50_ms.max(1e-9),
        sent_fps: sent as f64 / wall_s.max(1e-9),
        sent,
        dropped,
    }
}
