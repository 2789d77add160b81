//! Live stereo cameras through OpenCV `VideoCapture`: two V4L2/UVC devices (`v4l2:/dev/video0`, or a bare
//! index `0`) or two GStreamer pipelines ending in `appsink` (`gst:videotestsrc ! … ! appsink`).
//!
//! One thread per camera loops `grab()` → stamp on the host clock → `retrieve()`, so the stamp is taken
//! the moment the frame is there, before the (slower) decode/convert; frames go through a short
//! drop-oldest queue (a slow consumer never stalls a camera). [`LiveStereo::next`] pairs the heads of the two
//! queues when their stamps are within the tolerance and otherwise drops the older one (counted as
//! unpaired). A camera that fails or delivers nothing for `stall_ms` ends the source with a clear error
//! ([`LiveStereo::failure`]); the pipeline then finishes normally, so the flight's findings survive.
//!
//! Optional recording of the pairs in the [`super::FlightFolder`] layout (`left/`, `right/`,
//! `manifest.json`), on its own thread; the manifest is rewritten (atomically) every 25 pairs and
//! marked complete at the end, so `linescout replay` can read the folder even after a crash.

use super::{Next, StereoFrame, StereoSource};
use crate::pipeline::{DropPolicy, Link};
use crate::telemetry::host_now_us;
use crossbeam_channel::{select, Receiver};
use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, videoio};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("camera {side} ({spec}): {reason}")]
    Camera {
        side: &'static str,
        spec: String,
        reason: String,
    },
    #[error("bad camera spec {spec:?}: {why} (use v4l2:/dev/videoN, a device index, or gst:<pipeline ending in appsink>)")]
    BadSpec { spec: String, why: String },
    #[error("recording to {path}: {source}")]
    Record {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot start the {0} thread: {1}")]
    Thread(&'static str, std::io::Error),
}

/// Where a camera's frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraSpec {
    V4l2Index(i32),
    V4l2Path(String),
    Gstreamer(String),
}

impl std::str::FromStr for CameraSpec {
    type Err = LiveError;
    fn from_str(s: &str) -> Result<Self, LiveError> {
        let bad = |why: &str| LiveError::BadSpec {
            spec: s.into(),
            why: why.into(),
        };
        let s = s.trim();
        if let Some(p) = s.strip_prefix("gst:") {
            let p = p.trim();
            if !p.contains("appsink") {
                return Err(bad("a GStreamer pipeline must end in appsink"));
            }
            return Ok(CameraSpec::Gstreamer(p.into()));
        }
        let dev = s.strip_prefix("v4l2:").unwrap_or(s);
        if dev.is_empty() {
            return Err(bad("empty"));
        }
        if let Ok(i) = dev.parse::<i32>() {
            return if i >= 0 {
                Ok(CameraSpec::V4l2Index(i))
            } else {
                Err(bad("negative device index"))
            };
        }
        if dev.starts_with('/') {
            return Ok(CameraSpec::V4l2Path(dev.into()));
        }
        Err(bad("not a device path, index or gst: pipeline"))
    }
}

impl std::fmt::Display for CameraSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CameraSpec::V4l2Index(i) => write!(f, "v4l2:{i}"),
            CameraSpec::V4l2Path(p) => write!(f, "v4l2:{p}"),
            CameraSpec::Gstreamer(p) => write!(f, "gst:{p}"),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Jpg,
    Png,
}

#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// The flight folder (`flight_logs/<flight>`).
    pub dir: PathBuf,
    pub format: ImageFormat,
    pub jpeg_quality: i32,
    /// Extra keys for the manifest (rig, tlog file names).
    pub manifest_extra: serde_json::Map<String, serde_json::Value>,
}

#[derive(Debug, Clone)]
pub struct LiveOptions {
    pub left: CameraSpec,
    pub right: CameraSpec,
    /// Requested V4L2 size and rate (ignored by GStreamer pipelines, which set their own caps).
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub fps: Option<f64>,
    /// Two frames whose grab stamps differ by at most this are a pair.
    pub pair_tolerance_us: u64,
    /// A camera silent this long has stopped.
    pub stall_ms: u64,
    pub record: Option<RecordOptions>,
}

