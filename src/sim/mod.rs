//! The simulated stereo inspection flight with ground truth.
//!
//! Owns: scene files (`assets/scenes/*.toml`) and the world built from them, the ray-casting renderer of
//! both cameras, the flight plan and its true poses, the simulated telemetry (`.tlog` writer), and
//! `ground_truth.json`. Uses `stereo::StereoRig` for the camera model (the renderer's rays and the
//! ground-truth projections both come from it). Must not touch: telemetry parsing (`telemetry`), depth,
//! detection or positioning code — those consume what this writes, through files only.

pub mod accel;
pub mod bench;
pub mod flight;
pub mod foliage;
pub mod geo;
pub mod geom;
pub mod ground;
pub mod raster;
pub mod render;
pub mod render_ref;
pub mod scene;
pub mod texture;
pub mod tlog;
pub mod truth;

use crate::stereo::{StereoError, StereoRig};
use flight::{left_camera_pose, Flight};
use render::{CameraShot, Rendered};
use scene::World;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("scene {path}: {msg}")]
    Scene { path: PathBuf, msg: String },
    #[error("rig {path}: {source} (write the default with `linescout sim rig --out {path}`)")]
    Rig { path: PathBuf, source: StereoError },
    #[error("{0}")]
    Stereo(#[from] StereoError),
    #[error("writing image {path}: {msg}")]
    Image { path: PathBuf, msg: String },
    #[error("MAVLink encoding: {0}")]
    Mavlink(String),
    #[error("bad option: {0}")]
    Options(String),
}

pub type Result<T> = std::result::Result<T, SimError>;

/// The seed paper's camera: DAHENG MER-502-79U3C, 2448 × 2048, 3.45 µm pixels, 25 mm lens.
pub const SENSOR_WIDTH_PX: u32 = 2448;
pub const SENSOR_HEIGHT_PX: u32 = 2048;
pub const PIXEL_PITCH_M: f64 = 3.45e-6;
pub const LENS_FOCAL_M: f64 = 0.025;
/// Baseline of the default rig (docs/sim.md explains the choice for a 5–30 m working range).
pub const DEFAULT_BASELINE_M: f64 = 0.25;

/// The default simulated rig: ideal, rectified, the seed paper's camera and lens.
pub fn default_rig() -> Result<StereoRig> {
    let f_px = LENS_FOCAL_M / PIXEL_PITCH_M;
    let mut rig = StereoRig::ideal_rectified(
        SENSOR_WIDTH_PX,
        SENSOR_HEIGHT_PX,
        f_px,
        (SENSOR_WIDTH_PX as f64 - 1.0) / 2.0,
        (SENSOR_HEIGHT_PX as f64 - 1.0) / 2.0,
        DEFAULT_BASELINE_M,
        0.0,
    )?;
    rig.pixel_pitch_m = Some(PIXEL_PITCH_M);
    Ok(rig)
}

/// The default rig with lens distortion (OpenCV k1 k2 p1 p2 [k3]) on both cameras: raw images are then
/// rendered distorted and the rig's rectification is computed by `cv::stereoRectify`.
pub fn distorted_rig(dist: &[f64]) -> Result<StereoRig> {
    let ideal = default_rig()?;
    let mut cam = ideal.left.clone();
    cam.dist = dist.to_vec();
    let mut rig = StereoRig::new(
        ideal.image_width,
        ideal.image_height,
        cam.clone(),
        cam,
        ideal.r,
        ideal.t_m,
        0.0,
    )?;
    rig.pixel_pitch_m = Some(PIXEL_PITCH_M);
    Ok(rig)
}

/// Bumped whenever the renderer, flight or truth change what a recording contains, so `--reuse` and
/// `linescout demo` do not keep a folder made by older code.
pub const OUTPUT_VERSION: u32 = 10;

/// Options of one recording.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    pub scene: PathBuf,
    pub out: PathBuf,
    /// Image scale relative to the rig's full resolution.
    pub scale: f64,
    /// Render only this many frames, evenly spread over the flight (telemetry still covers all of it).
    pub frames: Option<usize>,
    /// Overrides the scene's seed.
    pub seed: Option<u64>,
}

