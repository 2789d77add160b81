//! `linescout replay`, `linescout demo` (the flight) and `linescout bench pipeline`: the binary side of the
//! pipeline, and the pilot window around a run (eframe on the main thread, the run on a background one).

use anyhow::{bail, Context, Result};
use clap::Args;
use linescout::capture::Pace;
use linescout::overlay::window::{self, WindowControls, WindowOptions, WindowOut, WindowShared};
use linescout::overlay::LayerMask;
use linescout::pipeline::replay::{
    replay as run_replay, replay_with, ReplayOptions, ReplayOutcome, RunHooks,
};
use linescout::pipeline::{DropPolicy, RunSummary};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Args)]
pub struct ReplayArgs {
    /// Recorded flight folder (manifest.json, left/, right/, flight.tlog, rig.yml).
    pub flight: PathBuf,
    /// Output folder for journal, evidence, overlay frames and report (default <flight>/run).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// As fast as possible and lossless (no frame dropped) instead of at recorded speed.
    #[arg(long)]
    pub fast: bool,
    /// Recorded-speed multiplier (ignored with --fast).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Write every N-th overlay frame (0 = none).
    #[arg(long, default_value_t = 1)]
    pub overlay_every: u64,
    /// Overlay frames as PNG (lossless) instead of JPEG.
    #[arg(long)]
    pub png: bool,
    /// Capacity of each inter-stage queue.
    #[arg(long, default_value_t = 2)]
    pub queue: usize,
    #[command(flatten)]
    pub window: WindowArgs,
    #[command(flatten)]
    pub vegetation: VegetationArgs,
    #[arg(long)]
    pub json: bool,
}

/// The vegetation/line stage's switches (shared by `replay` and `demo`).
#[derive(Args, Clone)]
pub struct VegetationArgs {
    /// Do not run the vegetation/line stage (conductor spans, trees, clearance).
    #[arg(long)]
    pub no_vegetation: bool,
    /// Tree boxes for the vegetation stage: `cnn` (the tree detector; lines only if its model or runtime
    /// is missing) or `none` (conductors only).
    #[arg(long, default_value = "cnn", value_parser = ["cnn", "none"])]
    pub tree_boxes: String,
}

impl VegetationArgs {
    fn choice(&self) -> linescout::pipeline::vegetation::TreeBoxChoice {
        linescout::pipeline::vegetation::TreeBoxChoice::parse(&self.tree_boxes).unwrap_or_default()
    }
}

/// One line about the vegetation stage of a run.
fn vegetation_line(s: &RunSummary) -> String {
    match &s.vegetation {
        None => "  vegetation: off".into(),
        Some(v) => format!(
            "  vegetation: {} pairs processed ({} skipped for newer ones, {} taken back to confirm a tree, {} without pose, \
             {} failed), p50 {:.0} ms; tree boxes: {}; {} spans, {} trees, {} clearances ({} violations), {} alarms",
            v.frames,
            v.dropped,
            v.held,
            v.no_pose,
            v.failed,
            v.p50_ms,
            v.tree_boxes,
            v.spans,
            v.trees,
            v.clearances,
            v.violations,
            v.alarms
        ),
    }
}

/// The pilot window's options (shared by `replay` and `demo`).
#[derive(Args, Clone)]
pub struct WindowArgs {
    /// No window: everything else runs the same (automatic when DISPLAY is not set).
    #[arg(long)]
    pub headless: bool,
    /// Open the window full screen (toggle with F).
    #[arg(long)]
    pub fullscreen: bool,
    /// Keep the window open on the last frame after the run until Q (the default closes it).
    #[arg(long)]
    pub hold: bool,
}

impl WindowArgs {
    fn wanted(&self) -> bool {
        if self.headless {
            return false;
        }
        if !window::display_available() {
            tracing::info!("no DISPLAY: running headless");
            return false;
        }
        true
    }
}