impl LiveOptions {
    pub fn new(left: CameraSpec, right: CameraSpec) -> Self {
        Self {
            left,
            right,
            width: None,
            height: None,
            fps: None,
            pair_tolerance_us: 20_000,
            stall_ms: 3000,
            record: None,
        }
    }
}

/// One grabbed frame.
struct Grabbed {
    t_us: u64,
    img: Mat,
}

enum CamMsg {
    Frame(Grabbed),
    Failed(String),
}

/// Counters of the live source.
#[derive(Debug, Default)]
pub struct LiveCounters {
    pub grabbed: [AtomicU64; 2],
    pub paired: AtomicU64,
    /// Frames dropped because no partner came within the tolerance.
    pub unpaired: [AtomicU64; 2],
    /// Frames lost in a camera's queue (the consumer was slower).
    pub queue_drops: [AtomicU64; 2],
    pub recorded: AtomicU64,
    pub record_drops: AtomicU64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct LiveStats {
    pub grabbed_left: u64,
    pub grabbed_right: u64,
    pub paired: u64,
    pub unpaired_left: u64,
    pub unpaired_right: u64,
    pub queue_drops_left: u64,
    pub queue_drops_right: u64,
    pub recorded: u64,
    pub record_drops: u64,
    pub failure: Option<String>,
}

const SIDES: [&str; 2] = ["left", "right"];

fn open_capture(spec: &CameraSpec, o: &LiveOptions) -> Result<videoio::VideoCapture, String> {
    let cap = match spec {
        CameraSpec::V4l2Index(i) => videoio::VideoCapture::new(*i, videoio::CAP_V4L2),
        CameraSpec::V4l2Path(p) => videoio::VideoCapture::from_file(p, videoio::CAP_V4L2),
        CameraSpec::Gstreamer(p) => {
            if !videoio::has_backend(videoio::VideoCaptureAPIs::CAP_GSTREAMER).unwrap_or(false) {
                return Err("this OpenCV has no GStreamer backend".into());
            }
            videoio::VideoCapture::from_file(p, videoio::CAP_GSTREAMER)
        }
    };
    let mut cap = cap.map_err(|e| format!("OpenCV: {e}"))?;
    if !cap.is_opened().unwrap_or(false) {
        return Err(match spec {
            CameraSpec::Gstreamer(_) => "GStreamer could not start the pipeline (run it with gst-launch-1.0 to see why)".into(),
            _ => "cannot open the device (does it exist? is it in use? is the user in the video group?)".into(),
        });
    }
    if !matches!(spec, CameraSpec::Gstreamer(_)) {
        // Best effort: a UVC camera picks the nearest mode it has.
        if let Some(w) = o.width {
            let _ = cap.set(videoio::CAP_PROP_FRAME_WIDTH, w as f64);
        }
        if let Some(h) = o.height {
            let _ = cap.set(videoio::CAP_PROP_FRAME_HEIGHT, h as f64);
        }
        if let Some(f) = o.fps {
            let _ = cap.set(videoio::CAP_PROP_FPS, f);
        }
        // Keep the driver queue short: an old buffered frame would carry a late stamp.
        let _ = cap.set(videoio::CAP_PROP_BUFFERSIZE, 1.0);
    }
    Ok(cap)
}

fn camera_thread(
    k: usize,
    spec: CameraSpec,
    opts: LiveOptions,
    link: Link<CamMsg>,
    stop: Arc<AtomicBool>,
    counters: Arc<LiveCounters>,
    ready: crossbeam_channel::Sender<Result<(), String>>,
) {
    let mut cap = match open_capture(&spec, &opts) {
        Ok(c) => {
            let _ = ready.send(Ok(()));
            c
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let mut fails = 0u32;
    while !stop.load(Ordering::Acquire) {
        // grab() returns when the frame is there; stamp before the decode in retrieve().
        let ok = cap.grab().unwrap_or(false);
        let t_us = host_now_us();
        if !ok {
            fails += 1;
            if fails >= 3 {
                let _ = link.send(CamMsg::Failed(
                    "the camera stopped delivering frames (grab failed 3 times: unplugged, or the pipeline ended)".into(),
                ));
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
            continue;
        }
        let mut img = Mat::default();
        match cap.retrieve(&mut img, 0) {
            Ok(true) if !img.empty() => {
                fails = 0;
                counters.grabbed[k].fetch_add(1, Ordering::Relaxed);
                let alive = link.send(CamMsg::Frame(Grabbed { t_us, img }));
                counters.queue_drops[k]
                    .store(link.dropped().load(Ordering::Relaxed), Ordering::Relaxed);
                if !alive {
                    break;
                }
            }
            Ok(_) => fails += 1,
            Err(e) => {
                tracing::warn!("camera {} retrieve failed: {e}", SIDES[k]);
                fails += 1;
            }
        }
    }
    let _ = cap.release();
}

#[derive(serde::Serialize)]
struct RecFrame {
    index: u64,
    t_us: u64,
    left: String,
    right: String,
}

struct Recorder {
    link: Option<Link<StereoFrame>>,
    thread: Option<JoinHandle<Option<String>>>,
}

fn write_manifest(
    o: &RecordOptions,
    frames: &[RecFrame],
    size: (i32, i32),
    complete: bool,
) -> std::io::Result<()> {
    let mut m = o.manifest_extra.clone();
    m.insert("source".into(), "linescout fly (live cameras)".into());
    m.insert("image_width".into(), size.0.into());
    m.insert("image_height".into(), size.1.into());
    m.insert(
        "format".into(),
        match o.format {
            ImageFormat::Jpg => "jpg",
            ImageFormat::Png => "png",
        }
        .into(),
    );
    m.insert("complete".into(), complete.into());
    m.insert(
        "frames".into(),
        serde_json::to_value(frames).map_err(std::io::Error::other)?,
    );
    let tmp = o.dir.join("manifest.json.tmp");
    std::fs::write(
        &tmp,
        serde_json::to_vec_pretty(&m).map_err(std::io::Error::other)?,
    )?;
    std::fs::rename(&tmp, o.dir.join("manifest.json"))
}

impl Recorder {
    fn start(o: RecordOptions, counters: Arc<LiveCounters>) -> Result<Self, LiveError> {
        for sub in ["left", "right"] {
            let p = o.dir.join(sub);
            std::fs::create_dir_all(&p).map_err(|source| LiveError::Record { path: p, source })?;
        }
        if o.dir.join("manifest.json").exists() {
            return Err(LiveError::Record {
                path: o.dir.join("manifest.json"),
                source: std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "a recording is already there: give another flight name",
                ),
            });
        }
        let (link, rx) = Link::<StereoFrame>::new(8, DropPolicy::DropOldest);
        let thread = std::thread::Builder::new()
            .name("capture-record".into())
            .spawn(move || record_loop(o, rx, counters))
            .map_err(|e| LiveError::Thread("record", e))?;
        Ok(Self {
            link: Some(link),
            thread: Some(thread),
        })
    }

    fn finish(&mut self, counters: &LiveCounters) {
        if let Some(l) = self.link.take() {
            counters
                .record_drops
                .store(l.dropped().load(Ordering::Relaxed), Ordering::Relaxed);
        }
        if let Some(t) = self.thread.take() {
            if let Ok(Some(e)) = t.join() {
                tracing::error!("recording: {e}");
            }
        }
    }
}

fn record_loop(
    o: RecordOptions,
    rx: Receiver<StereoFrame>,
    counters: Arc<LiveCounters>,
) -> Option<String> {
    let ext = match o.format {
        ImageFormat::Jpg => "jpg",
        ImageFormat::Png => "png",
    };
    let params = match o.format {
        ImageFormat::Jpg => {
            Vector::<i32>::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, o.jpeg_quality])
        }
        ImageFormat::Png => Vector::<i32>::from_slice(&[imgcodecs::IMWRITE_PNG_COMPRESSION, 1]),
    };
    let mut frames = Vec::new();
    let mut size = (0, 0);
    let mut error = None;
    for f in rx {
        let (l, r) = (
            format!("left/{:06}.{ext}", f.index),
            format!("right/{:06}.{ext}", f.index),
        );
        let ok = imgcodecs::imwrite(o.dir.join(&l), &*f.left, &params)
            .and_then(|a| Ok(a && imgcodecs::imwrite(o.dir.join(&r), &*f.right, &params)?));
        match ok {
            Ok(true) => {}
            Ok(false) | Err(_) => {
                error = Some(format!(
                    "cannot write pair {} to {}",
                    f.index,
                    o.dir.display()
                ));
                tracing::error!(
                    "recording stopped: cannot write pair {} to {} (disk full?)",
                    f.index,
                    o.dir.display()
                );
                break;
            }
        }
        size = (f.left.cols(), f.left.rows());
        frames.push(RecFrame {
            index: f.index,
            t_us: f.t_us,
            left: l,
            right: r,
        });
        counters.recorded.fetch_add(1, Ordering::Relaxed);
        if frames.len() % 25 == 1 {
            if let Err(e) = write_manifest(&o, &frames, size, false) {
                tracing::warn!("recording manifest: {e}");
            }
        }
    }
    if !frames.is_empty() {
        if let Err(e) = write_manifest(&o, &frames, size, error.is_none()) {
            return Some(format!("manifest: {e}"));
        }
    }
    error
}

/// Pairs the heads of the two queues: equal within `tol_us` → a pair; otherwise the older head can have no
/// partner any more (the other camera is already past it) and is dropped, counted in `unpaired`.
pub fn pair_heads<T>(
    q: &mut [VecDeque<T>; 2],
    tol_us: u64,
    unpaired: &mut [u64; 2],
    t_us: impl Fn(&T) -> u64,
) -> Option<(T, T)> {
    while let (Some(l), Some(r)) = (q[0].front(), q[1].front()) {
        let (tl, tr) = (t_us(l), t_us(r));
        if tl.abs_diff(tr) <= tol_us {
            return q[0].pop_front().zip(q[1].pop_front());
        }
        let k = usize::from(tl >= tr);
        q[k].pop_front();
        unpaired[k] += 1;
    }
    None
}

/// Two live cameras as one stereo source.
pub struct LiveStereo {
    rx: [Receiver<CamMsg>; 2],
    queues: [VecDeque<Grabbed>; 2],
    last_frame: [Instant; 2],
    threads: Vec<JoinHandle<()>>,
    cam_stop: Arc<AtomicBool>,
    stop: Option<Arc<AtomicBool>>,
    counters: Arc<LiveCounters>,
    opts: LiveOptions,
    recorder: Option<Recorder>,
    failure: Arc<Mutex<Option<String>>>,
    next_index: u64,
    size: Option<(u32, u32)>,
    ended: bool,
}

impl LiveStereo {
    /// Opens both cameras (each on its own thread); fails naming the camera that cannot be opened.
    pub fn open(opts: LiveOptions) -> Result<Self, LiveError> {
        let counters = Arc::new(LiveCounters::default());
        let cam_stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        let mut rxs = Vec::new();
        let mut readies = Vec::new();
        for (k, spec) in [opts.left.clone(), opts.right.clone()]
            .into_iter()
            .enumerate()
        {
            let (link, rx) = Link::<CamMsg>::new(4, DropPolicy::DropOldest);
            let (rtx, rrx) = crossbeam_channel::bounded(1);
            let (o, stop, c) = (opts.clone(), cam_stop.clone(), counters.clone());
            let spec2 = spec.clone();
            let th = std::thread::Builder::new()
                .name(format!("capture-{}", SIDES[k]))
                .spawn(move || camera_thread(k, spec2, o, link, stop, c, rtx))
                .map_err(|e| LiveError::Thread("camera", e))?;
            threads.push(th);
            rxs.push(rx);
            readies.push((spec, rrx));
        }
        let mut err = None;
        for (k, (spec, r)) in readies.into_iter().enumerate() {
            let res = r
                .recv_timeout(Duration::from_secs(15))
                .unwrap_or_else(|_| Err("did not open within 15 s".into()));
            if let (Err(reason), None) = (res, &err) {
                err = Some(LiveError::Camera {
                    side: SIDES[k],
                    spec: spec.to_string(),
                    reason,
                });
            }
        }
        if let Some(e) = err {
            cam_stop.store(true, Ordering::Release);
            drop(rxs);
            for t in threads {
                let _ = t.join();
            }
            return Err(e);
        }
        let recorder = opts
            .record
            .clone()
            .map(|r| Recorder::start(r, counters.clone()))
            .transpose()?;
        let mut rxs = rxs.into_iter();
        let (Some(l), Some(r)) = (rxs.next(), rxs.next()) else {
            return Err(LiveError::BadSpec {
                spec: String::new(),
                why: "internal: two cameras expected".into(),
            });
        };
        Ok(Self {
            rx: [l, r],
            queues: [VecDeque::new(), VecDeque::new()],
            last_frame: [Instant::now(); 2],
            threads,
            cam_stop,
            stop: None,
            counters,
            opts,
            recorder,
            failure: Arc::new(Mutex::new(None)),
            next_index: 0,
            size: None,
            ended: false,
        })
    }