/// `manifest.json`: what a recording holds and how it was made.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct Manifest {
    pub scene: String,
    pub scene_file: String,
    pub seed: u64,
    pub scale: f64,
    /// FNV-1a of the scene text, the rig text and the options: a recording is reused only if it matches.
    pub fingerprint: String,
    pub image_width: u32,
    pub image_height: u32,
    pub format: String,
    pub flight_duration_s: f64,
    pub tlog: String,
    pub ground_truth: String,
    pub rig: String,
    pub frames: Vec<ManifestFrame>,
    pub complete: bool,
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct ManifestFrame {
    pub index: usize,
    pub t_us: u64,
    pub left: String,
    pub right: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordSummary {
    pub out: PathBuf,
    pub reused: bool,
    pub frames: usize,
    pub image_width: u32,
    pub image_height: u32,
    pub flight_duration_s: f64,
    pub render_s: f64,
    pub s_per_pair: f64,
    pub insulators: usize,
    pub trees: usize,
    pub spans: usize,
    pub clearance_violations: usize,
    pub tlog_messages: tlog::Counts,
}

fn fnv1a(parts: &[&[u8]]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for p in parts {
        for b in *p {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        h ^= 0xff;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| SimError::Io {
        path: path.to_path_buf(),
        source: e,
    })
}

fn write(path: &Path, data: &[u8]) -> Result<()> {
    std::fs::write(path, data).map_err(|e| SimError::Io {
        path: path.to_path_buf(),
        source: e,
    })
}

/// Which renderer draws the images: `Fast` for everything; `Reference` (the renderer before the speed work)
/// only for `bench sim` and comparison tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Renderer {
    Fast,
    Reference,
}

/// A loaded simulation: world, flight plan and the (scaled) rig.
pub struct Simulation {
    pub world: World,
    pub flight: Flight,
    pub rig: StereoRig,
    pub rig_path: PathBuf,
    pub scale: f64,
    pub clocks: tlog::Clocks,
}

impl Simulation {
    pub fn load(scene_path: &Path, scale: f64, seed: Option<u64>) -> Result<Self> {
        if !(scale.is_finite() && scale > 0.0 && scale <= 1.0) {
            return Err(SimError::Options(format!(
                "--scale {scale}: use a value in (0, 1]"
            )));
        }
        let mut cfg = scene::SceneConfig::load(scene_path)?;
        if let Some(s) = seed {
            cfg.seed = s;
        }
        let rig_path = scene_path
            .parent()
            .unwrap_or_else(|| Path::new("."))
            .join(&cfg.camera.rig);
        let full = StereoRig::load(&rig_path).map_err(|e| SimError::Rig {
            path: rig_path.clone(),
            source: e,
        })?;
        let rig = full.scaled(scale)?;
        let world = World::build(cfg);
        let flight = Flight::plan(&world);
        let f = &world.cfg.flight;
        let takeoff = f.takeoff_unix_us;
        let s_us = |s: f64| (s * 1e6).round() as u64;
        let clocks = tlog::Clocks {
            takeoff_unix_us: takeoff,
            boot_unix_us: takeoff - s_us(f.boot_before_takeoff_s),
            log_start_unix_us: takeoff - s_us(f.log_margin_s),
            log_end_unix_us: takeoff + s_us(flight.duration_s + f.log_margin_s),
        };
        Ok(Self {
            world,
            flight,
            rig,
            rig_path,
            scale,
            clocks,
        })
    }

    /// Flight times (s from take-off) of the camera frames; `limit` spreads that many over the flight.
    pub fn frame_times(&self, limit: Option<usize>) -> Vec<f64> {
        let fps = self.world.cfg.flight.fps;
        let n = (self.flight.duration_s * fps).floor() as usize + 1;
        let all: Vec<f64> = (0..n).map(|k| k as f64 / fps).collect();
        match limit {
            Some(m) if m < all.len() => (0..m).map(|i| all[i * all.len() / m.max(1)]).collect(),
            _ => all,
        }
    }

    /// Left and right camera shots at flight time `t_s`.
    pub fn shots(&self, t_s: f64, frame_seed: u64) -> (CameraShot, CameraShot) {
        let cam = &self.world.cfg.camera;
        let b = self.rig.baseline_m();
        let exposure_s = cam.exposure_ms * 1e-3;
        let blur = exposure_s > 0.0;
        let times = if blur {
            [t_s - exposure_s / 2.0, t_s + exposure_s / 2.0]
        } else {
            [t_s, t_s]
        };
        let mut lrot = [nalgebra::Matrix3::identity(); 2];
        let mut lc = [nalgebra::Point3::origin(); 2];
        let mut rrot = lrot;
        let mut rc = lc;
        // right_cam_from_left_cam: p_r = R p_l + T, so left_from_right = Rᵀ and the right centre is −RᵀT.
        let left_from_right = self.rig.r.transpose();
        let right_centre_in_left = -(self.rig.r.transpose() * self.rig.t_m);
        for k in 0..2 {
            let pose = self.flight.pose(times[k]);
            let (rot, c) = left_camera_pose(&pose, cam.gimbal_down_m, b);
            lrot[k] = rot;
            lc[k] = c;
            rrot[k] = rot * left_from_right;
            rc[k] = c + rot * right_centre_in_left;
        }
        let w = self.rig.image_width;
        let h = self.rig.image_height;
        let left = CameraShot {
            width: w,
            height: h,
            intr: self.rig.left.clone(),
            world_from_cam: lrot,
            centre: lc,
            gain: 1.0,
            white_balance: [1.0, 1.0, 1.0],
            noise_sigma: cam.noise_sigma,
            motion_blur: blur,
            noise_seed: frame_seed.wrapping_mul(2),
        };
        let right = CameraShot {
            intr: self.rig.right.clone(),
            world_from_cam: rrot,
            centre: rc,
            gain: cam.right_gain,
            white_balance: cam.right_white_balance,
            noise_seed: frame_seed.wrapping_mul(2) + 1,
            ..left.clone()
        };
        (left, right)
    }

    /// Render both cameras at flight time `t_s` (in parallel over rows, one camera after the other).
    pub fn render_pair(&self, t_s: f64, frame_seed: u64) -> (Rendered, Rendered, CameraShot) {
        self.render_pair_with(t_s, frame_seed, Renderer::Fast)
    }

    /// `render_pair` with a chosen renderer (the reference one is for benchmarks and comparisons).
    pub fn render_pair_with(
        &self,
        t_s: f64,
        frame_seed: u64,
        renderer: Renderer,
    ) -> (Rendered, Rendered, CameraShot) {
        let (ls, rs) = self.shots(t_s, frame_seed);
        let f = match renderer {
            Renderer::Fast => render::render,
            Renderer::Reference => render_ref::render,
        };
        let l = f(&self.world, &ls);
        let r = f(&self.world, &rs);
        (l, r, ls)
    }
}

fn encode(img: &Rendered, path: &Path, format: &str) -> Result<()> {
    use opencv::core::{Mat, Vector};
    use opencv::imgcodecs;
    use opencv::prelude::*;
    let err = |e: opencv::Error| SimError::Image {
        path: path.to_path_buf(),
        msg: e.to_string(),
    };
    let flat = Mat::from_slice(&img.bgr).map_err(err)?;
    let m = flat.reshape(3, img.height as i32).map_err(err)?;
    let params: Vector<i32> = if format == "png" {
        Vector::from_slice(&[imgcodecs::IMWRITE_PNG_COMPRESSION, 3])
    } else {
        Vector::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, 95])
    };
    let ok = imgcodecs::imwrite(path, &m, &params).map_err(err)?;
    if !ok {
        return Err(SimError::Image {
            path: path.to_path_buf(),
            msg: "OpenCV refused to write the file (is the folder writable?)".into(),
        });
    }
    Ok(())
}