/// Run `body` (the pipeline) with the pilot window when one is wanted: the window owns the main thread,
/// `body` runs on a background thread and gets the hooks (window output, layers, pause, marks). Closing
/// the window stops the run cleanly; the run's end closes the window (unless `--hold`). Without a window,
/// `body` runs here with empty hooks.
pub(crate) fn with_window<T: Send + 'static>(
    w: &WindowArgs,
    title: &str,
    live: bool,
    stop: Arc<AtomicBool>,
    body: impl FnOnce(RunHooks) -> Result<T> + Send + 'static,
    note: impl Fn(&T) -> String + Send + 'static,
) -> Result<T> {
    if !w.wanted() {
        return body(RunHooks::default());
    }
    let shared = WindowShared::new();
    let layers = LayerMask::default();
    let pause = Arc::new(AtomicBool::new(false));
    let (ctl_tx, ctl_rx) = crossbeam_channel::unbounded();
    let hooks = RunHooks {
        video: vec![Box::new(WindowOut::new(shared.clone()))],
        layers: Some(layers.clone()),
        pause: Some(pause.clone()),
        control: Some(ctl_rx),
    };
    let run = {
        let shared = shared.clone();
        std::thread::Builder::new()
            .name("pipeline".into())
            .spawn(move || {
                let r = body(hooks);
                shared.finish(match &r {
                    Ok(t) => note(t),
                    Err(e) => format!("run failed: {e:#}"),
                });
                r
            })
            .context("starting the pipeline thread")?
    };
    let controls = WindowControls {
        layers,
        pause: pause.clone(),
        stop: stop.clone(),
        control: ctl_tx,
        live,
    };
    let opts = WindowOptions {
        title: title.into(),
        fullscreen: w.fullscreen,
        hold: w.hold,
    };
    if let Err(e) = window::run(shared.clone(), controls, opts) {
        // No GL/X after all: the run goes on headless.
        tracing::error!("{e}; going on headless");
    } else if !shared.done.load(Ordering::Acquire) {
        tracing::warn!("window closed: stopping the run cleanly (journal flushed, report written)");
        stop.store(true, Ordering::Release);
    }
    // A window gone must not leave a paused replay holding forever.
    pause.store(false, Ordering::Release);
    run.join()
        .map_err(|_| anyhow::anyhow!("the pipeline thread panicked"))?
}

/// Ctrl-C / SIGTERM set the flag: capture stops, frames in flight finish, the journal is flushed. A
/// second signal exits at once.
pub(crate) fn stop_flag() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    if let Err(e) = ctrlc::set_handler(move || {
        if s.swap(true, Ordering::AcqRel) {
            // Second signal: the user insists.
            std::process::exit(130);
        }
        tracing::warn!("stop requested: finishing the frames in flight, flushing the journal");
    }) {
        tracing::warn!(
            "cannot install the Ctrl-C/SIGTERM handler ({e}); a signal will kill without flushing"
        );
    }
    stop
}

fn stage_table(s: &RunSummary) {
    println!(
        "  {:<10} {:>6} {:>9} {:>9} {:>9}",
        "stage", "n", "p50 ms", "p95 ms", "mean ms"
    );
    for (k, p) in &s.stages {
        println!(
            "  {:<10} {:>6} {:>9.1} {:>9.1} {:>9.1}",
            k, p.n, p.p50_ms, p.p95_ms, p.mean_ms
        );
    }
    let e = &s.end_to_end;
    println!(
        "  {:<10} {:>6} {:>9.1} {:>9.1} {:>9.1}",
        "end-to-end", e.n, e.p50_ms, e.p95_ms, e.mean_ms
    );
}

pub fn replay(a: ReplayArgs) -> Result<()> {
    if !a.flight.join("manifest.json").exists() {
        bail!(
            "{}: no manifest.json; give a recorded flight folder (see `linescout sim record`)",
            a.flight.display()
        );
    }
    let opts = ReplayOptions {
        out: a.out.clone(),
        pace: if a.fast {
            Pace::Fast
        } else {
            Pace::Recorded { speed: a.speed }
        },
        policy: if a.fast {
            DropPolicy::Block
        } else {
            DropPolicy::DropOldest
        },
        overlay_every: a.overlay_every,
        queue_len: a.queue,
        overlay_png: a.png,
        vegetation: !a.vegetation.no_vegetation,
        tree_boxes: a.vegetation.choice(),
        ..ReplayOptions::default()
    };
    let flight = a.flight.clone();
    let stop = stop_flag();
    let o: ReplayOutcome = with_window(
        &a.window,
        "linescout replay",
        false,
        stop.clone(),
        move |hooks| {
            replay_with(&flight, &opts, stop, hooks)
                .with_context(|| format!("replaying {}", flight.display()))
        },
        |o: &ReplayOutcome| match &o.report_html {
            Some(h) => format!("finished: report {}", h.display()),
            None => "finished (no report, see the log)".into(),
        },
    )?;
    if a.json {
        println!("{}", serde_json::to_string(&o)?);
        return Ok(());
    }
    let s = &o.summary;
    println!(
        "replay of {} ({}x{}) → {}",
        a.flight.display(),
        o.image_width,
        o.image_height,
        o.out.display()
    );
    print_run(s);
    print_files(o.overlay_frames, &o.overlay_dir, &o.journal, &o.report_html);
    println!("  stop: {}", s.stop_reason);
    Ok(())
}

