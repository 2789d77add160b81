//! The demos.
//!
//! - `linescout demo` ([`run_flight_demo`]): the simulated inspection flight end to end. The built-in
//!   vehicle simulator replays the flight's tlog onto a real UDP MAVLink link in real time (× `speed`); a
//!   live `telemetry::Node` receives it; the pipeline runs on the recorded pairs, re-stamped onto the live
//!   clock, and takes every pose from what arrived over UDP (never from the file); the report is written
//!   at the landing the link reports (EXTENDED_SYS_STATE → ON_GROUND).
//! - `linescout demo --stereo` ([`run_stereo_demo`]): calibrate on OpenCV's real sample pairs, check the
//!   rectification and triangulation on the boards themselves, then rectify and triangulate the Aloe pair
//!   and compare with its ground truth.
//!
//! Owns only the demos' orchestration and their files; geometry comes from `stereo`, the run from
//! `pipeline`, MAVLink from `telemetry`.

use crate::stereo::{self, CalibrationInput, StereoRig};
use nalgebra::Point2;
use opencv::core::{self as cvcore, Mat, Point, Scalar, Vector, CV_8U};
use opencv::prelude::*;
use opencv::{calib3d, imgcodecs, imgproc};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Where Debian's `opencv-doc` puts OpenCV's sample data; `LINESCOUT_OPENCV_SAMPLES` overrides.
pub fn opencv_samples_dir() -> PathBuf {
    std::env::var_os("LINESCOUT_OPENCV_SAMPLES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/share/doc/opencv-doc/examples/data"))
}

