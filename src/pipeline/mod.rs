//! The real-time pipeline: one thread per stage, joined by bounded channels carrying `Arc`'d work.
//!
//! ```text
//! capture ─[link 0]→ depth (rectify + depth map) ─[link 1]→ detect (saliency + skeleton) ─[link 2]→
//!   position (pose at t_us, geo::locate, finding IDs) ─[link 3]→ output (sinks: journal, log, overlay)
//! ```
//!
//! Owns: the threads, the links and their drop policy, per-stage latency/queue/drop counters, the event
//! types sinks receive ([`FrameResult`], [`FindingEvent`], [`Alarm`], [`Health`]) and the [`Sink`] trait.
//! Must not touch any algorithm: depth, detection, positioning, journal and report are called, not copied.
//! `detect::InsulatorDetector::detect` does saliency and the skeleton search in one call, so they share
//! one thread. See `docs/pipeline.md`.

pub mod control;
pub mod live;
pub mod mavlink_sink;
pub mod replay;
pub mod sink;
pub mod source;
pub mod telemetry;
pub mod vegetation;

pub use control::{Control, OperatorMark};
pub use sink::{JournalSink, LogSink, Sink};
pub use telemetry::{ReplayTelemetry, TelemetrySource, TelemetryStrip};
pub use vegetation::{VegetationEvent, VegetationSetup, VegetationSummary, VegetationView};