/// What `replay` and `demo` both print about a run: frame counts, rates, results, stages, vegetation.
fn print_run(s: &RunSummary) {
    println!(
        "  frames {} captured, {} skipped (missing/corrupt), {} processed, {} dropped {:?}, failed {:?}",
        s.captured, s.skipped, s.processed, s.dropped, s.dropped_per_link, s.failed
    );
    println!(
        "  {:.1} s wall, {:.2} frames/s; {} detections, {} located sightings, {} findings, {} alarms, {} operator marks",
        s.wall_s, s.fps, s.detections, s.sightings, s.findings, s.alarms, s.marks
    );
    stage_table(s);
    println!("{}", vegetation_line(s));
}

/// Where a run's overlay frames, journal and report are.
fn print_files(frames: usize, dir: &Path, journal: &Path, report: &Option<PathBuf>) {
    println!("  overlay: {frames} frames in {}", dir.display());
    print_outputs(journal, report);
}

/// The journal and report lines (also `fly`'s).
pub(crate) fn print_outputs(journal: &Path, report: &Option<PathBuf>) {
    println!("  journal: {}", journal.display());
    match report {
        Some(h) => println!("  report:  {}", h.display()),
        None => println!("  report:  not written (see the log)"),
    }
}

#[derive(Args)]
pub struct BenchPipelineArgs {
    /// Recorded flight folder(s), one table row each (default flight_logs/demo; `linescout demo` records it).
    #[arg(long, num_args = 1.., default_values = ["flight_logs/demo"])]
    pub data: Vec<PathBuf>,
    /// Rate at which the source offers pairs (the real-time target is 10 pairs/s).
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    #[arg(long, default_value_t = 2)]
    pub queue: usize,
    /// Also run the vegetation stage (off by default: the benchmark measures the insulator path).
    #[arg(long)]
    pub vegetation: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct BenchRow {
    flight: PathBuf,
    width: u32,
    height: u32,
    /// Real-time run: the source offers `offered_hz` pairs/s, the links drop the oldest when a stage lags.
    offered_hz: f64,
    fps: f64,
    latency_ms_p50: f64,
    latency_ms_p95: f64,
    drops: u64,
    /// p50 per stage in the real-time run, ms.
    stages: BTreeMap<String, f64>,
    frames: u64,
    processed: u64,
    skipped: u64,
    /// Lossless, as fast as possible: one thread per stage…
    throughput_fps: f64,
    /// …and the peer: the same stages and sinks back to back on one thread.
    sequential_fps: f64,
    /// throughput_fps / sequential_fps.
    pipeline_vs_sequential: f64,
}

#[derive(Serialize)]
struct BenchReport {
    data: Vec<PathBuf>,
    note: &'static str,
    resolutions: Vec<BenchRow>,
}

fn fresh_dir() -> PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    std::env::temp_dir().join(format!(
        "linescout-bench-pipeline-{}-{nanos}",
        std::process::id()
    ))
}

fn bench_run(dir: &Path, opts: ReplayOptions, stop: &Arc<AtomicBool>) -> Result<ReplayOutcome> {
    let out = fresh_dir();
    let opts = ReplayOptions {
        out: Some(out.clone()),
        log_every: 0,
        ..opts
    };
    let r = run_replay(dir, &opts, stop.clone());
    // Only the folder this run created is removed.
    let _ = std::fs::remove_dir_all(&out);
    r.with_context(|| format!("benchmarking on {}", dir.display()))
}

fn bench_one(dir: &Path, a: &BenchPipelineArgs, stop: &Arc<AtomicBool>) -> Result<BenchRow> {
    let stop = stop.clone();
    let base = ReplayOptions {
        overlay_every: 1,
        queue_len: a.queue,
        vegetation: a.vegetation,
        ..ReplayOptions::default()
    };
    let rt = bench_run(
        dir,
        ReplayOptions {
            pace: Pace::RateHz(a.rate_hz),
            policy: DropPolicy::DropOldest,
            ..base.clone()
        },
        &stop,
    )?;
    let fast = ReplayOptions {
        pace: Pace::Fast,
        policy: DropPolicy::Block,
        ..base
    };
    let thr = bench_run(dir, fast.clone(), &stop)?;
    let seq = bench_run(
        dir,
        ReplayOptions {
            sequential: true,
            ..fast
        },
        &stop,
    )?;
    let s = &rt.summary;
    Ok(BenchRow {
        flight: dir.to_path_buf(),
        width: rt.image_width,
        height: rt.image_height,
        offered_hz: a.rate_hz,
        fps: s.fps,
        latency_ms_p50: s.end_to_end.p50_ms,
        latency_ms_p95: s.end_to_end.p95_ms,
        drops: s.dropped,
        stages: s
            .stages
            .iter()
            .map(|(k, p)| (k.clone(), p.p50_ms))
            .collect(),
        frames: s.captured,
        processed: s.processed,
        skipped: s.skipped,
        throughput_fps: thr.summary.fps,
        sequential_fps: seq.summary.fps,
        pipeline_vs_sequential: thr.summary.fps / seq.summary.fps,
    })
}