    /// Why the source ended early (a camera stopped), if it did. Shared: readable after the pipeline
    /// took the source.
    pub fn failure(&self) -> Arc<Mutex<Option<String>>> {
        self.failure.clone()
    }

    pub fn counters(&self) -> Arc<LiveCounters> {
        self.counters.clone()
    }

    fn fail(&mut self, msg: String) -> Next {
        tracing::error!("{msg}; stopping capture — the frames in flight finish and the journal and report are written");
        *self.failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(msg);
        self.end()
    }

    fn end(&mut self) -> Next {
        if !self.ended {
            self.ended = true;
            self.cam_stop.store(true, Ordering::Release);
            if let Some(mut r) = self.recorder.take() {
                r.finish(&self.counters);
            }
        }
        Next::End
    }

    fn take(&mut self, k: usize, m: CamMsg) -> Option<String> {
        match m {
            CamMsg::Frame(g) => {
                self.last_frame[k] = Instant::now();
                self.queues[k].push_back(g);
                None
            }
            CamMsg::Failed(why) => Some(why),
        }
    }
}

pub fn stats(c: &LiveCounters, failure: &Mutex<Option<String>>) -> LiveStats {
    let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
    LiveStats {
        grabbed_left: g(&c.grabbed[0]),
        grabbed_right: g(&c.grabbed[1]),
        paired: g(&c.paired),
        unpaired_left: g(&c.unpaired[0]),
        unpaired_right: g(&c.unpaired[1]),
        queue_drops_left: g(&c.queue_drops[0]),
        queue_drops_right: g(&c.queue_drops[1]),
        recorded: g(&c.recorded),
        record_drops: g(&c.record_drops),
        failure: failure.lock().unwrap_or_else(|p| p.into_inner()).clone(),
    }
}

impl StereoSource for LiveStereo {
    fn next(&mut self) -> Next {
        if self.ended {
            return Next::End;
        }
        loop {
            if self
                .stop
                .as_ref()
                .is_some_and(|s| s.load(Ordering::Acquire))
            {
                return self.end();
            }
            let mut unpaired = [0u64; 2];
            let pair = pair_heads(
                &mut self.queues,
                self.opts.pair_tolerance_us,
                &mut unpaired,
                |g| g.t_us,
            );
            for (k, n) in unpaired.iter().enumerate() {
                self.counters.unpaired[k].fetch_add(*n, Ordering::Relaxed);
            }
            if let Some((l, r)) = pair {
                let frame = StereoFrame {
                    index: self.next_index,
                    t_us: l.t_us,
                    left: Arc::new(l.img),
                    right: Arc::new(r.img),
                };
                self.next_index += 1;
                self.counters.paired.fetch_add(1, Ordering::Relaxed);
                if self.size.is_none() {
                    self.size = Some((frame.left.cols() as u32, frame.left.rows() as u32));
                }
                if let Some(rec) = self.recorder.as_ref().and_then(|r| r.link.as_ref()) {
                    rec.send(frame.clone());
                }
                return Next::Frame(frame);
            }
            for (k, side) in SIDES.iter().enumerate() {
                if self.last_frame[k].elapsed() > Duration::from_millis(self.opts.stall_ms) {
                    let spec = if k == 0 {
                        &self.opts.left
                    } else {
                        &self.opts.right
                    };
                    let msg = format!(
                        "camera {side} ({spec}) delivered no frame for {} ms",
                        self.opts.stall_ms
                    );
                    return self.fail(msg);
                }
            }
            let got = select! {
                recv(self.rx[0]) -> m => m.map(|m| (0, m)),
                recv(self.rx[1]) -> m => m.map(|m| (1, m)),
                default(Duration::from_millis(50)) => continue,
            };
            match got {
                Ok((k, m)) => {
                    if let Some(why) = self.take(k, m) {
                        let spec = if k == 0 {
                            &self.opts.left
                        } else {
                            &self.opts.right
                        };
                        let msg = format!("camera {} ({spec}): {why}", SIDES[k]);
                        return self.fail(msg);
                    }
                }
                Err(_) => return self.fail("a camera thread ended unexpectedly".into()),
            }
        }
    }

