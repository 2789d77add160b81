//! The WCS → ground transform: the rigid motion `ground_from_left_cam` that minimises the maximum pole
//! deviation H_n (the paper's eq. 4–5, a Chebyshev / minimax problem).
//!
//! Method: start from the least-squares rigid fit (Kabsch), then minimise the log-sum-exp smooth maximum
//! `m + (1/τ) ln Σ exp(τ (H_n − m))` — an upper bound of max H_n within ln(N)/τ — with BFGS (a quasi-Newton
//! method, as the paper) and τ raised ×4 per stage (continuation) until the bound is below 10⁻⁵ of the maximum.
//! The rotation is parametrised about the centroid of the surveyed points, so rotation and translation are
//! not coupled by the 20–50 m lever arm.

use super::{FieldCalError, Result};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const GROUND_FORMAT: &str = "linescout-ground/1";

/// Default weight of the RMS pole deviation added to the smooth maximum. The pure minimax objective is flat
/// along rotations about an axis through the worst (farthest) poles: on the default simulation it turned the
/// frame by 1.9° — the camera centre 1.4 m off — for a 3 % lower maximum than least squares. With 0.2 the
/// maximum is 1 % above the pure minimax and the mean pole deviation 30 % lower (docs/fieldcal.md).
pub const DEFAULT_TIE_BREAK: f64 = 0.2;

/// The ground-transform file (JSON): `point_in_ground = rotation · point_in_left_cam + translation_m`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTransform {
    pub format: String,
    /// Rotation of `ground_from_left_cam`, row-major.
    pub rotation: [[f64; 3]; 3],
    pub translation_m: [f64; 3],
    /// The same rotation as angles about x, y, z (R = Rz·Ry·Rx), degrees — the paper's R1 R2 R3.
    pub angles_deg: [f64; 3],
    /// Scale factor k of the right-image coordinates found by the focal equalisation (1 = none). The rig
    /// file holds the right camera in raw pixels; k is what the paper's eq. (2) model needs.
    pub right_scale_k: f64,
    pub method: String,
    /// Maximum pole deviation of the fit (m) and per pole, in `pole_ids` order.
    pub h_max_m: f64,
    pub h_per_pole_m: Vec<f64>,
    pub pole_ids: Vec<u32>,
}