fn fingerprint(opts: &RecordOptions, sim_rig: &Path, scene_text: &[u8]) -> Result<String> {
    let rig_text = read(sim_rig)?;
    let o = format!(
        "{}|{:?}|{:?}|{}",
        opts.scale, opts.frames, opts.seed, OUTPUT_VERSION
    );
    Ok(fnv1a(&[scene_text, &rig_text, o.as_bytes()]))
}

/// The recording in `out` if it is complete and made from the same scene, rig and options.
pub fn existing_recording(opts: &RecordOptions) -> Option<Manifest> {
    let text = std::fs::read(opts.out.join("manifest.json")).ok()?;
    let m: Manifest = serde_json::from_slice(&text).ok()?;
    let scene_text = std::fs::read(&opts.scene).ok()?;
    let cfg: scene::SceneConfig = ::toml::from_str(std::str::from_utf8(&scene_text).ok()?).ok()?;
    let rig_path = opts
        .scene
        .parent()
        .unwrap_or_else(|| Path::new("."))
        .join(&cfg.camera.rig);
    let fp = fingerprint(opts, &rig_path, &scene_text).ok()?;
    let files_ok = m
        .frames
        .iter()
        .all(|f| opts.out.join(&f.left).is_file() && opts.out.join(&f.right).is_file())
        && opts.out.join(&m.tlog).is_file()
        && opts.out.join(&m.ground_truth).is_file();
    (m.complete && m.fingerprint == fp && files_ok).then_some(m)
}

