//! The vegetation/line stage as a pipeline thread.
//!
//! ```text
//! depth ─[veg link: VEG_QUEUE_PAIRS deep, drop-oldest]→ vegetation (VegetationStage::process)
//!                                                         ─[events, unbounded]→ output (sinks)
//! ```
//!
//! Owns: the stage thread, its drop-oldest input queue, its counters, the tree-box source choice (the CNN of
//! `crate::trees` when model and runtime load, else lines only, said once), the ground frame anchored at
//! the first pose, and [`VegetationView`] — the stage's 3-D spans and trees projected into a newer frame
//! for the overlay. Must not touch the vegetation algorithm (`crate::vegetation` is called as it is) or the
//! tree network (`crate::trees`).
//!
//! The stage runs slower than the insulator path (0.1–1 s per pair, seconds on a weak PC), so its input
//! is a short queue that drops its oldest pair when full, whatever the run's drop policy: a lossless
//! replay still never waits on it. The queue (not a latest-only slot) absorbs the bursts — a frame full
//! of tree boxes costs 4× a bare one — that made it skip the very pair that would have confirmed a
//! violating tree (seen in two consecutive pairs of the demo); under sustained overload it still keeps
//! up by dropping, at most `VEG_QUEUE_PAIRS` pairs behind. The pair right after the one in work is kept
//! aside when dropped, and taken back when that one saw a tree that another sighting must confirm; when
//! it is not needed it stays aside until the next pair is done, which may need it (the tree first seen
//! in its second pair).

use super::{Alarm, DepthOut, Link, SuccessorHold, TelemetrySource};
use crate::geo::{Geodetic, MountConfig, UavPose};
use crate::journal::Sighting;
use crate::stereo::StereoRig;
use crate::vegetation::{
    ClearanceSeverity, ClearanceTable, FrameInput, GroundFrame, KnownTower, TreeBoxSource,
    VegetationConfig, VegetationError, VegetationOut, VegetationStage,
};
use crossbeam_channel::{Receiver, Sender};
use nalgebra::Point3;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// Where the stage's tree boxes come from.
#[derive(Debug, Clone)]
pub enum TreeBoxChoice {
    /// The CNN (`crate::trees`); falls back to lines only (logged once) when model or runtime do not load.
    Cnn { model: PathBuf, ort_lib: PathBuf },
    /// Conductors only.
    None,
    /// Any other source, built on the stage's thread (tests, oracle boxes of a simulator flight).
    Custom(TreeBoxFactory),
}

/// Builds a tree-box source on the vegetation thread.
#[derive(Clone)]
pub struct TreeBoxFactory(pub Arc<dyn Fn() -> Box<dyn TreeBoxSource> + Send + Sync>);

impl std::fmt::Debug for TreeBoxFactory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TreeBoxFactory(..)")
    }
}

impl TreeBoxChoice {
    /// `cnn` or `none` (command-line spelling).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "cnn" => Some(Self::default()),
            "none" => Some(Self::None),
            _ => None,
        }
    }
}

impl Default for TreeBoxChoice {
    fn default() -> Self {
        Self::Cnn {
            model: PathBuf::from(crate::trees::DEFAULT_MODEL),
            ort_lib: crate::trees::ort_lib_path(None),
        }
    }
}

/// What the vegetation stage of a run needs (besides the rig and mount of the pipeline).
#[derive(Debug, Clone)]
pub struct VegetationSetup {
    pub line_voltage_kv: f64,
    pub table: ClearanceTable,
    pub boxes: TreeBoxChoice,
    /// Take-off pad height above the ground (m): the ground frame sits this far below home.
    pub home_agl_m: f64,
    pub max_range_m: f64,
    /// Test hook: extra delay per processed pair (ms), to show a slow stage never holds the others up.
    pub slow_ms: u64,
    /// Every pair through the stage (its link blocks instead of dropping): for evaluations of a recording
    /// only — the insulator path then runs at the vegetation stage's pace. Never for a live flight.
    pub lossless: bool,
    /// The line's towers (from the line file): tree boxes on their lattice are dropped.
    pub towers: Vec<KnownTower>,
}