pub fn bench_pipeline(a: BenchPipelineArgs) -> Result<()> {
    for d in &a.data {
        if !d.join("manifest.json").exists() {
            bail!("{}: no manifest.json; give a recorded flight folder (`linescout demo` records flight_logs/demo)", d.display());
        }
    }
    let stop = stop_flag();
    let rows = a
        .data
        .iter()
        .map(|d| bench_one(d, &a, &stop))
        .collect::<Result<Vec<_>>>()?;
    let rep = BenchReport {
        data: a.data.clone(),
        note: "wall-clock figures from a machine shared with other jobs; compare ratios within one run",
        resolutions: rows,
    };
    if a.json {
        println!("{}", serde_json::to_string(&rep)?);
        return Ok(());
    }
    println!(
        "pipeline benchmark (source offers {} pairs/s; {})",
        a.rate_hz, rep.note
    );
    println!(
        "{:>11} {:>7} {:>8} {:>8} {:>6} {:>9} {:>9} {:>6}  stages p50 ms (real-time run)",
        "resolution", "fps", "p50 ms", "p95 ms", "drops", "max fps", "1-thread", "ratio"
    );
    for r in &rep.resolutions {
        let st: Vec<String> = r
            .stages
            .iter()
            .map(|(k, v)| format!("{k} {v:.0}"))
            .collect();
        println!(
            "{:>11} {:>7.2} {:>8.0} {:>8.0} {:>6} {:>9.2} {:>9.2} {:>6.2}  {}",
            format!("{}x{}", r.width, r.height),
            r.fps,
            r.latency_ms_p50,
            r.latency_ms_p95,
            r.drops,
            r.throughput_fps,
            r.sequential_fps,
            r.pipeline_vs_sequential,
            st.join(", ")
        );
        println!("{:>11} on {}", "", r.flight.display());
    }
    Ok(())
}

/// `linescout demo`'s run options (the flight itself is recorded or re-used by `sim`).
#[derive(Args, Clone)]
pub struct DemoRunArgs {
    /// Fly this recorded flight folder as it is, instead of recording or re-using --flight-out.
    #[arg(long)]
    pub flight: Option<PathBuf>,
    /// Speed of the vehicle simulator and the camera replay (1 = real time: ≈ 170 s for the demo flight).
    #[arg(long, default_value_t = 4.0)]
    pub speed: f64,
    /// UDP port (127.0.0.1) the onboard side listens on for the vehicle's MAVLink (default: a free one).
    #[arg(long)]
    pub mavlink_port: Option<u16>,
    /// Output folder of the run (default <flight>/demo-run-<unix time>; must not hold a journal yet).
    #[arg(long)]
    pub run_out: Option<PathBuf>,
    /// Write every N-th overlay frame to disk (0 = none).
    #[arg(long, default_value_t = 1)]
    pub overlay_every: u64,
    /// The camera is the simulator itself: render each pair of --scene at --scale when its instant comes
    /// while flying (nothing recorded first; late pairs are skipped when rendering lags the flight).
    #[arg(long, conflicts_with = "flight")]
    pub live_sim: bool,
    /// With --live-sim: render only this many frame times, spread over the flight (default: all).
    #[arg(long, requires = "live_sim")]
    pub frames: Option<usize>,
    #[command(flatten)]
    pub window: WindowArgs,
    #[command(flatten)]
    pub vegetation: VegetationArgs,
}