/// Record a flight: images, manifest, tlog and ground truth. Frames already on disk from an interrupted
/// run are not trusted; the manifest is written last, so an incomplete folder is never taken as done.
pub fn record(opts: &RecordOptions) -> Result<RecordSummary> {
    let scene_text = read(&opts.scene)?;
    let sim = Simulation::load(&opts.scene, opts.scale, opts.seed)?;
    let fp = fingerprint(opts, &sim.rig_path, &scene_text)?;
    let out = &opts.out;
    for d in [out.clone(), out.join("left"), out.join("right")] {
        std::fs::create_dir_all(&d).map_err(|e| SimError::Io {
            path: d.clone(),
            source: e,
        })?;
    }
    // A stale manifest must not survive a partial re-record.
    let _ = std::fs::remove_file(out.join("manifest.json"));
    let world = &sim.world;
    let cfg = &world.cfg;
    let seed = cfg.seed;
    let rig_file = out.join("rig.yml");
    sim.rig.save(&rig_file)?;

    let (tlog_bytes, counts) = tlog::write_tlog(world, &sim.flight, &sim.clocks, seed)
        .map_err(|e| SimError::Mavlink(e.to_string()))?;
    write(&out.join("flight.tlog"), &tlog_bytes)?;

    let geom = truth::InsulatorGeometry::new(world);
    let times = sim.frame_times(opts.frames);
    let ext = cfg.camera.format.as_str();
    let t_start = Instant::now();
    let mut frames = Vec::with_capacity(times.len());
    let mut mframes = Vec::with_capacity(times.len());
    for (k, &t_s) in times.iter().enumerate() {
        let index = (t_s * cfg.flight.fps).round() as usize;
        let frame_seed = seed.wrapping_mul(1_000_003).wrapping_add(index as u64);
        let (l, r, ls) = sim.render_pair(t_s, frame_seed);
        let lname = format!("left/{index:06}.{ext}");
        let rname = format!("right/{index:06}.{ext}");
        encode(&l, &out.join(&lname), ext)?;
        encode(&r, &out.join(&rname), ext)?;
        let pose = sim.flight.pose(t_s);
        let (uav, gimbal) = truth::pose_truth(world, &pose);
        let t_us = sim.clocks.unix_us(t_s);
        frames.push(truth::FrameTruth {
            index,
            t_us,
            flight_time_s: t_s,
            left: lname.clone(),
            right: rname.clone(),
            uav,
            gimbal,
            left_camera: truth::camera_truth(world, &ls.world_from_cam[0], &ls.centre[0]),
            insulators: truth::insulators_in_frame(world, &geom, &sim.rig, &ls, &l),
        });
        mframes.push(ManifestFrame {
            index,
            t_us,
            left: lname,
            right: rname,
        });
        tracing::info!(
            "frame {}/{} (t = {:.1} s) rendered, {:.2} s per pair so far",
            k + 1,
            times.len(),
            t_s,
            t_start.elapsed().as_secs_f64() / (k + 1) as f64
        );
    }
    let render_s = t_start.elapsed().as_secs_f64();
    let (towers, insulators, trees, spans) = truth::static_truth(world);
    let violations = spans.iter().filter(|s| s.clearance.violated).count();
    let gt = truth::GroundTruth {
        schema_version: 1,
        scene: cfg.name.clone(),
        seed,
        reference: truth::Reference {
            origin: cfg.reference,
            frame: "ENU (x east, y north, z up) tangent at the reference; *_enu fields in metres",
        },
        rig: truth::RigTruth {
            file: "rig.yml".into(),
            source_file: sim.rig_path.display().to_string(),
            scale: sim.scale,
            image_width: sim.rig.image_width,
            image_height: sim.rig.image_height,
            focal_px: sim.rig.focal_px(),
            cx_px: sim.rig.left.cx(),
            cy_px: sim.rig.left.cy(),
            baseline_m: sim.rig.baseline_m(),
            distortion: sim.rig.left.dist.clone(),
            gimbal_down_m: cfg.camera.gimbal_down_m,
            mount: "gimbal centre gimbal_down_m below the UAV origin (body z); cameras at ±baseline/2 along the gimbal's right axis; optical axis = gimbal forward",
        },
        clocks: sim.clocks,
        noise: serde_json::json!({
            "gnss": cfg.noise.gnss,
            "gnss_model": tlog::GnssModel::named(&cfg.noise.gnss),
            "attitude_sigma_deg": cfg.noise.attitude_sigma_deg,
            "gimbal_sigma_deg": cfg.noise.gimbal_sigma_deg,
            "link_latency_ms": cfg.noise.link_latency_ms,
            "link_jitter_ms": cfg.noise.link_jitter_ms,
        }),
        towers,
        insulators,
        trees,
        spans,
        frames,
    };
    let gt_json = serde_json::to_vec_pretty(&gt).map_err(|e| SimError::Options(e.to_string()))?;
    write(&out.join("ground_truth.json"), &gt_json)?;
    // The tower list a utility would hand over with the job, so reports name towers and spans.
    write(
        &out.join("line.toml"),
        sim_line_file(&sim.world, &gt.towers).as_bytes(),
    )?;
    let manifest = Manifest {
        scene: cfg.name.clone(),
        scene_file: opts.scene.display().to_string(),
        seed,
        scale: sim.scale,
        fingerprint: fp,
        image_width: sim.rig.image_width,
        image_height: sim.rig.image_height,
        format: ext.to_string(),
        flight_duration_s: sim.flight.duration_s,
        tlog: "flight.tlog".into(),
        ground_truth: "ground_truth.json".into(),
        rig: "rig.yml".into(),
        frames: mframes,
        complete: true,
    };
    let mj = serde_json::to_vec_pretty(&manifest).map_err(|e| SimError::Options(e.to_string()))?;
    write(&out.join("manifest.json"), &mj)?;
    let n = times.len();
    Ok(RecordSummary {
        out: out.clone(),
        reused: false,
        frames: n,
        image_width: sim.rig.image_width,
        image_height: sim.rig.image_height,
        flight_duration_s: sim.flight.duration_s,
        render_s,
        s_per_pair: if n > 0 { render_s / n as f64 } else { 0.0 },
        insulators: world.insulators.len(),
        trees: world.trees.len(),
        spans: gt.spans.len(),
        clearance_violations: violations,
        tlog_messages: counts,
    })
}