impl VegetationSetup {
    pub fn new(line_voltage_kv: f64) -> Self {
        Self {
            line_voltage_kv,
            table: ClearanceTable::default_fac003(),
            boxes: TreeBoxChoice::default(),
            home_agl_m: 0.3,
            max_range_m: 120.0,
            slow_ms: 0,
            lossless: false,
            towers: Vec::new(),
        }
    }

    /// The line's voltage from its line file (`line.toml` / `line.json`, `voltage_kv`). `Err` says why the
    /// stage cannot run (so the caller can log it and run without it).
    pub fn from_line_file(path: Option<&Path>) -> Result<Self, String> {
        let p = path.ok_or("no line file (line.toml with voltage_kv) for the clearance table")?;
        let line = crate::report::line::LineFile::load(p).map_err(|e| format!("{e}"))?;
        let kv = line.voltage_kv.ok_or_else(|| {
            format!(
                "{}: no voltage_kv (the clearance table needs the line voltage)",
                p.display()
            )
        })?;
        let mut setup = Self::new(kv);
        setup.towers = known_towers(&line);
        Ok(setup)
    }
}

/// The line file's towers, for the vegetation stage's tower exclusion and phase geometry.
pub fn known_towers(line: &crate::report::line::LineFile) -> Vec<KnownTower> {
    line.towers
        .iter()
        .enumerate()
        .map(|(i, t)| KnownTower {
            lat_deg: t.lat_deg,
            lon_deg: t.lon_deg,
            base_alt_m: t.base_alt_m,
            height_m: t.height_m,
            phases: line.tower_phases(i).to_vec(),
        })
        .collect()
}

pub use crate::trees::boxes::CnnTreeBoxes;

/// Live counters of the vegetation stage (atomics, read by the output stage).
#[derive(Debug, Default)]
pub struct VegetationCounters {
    pub done: AtomicU64,
    pub failed: AtomicU64,
    /// Pairs without a pose at their instant (not processed: a pair needs its place in the ground frame).
    pub no_pose: AtomicU64,
    /// Dropped pairs taken back from the link's hold to confirm a tree seen in the pair before.
    pub held: AtomicU64,
    pub last_us: AtomicU64,
    pub sum_us: AtomicU64,
}

/// One processed pair, sent to the output stage (never dropped: it carries alarms and sightings).
pub struct VegetationEvent {
    pub out: Arc<VegetationOut>,
    pub frame: GroundFrame,
    /// Where the tree boxes came from ("cnn", "none").
    pub boxes_label: String,
}

/// What the vegetation stage thread reports at its end.
#[derive(Debug, Clone, Default, Serialize)]
pub struct VegetationSummary {
    /// Pairs processed by the stage.
    pub frames: u64,
    /// Pairs it never took (dropped, oldest first, from its full input queue).
    pub dropped: u64,
    /// Pairs dropped from the queue but then processed: the pair right after one that saw a tree
    /// within the warning band once (its confirmation).
    pub held: u64,
    pub failed: u64,
    pub no_pose: u64,
    pub tree_boxes: String,
    pub spans: usize,
    pub trees: usize,
    pub clearances: usize,
    pub violations: usize,
    pub alarms: usize,
    pub conductor_sightings: usize,
    pub tree_sightings: usize,
    pub p50_ms: f64,
    pub mean_ms: f64,
    /// Why the stage was off or stopped, when it was.
    pub off_reason: Option<String>,
}

/// The tree-box source of a run: the CNN, or lines only with the reason logged once.
fn tree_boxes(choice: &TreeBoxChoice) -> Box<dyn TreeBoxSource> {
    match choice {
        TreeBoxChoice::None => {
            tracing::info!("vegetation stage: no tree detector asked for, conductors only");
            Box::new(crate::vegetation::NoTreeBoxes)
        }
        TreeBoxChoice::Custom(f) => (f.0)(),
        TreeBoxChoice::Cnn { model, ort_lib } => match CnnTreeBoxes::load(model, ort_lib) {
            Ok(c) => Box::new(c),
            Err(e) => {
                tracing::warn!("vegetation stage runs lines-only (no tree boxes): {e}");
                Box::new(crate::vegetation::NoTreeBoxes)
            }
        },
    }
}

