//! One camera's calibration from surveyed 3-D markers, and the paper's focal-length-equalising iteration.
//!
//! The markers of a pole grid are one non-planar view, so the calibration is: a normalised DLT (Hartley) for
//! the projection matrix, K from it (K Kᵀ = M Mᵀ), then OpenCV's `calibrateCamera` (Levenberg–Marquardt, the
//! intrinsic guess from the DLT; square pixels, k1 only — 100 points of one view do not support more).

use super::{FieldCalError, FieldCalOptions, Result};
use crate::cvx;
use crate::stereo::CameraIntrinsics;
use nalgebra::{
    DMatrix, Isometry3, Matrix3, Matrix3x4, Point2, Point3, Rotation3, Translation3,
    UnitQuaternion, Vector3,
};
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;
use serde::Serialize;

/// A calibrated camera: intrinsics in the (possibly k-scaled) pixel coordinates it was fitted to, and its pose.
#[derive(Debug, Clone)]
pub struct CameraCal {
    pub intrinsics: CameraIntrinsics,
    pub cam_from_ground: Isometry3<f64>,
    pub rms_px: f64,
}

impl CameraCal {
    /// The intrinsics in raw pixels when this calibration was fitted to pixels multiplied by `k`.
    pub fn intrinsics_unscaled(&self, k: f64) -> CameraIntrinsics {
        let mut i = self.intrinsics.clone();
        for (r, c) in [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2)] {
            i.k[(r, c)] /= k;
        }
        i
    }
}

fn calib_err(camera: &str, reason: impl Into<String>) -> FieldCalError {
    FieldCalError::Calibration {
        camera: camera.into(),
        reason: reason.into(),
    }
}

/// Hartley-normalised DLT projection matrix of 3-D/2-D pairs; `None` if degenerate.
fn dlt(obj: &[Point3<f64>], px: &[Point2<f64>]) -> Option<Matrix3x4<f64>> {
    let n = obj.len() as f64;
    let c3 = obj.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let s3 = 3f64.sqrt() / (obj.iter().map(|p| (p.coords - c3).norm()).sum::<f64>() / n);
    let c2 = px
        .iter()
        .fold(nalgebra::Vector2::zeros(), |a, p| a + p.coords)
        / n;
    let s2 = 2f64.sqrt() / (px.iter().map(|p| (p.coords - c2).norm()).sum::<f64>() / n);
    let mut a = DMatrix::<f64>::zeros(2 * obj.len(), 12);
    for (i, (p, q)) in obj.iter().zip(px).enumerate() {
        let x = (p.coords - c3) * s3;
        let (u, v) = ((q.x - c2.x) * s2, (q.y - c2.y) * s2);
        let xh = [x.x, x.y, x.z, 1.0];
        for j in 0..4 {
            a[(2 * i, j)] = xh[j];
            a[(2 * i, 8 + j)] = -u * xh[j];
            a[(2 * i + 1, 4 + j)] = xh[j];
            a[(2 * i + 1, 8 + j)] = -v * xh[j];
        }
    }
    let ata = a.transpose() * &a;
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let h = eig.eigenvectors.column(imin);
    let pn = Matrix3x4::from_row_slice(h.as_slice());
    let t2 = Matrix3::new(s2, 0.0, -s2 * c2.x, 0.0, s2, -s2 * c2.y, 0.0, 0.0, 1.0);
    let mut t3 = nalgebra::Matrix4::identity() * s3;
    t3[(3, 3)] = 1.0;
    for r in 0..3 {
        t3[(r, 3)] = -s3 * c3[r];
    }
    let p = t2.try_inverse()? * pn * t3;
    p.iter().all(|v| v.is_finite()).then_some(p)
}

/// Upper-triangular K with positive diagonal from a DLT projection matrix (K Kᵀ = M Mᵀ up to scale).
fn k_from_projection(p: &Matrix3x4<f64>) -> Option<Matrix3<f64>> {
    let m = p.fixed_view::<3, 3>(0, 0).into_owned();
    let a = m * m.transpose();
    // Flip so that an ordinary (lower) Cholesky gives the upper-triangular factor.
    let j = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0);
    let l = (j * a * j).cholesky()?.l();
    let k = j * l * j;
    let k = k / k[(2, 2)];
    (k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0).then_some(k)
}

