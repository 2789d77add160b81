//! Replay of a recorded flight folder through the pipeline, with the journal, log and overlay sinks; the
//! outputs go to a separate folder (default `<flight>/run/`), the recording itself is only read.

use super::{
    DropPolicy, JournalSink, LogSink, Pipeline, PipelineConfig, PipelineError, ReplayTelemetry,
    RunSummary, Sink,
};
use crate::capture::{FlightFolder, Pace};
use crate::geo::MountConfig;
use crate::journal::FlightInfo;
use crate::overlay::OverlaySink;
use crate::stereo::StereoRig;
use nalgebra::Vector3;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Output folder (default `<flight>/run`).
    pub out: Option<PathBuf>,
    pub pace: Pace,
    pub policy: DropPolicy,
    /// Write every N-th overlay frame (1 = all, 0 = none).
    pub overlay_every: u64,
    pub queue_len: usize,
    /// Test hook, see [`Pipeline::slow_depth_ms`].
    pub slow_depth_ms: u64,
    /// Log a health line every N processed frames.
    pub log_every: u64,
    /// Overlay frames as PNG instead of JPEG.
    pub overlay_png: bool,
    /// Run the stages back to back on one thread (the benchmark's peer) instead of one thread each.
    pub sequential: bool,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self {
            out: None,
            pace: Pace::Recorded { speed: 1.0 },
            policy: DropPolicy::DropOldest,
            overlay_every: 1,
            queue_len: 2,
            slow_depth_ms: 0,
            log_every: 10,
            overlay_png: false,
            sequential: false,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ReplayOutcome {
    pub out: PathBuf,
    pub summary: RunSummary,
    pub overlay_frames: usize,
    pub overlay_dir: PathBuf,
    pub report_html: Option<PathBuf>,
    pub journal: PathBuf,
    pub image_width: u32,
    pub image_height: u32,
}

fn json(path: &Path) -> Result<serde_json::Value, PipelineError> {
    let text = std::fs::read_to_string(path).map_err(|source| PipelineError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| PipelineError::Flight {
        path: path.to_path_buf(),
        reason: format!("not JSON: {e}"),
    })
}

/// Replay `flight` (manifest.json, left/, right/, flight.tlog, rig.yml[, ground_truth.json]).
pub fn replay(
    flight: &Path,
    opts: &ReplayOptions,
    stop: Arc<AtomicBool>,
) -> Result<ReplayOutcome, PipelineError> {
    let manifest = json(&flight.join("manifest.json"))?;
    let rel = |k: &str, d: &str| flight.join(manifest.get(k).and_then(|v| v.as_str()).unwrap_or(d));
    let rig = StereoRig::load(&rel("rig", "rig.yml"))?;
    // The mount (gimbal below the body origin, left camera half a baseline left of the gimbal centre) is
    // part of the rig's installation; a simulator recording states it in ground_truth.json.
    let gimbal_down_m = json(&rel("ground_truth", "ground_truth.json"))
        .ok()
        .and_then(|g| g["rig"]["gimbal_down_m"].as_f64())
        .unwrap_or(0.0);
    let mount = MountConfig {
        gimbal_in_body_m: Vector3::new(0.0, 0.0, gimbal_down_m),
        cam_in_gimbal_m: Vector3::new(0.0, -0.5 * rig.baseline_m(), 0.0),
        ..MountConfig::default()
    };
    let telemetry = ReplayTelemetry::from_tlog(&rel("tlog", "flight.tlog"))?;
    let source = FlightFolder::open(flight, opts.pace)?;
    let (w, h) = (rig.image_width, rig.image_height);
    let out = opts.out.clone().unwrap_or_else(|| flight.join("run"));
    let t0 = source.stamps_us().first().copied().unwrap_or(0);
    let info = FlightInfo {
        flight: flight
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        t_us: t0 as i64,
        software: format!("linescout {} replay", env!("CARGO_PKG_VERSION")),
        rig_file: Some(rel("rig", "rig.yml").display().to_string()),
        // Absolute, so the report finds them from the output folder wherever that is.
        tlog: std::path::absolute(rel("tlog", "flight.tlog"))
            .ok()
            .map(|p| p.display().to_string()),
        line_file: ["line.toml", "line.json"]
            .iter()
            .map(|n| flight.join(n))
            .find(|p| p.is_file())
            .and_then(|p| std::path::absolute(p).ok())
            .map(|p| p.display().to_string()),
        ..FlightInfo::default()
    };
    let journal = JournalSink::create(&out, info)?;
    let overlay_dir = out.join("overlay");
    let mut sinks: Vec<Box<dyn Sink>> = vec![
        Box::new(LogSink {
            every: opts.log_every,
        }),
        Box::new(journal),
    ];
    if opts.overlay_every > 0 {
        let o = OverlaySink::new(&overlay_dir, opts.overlay_every)?;
        sinks.push(Box::new(if opts.overlay_png { o.png() } else { o }));
    }
    let pipeline = Pipeline {
        config: PipelineConfig {
            queue_len: opts.queue_len,
            policy: opts.policy,
            mount,
            ..PipelineConfig::default()
        },
        rig: Arc::new(rig),
        telemetry: Arc::new(telemetry),
        sinks,
        stop,
        slow_depth_ms: opts.slow_depth_ms,
    };
    let (summary, _sinks) = if opts.sequential {
        pipeline.run_sequential(Box::new(source))?
    } else {
        pipeline.run(Box::new(source))?
    };
    let overlay_frames = std::fs::read_dir(&overlay_dir)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter(|e| {
                    e.path()
                        .extension()
                        .is_some_and(|x| x == "jpg" || x == "png")
                })
                .count()
        })
        .unwrap_or(0);
    let html = out.join("report").join("report.html");
    Ok(ReplayOutcome {
        journal: out.join(crate::journal::JOURNAL_FILE),
        out,
        summary,
        overlay_frames,
        overlay_dir,
        report_html: html.exists().then_some(html),
        image_width: w,
        image_height: h,
    })
}