/// The 13 chessboard pairs of OpenCV's `stereo_calib` sample (there is no pair 10).
pub fn sample_chessboard_pairs(dir: &Path) -> (Vec<PathBuf>, Vec<PathBuf>) {
    let ids = (1..=14).filter(|i| *i != 10);
    let left = ids
        .clone()
        .map(|i| dir.join(format!("left{i:02}.jpg")))
        .collect();
    let right = ids.map(|i| dir.join(format!("right{i:02}.jpg"))).collect();
    (left, right)
}

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("OpenCV's sample data is not at {0}: install Debian's opencv-doc (make demo does) or set LINESCOUT_OPENCV_SAMPLES")]
    NoSamples(PathBuf),
    #[error(transparent)]
    Stereo(#[from] stereo::StereoError),
    #[error("OpenCV: {0}")]
    Cv(#[from] opencv::Error),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Pipeline(#[from] crate::pipeline::PipelineError),
    #[error(transparent)]
    Telemetry(#[from] crate::telemetry::TelemetryError),
    #[error(transparent)]
    Capture(#[from] crate::capture::CaptureError),
    #[error("demo: {0}")]
    Invalid(String),
}

/// Figures the demo measured.
#[derive(Debug, Clone, Serialize)]
pub struct StereoDemoReport {
    pub pairs_used: usize,
    pub rms_stereo_px: f64,
    pub baseline_squares: f64,
    /// |row_left − row_right| of the board corners after rectification, px.
    pub rect_row_error_mean_px: f64,
    pub rect_row_error_max_px: f64,
    /// Triangulated distance between neighbouring corners, in squares (truth: 1).
    pub corner_spacing_mean: f64,
    pub corner_spacing_std: f64,
    pub aloe_density: f64,
    pub aloe_bad2_covered: f64,
    pub aloe_points: usize,
    pub aloe_depth_median_m: f64,
    pub outputs: Vec<PathBuf>,
}

/// Run the stereo demo, writing into `out`.
pub fn run_stereo_demo(out: &Path, calib_dir: &Path) -> Result<StereoDemoReport, DemoError> {
    let data = opencv_samples_dir();
    if !data.join("left01.jpg").is_file() {
        return Err(DemoError::NoSamples(data));
    }
    std::fs::create_dir_all(out).map_err(|e| DemoError::Io {
        path: out.into(),
        source: e,
    })?;
    let mut outputs = Vec::new();

    // 1. Calibrate. The physical square size of OpenCV's sample board is not published: lengths are in squares.
    let (left, right) = sample_chessboard_pairs(&data);
    tracing::info!(pairs = left.len(), dir = %data.display(), "calibrating on OpenCV's sample chessboard pairs");
    let input = CalibrationInput {
        left,
        right,
        pattern: (9, 6),
        square_m: 1.0,
        drop_outliers: false,
        alpha: 0.0,
    };
    let report = stereo::calibrate_chessboard(&input)?;
    let rig = report
        .rig
        .clone()
        .ok_or_else(|| stereo::StereoError::InvalidRig("calibration gave no rig".into()))?;
    println!(
        "calibrated {} pairs: RMS left {:.3} px, right {:.3} px, stereo {:.3} px; fx {:.2} px; baseline {:.3} squares",
        report.pairs_used, report.rms_left, report.rms_right, report.rms_stereo, report.fx, report.baseline
    );
    let rig_path = out.join("opencv_sample_rig.yml");
    rig.save(&rig_path)?;
    outputs.push(rig_path);

    // 2. Check rectification and triangulation on the boards: rows must agree, neighbours be 1 square apart.
    let (mut row_err, mut spacing) = (Vec::new(), Vec::new());
    for v in report.per_view.iter().filter(|v| v.used) {
        let gl = imgcodecs::imread(&v.left, imgcodecs::IMREAD_GRAYSCALE)?;
        let gr = imgcodecs::imread(&v.right, imgcodecs::IMREAD_GRAYSCALE)?;
        let (Some(cl), Some(cr)) = (
            stereo::find_corners(&gl, (9, 6))?,
            stereo::find_corners(&gr, (9, 6))?,
        ) else {
            continue;
        };
        let mut pts = Vec::new();
        for (a, b) in cl.iter().zip(cr.iter()) {
            let (pl, pr) = (
                Point2::new(a.x as f64, a.y as f64),
                Point2::new(b.x as f64, b.y as f64),
            );
            if let (Some(rl), Some(rr)) =
                (rig.rectify_left_pixel(&pl), rig.rectify_right_pixel(&pr))
            {
                row_err.push((rl.y - rr.y).abs());
            }
            pts.push(rig.triangulate(&pl, &pr).map(|t| t.point_in_left_cam));
        }
        for r in 0..6 {
            for c in 0..8 {
                if let (Some(a), Some(b)) = (pts[r * 9 + c], pts[r * 9 + c + 1]) {
                    spacing.push((a - b).norm());
                }
            }
        }
    }
    let (rm, rx) = (mean(&row_err), row_err.iter().cloned().fold(0.0, f64::max));
    let (sm, ss) = (mean(&spacing), std(&spacing));
    println!("rectified board corners: row error mean {rm:.3} px, max {rx:.3} px");
    println!(
        "triangulated neighbouring corners: {sm:.4} ± {ss:.4} squares apart (truth 1), over {} pairs",
        spacing.len()
    );
    let vis = out.join("rectified_pair01.jpg");
    write_rectified_preview(&rig, &input.left[0], &input.right[0], &vis)?;
    outputs.push(vis);

    // 3. Aloe: rectify with its rig, match densely (SGBM until the depth stage lands), triangulate, compare.
    let aloe_rig = StereoRig::load(&calib_dir.join("aloe_middlebury2006.yml"))?;
    let al = imgcodecs::imread(data.join("aloeL.jpg"), imgcodecs::IMREAD_COLOR)?;
    let ar = imgcodecs::imread(data.join("aloeR.jpg"), imgcodecs::IMREAD_COLOR)?;
    let gt = imgcodecs::imread(data.join("aloeGT.png"), imgcodecs::IMREAD_GRAYSCALE)?;
    if al.empty() || ar.empty() || gt.empty() {
        return Err(DemoError::NoSamples(data));
    }
    let (rl, rr) = aloe_rig.rectifier()?.rectify_pair(&al, &ar)?;
    let (mut gl, mut gr) = (Mat::default(), Mat::default());
    imgproc::cvt_color_def(&rl, &mut gl, imgproc::COLOR_BGR2GRAY)?;
    imgproc::cvt_color_def(&rr, &mut gr, imgproc::COLOR_BGR2GRAY)?;
    let mut sgbm = calib3d::StereoSGBM::create(
        0,
        128,
        5,
        8 * 25,
        32 * 25,
        1,
        63,
        10,
        100,
        2,
        calib3d::StereoSGBM_MODE_SGBM_3WAY,
    )?;
    let mut disp16 = Mat::default();
    sgbm.compute(&gl, &gr, &mut disp16)?;
    let (mut covered, mut bad, mut valid) = (0usize, 0usize, 0usize);
    let mut depths = Vec::new();
    let ply = out.join("aloe_points.ply");
    let mut points: Vec<([f32; 3], [u8; 3])> = Vec::new();
    for y in 0..disp16.rows() {
        for x in 0..disp16.cols() {
            let d16 = *disp16.at_2d::<i16>(y, x)?;
            let g = *gt.at_2d::<u8>(y, x)? as f64;
            let d = d16 as f64 / 16.0;
            let has = d16 > 0;
            if g > 0.0 {
                valid += 1;
                if has {
                    covered += 1;
                    if (d - g).abs() > 2.0 {
                        bad += 1;
                    }
                }
            }
            if has {
                if let Some(p) = aloe_rig.disparity_to_point_rect(x as f64, y as f64, d) {
                    let c = rl.at_2d::<cvcore::Vec3b>(y, x)?;
                    depths.push(p.z);
                    points.push(([p.x as f32, p.y as f32, p.z as f32], [c[2], c[1], c[0]]));
                }
            }
        }
    }
    write_ply(&ply, &points)?;
    outputs.push(ply);
    let density = covered as f64 / valid.max(1) as f64;
    let bad2 = bad as f64 / covered.max(1) as f64;
    depths.sort_by(f64::total_cmp);
    let dmed = depths.get(depths.len() / 2).copied().unwrap_or(f64::NAN);
    println!(
        "Aloe {}x{}: {} points triangulated, median depth {:.3} m; vs GT: density {:.1} %, bad-2px {:.2} % of covered",
        rl.cols(),
        rl.rows(),
        points.len(),
        dmed,
        100.0 * density,
        100.0 * bad2
    );
    let dvis = out.join("aloe_disparity.png");
    let mut d8 = Mat::default();
    disp16.convert_to(&mut d8, CV_8U, 255.0 / (128.0 * 16.0), 0.0)?;
    let mut color = Mat::default();
    imgproc::apply_color_map(&d8, &mut color, imgproc::COLORMAP_TURBO)?;
    imgcodecs::imwrite_def(&dvis, &color)?;
    outputs.push(dvis);

    Ok(StereoDemoReport {
        pairs_used: report.pairs_used,
        rms_stereo_px: report.rms_stereo,
        baseline_squares: report.baseline,
        rect_row_error_mean_px: rm,
        rect_row_error_max_px: rx,
        corner_spacing_mean: sm,
        corner_spacing_std: ss,
        aloe_density: density,
        aloe_bad2_covered: bad2,
        aloe_points: points.len(),
        aloe_depth_median_m: dmed,
        outputs,
    })
}

/// Side-by-side rectified pair with horizontal guide lines: corresponding points must sit on one line.
pub fn write_rectified_preview(
    rig: &StereoRig,
    left: &Path,
    right: &Path,
    out: &Path,
) -> Result<(), DemoError> {
    let l = imgcodecs::imread(left, imgcodecs::IMREAD_COLOR)?;
    let r = imgcodecs::imread(right, imgcodecs::IMREAD_COLOR)?;
    if l.empty() {
        return Err(stereo::StereoError::ImageUnreadable { path: left.into() }.into());
    }
    if r.empty() {
        return Err(stereo::StereoError::ImageUnreadable { path: right.into() }.into());
    }
    let (rl, rr) = rig.rectifier()?.rectify_pair(&l, &r)?;
    let mut both = Mat::default();
    let v: Vector<Mat> = Vector::from_iter([rl, rr]);
    cvcore::hconcat(&v, &mut both)?;
    let w = both.cols();
    let mut y = 16;
    while y < both.rows() {
        imgproc::line(
            &mut both,
            Point::new(0, y),
            Point::new(w - 1, y),
            Scalar::new(0.0, 255.0, 0.0, 0.0),
            1,
            imgproc::LINE_8,
            0,
        )?;
        y += 32;
    }
    imgcodecs::imwrite_def(out, &both)?;
    Ok(())
}

fn write_ply(path: &Path, points: &[([f32; 3], [u8; 3])]) -> Result<(), DemoError> {
    let io = |e| DemoError::Io {
        path: path.into(),
        source: e,
    };
    let f = std::fs::File::create(path).map_err(io)?;
    let mut w = std::io::BufWriter::new(f);
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\ncomment linescout: points in the rectified left camera frame, metres\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    )
    .map_err(io)?;
    for (p, c) in points {
        for v in p {
            w.write_all(&v.to_le_bytes()).map_err(io)?;
        }
        w.write_all(c).map_err(io)?;
    }
    w.flush().map_err(io)?;
    Ok(())
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.iter().sum::<f64>() / v.len() as f64
}

fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

// ---------------------------------------------------------------------------------------------------
// The flight demo.

use crate::capture::Pace;
use crate::pipeline::live::LiveTelemetry;
use crate::pipeline::replay::{count_overlay_frames, load_flight, standard_sinks, FlightSetup};
use crate::pipeline::replay::{ReplayOptions, RunHooks};
use crate::pipeline::source::{ReplaySource, Stamp};
use crate::pipeline::{DropPolicy, Pipeline, PipelineConfig, RunSummary, TelemetrySource};
use crate::telemetry::link::{self, Address};
use crate::telemetry::node::NodeReport;
use crate::telemetry::tlog::{read_tlog, TlogRecord};
use crate::telemetry::{host_now_us, Node, NodeConfig};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct FlightDemoOptions {
    /// Recorded flight folder (pairs, manifest, flight.tlog, rig.yml).
    pub flight: PathBuf,
    /// Output folder (journal, evidence, overlay frames, report, received.tlog); must not hold a journal.
    pub out: PathBuf,
    /// Replay speed of the vehicle simulator and the camera (1 = real time).
    pub speed: f64,
    /// UDP port the onboard side listens on (127.0.0.1); `None` picks a free one.
    pub port: Option<u16>,
    pub overlay_every: u64,
    pub queue_len: usize,
    pub log_every: u64,
    /// Run the vegetation/line stage (voltage from the flight's line file).
    pub vegetation: bool,
    pub tree_boxes: crate::pipeline::vegetation::TreeBoxChoice,
    /// Render the pairs live from this scene while flying instead of reading `flight`'s recorded ones.
    pub live_sim: Option<LiveSimOptions>,
}

/// `linescout demo --live-sim`: the camera is the simulator, rendering while the flight is flown.
#[derive(Debug, Clone)]
pub struct LiveSimOptions {
    pub scene: PathBuf,
    /// Image scale relative to the rig's full resolution (small: rendering competes with the pipeline).
    pub scale: f64,
    /// Render only this many frame times, spread over the flight (`None`: every frame of the scene).
    pub frames: Option<usize>,
}

impl Default for FlightDemoOptions {
    fn default() -> Self {
        Self {
            flight: PathBuf::from("flight_logs/demo"),
            out: PathBuf::from("flight_logs/demo/run"),
            speed: 4.0,
            port: None,
            overlay_every: 1,
            queue_len: 2,
            log_every: 10,
            vegetation: true,
            tree_boxes: Default::default(),
            live_sim: None,
        }
    }
}

/// What the vehicle simulator sent.
#[derive(Debug, Clone, Default, Serialize)]
pub struct VehicleStats {
    pub frames_sent: u64,
    pub bytes_sent: u64,
    /// Frames in the tlog (all of them are sent unless stopped early).
    pub frames_in_tlog: u64,
    pub wall_s: f64,
    pub error: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct FlightDemoOutcome {
    pub flight: PathBuf,
    pub out: PathBuf,
    /// The UDP link the telemetry came over.
    pub link: String,
    pub speed: f64,
    pub summary: RunSummary,
    pub vehicle: VehicleStats,
    /// The onboard node's counters of the UDP link (messages received, loss, heartbeats sent back).
    pub telemetry: Option<NodeReport>,
    /// What arrived over UDP, as a tlog.
    pub received_tlog: PathBuf,
    pub overlay_frames: usize,
    pub overlay_dir: PathBuf,
    pub report_html: Option<PathBuf>,
    pub journal: PathBuf,
    pub image_width: u32,
    pub image_height: u32,
    /// The live simulator camera (`--live-sim`): pairs rendered, late ones skipped, render times.
    pub live_sim: Option<crate::capture::sim::SimStats>,
}

/// The flight's fixed parts for `--live-sim`, made from the scene without rendering a single image: the
/// scaled rig, the vehicle's tlog and the line file, written to `dir` (the report links to them).
fn live_sim_flight(
    o: &LiveSimOptions,
    dir: &Path,
) -> Result<(Arc<crate::sim::Simulation>, FlightSetup), DemoError> {
    use crate::sim::{self, Simulation};
    let bad = |e: sim::SimError| DemoError::Invalid(format!("{}: {e}", o.scene.display()));
    let s = Simulation::load(&o.scene, o.scale, None).map_err(bad)?;
    std::fs::create_dir_all(dir).map_err(|e| DemoError::Io {
        path: dir.into(),
        source: e,
    })?;
    let write = |name: &str, data: &[u8]| {
        let p = dir.join(name);
        std::fs::write(&p, data)
            .map(|_| p.clone())
            .map_err(|e| DemoError::Io { path: p, source: e })
    };
    let cfg = &s.world.cfg;
    let (tlog_bytes, _) = sim::tlog::write_tlog(&s.world, &s.flight, &s.clocks, cfg.seed)
        .map_err(|e| DemoError::Invalid(format!("simulated tlog: {e}")))?;
    let tlog = write("flight.tlog", &tlog_bytes)?;
    let (towers, _, _, _) = sim::truth::static_truth(&s.world);
    let line = write(
        "line.toml",
        sim::sim_line_file(&s.world, &towers).as_bytes(),
    )?;
    let rig_file = dir.join("rig.yml");
    s.rig.save(&rig_file)?;
    let mount = crate::geo::MountConfig {
        gimbal_in_body_m: nalgebra::Vector3::new(0.0, 0.0, cfg.camera.gimbal_down_m),
        cam_in_gimbal_m: nalgebra::Vector3::new(0.0, -0.5 * s.rig.baseline_m(), 0.0),
        ..crate::geo::MountConfig::default()
    };
    let abs = |p: &Path| std::path::absolute(p).ok().map(|p| p.display().to_string());
    let info = crate::journal::FlightInfo {
        flight: format!("{} (live simulator)", cfg.name),
        software: format!("linescout {} demo --live-sim", env!("CARGO_PKG_VERSION")),
        rig_file: abs(&rig_file),
        tlog: abs(&tlog),
        line_file: abs(&line),
        ..Default::default()
    };
    let setup = FlightSetup {
        rig: s.rig.clone(),
        mount,
        tlog,
        info,
    };
    Ok((Arc::new(s), setup))
}

fn free_udp_port() -> Result<u16, DemoError> {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").map_err(|e| DemoError::Io {
        path: "udp 127.0.0.1:0".into(),
        source: e,
    })?;
    s.local_addr().map(|a| a.port()).map_err(|e| DemoError::Io {
        path: "udp 127.0.0.1:0".into(),
        source: e,
    })
}

/// The built-in vehicle simulator: sends the tlog's frames to `addr` at the recorded pace / `speed`,
/// starting at `start`; drains what comes back (the onboard node's heartbeats). Stops early on `stop`.
fn vehicle_sim(
    records: Arc<Vec<TlogRecord>>,
    addr: Address,
    speed: f64,
    start: Instant,
    stop: Arc<AtomicBool>,
    sent: Arc<AtomicU64>,
) -> VehicleStats {
    let mut st = VehicleStats {
        frames_in_tlog: records.len() as u64,
        ..Default::default()
    };
    let mut l = match link::open(&addr) {
        Ok(l) => l,
        Err(e) => {
            st.error = Some(e.to_string());
            return st;
        }
    };
    let t0 = records.first().map_or(0, |r| r.t_us);
    let mut scratch = [0u8; 2048];
    for r in records.iter() {
        let due = Duration::from_secs_f64(r.t_us.saturating_sub(t0) as f64 / 1e6 / speed);
        loop {
            if stop.load(Ordering::Acquire) {
                st.wall_s = start.elapsed().as_secs_f64();
                return st;
            }
            let now = start.elapsed();
            if now >= due {
                break;
            }
            // Wait by reading: it drains the node's heartbeats and returns at the timeout.
            let _ = l.read(&mut scratch, (due - now).min(Duration::from_millis(20)));
        }
        match l.write(&r.frame.raw) {
            Ok(_) => {
                st.frames_sent += 1;
                st.bytes_sent += r.frame.raw.len() as u64;
                sent.store(st.frames_sent, Ordering::Relaxed);
            }
            Err(e) => {
                st.error = Some(format!("{addr}: {e}"));
                break;
            }
        }
    }
    st.wall_s = start.elapsed().as_secs_f64();
    st
}

/// Run the flight demo (see the module doc). `hooks` plugs in the window; `stop` ends it early (cleanly).
pub fn run_flight_demo(
    o: &FlightDemoOptions,
    stop: Arc<AtomicBool>,
    mut hooks: RunHooks,
) -> Result<FlightDemoOutcome, DemoError> {
    if !(o.speed.is_finite() && o.speed > 0.0) {
        return Err(DemoError::Invalid(format!(
            "speed {} must be a positive number (1 = real time)",
            o.speed
        )));
    }
    let (live_sim, setup) = match &o.live_sim {
        Some(ls) => {
            let (s, f) = live_sim_flight(ls, &o.out.join("live-sim"))?;
            (Some((s, ls.frames)), f)
        }
        None => (None, load_flight(&o.flight, "demo")?),
    };
    let FlightSetup {
        rig,
        mount,
        tlog,
        mut info,
    } = setup;
    let (records, _) = read_tlog(&tlog)?;
    if records.is_empty() {
        return Err(DemoError::Invalid(format!(
            "{} holds no MAVLink frames: re-record the flight (linescout sim record)",
            tlog.display()
        )));
    }
    let tlog_t0 = records[0].t_us;
    let records = Arc::new(records);

    // Onboard side: a live node on UDP, recording what it receives.
    let port = match o.port {
        Some(p) => p,
        None => free_udp_port()?,
    };
    let listen = Address::UdpIn(std::net::SocketAddr::from(([127, 0, 0, 1], port)));
    std::fs::create_dir_all(&o.out).map_err(|e| DemoError::Io {
        path: o.out.clone(),
        source: e,
    })?;
    if o.out.join(crate::journal::JOURNAL_FILE).exists() {
        return Err(crate::pipeline::PipelineError::OutputExists {
            path: o.out.join(crate::journal::JOURNAL_FILE),
        }
        .into());
    }
    let received_tlog = o.out.join("received.tlog");
    let mut ncfg = NodeConfig::new(listen.clone());
    ncfg.record = Some(received_tlog.clone());
    let node = Node::start(ncfg)?;
    let live = Arc::new(LiveTelemetry::new(Arc::new(node)));

    // Vehicle side: the same instant starts the tlog and the camera clock.
    let start = Instant::now();
    let host0_us = host_now_us();
    let vstop = Arc::new(AtomicBool::new(false));
    let vdone = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let target = Address::UdpOut(std::net::SocketAddr::from(([127, 0, 0, 1], port)));
    let vehicle = {
        let (records, vstop, vdone, sent) =
            (records.clone(), vstop.clone(), vdone.clone(), sent.clone());
        let speed = o.speed;
        std::thread::Builder::new()
            .name("vehicle-sim".into())
            .spawn(move || {
                let st = vehicle_sim(records, target, speed, start, vstop, sent);
                vdone.store(true, Ordering::Release);
                st
            })
            .map_err(|e| DemoError::Invalid(format!("cannot start the vehicle simulator: {e}")))?
    };
    tracing::info!(link = %listen, speed = o.speed, "vehicle simulator replaying {} onto UDP", tlog.display());

    let end = {
        let (vdone, live) = (vdone.clone(), live.clone());
        // The camera stops at the landing (or when the vehicle simulator has sent everything).
        move || vdone.load(Ordering::Acquire) || live.landing_t_us().is_some()
    };
    let pace = Pace::Recorded { speed: o.speed };
    let (source, sim_counters): (Box<dyn crate::capture::StereoSource>, _) = match live_sim {
        // The camera renders each pair when its instant comes, on the clock the vehicle flies by.
        Some((sim, frames)) => {
            let src = crate::capture::sim::SimSource::new(sim.clone(), frames, pace)
                .clocked(start, tlog_t0, Some(host0_us))
                .wait_at_end_until(Box::new(end));
            let n = sim.frame_times(frames).len();
            let c = src.counters();
            (Box::new(src), Some((c, n, sim)))
        }
        None => (
            Box::new(
                ReplaySource::open(&o.flight, pace)?
                    .clocked(start, tlog_t0, Stamp::Live { host0_us })
                    .wait_at_end_until(Box::new(end)),
            ),
            None,
        ),
    };
    // Live: the window's pause freezes the display only; the source is not told.
    hooks.pause = None;
    let ropts = ReplayOptions {
        overlay_every: o.overlay_every,
        log_every: o.log_every,
        vegetation: o.vegetation,
        tree_boxes: o.tree_boxes.clone(),
        ..ReplayOptions::default()
    };
    let vegetation = ropts
        .vegetation
        .then(|| {
            crate::pipeline::replay::vegetation_setup(
                info.line_file.as_deref().map(std::path::Path::new),
                &ropts,
            )
        })
        .flatten();
    info.t_us = host0_us as i64;
    let sinks = standard_sinks(&o.out, info, &ropts, &mut hooks)?;
    let (w, h) = (rig.image_width, rig.image_height);
    let telemetry: Arc<dyn TelemetrySource> = live.clone();
    let pipeline = Pipeline {
        config: PipelineConfig {
            queue_len: o.queue_len,
            policy: DropPolicy::DropOldest,
            mount,
            vegetation,
            ..PipelineConfig::default()
        },
        rig: Arc::new(rig),
        telemetry,
        sinks,
        stop: stop.clone(),
        slow_depth_ms: 0,
    };
    let control = hooks
        .control
        .take()
        .unwrap_or_else(crossbeam_channel::never);
    let run = pipeline.run_with_control(source, control);
    vstop.store(true, Ordering::Release);
    let vehicle = vehicle.join().unwrap_or_else(|_| VehicleStats {
        error: Some("vehicle simulator panicked".into()),
        ..Default::default()
    });
    let telemetry = Arc::try_unwrap(live).ok().and_then(LiveTelemetry::finish);
    let (summary, _sinks) = run?;
    let overlay_dir = o.out.join("overlay");
    let html = o.out.join("report").join("report.html");
    Ok(FlightDemoOutcome {
        // With the live simulator, the flight's fixed parts (tlog, rig, line file) are in the run.
        flight: if o.live_sim.is_some() {
            o.out.join("live-sim")
        } else {
            o.flight.clone()
        },
        out: o.out.clone(),
        link: listen.to_string(),
        speed: o.speed,
        summary,
        vehicle,
        telemetry,
        received_tlog,
        overlay_frames: count_overlay_frames(&overlay_dir),
        overlay_dir,
        report_html: html.exists().then_some(html),
        journal: o.out.join(crate::journal::JOURNAL_FILE),
        image_width: w,
        image_height: h,
        live_sim: sim_counters.map(|(c, n, sim)| crate::capture::sim::stats(&c, n, &sim)),
    })
}
