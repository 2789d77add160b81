//! Field calibration of a tower-mounted stereo pair with pole rulers (the vegetation paper, §IV-B/C/E).
//!
//! Owns: the marker-file format (image coordinates of the pole markers in both cameras plus their surveyed
//! ground coordinates), the per-camera calibration from those 3-D/2-D pairs, the paper's focal-length-equalising
//! scale-factor iteration, the WCS → ground transform by minimax (Chebyshev) of the pole deviations, the files
//! it writes (the rig YAML of `stereo` and a ground-transform JSON), and a seeded simulator of pole data.
//! Must not touch: chessboard calibration and the rig file format (that is `stereo`), detection, telemetry,
//! the watch loop (`watch` reads the files written here).
//!
//! Frames: `left_cam` (x right, y down, z forward) is the paper's WCS; `ground` is the survey frame of the
//! markers file (x, y horizontal, z up, metres; the paper's GCS has y up — see docs/fieldcal.md).

mod calib;
mod ground;
mod markers;
mod sim;

pub use calib::{calibrate_camera, equalise_focal, next_scale, CameraCal, EqualiseRow, Equalised};
pub use ground::{
    fit_least_squares, fit_minimax, pole_deviations, GroundFit, GroundTransform, DEFAULT_TIE_BREAK,
    GROUND_FORMAT,
};
pub use markers::{Marker, MarkerSet};
pub use sim::{simulate_poles, write_tower_pairs, PoleSim, PoleSimTruth};

use crate::stereo::{CameraIntrinsics, StereoError, StereoRig};
use nalgebra::{Point2, Point3};
use serde::Serialize;
use std::path::PathBuf;