/// Calibrate one camera from markers (ground points and raw pixels multiplied by `k`, the paper's Step 3.1).
pub fn calibrate_camera(
    camera: &str,
    obj: &[Point3<f64>],
    px: &[Point2<f64>],
    size: (u32, u32),
    k: f64,
) -> Result<CameraCal> {
    if obj.len() != px.len() || obj.len() < 6 {
        return Err(calib_err(
            camera,
            format!("{} markers; need at least 6", px.len()),
        ));
    }
    let scaled: Vec<Point2<f64>> = px.iter().map(|p| Point2::new(k * p.x, k * p.y)).collect();
    let p = dlt(obj, &scaled).ok_or_else(|| {
        calib_err(
            camera,
            "the DLT is degenerate (markers coplanar or repeated?)",
        )
    })?;
    let mut k0 = k_from_projection(&p).ok_or_else(|| {
        calib_err(
            camera,
            "the DLT gave no valid camera matrix; check the marker pixels",
        )
    })?;
    // Square pixels and no skew (the guess must satisfy the constraints the refinement keeps fixed).
    let f = 0.5 * (k0[(0, 0)] + k0[(1, 1)]);
    k0[(0, 0)] = f;
    k0[(1, 1)] = f;
    k0[(0, 1)] = 0.0;

    let mut o = Vector::<Point3f>::new();
    let mut q = Vector::<Point2f>::new();
    for (a, b) in obj.iter().zip(&scaled) {
        o.push(Point3f::new(a.x as f32, a.y as f32, a.z as f32));
        q.push(Point2f::new(b.x as f32, b.y as f32));
    }
    let objs = Vector::<Vector<Point3f>>::from_iter([o]);
    let imgs = Vector::<Vector<Point2f>>::from_iter([q]);
    let mut km = cvx::from_smatrix(&k0).map_err(|e| calib_err(camera, e.to_string()))?;
    let mut dist = Mat::zeros(1, 5, opencv::core::CV_64F)?.to_mat()?;
    let (mut rv, mut tv) = (Vector::<Mat>::new(), Vector::<Mat>::new());
    let flags = calib3d::CALIB_USE_INTRINSIC_GUESS
        | calib3d::CALIB_FIX_ASPECT_RATIO
        | calib3d::CALIB_ZERO_TANGENT_DIST
        | calib3d::CALIB_FIX_K2
        | calib3d::CALIB_FIX_K3;
    let crit = TermCriteria::new(
        TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
        100,
        f64::EPSILON,
    )?;
    let w = ((size.0 as f64) * k.max(1.0)).ceil() as i32;
    let h = ((size.1 as f64) * k.max(1.0)).ceil() as i32;
    let rms = calib3d::calibrate_camera(
        &objs,
        &imgs,
        Size::new(w, h),
        &mut km,
        &mut dist,
        &mut rv,
        &mut tv,
        flags,
        crit,
    )
    .map_err(|e| calib_err(camera, e.to_string()))?;
    let kk: Matrix3<f64> = cvx::to_smatrix(&km).map_err(|e| calib_err(camera, e.to_string()))?;
    let d = cvx::to_vec(&dist).map_err(|e| calib_err(camera, e.to_string()))?;
    let (r, t) = (
        rv.get(0).map_err(|e| calib_err(camera, e.to_string()))?,
        tv.get(0).map_err(|e| calib_err(camera, e.to_string()))?,
    );
    let r: Vector3<f64> = cvx::to_smatrix(&r).map_err(|e| calib_err(camera, e.to_string()))?;
    let t: Vector3<f64> = cvx::to_smatrix(&t).map_err(|e| calib_err(camera, e.to_string()))?;
    if !rms.is_finite() || kk[(0, 0)] <= 0.0 {
        return Err(calib_err(camera, format!("no valid solution (RMS {rms})")));
    }
    let rot = Rotation3::new(r);
    let mut dist5 = d;
    dist5.resize(5, 0.0);
    Ok(CameraCal {
        intrinsics: CameraIntrinsics { k: kk, dist: dist5 },
        cam_from_ground: Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_rotation_matrix(&rot),
        ),
        rms_px: rms,
    })
}