/// `linescout demo`: record (or re-use) the simulated flight, then fly it end to end.
pub fn demo(scene: &Path, flight: &Path, scale: f64, a: &DemoRunArgs, json: bool) -> Result<()> {
    if a.live_sim {
        let ls = linescout::demo::LiveSimOptions {
            scene: scene.to_path_buf(),
            scale,
            frames: a.frames,
        };
        return flight_demo(flight, a, json, Some(ls));
    }
    if let Some(f) = &a.flight {
        if !f.join("manifest.json").exists() {
            bail!(
                "{}: no manifest.json; give a recorded flight folder (see `linescout sim record`)",
                f.display()
            );
        }
        return flight_demo(f, a, json, None);
    }
    let rec = linescout::sim::record_or_reuse(&linescout::sim::RecordOptions {
        scene: scene.to_path_buf(),
        out: flight.to_path_buf(),
        scale,
        frames: None,
        seed: None,
    })
    .with_context(|| {
        format!(
            "demo flight from {} into {}",
            scene.display(),
            flight.display()
        )
    })?;
    if !json {
        println!(
            "flight {} ({}): {} stereo pairs at {} x {} px, {:.0} s of flight",
            flight.display(),
            if rec.reused { "re-used" } else { "recorded" },
            rec.frames,
            rec.image_width,
            rec.image_height,
            rec.flight_duration_s
        );
    }
    flight_demo(flight, a, json, None)
}

/// The flight demo end to end (after the flight was recorded or re-used).
pub fn flight_demo(
    flight: &Path,
    a: &DemoRunArgs,
    json: bool,
    live_sim: Option<linescout::demo::LiveSimOptions>,
) -> Result<()> {
    use linescout::demo::{run_flight_demo, FlightDemoOptions, FlightDemoOutcome};
    let out = a.run_out.clone().unwrap_or_else(|| {
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        if live_sim.is_some() {
            // Nothing is recorded: the run gets a folder next to the demo flight's.
            flight
                .parent()
                .unwrap_or(Path::new("."))
                .join(format!("live-sim-run-{secs}"))
        } else {
            flight.join(format!("demo-run-{secs}"))
        }
    });
    let opts = FlightDemoOptions {
        flight: flight.to_path_buf(),
        out,
        speed: a.speed,
        port: a.mavlink_port,
        overlay_every: a.overlay_every,
        log_every: if json { 0 } else { 10 },
        vegetation: !a.vegetation.no_vegetation,
        tree_boxes: a.vegetation.choice(),
        live_sim,
        ..FlightDemoOptions::default()
    };
    let stop = stop_flag();
    let o: FlightDemoOutcome = with_window(
        &a.window,
        "linescout demo",
        true,
        stop.clone(),
        move |hooks| {
            run_flight_demo(&opts, stop, hooks)
                .with_context(|| format!("demo flight {}", opts.flight.display()))
        },
        |o: &FlightDemoOutcome| match &o.report_html {
            Some(h) => format!("landed: report {}", h.display()),
            None => "finished (no report, see the log)".into(),
        },
    )?;
    if json {
        println!("{}", serde_json::to_string(&o)?);
        return Ok(());
    }
    let s = &o.summary;
    println!(
        "demo flight {} ({}x{}) at x{} → {}",
        o.flight.display(),
        o.image_width,
        o.image_height,
        o.speed,
        o.out.display()
    );
    let v = &o.vehicle;
    println!(
        "  vehicle simulator: {} of {} tlog frames sent over UDP ({} bytes) in {:.1} s{}",
        v.frames_sent,
        v.frames_in_tlog,
        v.bytes_sent,
        v.wall_s,
        v.error
            .as_ref()
            .map(|e| format!(" — error: {e}"))
            .unwrap_or_default()
    );
    match &o.telemetry {
        Some(t) => println!(
            "  onboard link {}: {} messages received, {} lost ({:.2} %), {} heartbeats sent back; recorded {}",
            o.link,
            t.health.received(),
            t.health.lost(),
            100.0 * t.health.loss_ratio(),
            t.heartbeats_sent,
            o.received_tlog.display()
        ),
        None => println!("  onboard link {}: no counters (node still shared)", o.link),
    }
    if let Some(l) = &o.live_sim {
        println!(
            "  live simulator camera {}x{}: {} of {} pairs rendered ({} late, skipped), {:.0} ms per pair (max {:.0})",
            l.image_width, l.image_height, l.rendered, l.frames, l.late, l.render_ms_mean, l.render_ms_max
        );
    }
    print_run(s);
    println!(
        "  {} of {} processed frames had a pose from the link",
        s.frames_with_pose, s.processed
    );
    println!(
        "  landing: {}",
        s.landing_t_us
            .map(|t| format!("seen on the link at {}", linescout::report::utc(t as i64)))
            .unwrap_or_else(|| format!("not seen (run ended: {})", s.stop_reason))
    );
    print_files(o.overlay_frames, &o.overlay_dir, &o.journal, &o.report_html);
    Ok(())
}