/// Everything that can go wrong in the field calibration. Messages name the file or pole and say what to do.
#[derive(Debug, thiserror::Error)]
pub enum FieldCalError {
    #[error("cannot read or write {path}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} line {line}: {reason}")]
    Parse {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("calibration of the {camera} camera failed: {reason}")]
    Calibration { camera: String, reason: String },
    #[error("the focal lengths did not converge within {iterations} iterations (last gap {gap_px:.2} px): check the markers of the right image")]
    NoConvergence { iterations: usize, gap_px: f64 },
    #[error("ground transform: {0}")]
    Ground(String),
    #[error("rig: {0}")]
    Stereo(#[from] StereoError),
    #[error("OpenCV: {0}")]
    Cv(#[from] opencv::Error),
}

pub type Result<T> = std::result::Result<T, FieldCalError>;

/// Options of [`run_field_calibration`].
#[derive(Debug, Clone)]
pub struct FieldCalOptions {
    /// The paper's regulating factor β.
    pub beta: f64,
    /// Stop when |f_l − f_r| ≤ this (px); the paper: 1.
    pub tol_px: f64,
    pub max_iterations: usize,
    /// Weight of the RMS pole deviation added to the minimax objective (0 = pure Chebyshev).
    pub tie_break: f64,
}

impl Default for FieldCalOptions {
    fn default() -> Self {
        Self {
            beta: 2.0,
            tol_px: 1.0,
            max_iterations: 40,
            tie_break: DEFAULT_TIE_BREAK,
        }
    }
}

/// Maximum and mean pole deviation (the paper's H_n, eq. 4) of one reconstruction model after its ground fit.
#[derive(Debug, Clone, Serialize)]
pub struct DeviationRow {
    /// `paper_initial`, `paper_equalised`, `rig`.
    pub model: String,
    pub what: String,
    pub h_max_m: f64,
    pub h_mean_m: f64,
    /// Max deviation when the ground transform is the least-squares (Kabsch) fit instead of the minimax one.
    pub h_max_least_squares_m: f64,
}

/// Everything the field calibration found.
#[derive(Debug, Clone, Serialize)]
pub struct FieldCalReport {
    pub markers: usize,
    pub poles: usize,
    pub iterations: Vec<EqualiseRow>,
    pub converged_after: usize,
    pub right_scale_k: f64,
    pub f_left_px: f64,
    pub f_right_px: f64,
    pub rms_left_px: f64,
    pub rms_right_px: f64,
    pub baseline_m: f64,
    pub deviations: Vec<DeviationRow>,
    /// Per pole deviation of the rig model after the minimax fit (m), in pole order.
    pub h_per_pole_m: Vec<f64>,
    pub pole_ids: Vec<u32>,
    #[serde(skip)]
    pub rig: StereoRig,
    #[serde(skip)]
    pub ground: GroundTransform,
}

/// The paper's traditional parallel-axis model, eq. (2): one focal length (camera 1's), the parallax in pixels
/// of each camera about its own principal point, the baseline |T|. Pixels are undistorted first but stay in each
/// camera's own pixel units, so a focal gap between the two cameras shows as it does in the paper.
pub fn reconstruct_paper(
    left: &CameraIntrinsics,
    right: &CameraIntrinsics,
    baseline_m: f64,
    px_left: &Point2<f64>,
    px_right: &Point2<f64>,
) -> Option<Point3<f64>> {
    let (xl, yl) = left.normalize(px_left);
    let (xr, _) = right.normalize(px_right);
    let (ul, vl) = (left.fx() * xl, left.fy() * yl);
    let ur = right.fx() * xr;
    let d = ul - ur;
    if d <= 1e-9 {
        return None;
    }
    let s = baseline_m / d;
    Some(Point3::new(s * ul, s * vl, s * left.fx()))
}

fn pole_groups(set: &MarkerSet) -> Vec<(u32, Vec<usize>)> {
    let mut ids: Vec<u32> = set.markers.iter().map(|m| m.pole).collect();
    ids.sort_unstable();
    ids.dedup();
    ids.into_iter()
        .map(|id| {
            let idx = (0..set.markers.len())
                .filter(|&i| set.markers[i].pole == id)
                .collect();
            (id, idx)
        })
        .collect()
}

fn deviation_row(
    model: &str,
    what: &str,
    points_in_left_cam: &[Point3<f64>],
    set: &MarkerSet,
    tie_break: f64,
) -> Result<(DeviationRow, GroundTransform, GroundFit)> {
    let groups = pole_groups(set);
    let truth: Vec<Point3<f64>> = set.markers.iter().map(|m| m.ground_point()).collect();
    let ls = fit_least_squares(points_in_left_cam, &truth)?;
    let ls_h = pole_deviations(&ls, points_in_left_cam, &truth, &groups);
    let fit = fit_minimax(points_in_left_cam, &truth, &groups, &ls, tie_break)?;
    let row = DeviationRow {
        model: model.into(),
        what: what.into(),
        h_max_m: fit.h_max_m,
        h_mean_m: fit.h_per_pole_m.iter().sum::<f64>() / fit.h_per_pole_m.len().max(1) as f64,
        h_max_least_squares_m: ls_h.iter().cloned().fold(0.0, f64::max),
    };
    Ok((row, fit.transform.clone(), fit))
}

/// The whole field calibration: calibrate both cameras from the markers, equalise the focal lengths by the
/// paper's scale-factor iteration, build the rig, and fit the ground transform (minimax) for three
/// reconstruction models: the paper's eq. (2) before and after equalisation, and the full rig triangulation
/// (what the rest of linescout uses; its transform is the one returned).
pub fn run_field_calibration(set: &MarkerSet, opt: &FieldCalOptions) -> Result<FieldCalReport> {
    set.check()?;
    let obj: Vec<Point3<f64>> = set.markers.iter().map(|m| m.ground_point()).collect();
    let px_l: Vec<Point2<f64>> = set.markers.iter().map(|m| m.left()).collect();
    let px_r: Vec<Point2<f64>> = set.markers.iter().map(|m| m.right()).collect();
    let size = (set.image_width, set.image_height);
    let left = calibrate_camera("left", &obj, &px_l, size, 1.0)?;
    let eq = equalise_focal(&left, &obj, &px_r, size, opt)?;
    let right_initial = &eq.initial;
    let right_scaled = &eq.last;
    // Extrinsics between the cameras from their poses in the ground frame: right_cam_from_left_cam.
    let rig_from = |right: &CameraCal, k: f64| -> Result<StereoRig> {
        let r = right
            .cam_from_ground
            .rotation
            .to_rotation_matrix()
            .into_inner()
            * left
                .cam_from_ground
                .rotation
                .to_rotation_matrix()
                .into_inner()
                .transpose();
        let t =
            right.cam_from_ground.translation.vector - r * left.cam_from_ground.translation.vector;
        Ok(StereoRig::new(
            set.image_width,
            set.image_height,
            left.intrinsics.clone(),
            right.intrinsics_unscaled(k),
            r,
            t,
            0.0,
        )?)
    };
    let rig = rig_from(right_scaled, eq.k)?;
    let baseline = rig.baseline_m();

    let recon_paper = |right: &CameraIntrinsics, k: f64| -> Vec<Point3<f64>> {
        px_l.iter()
            .zip(&px_r)
            .map(|(l, r)| {
                reconstruct_paper(
                    &left.intrinsics,
                    right,
                    baseline,
                    l,
                    &Point2::new(k * r.x, k * r.y),
                )
                .unwrap_or(Point3::new(f64::NAN, f64::NAN, f64::NAN))
            })
            .collect()
    };
    let mut deviations = Vec::new();
    let p0 = recon_paper(&right_initial.intrinsics, 1.0);
    let p1 = recon_paper(&right_scaled.intrinsics, eq.k);
    for (name, what, pts) in [
        (
            "paper_initial",
            "eq. (2), first calibration (focal gap)",
            &p0,
        ),
        (
            "paper_equalised",
            "eq. (2), after the scale-factor iteration",
            &p1,
        ),
    ] {
        if pts.iter().any(|p| !p.coords.iter().all(|v| v.is_finite())) {
            return Err(FieldCalError::Ground(format!(
                "{what}: a marker reconstructs at or beyond infinity (non-positive parallax); check that left/right columns are not swapped"
            )));
        }
        deviations.push(deviation_row(name, what, pts, set, opt.tie_break)?.0);
    }
    let mut p_rig = Vec::with_capacity(px_l.len());
    for (i, (l, r)) in px_l.iter().zip(&px_r).enumerate() {
        match rig.triangulate(l, r) {
            Some(t) if t.in_front => p_rig.push(t.point_in_left_cam),
            _ => {
                let m = &set.markers[i];
                return Err(FieldCalError::Ground(format!(
                    "pole {} marker {} does not triangulate in front of both cameras; check its pixel coordinates",
                    m.pole, m.marker
                )));
            }
        }
    }
    let (row, transform, fit) = deviation_row(
        "rig",
        "full rig triangulation (linescout), equalised rig",
        &p_rig,
        set,
        opt.tie_break,
    )?;
    deviations.push(row);
    let groups = pole_groups(set);
    Ok(FieldCalReport {
        markers: set.markers.len(),
        poles: groups.len(),
        converged_after: eq.rows.len(),
        iterations: eq.rows.clone(),
        right_scale_k: eq.k,
        f_left_px: left.intrinsics.fx(),
        f_right_px: right_scaled.intrinsics.fx(),
        rms_left_px: left.rms_px,
        rms_right_px: right_scaled.rms_px,
        baseline_m: baseline,
        deviations,
        h_per_pole_m: fit.h_per_pole_m.clone(),
        pole_ids: groups.iter().map(|g| g.0).collect(),
        rig,
        ground: GroundTransform {
            right_scale_k: eq.k,
            ..transform
        },
    })
}