/// Render the left and right images at one flight time and write them as `<stem>_left.<ext>` and
/// `<stem>_right.<ext>` (extension from `stem`'s, jpg or png); returns the two paths.
pub fn render_still(scene: &Path, t_s: f64, scale: f64, stem: &Path) -> Result<(PathBuf, PathBuf)> {
    let sim = Simulation::load(scene, scale, None)?;
    if !(0.0..=sim.flight.duration_s).contains(&t_s) {
        return Err(SimError::Options(format!(
            "--t {t_s}: the flight lasts {:.1} s",
            sim.flight.duration_s
        )));
    }
    let ext = match stem.extension().and_then(|e| e.to_str()) {
        Some("png") => "png",
        Some("jpg") | Some("jpeg") | None => "jpg",
        Some(e) => {
            return Err(SimError::Options(format!(
                "{}: .{e} is not jpg or png",
                stem.display()
            )))
        }
    };
    let base = stem.with_extension("");
    let name = base
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let lp = base.with_file_name(format!("{name}_left.{ext}"));
    let rp = base.with_file_name(format!("{name}_right.{ext}"));
    let (l, r, _) = sim.render_pair(t_s, sim.world.cfg.seed);
    encode(&l, &lp, ext)?;
    encode(&r, &rp, ext)?;
    Ok((lp, rp))
}