/// Nice this thread to 10: on two cores the seconds-long stage would otherwise take CPU time the
/// insulator stages need (measured: drops at ×4 real time, docs/pipeline.md); at nice 10 the scheduler
/// gives it the idle time first. Linux nice values are per thread. A failure only costs that priority.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid and setpriority have no memory-safety preconditions.
        let rc = unsafe {
            let tid = libc::gettid();
            libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 10)
        };
        if rc != 0 {
            tracing::debug!(
                "vegetation thread keeps its priority: {}",
                std::io::Error::last_os_error()
            );
        }
    }
}

/// The stage thread: takes the rectified pairs in order from its queue, places each with the pose at its
/// instant, processes it.
pub(crate) struct VegThread {
    pub setup: VegetationSetup,
    pub rig: StereoRig,
    pub mount: MountConfig,
    pub telemetry: Arc<dyn TelemetrySource>,
    pub counters: Arc<VegetationCounters>,
    /// After a stop the stage starts no new pair (it may hold one for seconds).
    pub stop: Arc<AtomicBool>,
    /// The successor of the pair in work when the link dropped it.
    pub hold: Arc<PairHold>,
}

impl VegThread {
    pub fn run(self, rx: Receiver<Arc<DepthOut>>, tx: Sender<VegetationEvent>) -> Vec<f64> {
        lower_priority();
        let mut lat = Vec::new();
        let mut boxes = Some(tree_boxes(&self.setup.boxes));
        let mut stage: Option<VegetationStage> = None;
        let mut next: Option<Arc<DepthOut>> = None;
        // The last kept pair that was not taken back: the one right before a later pair in work.
        let mut passed_over: Option<Arc<DepthOut>> = None;
        loop {
            let d = match next.take() {
                Some(d) => d,
                None => match rx.recv() {
                    Ok(d) => d,
                    Err(_) => break,
                },
            };
            self.hold.started();
            if self.stop.load(Ordering::Acquire) {
                continue;
            }
            let t = Instant::now();
            let f = &d.cap.frame;
            if self.setup.slow_ms > 0 {
                std::thread::sleep(std::time::Duration::from_millis(self.setup.slow_ms));
            }
            let pose = match self.telemetry.pose_at_host_us(f.t_us) {
                Ok(p) => p,
                Err(e) => {
                    self.counters.no_pose.fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(frame = f.index, "vegetation: no pose, pair skipped: {e}");
                    continue;
                }
            };
            if stage.is_none() {
                // The ground frame is anchored once, on the ground below home, at the first placed pair.
                let strip = self.telemetry.strip_at(f.t_us);
                let Some(rel) = strip.rel_alt_m else {
                    self.counters.no_pose.fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(
                        frame = f.index,
                        "vegetation: no relative altitude yet, cannot place the ground"
                    );
                    continue;
                };
                let origin = Geodetic::new(
                    pose.position.lat_deg,
                    pose.position.lon_deg,
                    pose.position.alt_m - rel - self.setup.home_agl_m,
                );
                let mut cfg =
                    VegetationConfig::new(self.setup.line_voltage_kv, self.setup.table.clone());
                cfg.max_range_m = self.setup.max_range_m;
                cfg.towers = self.setup.towers.clone();
                cfg.line_altitude_m = Some(origin.alt_m);
                let Some(b) = boxes.take() else { break };
                match VegetationStage::new(
                    self.rig.clone(),
                    self.mount,
                    GroundFrame::new(origin),
                    cfg,
                    b,
                ) {
                    Ok(s) => stage = Some(s),
                    Err(e) => {
                        // A configuration error (no clearance row for this voltage…): it will not get
                        // better with the next pair. Stop the stage, keep the run.
                        self.counters.failed.fetch_add(1, Ordering::Relaxed);
                        tracing::error!("vegetation stage off: {e}");
                        break;
                    }
                }
            }
            let Some(st) = stage.as_mut() else { break };
            let res = st.ground_from_pose(&pose).and_then(|g| {
                st.process(&FrameInput {
                    index: f.index,
                    t_us: f.t_us,
                    left_rect: &d.left_rect,
                    right_rect: &d.right_rect,
                    ground_from_rect: g,
                })
            });
            match res {
                Ok(out) => {
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    lat.push(ms);
                    let c = &self.counters;
                    c.done.fetch_add(1, Ordering::Relaxed);
                    c.last_us.store((ms * 1e3) as u64, Ordering::Relaxed);
                    c.sum_us.fetch_add((ms * 1e3) as u64, Ordering::Relaxed);
                    // A tree seen once within the warning band needs another sighting: the pair
                    // right after this one, if the link dropped it meanwhile, comes next (the demo's
                    // violating tree is in two consecutive pairs; under load the second was lost).
                    // Or the one right before it, dropped while the pair before that was in work
                    // (the demo's violating tree in frames 27 and 28: 27 dropped under 26, 28 the
                    // first sighting — the tree went unconfirmed in some runs); a stage fed one pair
                    // out of order joins it like any other (tracks and trees join by position).
                    let kept = self.hold.take().filter(|k| k.cap.frame.index > f.index);
                    let pending = confirmation_pending(&out);
                    let before = passed_over
                        .take()
                        .filter(|p| p.cap.frame.index + 1 == f.index);
                    let back = match (pending, kept, before) {
                        (true, Some(k), _) => Some((k, "next")),
                        (true, None, Some(p)) => Some((p, "before")),
                        (_, k, _) => {
                            passed_over = k;
                            None
                        }
                    };
                    if let Some((k, which)) = back {
                        c.held.fetch_add(1, Ordering::Relaxed);
                        tracing::debug!(
                            frame = f.index,
                            taken = k.cap.frame.index,
                            "vegetation: the dropped pair {which} is taken back to confirm a tree"
                        );
                        next = Some(k);
                    }
                    let ev = VegetationEvent {
                        out: Arc::new(out),
                        frame: *st.ground_frame(),
                        boxes_label: st.tree_box_label(),
                    };
                    if tx.send(ev).is_err() {
                        break;
                    }
                }
                Err(e) => {
                    self.counters.failed.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(
                        frame = f.index,
                        "vegetation stage failed: {e}; pair skipped"
                    );
                }
            }
        }
        lat
    }
}