impl GroundTransform {
    pub fn from_isometry(iso: &Isometry3<f64>, method: &str) -> Self {
        let r = iso.rotation.to_rotation_matrix().into_inner();
        let t = iso.translation.vector;
        let ay = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
        let ax = r[(2, 1)].atan2(r[(2, 2)]);
        let az = r[(1, 0)].atan2(r[(0, 0)]);
        Self {
            format: GROUND_FORMAT.into(),
            rotation: [
                [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
                [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
                [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
            ],
            translation_m: [t.x, t.y, t.z],
            angles_deg: [ax.to_degrees(), ay.to_degrees(), az.to_degrees()],
            right_scale_k: 1.0,
            method: method.into(),
            h_max_m: f64::NAN,
            h_per_pole_m: Vec::new(),
            pole_ids: Vec::new(),
        }
    }

    pub fn ground_from_left_cam(&self) -> Isometry3<f64> {
        let r = Matrix3::from_fn(|i, j| self.rotation[i][j]);
        // Re-orthonormalise: a hand-edited file may carry rounding.
        let rot = Rotation3::from_matrix_eps(&r, 1e-12, 100, Rotation3::identity());
        Isometry3::from_parts(
            Translation3::new(
                self.translation_m[0],
                self.translation_m[1],
                self.translation_m[2],
            ),
            UnitQuaternion::from_rotation_matrix(&rot),
        )
    }

    pub fn to_ground(&self, point_in_left_cam: &Point3<f64>) -> Point3<f64> {
        self.ground_from_left_cam() * point_in_left_cam
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let io = |source| FieldCalError::Io {
            path: path.to_path_buf(),
            source,
        };
        let text =
            serde_json::to_string_pretty(self).map_err(|e| FieldCalError::Ground(e.to_string()))?;
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, text + "\n").map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| FieldCalError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let g: Self = serde_json::from_str(&text).map_err(|e| FieldCalError::Parse {
            path: path.to_path_buf(),
            line: e.line(),
            reason: format!("{e}; write it with `linescout calibrate --field`"),
        })?;
        if g.format != GROUND_FORMAT {
            return Err(FieldCalError::Invalid {
                path: path.to_path_buf(),
                reason: format!("format {:?}, expected {GROUND_FORMAT:?}", g.format),
            });
        }
        let finite = g
            .rotation
            .iter()
            .flatten()
            .chain(&g.translation_m)
            .all(|v| v.is_finite());
        let r = Matrix3::from_fn(|i, j| g.rotation[i][j]);
        if !finite || (r * r.transpose() - Matrix3::identity()).norm() > 1e-6 {
            return Err(FieldCalError::Invalid {
                path: path.to_path_buf(),
                reason: "rotation is not a rotation matrix (rows must be orthonormal)".into(),
            });
        }
        Ok(g)
    }
}

/// Result of a fit.
#[derive(Debug, Clone)]
pub struct GroundFit {
    pub transform: GroundTransform,
    pub h_max_m: f64,
    pub h_per_pole_m: Vec<f64>,
    /// BFGS iterations over all continuation stages.
    pub iterations: usize,
}

/// Per-pole deviation: the RMS distance of its markers to their surveyed positions — the paper's
/// H_n = ½ √Σ_j |·|² for 4 markers (½ = 1/√4), kept as an RMS when a marker is missing.
pub fn pole_deviations(
    t: &GroundTransform,
    points_in_left_cam: &[Point3<f64>],
    truth: &[Point3<f64>],
    groups: &[(u32, Vec<usize>)],
) -> Vec<f64> {
    let iso = t.ground_from_left_cam();
    let moved: Vec<Point3<f64>> = points_in_left_cam.iter().map(|p| iso * p).collect();
    deviations(&moved, truth, groups)
}

fn deviations(
    moved: &[Point3<f64>],
    truth: &[Point3<f64>],
    groups: &[(u32, Vec<usize>)],
) -> Vec<f64> {
    groups
        .iter()
        .map(|(_, idx)| {
            let s: f64 = idx
                .iter()
                .map(|&i| (moved[i] - truth[i]).norm_squared())
                .sum();
            (s / idx.len().max(1) as f64).sqrt()
        })
        .collect()
}

/// Least-squares rigid fit (Kabsch): the start of the minimax fit and the comparison in the report.
pub fn fit_least_squares(
    points_in_left_cam: &[Point3<f64>],
    truth: &[Point3<f64>],
) -> Result<GroundTransform> {
    if points_in_left_cam.len() != truth.len() || truth.len() < 3 {
        return Err(FieldCalError::Ground("need at least 3 point pairs".into()));
    }
    let n = truth.len() as f64;
    let cp = points_in_left_cam
        .iter()
        .fold(Vector3::zeros(), |a, p| a + p.coords)
        / n;
    let cq = truth.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut h = Matrix3::zeros();
    for (p, q) in points_in_left_cam.iter().zip(truth) {
        h += (p.coords - cp) * (q.coords - cq).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => {
            return Err(FieldCalError::Ground(
                "SVD failed (degenerate points)".into(),
            ))
        }
    };
    let v = vt.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let t = cq - r * cp;
    if !r.iter().chain(t.iter()).all(|x| x.is_finite()) {
        return Err(FieldCalError::Ground("non-finite least-squares fit".into()));
    }
    let iso = Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    );
    Ok(GroundTransform::from_isometry(
        &iso,
        "least squares (Kabsch)",
    ))
}

/// Minimax (Chebyshev) fit of the pole deviations, started at `start`.
pub fn fit_minimax(
    points_in_left_cam: &[Point3<f64>],
    truth: &[Point3<f64>],
    groups: &[(u32, Vec<usize>)],
    start: &GroundTransform,
    tie_break: f64,
) -> Result<GroundFit> {
    let iso0 = start.ground_from_left_cam();
    let base: Vec<Point3<f64>> = points_in_left_cam.iter().map(|p| iso0 * p).collect();
    let c = truth.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / truth.len().max(1) as f64;
    // x = (rotation vector about the centroid c, translation): ground = R(ω)(base − c) + c + δt.
    let apply = |x: &[f64; 6]| -> Vec<Point3<f64>> {
        let r = Rotation3::new(Vector3::new(x[0], x[1], x[2]));
        let dt = Vector3::new(x[3], x[4], x[5]);
        base.iter()
            .map(|p| Point3::from(r * (p.coords - c) + c + dt))
            .collect()
    };
    let hmax = |x: &[f64; 6]| {
        deviations(&apply(x), truth, groups)
            .into_iter()
            .fold(0.0, f64::max)
    };
    let h0 = hmax(&[0.0; 6]);
    if !h0.is_finite() {
        return Err(FieldCalError::Ground(
            "non-finite pole deviations (check the reconstruction)".into(),
        ));
    }
    let mut x = [0.0; 6];
    let mut iterations = 0;
    if h0 > 0.0 {
        let ln_n = (groups.len() as f64).ln().max(1e-3);
        let mut tau = 10.0 / h0;
        while ln_n / tau > 1e-5 * h0 {
            let f = |x: &[f64; 6]| {
                let h = deviations(&apply(x), truth, groups);
                let m = h.iter().cloned().fold(0.0, f64::max);
                let rms = (h.iter().map(|v| v * v).sum::<f64>() / h.len().max(1) as f64).sqrt();
                m + h.iter().map(|v| (tau * (v - m)).exp()).sum::<f64>().ln() / tau
                    + tie_break * rms
            };
            iterations += bfgs(&f, &mut x, 200);
            tau *= 4.0;
        }
    }
    // Never worse than the start.
    if hmax(&x) > h0 {
        x = [0.0; 6];
    }
    let r = Rotation3::new(Vector3::new(x[0], x[1], x[2]));
    let dt = Vector3::new(x[3], x[4], x[5]);
    // ground = R (iso0 p − c) + c + dt  =  (R·R0) p + R (t0 − c) + c + dt
    let r0 = iso0.rotation.to_rotation_matrix();
    let rot = r * r0;
    let t = r * (iso0.translation.vector - c) + c + dt;
    let iso = Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rot),
    );
    let mut transform = GroundTransform::from_isometry(
        &iso,
        &format!("minimax (Chebyshev) of the pole deviations + {tie_break} x RMS tie-break: log-sum-exp continuation + BFGS"),
    );
    let h = pole_deviations(&transform, points_in_left_cam, truth, groups);
    let h_max_m = h.iter().cloned().fold(0.0, f64::max);
    transform.h_max_m = h_max_m;
    transform.h_per_pole_m = h.clone();
    transform.pole_ids = groups.iter().map(|g| g.0).collect();
    Ok(GroundFit {
        transform,
        h_max_m,
        h_per_pole_m: h,
        iterations,
    })
}