/// `line.toml` of a simulated line: its towers in order (IDs "T0", "T1", …), each with its conductors'
/// attachment points (string bottoms: offset from the tower axis along `line_right`, height above the
/// base), as a utility's structure drawings would give them.
pub fn sim_line_file(world: &scene::World, towers: &[truth::TowerTruth]) -> String {
    let line = &world.cfg.line;
    crate::report::line::LineFile {
        name: world.cfg.name.clone(),
        voltage_kv: Some(line.voltage_kv),
        required_clearance_m: Some(line.required_clearance_m),
        tower_radius_m: None,
        phases: Vec::new(),
        towers: towers
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let base = world.towers.get(i).copied();
                let mut ins: Vec<&scene::InsulatorInfo> =
                    world.insulators.iter().filter(|s| s.tower == i).collect();
                ins.sort_by_key(|s| s.position);
                let phases = base
                    .map(|b| {
                        ins.iter()
                            .map(|s| {
                                let d = nalgebra::Vector3::from(s.bottom_enu) - b.coords;
                                crate::report::line::LinePhase {
                                    offset_m: d.dot(&world.line_right),
                                    attach_height_m: d.z,
                                }
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                crate::report::line::LineTower {
                    id: format!("T{}", t.id),
                    lat_deg: t.base.lat_deg,
                    lon_deg: t.base.lon_deg,
                    base_alt_m: Some(t.base.alt_m),
                    height_m: Some(t.height_m),
                    phases,
                }
            })
            .collect(),
    }
    .to_toml()
}

/// Record unless `out` already holds a complete recording of the same scene and options.
pub fn record_or_reuse(opts: &RecordOptions) -> Result<RecordSummary> {
    if let Some(m) = existing_recording(opts) {
        let gt: serde_json::Value = serde_json::from_slice(&read(&opts.out.join(&m.ground_truth))?)
            .map_err(|e| {
                SimError::Options(format!("{}: {e}", opts.out.join(&m.ground_truth).display()))
            })?;
        // Recordings made before line.toml existed, or before it gave the towers' phases, get the
        // current one (the scene is the same: same fingerprint).
        let line_path = opts.out.join("line.toml");
        let current = crate::report::line::LineFile::load(&line_path)
            .is_ok_and(|l| !l.tower_phases(0).is_empty());
        if !current {
            let sim = Simulation::load(&opts.scene, opts.scale, opts.seed)?;
            let (towers, _, _, _) = truth::static_truth(&sim.world);
            write(&line_path, sim_line_file(&sim.world, &towers).as_bytes())?;
        }
        let len = |k: &str| gt.get(k).and_then(|v| v.as_array()).map_or(0, |a| a.len());
        let violations = gt.get("spans").and_then(|v| v.as_array()).map_or(0, |a| {
            a.iter()
                .filter(|s| s["clearance"]["violated"].as_bool() == Some(true))
                .count()
        });
        return Ok(RecordSummary {
            out: opts.out.clone(),
            reused: true,
            frames: m.frames.len(),
            image_width: m.image_width,
            image_height: m.image_height,
            flight_duration_s: m.flight_duration_s,
            render_s: 0.0,
            s_per_pair: 0.0,
            insulators: len("insulators"),
            trees: len("trees"),
            spans: len("spans"),
            clearance_violations: violations,
            tlog_messages: Default::default(),
        });
    }
    record(opts)
}