/// Pairs the vegetation stage's input holds before it drops the oldest: enough for a burst of slow
/// frames (0.8–1.2 s CNN frames at 2 fps), few enough that its results lag the camera by ≤ 3 s at 2 fps
/// (the overlay projects them into the newer frame it shows).
pub const VEG_QUEUE_PAIRS: usize = 6;

/// The link into the vegetation stage: [`VEG_QUEUE_PAIRS`] deep, dropping the oldest whatever the run's
/// policy, or blocking for a lossless evaluation ([`VegetationSetup::lossless`]).
/// Dropping, it keeps the successor of the pair in work ([`SuccessorHold`]).
pub(crate) fn link(
    lossless: bool,
) -> (Link<Arc<DepthOut>>, Receiver<Arc<DepthOut>>, Arc<PairHold>) {
    let policy = if lossless {
        super::DropPolicy::Block
    } else {
        super::DropPolicy::DropOldest
    };
    let hold = Arc::new(PairHold::default());
    let (l, r) = Link::new(VEG_QUEUE_PAIRS, policy);
    (l.with_hold(hold.clone()), r, hold)
}

/// The vegetation link's kept successor pair.
pub(crate) type PairHold = SuccessorHold<Arc<DepthOut>>;

/// Whether this pair leaves a tree seen within the warning band that another sighting must confirm
/// (an unconfirmed warning or violation among the trees it saw).
fn confirmation_pending(out: &VegetationOut) -> bool {
    out.clearances.iter().any(|c| {
        !c.confirmed && c.severity >= ClearanceSeverity::Warning && out.trees_seen.contains(&c.tree)
    })
}

/// One tree as the overlay draws it, in the frame being shown.
#[derive(Debug, Clone, Serialize)]
pub struct TreeMark {
    pub id: usize,
    /// `[x0, y0, x1, y1]`, rectified left pixels of the shown frame.
    pub rect_px: [f32; 4],
    pub height_m: f64,
    pub clearance_m: Option<f64>,
    pub severity: ClearanceSeverity,
}