/// BFGS with a central-difference gradient and Armijo backtracking; returns the iterations done.
fn bfgs(f: &dyn Fn(&[f64; 6]) -> f64, x: &mut [f64; 6], max_it: usize) -> usize {
    type V6 = nalgebra::SVector<f64, 6>;
    let grad = |x: &V6| -> V6 {
        let mut g = V6::zeros();
        for i in 0..6 {
            let h = 1e-7;
            let (mut a, mut b) = (*x, *x);
            a[i] += h;
            b[i] -= h;
            g[i] = (f(&a.into()) - f(&b.into())) / (2.0 * h);
        }
        g
    };
    let mut xv = V6::from_column_slice(x);
    let mut fx = f(&xv.into());
    let mut g = grad(&xv);
    let mut hinv = nalgebra::SMatrix::<f64, 6, 6>::identity();
    let mut it = 0;
    while it < max_it {
        it += 1;
        if g.norm() < 1e-12 {
            break;
        }
        let mut d = -(hinv * g);
        if d.dot(&g) >= 0.0 {
            // Not a descent direction (curvature lost at a kink): restart from steepest descent.
            hinv = nalgebra::SMatrix::identity();
            d = -g;
        }
        let mut a = 1.0;
        let mut accepted = None;
        for _ in 0..60 {
            let xn = xv + d * a;
            let fxn = f(&xn.into());
            if fxn <= fx + 1e-4 * a * g.dot(&d) {
                accepted = Some((xn, fxn));
                break;
            }
            a *= 0.5;
        }
        let Some((xn, fxn)) = accepted else { break };
        let gn = grad(&xn);
        let s = xn - xv;
        let y = gn - g;
        let sy = s.dot(&y);
        if sy > 1e-18 {
            let rho = 1.0 / sy;
            let i6 = nalgebra::SMatrix::<f64, 6, 6>::identity();
            hinv = (i6 - s * y.transpose() * rho) * hinv * (i6 - y * s.transpose() * rho)
                + s * s.transpose() * rho;
        }
        let done = s.norm() < 1e-13 || (fx - fxn).abs() < 1e-15 * fx.abs().max(1e-300);
        xv = xn;
        fx = fxn;
        g = gn;
        if done {
            break;
        }
    }
    *x = xv.into();
    it
}
