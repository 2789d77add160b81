//! Seeded simulator of the pole-ruler set-up: a tower-mounted camera pair with a deliberate focal gap (PTZ zoom
//! settings of low precision), a grid of vertical poles with a marker every metre, marker projections with
//! Gaussian pixel noise, optionally a sloping ground.
//!
//! Ground frame: x right (across the view), y forward (away from the tower), z up; the tower foot is the origin.

use super::{Marker, MarkerSet};
use crate::stereo::CameraIntrinsics;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr_free::normal;
use serde::{Deserialize, Serialize};

/// Simulation parameters (defaults: the paper's set-up — 13 m tower, cameras 2 m apart, a 5 × 5 grid of 4 m
/// poles every 5 m starting 25 m from the tower).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct PoleSim {
    pub seed: u64,
    pub image_width: u32,
    pub image_height: u32,
    pub f_left_px: f64,
    pub f_right_px: f64,
    /// Principal point offset from the image centre (px), left and right.
    pub pp_offset_left_px: [f64; 2],
    pub pp_offset_right_px: [f64; 2],
    /// Radial distortion k1 of each camera.
    pub k1_left: f64,
    pub k1_right: f64,
    pub camera_height_m: f64,
    pub baseline_m: f64,
    /// Downward tilt of both cameras, degrees.
    pub tilt_deg: f64,
    /// Pan of both cameras (about the vertical), degrees.
    pub pan_deg: f64,
    /// Small rotation of the right camera relative to the left (rotation vector, degrees).
    pub right_misalignment_deg: [f64; 3],
    pub grid_rows: u32,
    pub grid_cols: u32,
    pub grid_spacing_m: f64,
    pub grid_start_m: f64,
    pub pole_length_m: f64,
    pub marker_spacing_m: f64,
    /// Ground slope rising away from the tower (degrees) and across (degrees).
    pub slope_forward_deg: f64,
    pub slope_across_deg: f64,
    /// Marker-centre extraction noise (1-σ, px).
    pub noise_px: f64,
}

impl Default for PoleSim {
    fn default() -> Self {
        Self {
            seed: 9,
            image_width: 1920,
            image_height: 1080,
            f_left_px: 1800.0,
            f_right_px: 1740.0,
            pp_offset_left_px: [6.0, -4.0],
            pp_offset_right_px: [-5.0, 3.0],
            k1_left: -0.04,
            k1_right: -0.03,
            camera_height_m: 13.0,
            baseline_m: 2.0,
            tilt_deg: 18.0,
            pan_deg: 0.0,
            right_misalignment_deg: [0.0, 0.0, 0.0],
            grid_rows: 5,
            grid_cols: 5,
            grid_spacing_m: 5.0,
            grid_start_m: 25.0,
            pole_length_m: 4.0,
            marker_spacing_m: 1.0,
            slope_forward_deg: 0.0,
            slope_across_deg: 0.0,
            noise_px: 0.5,
        }
    }
}

/// The truth behind a simulated marker set.
#[derive(Debug, Clone)]
pub struct PoleSimTruth {
    pub left: CameraIntrinsics,
    pub right: CameraIntrinsics,
    pub ground_from_left_cam: Isometry3<f64>,
    pub ground_from_right_cam: Isometry3<f64>,
}