/// The vegetation stage's latest state projected into a (newer) shown frame: what the overlay draws.
#[derive(Debug, Clone, Default, Serialize)]
pub struct VegetationView {
    /// Frame the stage last processed, and how much older it is than the shown one (s).
    pub from_frame: u64,
    pub age_s: f64,
    /// Conductor curves as polylines (rectified left pixels of the shown frame; parts behind the camera cut).
    pub conductors_px: Vec<Vec<[f32; 2]>>,
    pub trees: Vec<TreeMark>,
    pub spans: usize,
    pub violations: usize,
    pub tree_boxes: String,
    /// Stage rate: pairs processed per second of wall time so far.
    pub rate_hz: f64,
    pub last_ms: f64,
}

impl VegetationView {
    /// Project `ev` (3-D spans and trees in its ground frame) into the frame of `pose`.
    pub fn project(
        ev: &VegetationEvent,
        rig: &StereoRig,
        mount: &MountConfig,
        pose: &UavPose,
        shown_t_us: u64,
    ) -> Result<Self, VegetationError> {
        let ground_from_rect = ev.frame.ground_from_rect(rig, mount, pose)?;
        // The chain is rigid, so the inverse rotation is the transpose.
        let rect_from_ground_rot = ground_from_rect.rotation.transpose();
        let t = ground_from_rect.translation_m;
        let (w, h) = (rig.image_width as f64, rig.image_height as f64);
        let to_px = |p: &Point3<f64>| -> Option<[f32; 2]> {
            let q = Point3::from(rect_from_ground_rot * (p.coords - t));
            if q.z <= 0.5 {
                return None;
            }
            let px = rig.project_rect_left(&q)?;
            // Keep a margin outside the image so lines leave it, but not points at infinity.
            (px.x > -w && px.x < 2.0 * w && px.y > -h && px.y < 2.0 * h)
                .then_some([px.x as f32, px.y as f32])
        };
        let out = &ev.out;
        let mut conductors_px = Vec::new();
        for s in &out.spans {
            let n = 60;
            let mut poly = Vec::new();
            for k in 0..=n {
                let sv = s.s_min + (s.s_max - s.s_min) * k as f64 / n as f64;
                match to_px(&s.point_at(sv)) {
                    Some(p) => poly.push(p),
                    None if poly.len() >= 2 => conductors_px.push(std::mem::take(&mut poly)),
                    None => poly.clear(),
                }
            }
            if poly.len() >= 2 {
                conductors_px.push(poly);
            }
        }
        let mut trees = Vec::new();
        for te in &out.trees {
            let top = Point3::from(te.top_enu);
            let foot = Point3::new(top.x, top.y, te.ground_z_m);
            let (Some(a), Some(b)) = (to_px(&top), to_px(&foot)) else {
                continue;
            };
            // A crown about 0.6 of the height wide: a box for the label, not a measurement.
            let half = (0.3 * (b[1] - a[1]).abs()).max(6.0);
            let cx = 0.5 * (a[0] + b[0]);
            let c = out.clearances.iter().find(|c| c.tree == te.id);
            trees.push(TreeMark {
                id: te.id,
                rect_px: [cx - half, a[1].min(b[1]), cx + half, a[1].max(b[1])],
                height_m: te.height_m,
                clearance_m: c.map(|c| c.distance_m),
                severity: c.map_or(ClearanceSeverity::Ok, |c| c.severity),
            });
        }
        Ok(Self {
            from_frame: out.index,
            age_s: shown_t_us.saturating_sub(out.t_us) as f64 / 1e6,
            conductors_px,
            trees,
            spans: out.spans.len(),
            violations: out
                .clearances
                .iter()
                .filter(|c| c.severity == ClearanceSeverity::Violation)
                .count(),
            tree_boxes: ev.boxes_label.clone(),
            rate_hz: 0.0,
            last_ms: out.ms,
        })
    }
}

/// Kind counts of a vegetation event's sightings (conductor, vegetation).
pub(crate) fn sighting_counts(s: &[Sighting]) -> (usize, usize) {
    use crate::journal::FindingKind;
    (
        s.iter()
            .filter(|x| x.kind == FindingKind::Conductor)
            .count(),
        s.iter()
            .filter(|x| x.kind == FindingKind::Vegetation)
            .count(),
    )
}

/// Alarms of an event (cloned for the sinks).
pub(crate) fn alarms(ev: &VegetationEvent) -> Vec<Alarm> {
    ev.out.alarms.clone()
}