use crate::capture::{Next, StereoFrame, StereoSource};
use crate::depth::{DepthConfig, DepthEstimator, DepthResult, MapOutputs};
use crate::detect::{DepthInput, DepthKind, Detection, DetectorConfig, InsulatorDetector};
use crate::geo::{self, LocateInput, Located, MountConfig, PixelTarget, UavPose};
use crate::journal::{Association, Finding, FindingKind, Findings, Severity, Sighting};
use crate::stereo::StereoRig;
use crossbeam_channel::{Receiver, Sender, TrySendError};
use opencv::core::{Mat, Rect};
use opencv::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{path} already exists: give another --out folder or remove it (a replay never appends to an earlier run)")]
    OutputExists { path: std::path::PathBuf },
    #[error("cannot write {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("the {0} sink is closed")]
    SinkClosed(&'static str),
    #[error("cannot start the {0} thread: {1}")]
    Thread(&'static str, std::io::Error),
    #[error("the {0} stage panicked")]
    Panicked(&'static str),
    #[error(transparent)]
    Capture(#[from] crate::capture::CaptureError),
    #[error(transparent)]
    Telemetry(#[from] crate::telemetry::TelemetryError),
    #[error("{path}: {reason}")]
    Flight {
        path: std::path::PathBuf,
        reason: String,
    },
    #[error(transparent)]
    Journal(#[from] crate::journal::JournalError),
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    #[error(transparent)]
    Depth(#[from] crate::depth::DepthError),
    #[error(transparent)]
    Detect(#[from] crate::detect::DetectError),
    #[error(transparent)]
    Stereo(#[from] crate::stereo::StereoError),
    #[error("OpenCV: {0}")]
    Cv(#[from] opencv::Error),
}

/// What a full link does with a new item.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum DropPolicy {
    /// Drop the oldest waiting item (real time: capture never blocks).
    DropOldest,
    /// Wait for room (lossless, e.g. `replay --fast`).
    Block,
}

/// A bounded link between two stages.
pub struct Link<T> {
    tx: Sender<T>,
    /// The sender's own handle on the queue, used to pop the oldest item when it is full.
    rx_oldest: Receiver<T>,
    policy: DropPolicy,
    dropped: Arc<AtomicU64>,
    hold: Option<Arc<SuccessorHold<T>>>,
}

/// A one-item side slot beside a drop-oldest [`Link`]: the first item the link drops after its consumer
/// started one is the oldest waiting, the successor of the item in work, and is kept here instead of
/// lost, so a consumer whose result needs the very next item (the vegetation stage confirming a tree
/// seen in one pair) can still take it. Lock-free: a one-place channel and two counters. A drop in the
/// instant between the consumer's receive and its [`Self::started`] counts for the item before (then
/// nothing is kept for this one; the consumer's index check rejects what is there).
pub struct SuccessorHold<T> {
    started: AtomicU64,
    kept_at: AtomicU64,
    tx: Sender<T>,
    rx: Receiver<T>,
}

impl<T> Default for SuccessorHold<T> {
    fn default() -> Self {
        let (tx, rx) = crossbeam_channel::bounded(1);
        Self {
            started: AtomicU64::new(0),
            kept_at: AtomicU64::new(u64::MAX),
            tx,
            rx,
        }
    }
}

impl<T> SuccessorHold<T> {
    /// The consumer starts work on an item.
    pub fn started(&self) {
        self.started.fetch_add(1, Ordering::AcqRel);
    }

    /// The sender drops `v`: kept when it is the first drop since the consumer's latest start (it
    /// replaces an older one not taken).
    fn offer(&self, v: T) {
        let s = self.started.load(Ordering::Acquire);
        if self.kept_at.swap(s, Ordering::AcqRel) == s {
            return;
        }
        let _ = self.rx.try_recv();
        let _ = self.tx.try_send(v);
    }

    /// The kept item, if any (it may be older than what the consumer just finished: check).
    pub fn take(&self) -> Option<T> {
        self.rx.try_recv().ok()
    }
}

impl<T> Link<T> {
    pub fn new(capacity: usize, policy: DropPolicy) -> (Self, Receiver<T>) {
        let (tx, rx) = crossbeam_channel::bounded(capacity.max(1));
        (
            Self {
                tx,
                rx_oldest: rx.clone(),
                policy,
                dropped: Arc::new(AtomicU64::new(0)),
                hold: None,
            },
            rx,
        )
    }

    /// Keep the successor of the consumer's item in `hold` when the link drops it.
    pub fn with_hold(mut self, hold: Arc<SuccessorHold<T>>) -> Self {
        self.hold = Some(hold);
        self
    }

    /// Send `v`; never blocks under `DropOldest`. Returns false once the receiving stage is gone.
    pub fn send(&self, mut v: T) -> bool {
        if self.policy == DropPolicy::Block {
            return self.tx.send(v).is_ok();
        }
        loop {
            match self.tx.try_send(v) {
                Ok(()) => return true,
                Err(TrySendError::Full(back)) => {
                    if let Ok(old) = self.rx_oldest.try_recv() {
                        self.dropped.fetch_add(1, Ordering::Relaxed);
                        if let Some(h) = &self.hold {
                            h.offer(old);
                        }
                    }
                    v = back;
                }
                Err(TrySendError::Disconnected(_)) => return false,
            }
        }
    }

    pub fn dropped(&self) -> Arc<AtomicU64> {
        self.dropped.clone()
    }

    pub fn len(&self) -> usize {
        self.tx.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tx.is_empty()
    }
}

/// Live counters of one stage (atomics: read by the output stage for the health line, no lock).
#[derive(Debug, Default)]
pub struct StageCounters {
    pub done: AtomicU64,
    pub failed: AtomicU64,
    pub last_us: AtomicU64,
    pub sum_us: AtomicU64,
}

impl StageCounters {
    fn record(&self, us: u64) {
        self.done.fetch_add(1, Ordering::Relaxed);
        self.last_us.store(us, Ordering::Relaxed);
        self.sum_us.fetch_add(us, Ordering::Relaxed);
    }
}

pub const STAGES: [&str; 4] = ["depth", "detect", "position", "output"];

/// A captured pair with its host-side receive instant (for end-to-end latency).
pub struct Captured {
    pub frame: StereoFrame,
    pub at: Instant,
}

/// Output of the depth stage.
pub struct DepthOut {
    pub cap: Arc<Captured>,
    pub left_rect: Mat,
    pub right_rect: Mat,
    pub depth: DepthResult,
    pub ms: f64,
}

/// Output of the detection stage.
pub struct DetectOut {
    pub depth: Arc<DepthOut>,
    pub detection: Detection,
    /// CV_32F final saliency at the detector's working scale (for the overlay); empty when none.
    pub saliency: Mat,
    pub ms: f64,
}

/// One detected insulator, positioned if possible.
#[derive(Debug, Clone, Serialize)]
pub struct LocatedInsulator {
    /// Axis-aligned box in rectified left pixels `[x0, y0, x1, y1]`.
    pub aabb_px: [f32; 4],
    pub score: f32,
    pub cap_count: usize,
    pub disparity_px: Option<f64>,
    pub sigma_disparity_px: Option<f64>,
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
    pub alt_m: Option<f64>,
    pub sigma_h_m: Option<f64>,
    pub sigma_v_m: Option<f64>,
    pub range_m: Option<f64>,
    pub finding_id: Option<String>,
    /// Why it was not located.
    pub not_located: Option<String>,
}

/// Everything about one processed frame (cheap to clone: the images are behind `Arc`s).
#[derive(Clone)]
pub struct FrameResult {
    pub index: u64,
    pub t_us: u64,
    pub work: Arc<DetectOut>,
    pub insulators: Vec<LocatedInsulator>,
    pub telemetry: TelemetryStrip,
    /// Latest fused findings (all of them so far), for lists and maps.
    pub findings: Arc<Vec<Finding>>,
    pub position_ms: f64,
    /// Capture → end of positioning.
    pub latency_ms: f64,
    /// The pose at the capture instant, when there was one.
    pub pose: Option<UavPose>,
    /// The vegetation stage's latest spans and trees projected into this frame (set by the output stage).
    pub vegetation: Option<Arc<VegetationView>>,
}

impl FrameResult {
    pub fn left_rect(&self) -> &Mat {
        &self.work.depth.left_rect
    }
    pub fn right_rect(&self) -> &Mat {
        &self.work.depth.right_rect
    }
    pub fn disparity(&self) -> &Mat {
        &self.work.depth.depth.disparity
    }
}

/// A located sighting, associated with a finding.
pub struct FindingEvent {
    pub finding_id: String,
    pub sighting: Sighting,
    pub finding: Finding,
    /// Evidence crop of the rectified left view (BGR).
    pub crop: Arc<Mat>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Alarm {
    pub t_us: u64,
    pub severity: Severity,
    pub text: String,
}

/// Pipeline health at one processed frame.
#[derive(Debug, Clone, Serialize)]
pub struct Health {
    pub t_us: u64,
    pub captured: u64,
    pub processed: u64,
    pub skipped: u64,
    /// Dropped by drop-oldest, all links.
    pub dropped: u64,
    pub dropped_per_link: Vec<u64>,
    pub queue_depths: Vec<usize>,
    /// Processed frames per second of wall time since the first frame.
    pub fps: f64,
    pub last_latency_ms: f64,
    /// Last per-stage times, ms.
    pub stage_ms: BTreeMap<String, f64>,
    pub telemetry: TelemetryStrip,
    /// The vegetation stage (slower than the others, so its own rate); `None` when it is off.
    pub vegetation: Option<VegetationHealth>,
}

/// Counters of the vegetation stage at one processed frame.
#[derive(Debug, Clone, Serialize)]
pub struct VegetationHealth {
    pub done: u64,
    pub dropped: u64,
    pub failed: u64,
    /// Pairs processed per second of wall time since the first one.
    pub rate_hz: f64,
    pub last_ms: f64,
}

/// Pipeline parameters.
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    /// Capacity of every link (default 2: one in work downstream, one waiting).
    pub queue_len: usize,
    pub policy: DropPolicy,
    pub depth: DepthConfig,
    pub detector: DetectorConfig,
    pub mount: MountConfig,
    /// Sightings beyond this range are not journalled (stereo error grows with range²).
    pub max_range_m: f64,
    pub association: Association,
    /// The vegetation/line stage (its own thread, a short drop-oldest input queue); `None` = off.
    pub vegetation: Option<VegetationSetup>,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            queue_len: 2,
            policy: DropPolicy::DropOldest,
            depth: DepthConfig::default(),
            detector: DetectorConfig::default(),
            mount: MountConfig::default(),
            max_range_m: 80.0,
            association: Association::default(),
            vegetation: None,
        }
    }
}

/// Latency percentiles of one stage, ms.
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub n: usize,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub mean_ms: f64,
}

pub fn percentiles(v: &[f64]) -> Percentiles {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    let q = |p: f64| {
        if s.is_empty() {
            f64::NAN
        } else {
            s[((p * (s.len() - 1) as f64).round() as usize).min(s.len() - 1)]
        }
    };
    Percentiles {
        n: s.len(),
        p50_ms: q(0.5),
        p95_ms: q(0.95),
        mean_ms: if s.is_empty() {
            f64::NAN
        } else {
            s.iter().sum::<f64>() / s.len() as f64
        },
    }
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// Pairs the source yielded (decoded).
    pub captured: u64,
    /// Frames the source had to skip (missing/corrupt).
    pub skipped: u64,
    pub processed: u64,
    pub dropped: u64,
    pub dropped_per_link: Vec<u64>,
    /// Frames a stage failed on (logged, counted, not retried).
    pub failed: BTreeMap<String, u64>,
    pub stages: BTreeMap<String, Percentiles>,
    /// Capture → all sinks done (overlay written).
    pub end_to_end: Percentiles,
    pub wall_s: f64,
    pub fps: f64,
    pub detections: usize,
    pub sightings: usize,
    pub findings: usize,
    pub alarms: usize,
    pub landing_t_us: Option<u64>,
    pub stop_reason: String,
    pub sink_errors: usize,
    /// Operator marks journalled (window `M`).
    pub marks: usize,
    /// Processed frames that had a pose at their capture instant.
    pub frames_with_pose: u64,
    /// The vegetation stage; `None` when it was off.
    pub vegetation: Option<VegetationSummary>,
}

struct Shared {
    counters: Vec<StageCounters>,
    captured: AtomicU64,
    skipped: AtomicU64,
    dropped: Vec<Arc<AtomicU64>>,
}

/// Gather the sighting's disparity from the depth map: median and robust spread of the known values in
/// the central 40 % of the box (a hanging string runs down its middle; the sides hold background).
fn box_disparity(disparity: &Mat, b: [f32; 4]) -> Option<(f64, f64)> {
    let (cx, hw) = (0.5 * (b[0] + b[2]), (0.2 * (b[2] - b[0])).max(2.0));
    let x0 = ((cx - hw).floor() as i32).max(0);
    let x1 = ((cx + hw).ceil() as i32).min(disparity.cols() - 1);
    let y0 = (b[1].floor() as i32).max(0);
    let y1 = (b[3].ceil() as i32).min(disparity.rows() - 1);
    let mut v = Vec::new();
    for y in y0..=y1 {
        for x in x0..=x1 {
            if let Ok(d) = disparity.at_2d::<f32>(y, x) {
                if d.is_finite() && *d > 0.0 {
                    v.push(*d as f64);
                }
            }
        }
    }
    if v.len() < 5 {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let med = v[v.len() / 2];
    let mut dev: Vec<f64> = v.iter().map(|x| (x - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    // The depth map is piecewise constant per region, so the spread is that of the regions under the box.
    let spread = 1.4826 * dev[dev.len() / 2];
    Some((med, spread.max(0.25)))
}

fn crop(img: &Mat, b: [f32; 4]) -> Result<Mat, opencv::Error> {
    let (w, h) = (b[2] - b[0], b[3] - b[1]);
    let x0 = ((b[0] - 0.2 * w).floor() as i32).clamp(0, img.cols() - 1);
    let y0 = ((b[1] - 0.2 * h).floor() as i32).clamp(0, img.rows() - 1);
    let x1 = ((b[2] + 0.2 * w).ceil() as i32).clamp(x0 + 1, img.cols());
    let y1 = ((b[3] + 0.2 * h).ceil() as i32).clamp(y0 + 1, img.rows());
    Mat::roi(img, Rect::new(x0, y0, x1 - x0, y1 - y0))?.try_clone()
}

/// The pipeline, ready to run.
pub struct Pipeline {
    pub config: PipelineConfig,
    pub rig: Arc<StereoRig>,
    pub telemetry: Arc<dyn TelemetrySource>,
    pub sinks: Vec<Box<dyn Sink>>,
    /// Set to stop: capture ends, the frames in flight finish, sinks flush.
    pub stop: Arc<AtomicBool>,
    /// Test hook: extra per-frame delay in the depth stage (to exercise drop-oldest), ms.
    pub slow_depth_ms: u64,
}

fn spawn<F, T>(name: &'static str, f: F) -> Result<std::thread::JoinHandle<T>, PipelineError>
where
    F: FnOnce() -> T + Send + 'static,
    T: Send + 'static,
{
    std::thread::Builder::new()
        .name(format!("pipe-{name}"))
        .spawn(f)
        .map_err(|e| PipelineError::Thread(name, e))
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The stage work, shared by the threaded run and the one-thread peer (so both do exactly the same).
struct Stages {
    rig: Arc<StereoRig>,
    rectifier: crate::stereo::Rectifier,
    estimator: DepthEstimator,
    detector: InsulatorDetector,
    telemetry: Arc<dyn TelemetrySource>,
    mount: MountConfig,
    max_range_m: f64,
    association: Association,
    slow_depth_ms: u64,
}

/// State the positioning stage carries from frame to frame.
#[derive(Default)]
struct PositionState {
    findings: Findings,
    pose_alarm: bool,
}

impl Stages {
    fn depth(&self, c: Arc<Captured>) -> Result<DepthOut, PipelineError> {
        let t = Instant::now();
        if self.slow_depth_ms > 0 {
            std::thread::sleep(std::time::Duration::from_millis(self.slow_depth_ms));
        }
        let (left_rect, right_rect) = self.rectifier.rectify_pair(&c.frame.left, &c.frame.right)?;
        let depth = self.estimator.estimate_with(
            &left_rect,
            &right_rect,
            Some(&self.rig),
            MapOutputs::DISPARITY,
        )?;
        Ok(DepthOut {
            cap: c,
            left_rect,
            right_rect,
            depth,
            ms: ms_since(t),
        })
    }

    fn detect(&self, d: Arc<DepthOut>) -> Result<DetectOut, PipelineError> {
        let t = Instant::now();
        let input = DepthInput {
            values: d.depth.disparity.clone(),
            valid: Some(d.depth.valid.clone()),
            kind: DepthKind::DisparityPx,
        };
        let detection = self.detector.detect(&d.left_rect, Some(&input))?;
        let saliency = detection
            .maps
            .as_ref()
            .and_then(|m| m.superpixels.render(&m.superpixels.saliency).ok())
            .unwrap_or_default();
        Ok(DetectOut {
            depth: d,
            detection,
            saliency,
            ms: ms_since(t),
        })
    }

    /// Pose at the capture instant, locate each detection, associate it with a finding.
    fn position(
        &self,
        w: Arc<DetectOut>,
        st: &mut PositionState,
    ) -> (FrameResult, Vec<FindingEvent>, Vec<Alarm>) {
        let t = Instant::now();
        let f = &w.depth.cap.frame;
        let strip = self.telemetry.strip_at(f.t_us);
        let pose = self.telemetry.pose_at_host_us(f.t_us);
        let mut alarms = Vec::new();
        // Alarms on changes only, so a long outage is one alarm, not one per frame.
        match (&pose, st.pose_alarm) {
            (Err(e), false) => {
                st.pose_alarm = true;
                alarms.push(Alarm {
                    t_us: f.t_us,
                    severity: Severity::Warning,
                    text: format!("no pose, findings not located: {e}"),
                });
            }
            (Ok(_), true) => {
                st.pose_alarm = false;
                alarms.push(Alarm {
                    t_us: f.t_us,
                    severity: Severity::Info,
                    text: "pose available again".into(),
                });
            }
            _ => {}
        }
        let mut events = Vec::new();
        let mut out = Vec::new();
        for ins in &w.detection.insulators {
            let b = ins.obb.aabb_px();
            let mut li = LocatedInsulator {
                aabb_px: b,
                score: ins.score,
                cap_count: ins.cap_count,
                disparity_px: None,
                sigma_disparity_px: None,
                lat_deg: None,
                lon_deg: None,
                alt_m: None,
                sigma_h_m: None,
                sigma_v_m: None,
                range_m: None,
                finding_id: None,
                not_located: None,
            };
            let located: Result<Located, String> = (|| {
                let (d, sd) =
                    box_disparity(&w.depth.depth.disparity, b).ok_or("no depth under the box")?;
                li.disparity_px = Some(d);
                li.sigma_disparity_px = Some(sd);
                let pose = pose.as_ref().map_err(|e| format!("no pose: {e}"))?;
                let target = PixelTarget::Pixel {
                    u: 0.5 * (b[0] + b[2]) as f64,
                    v: 0.5 * (b[1] + b[3]) as f64,
                    disparity_px: d,
                    sigma_px: 1.0,
                    sigma_disparity_px: sd,
                };
                geo::locate(&LocateInput {
                    rig: &self.rig,
                    mount: &self.mount,
                    pose,
                    target,
                })
                .map_err(|e| e.to_string())
            })();
            match located {
                Ok(l) if l.range_m <= self.max_range_m => {
                    li.lat_deg = Some(l.position.lat_deg);
                    li.lon_deg = Some(l.position.lon_deg);
                    li.alt_m = Some(l.position.alt_m);
                    li.sigma_h_m = Some(l.sigma_h_m);
                    li.sigma_v_m = Some(l.sigma_v_m);
                    li.range_m = Some(l.range_m);
                    let s = Sighting {
                        t_us: f.t_us as i64,
                        frame: f.index,
                        kind: FindingKind::Insulator,
                        lat_deg: l.position.lat_deg,
                        lon_deg: l.position.lon_deg,
                        alt_m: l.position.alt_m,
                        sigma_h_m: l.sigma_h_m,
                        sigma_v_m: l.sigma_v_m,
                        confidence: ins.score as f64,
                        attrs: serde_json::json!({
                            "cap_count": ins.cap_count,
                            "range_m": l.range_m,
                            "disparity_px": li.disparity_px,
                            "bbox_px": b,
                        }),
                        evidence: None,
                    };
                    let id = st.findings.assign(&s, &self.association);
                    li.finding_id = Some(id.clone());
                    if let Some(finding) = st.findings.list.iter().find(|x| x.id == id).cloned() {
                        let crop = crop(&w.depth.left_rect, b).unwrap_or_default();
                        events.push(FindingEvent {
                            finding_id: id,
                            sighting: s,
                            finding,
                            crop: Arc::new(crop),
                        });
                    }
                }
                Ok(l) => {
                    li.not_located = Some(format!(
                        "range {:.0} m beyond {:.0} m",
                        l.range_m, self.max_range_m
                    ))
                }
                Err(e) => li.not_located = Some(e),
            }
            out.push(li);
        }
        let position_ms = ms_since(t);
        let r = FrameResult {
            index: f.index,
            t_us: f.t_us,
            latency_ms: ms_since(w.depth.cap.at),
            work: w.clone(),
            insulators: out,
            telemetry: strip,
            findings: Arc::new(st.findings.list.clone()),
            position_ms,
            pose: pose.as_ref().ok().copied(),
            vegetation: None,
        };
        (r, events, alarms)
    }
}

/// The output stage: calls every sink, keeps the run's counts.
struct Output {
    sinks: Vec<Box<dyn Sink>>,
    telemetry: Arc<dyn TelemetrySource>,
    marks: usize,
    frames_with_pose: u64,
    /// Asked again each frame until it reports a landing (a live flight lands while running).
    landing: Option<u64>,
    landed_done: bool,
    processed: u64,
    last_t_us: u64,
    first_at: Option<Instant>,
    finding_ids: std::collections::BTreeSet<String>,
    detections: usize,
    sightings: usize,
    alarms: usize,
    sink_errors: usize,
    lat: Vec<f64>,
    e2e: Vec<f64>,
    veg: Option<VegState>,
}

/// What the output stage keeps of the vegetation stage.
struct VegState {
    counters: Arc<vegetation::VegetationCounters>,
    dropped: Arc<AtomicU64>,
    rig: Arc<StereoRig>,
    mount: MountConfig,
    latest: Option<VegetationEvent>,
    first_at: Option<Instant>,
    summary: VegetationSummary,
    /// Stage latencies, handed over when its thread is joined.
    lat: Vec<f64>,
}

impl VegState {
    fn health(&self) -> VegetationHealth {
        let done = self.counters.done.load(Ordering::Relaxed);
        VegetationHealth {
            done,
            dropped: self.dropped.load(Ordering::Relaxed),
            failed: self.counters.failed.load(Ordering::Relaxed),
            // Intervals between processed pairs over the time since the first one.
            rate_hz: self
                .first_at
                .map(|f| done.saturating_sub(1) as f64 / f.elapsed().as_secs_f64().max(1e-9))
                .unwrap_or(0.0),
            last_ms: self.counters.last_us.load(Ordering::Relaxed) as f64 / 1e3,
        }
    }
}

impl Output {
    fn new(sinks: Vec<Box<dyn Sink>>, telemetry: Arc<dyn TelemetrySource>) -> Self {
        Self {
            sinks,
            landing: telemetry.landing_t_us(),
            telemetry,
            marks: 0,
            frames_with_pose: 0,
            landed_done: false,
            processed: 0,
            last_t_us: 0,
            first_at: None,
            finding_ids: Default::default(),
            detections: 0,
            sightings: 0,
            alarms: 0,
            sink_errors: 0,
            lat: Vec::new(),
            e2e: Vec::new(),
            veg: None,
        }
    }

    /// A vegetation result: its alarms go to every sink like the others', then the event itself.
    fn vegetation(&mut self, ev: VegetationEvent) {
        let Some(v) = self.veg.as_mut() else { return };
        v.first_at.get_or_insert_with(Instant::now);
        let (nc, nt) = vegetation::sighting_counts(&ev.out.sightings);
        let s = &mut v.summary;
        s.conductor_sightings += nc;
        s.tree_sightings += nt;
        s.alarms += ev.out.alarms.len();
        s.spans = ev.out.spans.len();
        s.trees = ev.out.trees.len();
        s.clearances = ev.out.clearances.len();
        s.violations = ev
            .out
            .clearances
            .iter()
            .filter(|c| c.severity == crate::vegetation::ClearanceSeverity::Violation)
            .count();
        s.tree_boxes = ev.boxes_label.clone();
        tracing::debug!(
            frame = ev.out.index,
            spans = s.spans,
            trees = s.trees,
            clearances = s.clearances,
            ms = ev.out.ms,
            "vegetation result"
        );
        let alarms = vegetation::alarms(&ev);
        self.events(&[], &alarms);
        self.call(|s| s.on_vegetation(&ev));
        if let Some(v) = self.veg.as_mut() {
            v.latest = Some(ev);
        }
    }

    /// The latest vegetation state projected into `r`'s frame (needs `r`'s pose).
    fn vegetation_view(&self, r: &FrameResult) -> Option<Arc<VegetationView>> {
        let v = self.veg.as_ref()?;
        let ev = v.latest.as_ref()?;
        let pose = r.pose.as_ref()?;
        match VegetationView::project(ev, &v.rig, &v.mount, pose, r.t_us) {
            Ok(mut view) => {
                view.rate_hz = v.health().rate_hz;
                Some(Arc::new(view))
            }
            Err(e) => {
                tracing::debug!(frame = r.index, "vegetation view not projected: {e}");
                None
            }
        }
    }

    fn call(&mut self, mut f: impl FnMut(&mut dyn Sink) -> Result<(), PipelineError>) {
        for s in self.sinks.iter_mut() {
            if let Err(e) = f(s.as_mut()) {
                self.sink_errors += 1;
                tracing::error!(sink = s.name(), "sink failed: {e}");
            }
        }
    }

    /// A request from the window: turned into sink calls on this (the output) thread, in order with the frames.
    fn control(&mut self, c: Control) {
        match c {
            Control::Mark {
                frame_index,
                t_us,
                frame,
            } => {
                let (lat, lon, alt, pose_error) = match self.telemetry.pose_at_host_us(t_us) {
                    Ok(p) => (
                        Some(p.position.lat_deg),
                        Some(p.position.lon_deg),
                        Some(p.position.alt_m),
                        None,
                    ),
                    Err(e) => (None, None, None, Some(e.to_string())),
                };
                self.marks += 1;
                let m = OperatorMark {
                    n: self.marks,
                    frame_index,
                    t_us,
                    lat_deg: lat,
                    lon_deg: lon,
                    alt_m: alt,
                    pose_error,
                    frame,
                };
                tracing::info!(frame = frame_index, lat = ?m.lat_deg, lon = ?m.lon_deg, "operator mark");
                self.call(|s| s.on_mark(&m));
            }
            Control::Redraw => self.call(|s| s.on_redraw()),
        }
    }

    fn events(&mut self, evs: &[FindingEvent], als: &[Alarm]) {
        for a in als {
            self.alarms += 1;
            self.call(|s| s.on_alarm(a));
        }
        for e in evs {
            self.sightings += 1;
            self.finding_ids.insert(e.finding_id.clone());
            self.call(|s| s.on_finding(e));
        }
    }

    fn frame(&mut self, r: &FrameResult, shared: &Shared, queue_depths: Vec<usize>) {
        let t = Instant::now();
        let with_veg;
        let r = match self.vegetation_view(r) {
            Some(v) => {
                with_veg = FrameResult {
                    vegetation: Some(v),
                    ..r.clone()
                };
                &with_veg
            }
            None => r,
        };
        let f0 = *self.first_at.get_or_insert(r.work.depth.cap.at);
        self.processed += 1;
        if r.telemetry.pose_error.is_none() {
            self.frames_with_pose += 1;
        }
        self.last_t_us = r.t_us;
        self.detections += r.insulators.len();
        let secs = f0.elapsed().as_secs_f64();
        let fps = if secs > 0.0 {
            self.processed.saturating_sub(1) as f64 / secs
        } else {
            0.0
        };
        let dropped_per_link: Vec<u64> = shared
            .dropped
            .iter()
            .map(|d| d.load(Ordering::Relaxed))
            .collect();
        let stage_ms: BTreeMap<String, f64> = [
            ("depth", r.work.depth.ms),
            ("detect", r.work.ms),
            ("position", r.position_ms),
            (
                "output",
                shared.counters[3].last_us.load(Ordering::Relaxed) as f64 / 1e3,
            ),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let veg_health = self.veg.as_ref().map(|v| v.health());
        let mut stage_ms = stage_ms;
        if let Some(v) = &veg_health {
            stage_ms.insert("vegetation".into(), v.last_ms);
        }
        let health = Health {
            t_us: r.t_us,
            captured: shared.captured.load(Ordering::Relaxed),
            processed: self.processed,
            skipped: shared.skipped.load(Ordering::Relaxed),
            dropped: dropped_per_link.iter().sum(),
            dropped_per_link,
            queue_depths,
            fps,
            last_latency_ms: r.latency_ms,
            stage_ms,
            telemetry: r.telemetry.clone(),
            vegetation: veg_health,
        };
        self.call(|s| s.on_health(&health));
        self.call(|s| s.on_frame_result(r));
        // A live link learns of the landing while flying: ask again until one is known.
        if self.landing.is_none() {
            self.landing = self.telemetry.landing_t_us();
        }
        if let (Some(tl), false) = (self.landing, self.landed_done) {
            if r.t_us >= tl {
                self.landed_done = true;
                self.call(|s| s.on_landing(tl));
            }
        }
        let ms = ms_since(t);
        self.lat.push(ms);
        shared.counters[3].record((ms * 1e3) as u64);
        self.e2e.push(ms_since(r.work.depth.cap.at));
    }

    fn finish(
        mut self,
        stopped: bool,
        shared: &Shared,
        stage_lat: [Vec<f64>; 3],
        t_start: Instant,
    ) -> (RunSummary, Vec<Box<dyn Sink>>) {
        let stop_reason = if stopped {
            "stopped"
        } else {
            "end of recording"
        };
        // A live link saw the landing after the last frame (the camera stops before the wheels touch):
        // it still closes the flight as a landing. A recording's landing beyond the frames does not.
        if self.landing.is_none() {
            self.landing = self.telemetry.landing_t_us();
        }
        if let (Some(tl), false, true) = (
            self.landing,
            self.landed_done,
            self.telemetry.landing_has_happened(),
        ) {
            self.landed_done = true;
            self.call(|s| s.on_landing(tl));
        }
        let last = self.last_t_us;
        // A recording usually stops a little before touchdown: when the telemetry has the landing and
        // the stream simply ended, the flight did land — write the landing report as in flight.
        if let (Some(tl), false, false) = (self.landing, self.landed_done, stopped) {
            self.landed_done = true;
            self.call(|s| s.on_landing(tl));
        }
        self.call(|s| s.finish(stop_reason, last));
        let dropped_per_link: Vec<u64> = shared
            .dropped
            .iter()
            .map(|d| d.load(Ordering::Relaxed))
            .collect();
        let [d, de, p] = stage_lat;
        let stages = STAGES
            .iter()
            .zip([&d, &de, &p, &self.lat])
            .map(|(n, v)| (n.to_string(), percentiles(v)))
            .collect();
        let failed = STAGES
            .iter()
            .zip(&shared.counters)
            .map(|(n, c)| (n.to_string(), c.failed.load(Ordering::Relaxed)))
            .collect();
        let summary = RunSummary {
            captured: shared.captured.load(Ordering::Relaxed),
            skipped: shared.skipped.load(Ordering::Relaxed),
            processed: self.processed,
            dropped: dropped_per_link.iter().sum(),
            dropped_per_link,
            failed,
            stages,
            end_to_end: percentiles(&self.e2e),
            wall_s: t_start.elapsed().as_secs_f64(),
            fps: self
                .first_at
                .map(|f| self.processed as f64 / f.elapsed().as_secs_f64().max(1e-9))
                .unwrap_or(0.0),
            detections: self.detections,
            sightings: self.sightings,
            findings: self.finding_ids.len(),
            alarms: self.alarms,
            landing_t_us: self.landing,
            stop_reason: stop_reason.into(),
            sink_errors: self.sink_errors,
            marks: self.marks,
            frames_with_pose: self.frames_with_pose,
            vegetation: self.veg.map(|v| {
                let mut s = v.summary;
                let p = percentiles(&v.lat);
                s.frames = v.counters.done.load(Ordering::Relaxed);
                s.failed = v.counters.failed.load(Ordering::Relaxed);
                s.no_pose = v.counters.no_pose.load(Ordering::Relaxed);
                s.held = v.counters.held.load(Ordering::Relaxed);
                s.dropped = v.dropped.load(Ordering::Relaxed).saturating_sub(s.held);
                s.p50_ms = p.p50_ms;
                s.mean_ms = p.mean_ms;
                s
            }),
        };
        (summary, self.sinks)
    }
}

/// Counters and one timing list of a stage thread.
fn stage_loop<I, O>(
    rx: Receiver<I>,
    link: Link<Arc<O>>,
    tap: Option<Link<Arc<O>>>,
    shared: Arc<Shared>,
    k: usize,
    index_of: impl Fn(&I) -> u64,
    f: impl Fn(I) -> Result<O, PipelineError>,
) -> Vec<f64> {
    let mut lat = Vec::new();
    for item in rx {
        let t = Instant::now();
        let idx = index_of(&item);
        match f(item) {
            Ok(o) => {
                let ms = ms_since(t);
                lat.push(ms);
                shared.counters[k].record((ms * 1e3) as u64);
                let o = Arc::new(o);
                // A side stage (vegetation) that stopped must not stop this one: its link result is ignored.
                if let Some(t) = &tap {
                    t.send(o.clone());
                }
                if !link.send(o) {
                    break;
                }
            }
            Err(e) => {
                shared.counters[k].failed.fetch_add(1, Ordering::Relaxed);
                tracing::error!(
                    frame = idx,
                    "{} stage failed: {e}; frame skipped",
                    STAGES[k]
                );
            }
        }
    }
    lat
}

/// What a run is made of, once the pipeline is taken apart.
type Parts = (
    Arc<Stages>,
    Vec<Box<dyn Sink>>,
    Arc<AtomicBool>,
    PipelineConfig,
);

impl Pipeline {
    fn parts(self) -> Result<Parts, PipelineError> {
        let Pipeline {
            config,
            rig,
            telemetry,
            sinks,
            stop,
            slow_depth_ms,
        } = self;
        let stages = Stages {
            rectifier: rig.rectifier()?,
            estimator: DepthEstimator::new(config.depth.clone())?,
            detector: InsulatorDetector::new(config.detector.clone())?,
            rig,
            telemetry,
            mount: config.mount,
            max_range_m: config.max_range_m,
            association: config.association,
            slow_depth_ms,
        };
        Ok((Arc::new(stages), sinks, stop, config))
    }

    /// Run until the source ends or `stop` is set, one thread per stage. Sinks get `finish` last; a sink
    /// error is logged and counted and the pipeline goes on (a full disk must not lose the frames in flight).
    pub fn run(
        self,
        source: Box<dyn StereoSource>,
    ) -> Result<(RunSummary, Vec<Box<dyn Sink>>), PipelineError> {
        self.run_with_control(source, crossbeam_channel::never())
    }

    /// [`Pipeline::run`], also serving the window's requests (`control`: operator marks) on the output
    /// thread, between frames and while none arrive (a paused replay still takes marks).
    pub fn run_with_control(
        self,
        mut source: Box<dyn StereoSource>,
        control: Receiver<Control>,
    ) -> Result<(RunSummary, Vec<Box<dyn Sink>>), PipelineError> {
        let t_start = Instant::now();
        let (stages, sinks, stop, config) = self.parts()?;
        source.set_stop(stop.clone());
        let cap = config.queue_len;
        let (l0, r0) = Link::<Arc<Captured>>::new(cap, config.policy);
        let (l1, r1) = Link::<Arc<DepthOut>>::new(cap, config.policy);
        let (l2, r2) = Link::<Arc<DetectOut>>::new(cap, config.policy);
        let (l3, r3) = Link::<FrameResult>::new(cap, config.policy);
        let shared = Arc::new(Shared {
            counters: (0..STAGES.len())
                .map(|_| StageCounters::default())
                .collect(),
            captured: AtomicU64::new(0),
            skipped: AtomicU64::new(0),
            dropped: vec![l0.dropped(), l1.dropped(), l2.dropped(), l3.dropped()],
        });
        let probe = (r0.clone(), r1.clone(), r2.clone(), r3.clone());

        let h_cap = {
            let (shared, stop) = (shared.clone(), stop.clone());
            spawn("capture", move || {
                while !stop.load(Ordering::Acquire) {
                    match source.next() {
                        Next::Frame(frame) => {
                            shared.captured.fetch_add(1, Ordering::Relaxed);
                            if !l0.send(Arc::new(Captured {
                                frame,
                                at: Instant::now(),
                            })) {
                                break;
                            }
                        }
                        Next::Skipped(e) => {
                            shared.skipped.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("{e}");
                        }
                        Next::End => break,
                    }
                }
                stop.load(Ordering::Acquire)
            })?
        };
        // The vegetation stage: fed by a short drop-oldest queue, results on their own unbounded channel.
        let (veg_link, veg_rx, h_veg, veg_state) = match config.vegetation.clone() {
            Some(setup) => {
                let (l, r, hold) = vegetation::link(setup.lossless);
                let counters = Arc::new(vegetation::VegetationCounters::default());
                let (tx, rx) = crossbeam_channel::unbounded::<VegetationEvent>();
                let state = VegState {
                    counters: counters.clone(),
                    dropped: l.dropped(),
                    rig: stages.rig.clone(),
                    mount: stages.mount,
                    latest: None,
                    first_at: None,
                    summary: VegetationSummary::default(),
                    lat: Vec::new(),
                };
                let th = vegetation::VegThread {
                    setup,
                    rig: (*stages.rig).clone(),
                    mount: stages.mount,
                    telemetry: stages.telemetry.clone(),
                    counters,
                    stop: stop.clone(),
                    hold,
                };
                let h = spawn("vegetation", move || th.run(r, tx))?;
                (Some(l), rx, Some(h), Some(state))
            }
            None => (None, crossbeam_channel::never(), None, None),
        };
        let h_depth = {
            let (shared, st) = (shared.clone(), stages.clone());
            spawn("depth", move || {
                stage_loop(
                    r0,
                    l1,
                    veg_link,
                    shared,
                    0,
                    |c: &Arc<Captured>| c.frame.index,
                    |c| st.depth(c),
                )
            })?
        };
        let h_detect = {
            let (shared, st) = (shared.clone(), stages.clone());
            spawn("detect", move || {
                stage_loop(
                    r1,
                    l2,
                    None,
                    shared,
                    1,
                    |d: &Arc<DepthOut>| d.cap.frame.index,
                    |d| st.detect(d),
                )
            })?
        };
        // Findings and alarms must never be dropped: they travel on their own unbounded channel, sent
        // before their frame; only the frame itself (overlay material) may be dropped at the last link.
        let (ev_tx, ev_rx) = crossbeam_channel::unbounded::<(u64, Vec<FindingEvent>, Vec<Alarm>)>();
        let h_pos = {
            let (shared, st) = (shared.clone(), stages.clone());
            spawn("position", move || {
                let mut lat = Vec::new();
                let mut ps = PositionState::default();
                for w in r2 {
                    let (r, events, alarms) = st.position(w, &mut ps);
                    lat.push(r.position_ms);
                    shared.counters[2].record((r.position_ms * 1e3) as u64);
                    if ev_tx.send((r.index, events, alarms)).is_err() || !l3.send(r) {
                        break;
                    }
                }
                lat
            })?
        };

        let mut out = Output::new(sinks, stages.telemetry.clone());
        out.veg = veg_state;
        let mut ctl = control;
        let mut veg_rx = veg_rx;
        let mut veg_open = h_veg.is_some();
        loop {
            let mut closed = false;
            let r = crossbeam_channel::select! {
                recv(r3) -> r => Some(r),
                recv(veg_rx) -> v => {
                    match v {
                        Ok(v) => out.vegetation(v),
                        // The stage ended (configuration error or end of input): frames only from now on.
                        Err(_) => {
                            veg_open = false;
                            veg_rx = crossbeam_channel::never();
                        }
                    }
                    None
                }
                recv(ctl) -> m => {
                    match m {
                        Ok(m) => out.control(m),
                        Err(_) => closed = true,
                    }
                    None
                }
            };
            if closed {
                // The window is gone: frames only from now on.
                ctl = crossbeam_channel::never();
            }
            let Some(r) = r else { continue };
            let Ok(r) = r else { break };
            while let Ok((idx, evs, als)) = ev_rx.try_recv() {
                out.events(&evs, &als);
                if idx >= r.index {
                    break;
                }
            }
            let q = vec![probe.0.len(), probe.1.len(), probe.2.len(), probe.3.len()];
            out.frame(&r, &shared, q);
        }
        // Marks sent while the last frames drained.
        while let Ok(m) = ctl.try_recv() {
            out.control(m);
        }
        for (_, evs, als) in ev_rx.iter() {
            out.events(&evs, &als);
        }
        // The vegetation stage finishes the pair it holds (it starts no new one after a stop).
        if veg_open {
            for v in veg_rx.iter() {
                out.vegetation(v);
            }
        }
        if let Some(h) = h_veg {
            let lat = h
                .join()
                .map_err(|_| PipelineError::Panicked("vegetation"))?;
            if let Some(v) = out.veg.as_mut() {
                v.lat = lat;
            }
        }
        let stopped = h_cap
            .join()
            .map_err(|_| PipelineError::Panicked("capture"))?;
        let d = h_depth
            .join()
            .map_err(|_| PipelineError::Panicked("depth"))?;
        let de = h_detect
            .join()
            .map_err(|_| PipelineError::Panicked("detect"))?;
        let p = h_pos
            .join()
            .map_err(|_| PipelineError::Panicked("position"))?;
        Ok(out.finish(stopped, &shared, [d, de, p], t_start))
    }

    /// The peer for the benchmark: the same stages and sinks, back to back on the calling thread, every
    /// frame processed (nothing dropped). Same summary as [`Pipeline::run`].
    pub fn run_sequential(
        self,
        mut source: Box<dyn StereoSource>,
    ) -> Result<(RunSummary, Vec<Box<dyn Sink>>), PipelineError> {
        let t_start = Instant::now();
        let (stages, sinks, stop, config) = self.parts()?;
        source.set_stop(stop.clone());
        if config.vegetation.is_some() {
            // The peer measures the insulator path; the vegetation stage exists only as its own thread.
            tracing::info!("one-thread run: the vegetation stage is not run");
        }
        let shared = Shared {
            counters: (0..STAGES.len())
                .map(|_| StageCounters::default())
                .collect(),
            captured: AtomicU64::new(0),
            skipped: AtomicU64::new(0),
            dropped: (0..4).map(|_| Arc::new(AtomicU64::new(0))).collect(),
        };
        let mut out = Output::new(sinks, stages.telemetry.clone());
        let mut ps = PositionState::default();
        let (mut ld, mut lde, mut lp) = (Vec::new(), Vec::new(), Vec::new());
        while !stop.load(Ordering::Acquire) {
            let frame = match source.next() {
                Next::Frame(f) => f,
                Next::Skipped(e) => {
                    shared.skipped.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("{e}");
                    continue;
                }
                Next::End => break,
            };
            shared.captured.fetch_add(1, Ordering::Relaxed);
            let idx = frame.index;
            let res = stages
                .depth(Arc::new(Captured {
                    frame,
                    at: Instant::now(),
                }))
                .map_err(|e| (0, e))
                .and_then(|d| {
                    ld.push(d.ms);
                    stages.detect(Arc::new(d)).map_err(|e| (1, e))
                });
            match res {
                Ok(w) => {
                    lde.push(w.ms);
                    let (r, evs, als) = stages.position(Arc::new(w), &mut ps);
                    lp.push(r.position_ms);
                    out.events(&evs, &als);
                    out.frame(&r, &shared, vec![0; 4]);
                }
                Err((k, e)) => {
                    shared.counters[k].failed.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(
                        frame = idx,
                        "{} stage failed: {e}; frame skipped",
                        STAGES[k]
                    );
                }
            }
        }
        let stopped = stop.load(Ordering::Acquire);
        Ok(out.finish(stopped, &shared, [ld, lde, lp], t_start))
    }
}