/// Small self-contained normal sampler (Box–Muller), so no extra crate is needed.
mod rand_distr_free {
    use rand::Rng;
    pub fn normal(rng: &mut impl Rng) -> f64 {
        let u1: f64 = rng.gen_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = rng.gen();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Simulate the marker file. Markers that fall outside either image (or behind a camera) are left out, as
/// they would be in the field.
pub fn simulate_poles(cfg: &PoleSim) -> (MarkerSet, PoleSimTruth) {
    let (w, h) = (cfg.image_width as f64, cfg.image_height as f64);
    let cam = |f: f64, off: [f64; 2], k1: f64| CameraIntrinsics {
        k: Matrix3::new(
            f,
            0.0,
            (w - 1.0) / 2.0 + off[0],
            0.0,
            f,
            (h - 1.0) / 2.0 + off[1],
            0.0,
            0.0,
            1.0,
        ),
        dist: vec![k1, 0.0, 0.0, 0.0, 0.0],
    };
    let left = cam(cfg.f_left_px, cfg.pp_offset_left_px, cfg.k1_left);
    let right = cam(cfg.f_right_px, cfg.pp_offset_right_px, cfg.k1_right);
    // Camera axes in the ground frame: x right, y down, z forward (tilted down by `tilt`, panned by `pan`).
    let (t, p) = (cfg.tilt_deg.to_radians(), cfg.pan_deg.to_radians());
    let z = Vector3::new(0.0, t.cos(), -t.sin());
    let x = Vector3::new(1.0, 0.0, 0.0);
    let y = z.cross(&x);
    let pan = Rotation3::from_axis_angle(&Vector3::z_axis(), -p);
    let r_gl = pan * Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    let c_left = Vector3::new(-cfg.baseline_m / 2.0, 0.0, cfg.camera_height_m);
    let c_left = pan * c_left;
    let ground_from_left = Isometry3::from_parts(
        Translation3::from(c_left),
        UnitQuaternion::from_rotation_matrix(&r_gl),
    );
    let mis = Rotation3::new(Vector3::from(
        cfg.right_misalignment_deg.map(f64::to_radians),
    ));
    let c_right = c_left + r_gl * Vector3::new(cfg.baseline_m, 0.0, 0.0);
    let ground_from_right = Isometry3::from_parts(
        Translation3::from(c_right),
        UnitQuaternion::from_rotation_matrix(&(r_gl * mis)),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let n_markers = (cfg.pole_length_m / cfg.marker_spacing_m).floor() as u32;
    let mut markers = Vec::new();
    let mut pole = 0;
    for row in 0..cfg.grid_rows {
        for col in 0..cfg.grid_cols {
            pole += 1;
            let gx = (col as f64 - (cfg.grid_cols as f64 - 1.0) / 2.0) * cfg.grid_spacing_m;
            let gy = cfg.grid_start_m + row as f64 * cfg.grid_spacing_m;
            let base_z = gy * cfg.slope_forward_deg.to_radians().tan()
                + gx * cfg.slope_across_deg.to_radians().tan();
            for j in 1..=n_markers {
                let g = Point3::new(gx, gy, base_z + j as f64 * cfg.marker_spacing_m);
                let pl = left.project(&(ground_from_left.inverse() * g));
                let pr = right.project(&(ground_from_right.inverse() * g));
                let (Some(pl), Some(pr)) = (pl, pr) else {
                    continue;
                };
                let mut n = || cfg.noise_px * normal(&mut rng);
                let (ul, vl, ur, vr) = (pl.x + n(), pl.y + n(), pr.x + n(), pr.y + n());
                let inside = |u: f64, v: f64| u >= 0.0 && u < w - 1.0 && v >= 0.0 && v < h - 1.0;
                if inside(ul, vl) && inside(ur, vr) {
                    markers.push(Marker {
                        pole,
                        marker: j,
                        ground_m: [g.x, g.y, g.z],
                        left_px: [ul, vl],
                        right_px: [ur, vr],
                    });
                }
            }
        }
    }
    (
        MarkerSet {
            image_width: cfg.image_width,
            image_height: cfg.image_height,
            markers,
            source: "simulated".into(),
        },
        PoleSimTruth {
            left,
            right,
            ground_from_left_cam: ground_from_left,
            ground_from_right_cam: ground_from_right,
        },
    )
}

/// Write a folder of simulated tower pairs in the recorded-flight layout (`manifest.json`, `left/`, `right/`,
/// PNG) for `linescout watch`: a noisy grey sky/field seen by the simulated cameras of `cfg`, with a dark
/// 3 px conductor from `conductor.0` to `conductor.1` (ground frame) when given. One frame per second.
pub fn write_tower_pairs(
    cfg: &PoleSim,
    dir: &std::path::Path,
    frames: usize,
    conductor: Option<(Point3<f64>, Point3<f64>)>,
) -> std::result::Result<usize, super::FieldCalError> {
    use opencv::core::{self, Mat, Point, Scalar, CV_8UC3};
    use opencv::{imgcodecs, imgproc};
    let io = |path: &std::path::Path| {
        let path = path.to_path_buf();
        move |source| super::FieldCalError::Io { path, source }
    };
    let (_, truth) = simulate_poles(cfg);
    for sub in ["left", "right"] {
        std::fs::create_dir_all(dir.join(sub)).map_err(io(&dir.join(sub)))?;
    }
    let (w, h) = (cfg.image_width as i32, cfg.image_height as i32);
    let mut list = Vec::new();
    for i in 0..frames {
        let mut imgs = Vec::new();
        for (k, (iso, cam)) in [
            (truth.ground_from_left_cam, &truth.left),
            (truth.ground_from_right_cam, &truth.right),
        ]
        .into_iter()
        .enumerate()
        {
            let base = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(165.0))?;
            let mut noise = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(0.0))?;
            core::set_rng_seed(
                (cfg.seed as i32)
                    .wrapping_mul(7919)
                    .wrapping_add((2 * i + k) as i32),
            )?;
            core::randn(&mut noise, &Scalar::all(0.0), &Scalar::all(6.0))?;
            let mut img = Mat::default();
            core::add(&base, &noise, &mut img, &core::no_array(), -1)?;
            if let Some((a, b)) = conductor {
                let steps = 400;
                let pts: Vec<Point> = (0..=steps)
                    .filter_map(|s| {
                        let p = a + (b - a) * (s as f64 / steps as f64);
                        let px = cam.project(&(iso.inverse() * p))?;
                        Some(Point::new(px.x.round() as i32, px.y.round() as i32))
                    })
                    .collect();
                for seg in pts.windows(2) {
                    imgproc::line(
                        &mut img,
                        seg[0],
                        seg[1],
                        Scalar::all(40.0),
                        3,
                        imgproc::LINE_AA,
                        0,
                    )?;
                }
            }
            imgs.push(img);
        }
        let (ln, rn) = (format!("left/{i:06}.png"), format!("right/{i:06}.png"));
        for (name, img) in [(&ln, &imgs[0]), (&rn, &imgs[1])] {
            let p = dir.join(name);
            let ok = imgcodecs::imwrite(p.as_os_str(), img, &core::Vector::new())?;
            if !ok {
                return Err(super::FieldCalError::Io {
                    path: p,
                    source: std::io::Error::other("the image could not be written"),
                });
            }
        }
        list.push(serde_json::json!({
            "index": i, "t_us": 1_700_000_000_000_000u64 + i as u64 * 1_000_000, "left": ln, "right": rn
        }));
    }
    let m = serde_json::json!({
        "image_width": cfg.image_width, "image_height": cfg.image_height, "frames": list, "complete": true
    });
    let mp = dir.join("manifest.json");
    std::fs::write(&mp, m.to_string()).map_err(io(&mp))?;
    Ok(frames)
}