/// One row of the iteration table (the paper's Fig. 9a).
#[derive(Debug, Clone, Serialize)]
pub struct EqualiseRow {
    pub iteration: usize,
    pub k: f64,
    pub f_left_px: f64,
    pub f_right_px: f64,
    pub gap_px: f64,
    pub rms_right_px: f64,
}

/// Result of [`equalise_focal`].
#[derive(Debug, Clone)]
pub struct Equalised {
    pub rows: Vec<EqualiseRow>,
    /// The final scale factor of the right-image coordinates.
    pub k: f64,
    /// Right camera at k = 1 (Step 1).
    pub initial: CameraCal,
    /// Right camera fitted to the k-scaled coordinates (f_right ≈ f_left).
    pub last: CameraCal,
}

/// The paper's scale-factor update (Step 3.2). `history` holds k_1..k_i (k_i = `k_i`); `increase` is
/// f_l ≥ f_r. If k_i is the largest value so far and must grow, extrapolate with β: k = β(k_i − 1) + 1;
/// otherwise bisect between k_i and its neighbour in the sorted history in the direction of the change.
/// The paper only writes the extrapolation upwards; here it is mirrored for a needed decrease below every
/// earlier value, and a step of β·max(|k_i − 1|, 10⁻³) is taken where β(k_i − 1) + 1 would not move k the
/// right way (both cases the paper's pseudo-code leaves undefined).
pub fn next_scale(history: &[f64], k_i: f64, increase: bool, beta: f64) -> f64 {
    let mut s: Vec<f64> = history.to_vec();
    s.sort_by(f64::total_cmp);
    s.dedup();
    let step = beta * (k_i - 1.0).abs().max(1e-3);
    let extrapolated = beta * (k_i - 1.0) + 1.0;
    if increase {
        match s.iter().find(|&&v| v > k_i) {
            Some(&above) => 0.5 * (k_i + above),
            None if extrapolated > k_i => extrapolated,
            None => k_i + step,
        }
    } else {
        match s.iter().rev().find(|&&v| v < k_i) {
            Some(&below) => 0.5 * (k_i + below),
            None if extrapolated < k_i => extrapolated,
            None => k_i - step,
        }
    }
}

/// The paper's calibration optimisation: re-calibrate the right camera with its marker pixels multiplied by
/// k_i until |f_l − f_r| ≤ `tol_px`. Camera 1's calibration does not depend on k, so it is done once.
pub fn equalise_focal(
    left: &CameraCal,
    obj: &[Point3<f64>],
    px_right: &[Point2<f64>],
    size: (u32, u32),
    opt: &FieldCalOptions,
) -> Result<Equalised> {
    let f_l = left.intrinsics.fx();
    let row = |i: usize, k: f64, c: &CameraCal| EqualiseRow {
        iteration: i,
        k,
        f_left_px: f_l,
        f_right_px: c.intrinsics.fx(),
        gap_px: f_l - c.intrinsics.fx(),
        rms_right_px: c.rms_px,
    };
    let initial = calibrate_camera("right", obj, px_right, size, 1.0)?;
    let mut rows = vec![row(1, 1.0, &initial)];
    if (f_l - initial.intrinsics.fx()).abs() <= opt.tol_px {
        return Ok(Equalised {
            rows,
            k: 1.0,
            last: initial.clone(),
            initial,
        });
    }
    let mut ks = vec![1.0];
    let mut k = f_l / initial.intrinsics.fx();
    for i in 2..=opt.max_iterations.max(2) {
        let cal = calibrate_camera("right", obj, px_right, size, k)?;
        ks.push(k);
        rows.push(row(i, k, &cal));
        let f_r = cal.intrinsics.fx();
        if (f_l - f_r).abs() <= opt.tol_px {
            return Ok(Equalised {
                rows,
                k,
                initial,
                last: cal,
            });
        }
        k = next_scale(&ks, k, f_l >= f_r, opt.beta);
    }
    Err(FieldCalError::NoConvergence {
        iterations: rows.len(),
        gap_px: rows.last().map_or(f64::NAN, |r| r.gap_px),
    })
}