    fn size(&self) -> Option<(u32, u32)> {
        self.size
    }

    fn skipped(&self) -> u64 {
        0
    }

    fn len_hint(&self) -> Option<usize> {
        None
    }

    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        self.stop = Some(stop);
    }
}

impl Drop for LiveStereo {
    fn drop(&mut self) {
        self.end();
        // The camera threads see the flag at their next grab.
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairing_by_stamp_drops_frames_without_partner() {
        // Left at 10 Hz; right at 10 Hz 5 ms late, missing one frame and with one stray frame.
        let mut q: [VecDeque<u64>; 2] = [
            [0, 100_000, 200_000, 300_000, 400_000].into(),
            [5_000, 160_000, 205_000, 305_000, 405_000].into(),
        ];
        let mut unpaired = [0; 2];
        let mut pairs = Vec::new();
        while let Some(p) = pair_heads(&mut q, 20_000, &mut unpaired, |t| *t) {
            pairs.push(p);
        }
        assert_eq!(
            pairs,
            vec![
                (0, 5_000),
                (200_000, 205_000),
                (300_000, 305_000),
                (400_000, 405_000)
            ]
        );
        // Left 100 ms had no partner (right skipped it); right 160 ms is a stray.
        assert_eq!(unpaired, [1, 1]);
        assert!(q[0].is_empty() && q[1].is_empty());
    }

    #[test]
    fn a_head_waits_for_its_partner() {
        let mut q: [VecDeque<u64>; 2] = [[1_000_000].into(), VecDeque::new()];
        let mut unpaired = [0; 2];
        assert!(pair_heads(&mut q, 20_000, &mut unpaired, |t| *t).is_none());
        assert_eq!(q[0].len(), 1, "kept until the other camera catches up");
        q[1].push_back(1_010_000);
        assert_eq!(
            pair_heads(&mut q, 20_000, &mut unpaired, |t| *t),
            Some((1_000_000, 1_010_000))
        );
        assert_eq!(unpaired, [0, 0]);
    }

    #[test]
    fn camera_specs() {
        assert_eq!("0".parse::<CameraSpec>().unwrap(), CameraSpec::V4l2Index(0));
        assert_eq!(
            "v4l2:/dev/video2".parse::<CameraSpec>().unwrap(),
            CameraSpec::V4l2Path("/dev/video2".into())
        );
        assert!(matches!(
            "gst:videotestsrc ! appsink".parse::<CameraSpec>().unwrap(),
            CameraSpec::Gstreamer(_)
        ));
        let e = "gst:videotestsrc ! fakesink"
            .parse::<CameraSpec>()
            .unwrap_err();
        assert!(e.to_string().contains("appsink"), "{e}");
        assert!("camera".parse::<CameraSpec>().is_err());
    }
}
