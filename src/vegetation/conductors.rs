//! Conductors in 3-D from one rectified pair: the paper's epipolar-line intersection matching.
//!
//! 1. `lines::LineDetector` finds conductors (straight Hough groups) in each rectified image.
//! 2. Each is refined to its wire centreline: samples every `sample_step_px` along the line, the peak of a
//!    thin-ridge response (max of top-hat and black-hat) across it with a sub-pixel parabola, and a robust
//!    quadratic of the normal offset along the line — the 2-D curve (a catenary's slight bend included).
//!    Two boundary lines of one wide wire refine onto the same centreline and are merged. Each curve is
//!    traced past its ends along the ridge while one quadratic holds it, and pieces of one wire are joined.
//! 3. Matching: a point on a left curve defines its epipolar line (the same row in the rectified right
//!    image); its partner is where that row crosses the same conductor's right curve. Which right curve is
//!    "the same conductor" is decided per pair of curves by slope (|Δθ|), the share of rows whose crossing
//!    gives a disparity inside the working range, and disparity consistency (an affine d(y) along the curve,
//!    as for any 3-D line or plane curve), then jointly by the left-to-right order of the conductors, which
//!    a monotone assignment (dynamic programming) preserves.
//! 4. Every matched point is triangulated (`StereoRig::disparity_to_point_rect`).
//!
//! Curve points whose tangent lies within `min_row_angle_deg` of the image rows are not matched: their
//! epipolar crossings are ill-conditioned (a 0.2 px error across the wire becomes 0.2 / tan θ px of
//! disparity).

use super::VegetationError;
use crate::lines::{Conductor, LineDetector};
use crate::stereo::StereoRig;
use nalgebra::{Matrix3, Point3, Vector3};
use opencv::core::{self as cv, Mat};
use opencv::imgproc;
use opencv::prelude::*;

#[derive(Debug, Clone, Copy)]
pub struct ConductorConfig {
    pub sample_step_px: f64,
    /// Half-width of the perpendicular search for the wire centre (px).
    pub search_half_px: i32,
    /// Structuring element of the ridge response (px, odd).
    pub ridge_kernel_px: i32,
    /// A centre sample must respond above median + k · robust σ of the response image.
    pub ridge_k_sigma: f64,
    /// Inlier residual of the 2-D curve fit (px).
    pub fit_residual_px: f64,
    pub min_points: usize,
    /// Conductors closer to horizontal than this in the image are not matched (degenerate epipolar crossing).
    pub min_row_angle_deg: f64,
    /// Largest slope difference between left and right images of one conductor.
    pub max_dtheta_deg: f64,
    /// Largest deviation from an affine d(y) for a matched point (px).
    pub disparity_residual_px: f64,
    /// Share of a left curve's points that must find a valid crossing.
    pub min_match_share: f64,
    /// Per-point disparity 1-σ used for the 3-D covariance (px).
    pub sigma_disparity_px: f64,
    /// Each refined curve is traced past its detected ends along the ridge (a sagging wire leaves a straight
    /// Hough segment within a short run): the largest gap bridged (px; 0 turns tracing off) and the search
    /// half-width around the predicted centre (px).
    pub trace_max_gap_px: f64,
    pub trace_search_half_px: i32,
}

impl Default for ConductorConfig {
    fn default() -> Self {
        Self {
            sample_step_px: 3.0,
            search_half_px: 4,
            ridge_kernel_px: 7,
            ridge_k_sigma: 2.5,
            fit_residual_px: 0.8,
            min_points: 10,
            min_row_angle_deg: 8.0,
            max_dtheta_deg: 8.0,
            disparity_residual_px: 0.6,
            min_match_share: 0.5,
            sigma_disparity_px: 0.25,
            trace_max_gap_px: 24.0,
            trace_search_half_px: 2,
        }
    }
}

/// A refined conductor centreline in one rectified image: `p(t) = origin + t·dir + (c0 + c1 t + c2 t²)·normal`.
#[derive(Debug, Clone)]
pub struct Curve2d {
    pub origin: [f64; 2],
    pub dir: [f64; 2],
    pub normal: [f64; 2],
    pub coeffs: [f64; 3],
    pub t_min: f64,
    pub t_max: f64,
    /// Inlier centre samples (px).
    pub points: Vec<[f64; 2]>,
    pub rms_px: f64,
    /// Image angle of the direction, [0, π).
    pub angle_rad: f64,
}

impl Curve2d {
    pub fn at(&self, t: f64) -> [f64; 2] {
        let o = self.coeffs[0] + self.coeffs[1] * t + self.coeffs[2] * t * t;
        [
            self.origin[0] + t * self.dir[0] + o * self.normal[0],
            self.origin[1] + t * self.dir[1] + o * self.normal[1],
        ]
    }

    /// x where the curve crosses row `y` inside its extent (± `slack` along the curve), if it does.
    pub fn x_at_row(&self, y: f64, slack: f64) -> Option<f64> {
        self.t_at_row(y, slack).map(|t| self.at(t)[0])
    }

    /// The curve parameter where it crosses row `y` inside its extent (± `slack`), if it does.
    pub fn t_at_row(&self, y: f64, slack: f64) -> Option<f64> {
        let (lo, hi) = (self.t_min - slack, self.t_max + slack);
        let f = |t: f64| self.at(t)[1] - y;
        let (mut a, mut b) = (lo, hi);
        let (mut fa, fb) = (f(a), f(b));
        if fa * fb > 0.0 {
            return None;
        }
        // The curve is monotone in y over its extent for anything steeper than a few degrees: bisection.
        for _ in 0..50 {
            let m = 0.5 * (a + b);
            let fm = f(m);
            if fa * fm <= 0.0 {
                b = m;
            } else {
                a = m;
                fa = fm;
            }
            if b - a < 1e-4 {
                break;
            }
        }
        Some(0.5 * (a + b))
    }

    /// Points whose local tangent is at least `min_sin` (sine of the angle) away from the image rows.
    pub fn steep_points(&self, min_sin: f64) -> impl Iterator<Item = &[f64; 2]> + '_ {
        self.points.iter().filter(move |p| {
            let t = (p[0] - self.origin[0]) * self.dir[0] + (p[1] - self.origin[1]) * self.dir[1];
            self.tangent_angle(t).sin().abs() >= min_sin
        })
    }

    /// Image angle of the curve's tangent at `t`, [0, π).
    pub fn tangent_angle(&self, t: f64) -> f64 {
        let s = self.coeffs[1] + 2.0 * self.coeffs[2] * t;
        let d = [
            self.dir[0] + s * self.normal[0],
            self.dir[1] + s * self.normal[1],
        ];
        d[1].atan2(d[0]).rem_euclid(std::f64::consts::PI)
    }

    /// x of the curve's straight chord at row `y` (extrapolated): for ordering conductors.
    fn chord_x_at_row(&self, y: f64) -> f64 {
        let p0 = self.at(self.t_min);
        let p1 = self.at(self.t_max);
        if (p1[1] - p0[1]).abs() < 1e-9 {
            return 0.5 * (p0[0] + p1[0]);
        }
        p0[0] + (y - p0[1]) * (p1[0] - p0[0]) / (p1[1] - p0[1])
    }
}

/// A conductor seen in both images, triangulated.
#[derive(Debug, Clone)]
pub struct Conductor3d {
    /// Index into this frame's left / right curves.
    pub left: usize,
    pub right: usize,
    /// Matched left pixels and disparities.
    pub pixels: Vec<[f64; 3]>,
    pub points_in_rect: Vec<Point3<f64>>,
    /// Per-point covariance in the rectified frame (m²), from the disparity and pixel σ.
    pub cov_rect: Vec<Matrix3<f64>>,
    pub disparity_rms_px: f64,
}

/// What one pair gave.
#[derive(Debug, Clone, Default)]
pub struct PairConductors {
    pub left_curves: Vec<Curve2d>,
    pub right_curves: Vec<Curve2d>,
    pub matched: Vec<Conductor3d>,
}

fn to_gray(img: &Mat) -> Result<Mat, VegetationError> {
    let mut g = Mat::default();
    match img.channels() {
        1 => img.convert_to(&mut g, cv::CV_8U, 1.0, 0.0)?,
        3 => imgproc::cvt_color_def(img, &mut g, imgproc::COLOR_BGR2GRAY)?,
        c => {
            return Err(VegetationError::Input(format!(
                "image with {c} channels (need grey or BGR)"
            )))
        }
    }
    Ok(g)
}

fn bilinear(m: &Mat, x: f64, y: f64) -> Option<f64> {
    let (w, h) = (m.cols(), m.rows());
    if x < 0.0 || y < 0.0 || x > (w - 1) as f64 || y > (h - 1) as f64 {
        return None;
    }
    let (x0, y0) = (x.floor() as i32, y.floor() as i32);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let g = |xx: i32, yy: i32| m.at_2d::<f32>(yy, xx).map(|v| *v as f64).ok();
    Some(
        (1.0 - fy) * ((1.0 - fx) * g(x0, y0)? + fx * g(x1, y0)?)
            + fy * ((1.0 - fx) * g(x0, y1)? + fx * g(x1, y1)?),
    )
}

/// Least-squares quadratic `o(t) = c0 + c1 t + c2 t²` with t scaled for conditioning.
fn fit_quadratic(ts: &[f64], os: &[f64]) -> Option<[f64; 3]> {
    if ts.len() < 3 {
        return None;
    }
    let s = ts.iter().fold(1.0f64, |a, t| a.max(t.abs()));
    let mut ata = Matrix3::<f64>::zeros();
    let mut atb = Vector3::<f64>::zeros();
    for (t, o) in ts.iter().zip(os) {
        let u = t / s;
        let row = Vector3::new(1.0, u, u * u);
        ata += row * row.transpose();
        atb += row * *o;
    }
    let c = ata.lu().solve(&atb)?;
    Some([c[0], c[1] / s, c[2] / (s * s)])
}

/// Refine a detected straight conductor onto the wire centreline.
pub fn refine_curve(
    resp: &Mat,
    thresh: f64,
    c: &Conductor,
    cfg: &ConductorConfig,
) -> Option<Curve2d> {
    let (ct, st) = (c.theta_rad.cos(), c.theta_rad.sin());
    let normal = [ct, st];
    let mut dir = [-st, ct];
    let [e0, e1] = c.endpoints;
    // Orient the direction from endpoint 0 to 1 and start at endpoint 0's foot on the line.
    let de = [e1[0] - e0[0], e1[1] - e0[1]];
    if de[0] * dir[0] + de[1] * dir[1] < 0.0 {
        dir = [-dir[0], -dir[1]];
    }
    let off0 = e0[0] * ct + e0[1] * st - c.rho_px;
    let origin = [e0[0] - off0 * ct, e0[1] - off0 * st];
    let len = de[0] * dir[0] + de[1] * dir[1];
    if len < cfg.sample_step_px * cfg.min_points as f64 {
        return None;
    }
    let frame = LineFrame {
        origin,
        dir,
        normal,
    };
    let (mut ts, mut os) = (Vec::new(), Vec::new());
    let mut t = 0.0;
    while t <= len {
        // A sample whose window leaves the image is skipped (the piece may start at the border).
        if let Ok(Some(o)) = ridge_peak(resp, thresh, &frame, t, 0.0, cfg.search_half_px) {
            ts.push(t);
            os.push(o);
        }
        t += cfg.sample_step_px;
    }
    let (coeffs, keep) = robust_quadratic(&ts, &os, cfg)?;
    let (mut ts, mut os): (Vec<f64>, Vec<f64>) = ts
        .iter()
        .zip(&os)
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|((t, o), _)| (*t, *o))
        .unzip();
    let (coeffs, keep) = if cfg.trace_max_gap_px > 0.0 {
        let before = trace_ridge(resp, thresh, &frame, &ts, &os, -1.0, cfg);
        let after = trace_ridge(resp, thresh, &frame, &ts, &os, 1.0, cfg);
        grow_fit(&mut ts, &mut os, coeffs, &before, &after, cfg)?
    } else {
        (coeffs, vec![true; ts.len()])
    };
    let inl: Vec<usize> = (0..ts.len()).filter(|&i| keep[i]).collect();
    if inl.len() < cfg.min_points {
        return None;
    }
    let angle_rad = dir[1].atan2(dir[0]).rem_euclid(std::f64::consts::PI);
    curve_from_fit(&frame, coeffs, &ts, &os, &inl, angle_rad)
}

/// The curve of a quadratic fit in `frame` over the inlier samples `inl` of (`ts`, `os`) (ascending in t).
fn curve_from_fit(
    frame: &LineFrame,
    coeffs: [f64; 3],
    ts: &[f64],
    os: &[f64],
    inl: &[usize],
    angle_rad: f64,
) -> Option<Curve2d> {
    let res2: f64 = inl
        .iter()
        .map(|&i| (os[i] - (coeffs[0] + coeffs[1] * ts[i] + coeffs[2] * ts[i] * ts[i])).powi(2))
        .sum();
    let mut curve = Curve2d {
        origin: frame.origin,
        dir: frame.dir,
        normal: frame.normal,
        coeffs,
        t_min: ts[*inl.first()?],
        t_max: ts[*inl.last()?],
        points: Vec::new(),
        rms_px: (res2 / inl.len() as f64).sqrt(),
        angle_rad,
    };
    curve.points = inl.iter().map(|&i| curve.at(ts[i])).collect();
    Some(curve)
}

/// Robust quadratic of the normal offsets: fitted on all samples, then twice on the inliers (2× and 1× the
/// residual tolerance). The coefficients and which samples are inliers.
fn robust_quadratic(
    ts: &[f64],
    os: &[f64],
    cfg: &ConductorConfig,
) -> Option<([f64; 3], Vec<bool>)> {
    let mut keep: Vec<bool> = vec![true; ts.len()];
    let mut coeffs = [0.0; 3];
    for round in 0..3 {
        let (kt, ko): (Vec<f64>, Vec<f64>) = ts
            .iter()
            .zip(os)
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|((t, o), _)| (*t, *o))
            .unzip();
        if kt.len() < cfg.min_points {
            return None;
        }
        coeffs = fit_quadratic(&kt, &ko)?;
        let tol = if round == 0 {
            2.0 * cfg.fit_residual_px
        } else {
            cfg.fit_residual_px
        };
        for i in 0..ts.len() {
            let e = os[i] - (coeffs[0] + coeffs[1] * ts[i] + coeffs[2] * ts[i] * ts[i]);
            keep[i] = e.abs() <= tol;
        }
    }
    Some((coeffs, keep))
}

/// The straight line a conductor was detected on: `p = origin + t·dir + o·normal`.
struct LineFrame {
    origin: [f64; 2],
    dir: [f64; 2],
    normal: [f64; 2],
}

/// Sub-pixel ridge peak across the line at `t` within ±`r` px of the offset `o_pred`: the offset, if the
/// peak passes `thresh` and lies inside the window; `Err(())` when the window leaves the image.
fn ridge_peak(
    resp: &Mat,
    thresh: f64,
    frame: &LineFrame,
    t: f64,
    o_pred: f64,
    r: i32,
) -> Result<Option<f64>, ()> {
    let base = [
        frame.origin[0] + t * frame.dir[0] + o_pred * frame.normal[0],
        frame.origin[1] + t * frame.dir[1] + o_pred * frame.normal[1],
    ];
    let mut v = Vec::with_capacity((2 * r + 3) as usize);
    for k in -r - 1..=r + 1 {
        let x = base[0] + k as f64 * frame.normal[0];
        let y = base[1] + k as f64 * frame.normal[1];
        v.push(bilinear(resp, x, y).ok_or(())?);
    }
    let (mut bi, mut bv) = (1usize, f64::MIN);
    for (i, &x) in v.iter().enumerate().take(v.len() - 1).skip(1) {
        if x > bv {
            bv = x;
            bi = i;
        }
    }
    if bv <= thresh || bi <= 1 || bi >= v.len() - 2 {
        return Ok(None);
    }
    let (a, b, c) = (v[bi - 1], v[bi], v[bi + 1]);
    let den = a - 2.0 * b + c;
    let sub = if den.abs() > 1e-9 {
        (0.5 * (a - c) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Ok(Some(o_pred + (bi as f64 - (r + 1) as f64) + sub))
}

/// Follow the ridge from the end of a refined piece (`side` −1: before its first sample, +1: after its
/// last) in steps of `sample_step_px`, each step predicted by a quadratic of a 30-sample window (below;
/// refitted every 4 accepted samples), until the ridge is missing for more than `trace_max_gap_px` or the image
/// ends. The samples found, as (t, offset).
fn trace_ridge(
    resp: &Mat,
    thresh: f64,
    frame: &LineFrame,
    ts: &[f64],
    os: &[f64],
    side: f64,
    cfg: &ConductorConfig,
) -> Vec<(f64, f64)> {
    const WINDOW: usize = 30;
    let n = ts.len();
    if n < cfg.min_points {
        return Vec::new();
    }
    // The window: the WINDOW samples nearest this end (ts is sorted ascending), its back nearest the end.
    let mut win: std::collections::VecDeque<(f64, f64)> = if side > 0.0 {
        (n.saturating_sub(WINDOW)..n)
            .map(|i| (ts[i], os[i]))
            .collect()
    } else {
        (0..n.min(WINDOW)).rev().map(|i| (ts[i], os[i])).collect()
    };
    let fit = |win: &std::collections::VecDeque<(f64, f64)>| {
        let (wt, wo): (Vec<f64>, Vec<f64>) = win.iter().copied().unzip();
        fit_quadratic(&wt, &wo)
    };
    let Some(mut coeffs) = fit(&win) else {
        return Vec::new();
    };
    let step = cfg.sample_step_px * side;
    let max_miss = (cfg.trace_max_gap_px / cfg.sample_step_px).ceil() as usize;
    let mut t = if side > 0.0 { ts[n - 1] } else { ts[0] };
    let (mut out, mut misses, mut since_fit) = (Vec::new(), 0usize, 0usize);
    // A wire crosses the image at most once: the image diagonal bounds the walk.
    let max_steps = ((resp.cols() as f64).hypot(resp.rows() as f64) / cfg.sample_step_px) as usize;
    for _ in 0..max_steps {
        t += step;
        let o_pred = coeffs[0] + coeffs[1] * t + coeffs[2] * t * t;
        match ridge_peak(resp, thresh, frame, t, o_pred, cfg.trace_search_half_px) {
            Err(()) => break,
            Ok(Some(o)) => {
                out.push((t, o));
                misses = 0;
                // New samples enter at the front; the back leaves. The back starts as the piece's sample
                // nearest the end, so for the first WINDOW steps the piece's farther samples stay and give
                // the prediction a longer base; after that the window is the WINDOW latest traced samples.
                // (Keeping the nearest piece samples instead made the flights' figures worse: seed 7's
                // oracle tree heights 0.28 → 0.68 m, the demo's conductors 0.32 → 0.37 m.)
                if win.len() == WINDOW {
                    win.pop_back();
                }
                win.push_front((t, o));
                since_fit += 1;
                if since_fit == 4 {
                    since_fit = 0;
                    if let Some(c) = fit(&win) {
                        coeffs = c;
                    }
                }
            }
            Ok(None) => {
                misses += 1;
                if misses > max_miss {
                    break;
                }
            }
        }
    }
    out
}

/// Add traced samples to a piece's fit while one quadratic still holds them: alternately from each side, the
/// next `GROW` traced samples join when at least 80 % lie within half of `fit_residual_px` of the current fit's
/// prediction; a side stops at its first block that does not. Growing no further than the quadratic holds
/// keeps the curve unbiased over the detected piece, and keeps the affine disparity along it that the
/// matching relies on. `ts`/`os` (the piece's inliers, ascending) gain the samples taken; the final fit and
/// its inliers.
fn grow_fit(
    ts: &mut Vec<f64>,
    os: &mut Vec<f64>,
    coeffs: [f64; 3],
    before: &[(f64, f64)],
    after: &[(f64, f64)],
    cfg: &ConductorConfig,
) -> Option<([f64; 3], Vec<bool>)> {
    const GROW: usize = 10;
    let within = |c: &[f64; 3], block: &[(f64, f64)]| {
        let ok = block
            .iter()
            .filter(|(t, o)| {
                (o - (c[0] + c[1] * t + c[2] * t * t)).abs() <= 0.5 * cfg.fit_residual_px
            })
            .count();
        ok * 5 >= block.len() * 4
    };
    let (mut nb, mut na) = (0usize, 0usize);
    let (mut open_b, mut open_a) = (!before.is_empty(), !after.is_empty());
    let mut c = coeffs;
    let mut grown: Vec<(f64, f64)> = ts.iter().copied().zip(os.iter().copied()).collect();
    while open_b || open_a {
        for side in [0, 1] {
            let (trace, n, open) = if side == 0 {
                (before, &mut nb, &mut open_b)
            } else {
                (after, &mut na, &mut open_a)
            };
            if !*open {
                continue;
            }
            let block = &trace[*n..(*n + GROW).min(trace.len())];
            if block.is_empty() || !within(&c, block) {
                *open = false;
                continue;
            }
            grown.extend_from_slice(block);
            *n += block.len();
            let (gt, go): (Vec<f64>, Vec<f64>) = grown.iter().copied().unzip();
            match robust_quadratic(&gt, &go, cfg) {
                Some((cc, _)) => c = cc,
                None => *open = false,
            }
        }
    }
    if nb == 0 && na == 0 {
        return Some((coeffs, vec![true; ts.len()]));
    }
    grown.sort_by(|a, b| a.0.total_cmp(&b.0));
    (*ts, *os) = grown.into_iter().unzip();
    robust_quadratic(ts, os, cfg)
}

/// Detect and refine conductors in one rectified image; duplicates (both boundaries of one wire) merged.
/// The 2-D detector runs once per ridge threshold in `ridge_k_sigmas` (σ; empty: its own), and the
/// runs' refined curves are pooled (the longest curve of a wire kept): the vegetation stage uses two
/// thresholds, each finding wires the other loses.
pub fn curves_in_image(
    img: &Mat,
    detector: &LineDetector,
    ridge_k_sigmas: &[f64],
    cfg: &ConductorConfig,
) -> Result<Vec<Curve2d>, VegetationError> {
    let gray = to_gray(img)?;
    // The 2-D detector's own ridge response (CV_32F) and threshold, so both see the same ridges.
    let (resp, thresh) =
        crate::lines::ridge_response(&gray, cfg.ridge_kernel_px, cfg.ridge_k_sigma)?;
    let own = [detector.cfg.ridge_k_sigma];
    let ks = if ridge_k_sigmas.is_empty() {
        &own[..]
    } else {
        ridge_k_sigmas
    };
    let mut curves: Vec<Curve2d> = Vec::new();
    // Every run's pieces are refined, also those a curve of another run covers: refined and traced from a
    // different piece, the same wire's curve can come out longer (skipping covered pieces measured worse,
    // docs/vegetation.md session 17); the duplicates go below.
    for det in detector.detect_at(&gray, ks)? {
        curves.extend(
            det.conductors
                .iter()
                .filter_map(|c| refine_curve(&resp, thresh, c, cfg)),
        );
    }
    curves.sort_by_key(|c| std::cmp::Reverse(c.points.len()));
    let mut out: Vec<Curve2d> = Vec::new();
    for c in curves {
        let dup = out.iter().any(|o| {
            // Same wire if most of c's points lie within 1.5 px of o's curve.
            let near = c
                .points
                .iter()
                .filter(|p| {
                    let d = [p[0] - o.origin[0], p[1] - o.origin[1]];
                    let t = d[0] * o.dir[0] + d[1] * o.dir[1];
                    let q = o.at(t);
                    (p[0] - q[0]).hypot(p[1] - q[1]) < 1.5
                        && t >= o.t_min - 10.0
                        && t <= o.t_max + 10.0
                })
                .count();
            near * 2 > c.points.len()
        });
        if !dup {
            out.push(c);
        }
    }
    Ok(join_pieces(out, cfg))
}

/// One curve through two pieces of the same wire, if one quadratic holds ≥ 90 % of their points within
/// `fit_residual_px` and the pieces are no further apart along it than three tracing gaps. Pieces split by
/// the detector (a bent wire gives two straight Hough lines) otherwise reach the matching as two curves
/// while the other image has one, and the one-to-one assignment can pair only one of them.
fn joined(a: &Curve2d, b: &Curve2d, cfg: &ConductorConfig) -> Option<Curve2d> {
    let pts: Vec<[f64; 2]> = a.points.iter().chain(&b.points).copied().collect();
    let n = pts.len() as f64;
    let mean = pts
        .iter()
        .fold([0.0, 0.0], |m, p| [m[0] + p[0] / n, m[1] + p[1] / n]);
    // Principal direction of the points: the frame of the joint fit.
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &pts {
        let (dx, dy) = (p[0] - mean[0], p[1] - mean[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let ang = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let dir = [ang.cos(), ang.sin()];
    let normal = [-dir[1], dir[0]];
    let to_frame = |p: &[f64; 2]| {
        let d = [p[0] - mean[0], p[1] - mean[1]];
        (
            d[0] * dir[0] + d[1] * dir[1],
            d[0] * normal[0] + d[1] * normal[1],
        )
    };
    let span = |c: &Curve2d| {
        c.points
            .iter()
            .map(|p| to_frame(p).0)
            .fold((f64::MAX, f64::MIN), |s, t| (s.0.min(t), s.1.max(t)))
    };
    let (sa, sb) = (span(a), span(b));
    let gap = sa.0.max(sb.0) - sa.1.min(sb.1);
    if gap > 3.0 * cfg.trace_max_gap_px.max(cfg.sample_step_px) {
        return None;
    }
    let mut tos: Vec<(f64, f64)> = pts.iter().map(to_frame).collect();
    tos.sort_by(|x, y| x.0.total_cmp(&y.0));
    let (ts, os): (Vec<f64>, Vec<f64>) = tos.into_iter().unzip();
    let (coeffs, keep) = robust_quadratic(&ts, &os, cfg)?;
    let inl: Vec<usize> = (0..ts.len()).filter(|&i| keep[i]).collect();
    if (inl.len() as f64) < 0.9 * n {
        return None;
    }
    let frame = LineFrame {
        origin: mean,
        dir,
        normal,
    };
    curve_from_fit(
        &frame,
        coeffs,
        &ts,
        &os,
        &inl,
        ang.rem_euclid(std::f64::consts::PI),
    )
}

/// Join pieces of one wire (`joined`) until no pair joins; larger pieces first.
fn join_pieces(mut curves: Vec<Curve2d>, cfg: &ConductorConfig) -> Vec<Curve2d> {
    'again: loop {
        for i in 0..curves.len() {
            for j in i + 1..curves.len() {
                if let Some(c) = joined(&curves[i], &curves[j], cfg) {
                    curves[i] = c;
                    curves.remove(j);
                    continue 'again;
                }
            }
        }
        break;
    }
    curves.sort_by_key(|c| std::cmp::Reverse(c.points.len()));
    curves
}

struct PairScore {
    score: f64,
    pixels: Vec<[f64; 3]>,
    rms: f64,
}

/// `steep`: the left curve's points steep enough to match (`Curve2d::steep_points`).
fn score_pair(
    l: &Curve2d,
    steep: &[[f64; 2]],
    r: &Curve2d,
    d_range: (f64, f64),
    cfg: &ConductorConfig,
) -> Option<PairScore> {
    // Slopes compared where both curves cross the left curve's middle row (a bent wire's pieces differ in
    // chord direction from the other image's piece of it), else by the chord directions.
    let (la, ra) = l
        .points
        .get(l.points.len() / 2)
        .and_then(|p| {
            let tl = l.t_at_row(p[1], 0.0)?;
            let tr = r.t_at_row(p[1], 0.0)?;
            Some((l.tangent_angle(tl), r.tangent_angle(tr)))
        })
        .unwrap_or((l.angle_rad, r.angle_rad));
    let dth = (la - ra).abs();
    let dth = dth.min(std::f64::consts::PI - dth);
    if dth > cfg.max_dtheta_deg.to_radians() {
        return None;
    }
    let mut px: Vec<[f64; 3]> = Vec::new();
    for p in steep {
        if let Some(xr) = r.x_at_row(p[1], 2.0 * cfg.sample_step_px) {
            let d = p[0] - xr;
            if d >= d_range.0 && d <= d_range.1 {
                px.push([p[0], p[1], d]);
            }
        }
    }
    if px.len() < cfg.min_points || (px.len() as f64) < cfg.min_match_share * steep.len() as f64 {
        return None;
    }
    // Affine d(y) along the conductor (robust: refit on inliers).
    let mut keep = vec![true; px.len()];
    let mut ab = (0.0, 0.0);
    for _ in 0..3 {
        let (mut n, mut sy, mut sd, mut syy, mut syd) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (q, k) in px.iter().zip(&keep) {
            if *k {
                n += 1.0;
                sy += q[1];
                sd += q[2];
                syy += q[1] * q[1];
                syd += q[1] * q[2];
            }
        }
        if n < cfg.min_points as f64 {
            return None;
        }
        let den = n * syy - sy * sy;
        let b = if den.abs() > 1e-9 {
            (n * syd - sy * sd) / den
        } else {
            0.0
        };
        ab = ((sd - b * sy) / n, b);
        for (q, k) in px.iter().zip(keep.iter_mut()) {
            *k = (q[2] - (ab.0 + ab.1 * q[1])).abs() <= 2.5 * cfg.disparity_residual_px;
        }
    }
    let inl: Vec<[f64; 3]> = px
        .iter()
        .zip(&keep)
        .filter(|(q, _)| (q[2] - (ab.0 + ab.1 * q[1])).abs() <= cfg.disparity_residual_px)
        .map(|(q, _)| *q)
        .collect();
    if inl.len() < cfg.min_points || (inl.len() as f64) < cfg.min_match_share * steep.len() as f64 {
        return None;
    }
    let rms = (inl
        .iter()
        .map(|q| (q[2] - (ab.0 + ab.1 * q[1])).powi(2))
        .sum::<f64>()
        / inl.len() as f64)
        .sqrt();
    Some(PairScore {
        score: inl.len() as f64 * (1.0 - 0.5 * rms / cfg.disparity_residual_px),
        pixels: inl,
        rms,
    })
}

/// Monotone (order-preserving) assignment of sorted left to sorted right curves maximising the summed
/// score: an alignment DP like an edit distance, where skipping a curve on either side costs nothing.
fn monotone_assignment(scores: &[Vec<Option<f64>>]) -> Vec<(usize, usize)> {
    let nl = scores.len();
    let nr = scores.first().map_or(0, |r| r.len());
    let mut best = vec![vec![0.0f64; nr + 1]; nl + 1];
    for i in (0..nl).rev() {
        for j in (0..nr).rev() {
            let mut b = best[i + 1][j].max(best[i][j + 1]);
            if let Some(s) = scores[i][j] {
                b = b.max(s + best[i + 1][j + 1]);
            }
            best[i][j] = b;
        }
    }
    let (mut i, mut j, mut out) = (0, 0, Vec::new());
    while i < nl && j < nr {
        if let Some(s) = scores[i][j] {
            if (best[i][j] - (s + best[i + 1][j + 1])).abs() < 1e-9 {
                out.push((i, j));
                i += 1;
                j += 1;
                continue;
            }
        }
        if (best[i][j] - best[i + 1][j]).abs() < 1e-9 {
            i += 1;
        } else {
            j += 1;
        }
    }
    out
}

/// Match refined curves of a rectified pair and triangulate: the epipolar-line intersection method.
pub fn match_curves(
    rig: &StereoRig,
    left: Vec<Curve2d>,
    right: Vec<Curve2d>,
    d_range: (f64, f64),
    cfg: &ConductorConfig,
) -> PairConductors {
    let min_sin = cfg.min_row_angle_deg.to_radians().sin();
    // A curve takes part where it is steep enough: a bent wire may run along the rows over part of it.
    // The left curves' steep points are found once here, not per candidate pair.
    let steep_left: Vec<Vec<[f64; 2]>> = left
        .iter()
        .map(|c| c.steep_points(min_sin).copied().collect())
        .collect();
    let y_ref = 0.5 * rig.image_height as f64;
    // Order both sides left to right along a common row.
    let mut li: Vec<usize> = (0..left.len())
        .filter(|&i| steep_left[i].len() >= cfg.min_points)
        .collect();
    let mut ri: Vec<usize> = (0..right.len())
        .filter(|&i| right[i].steep_points(min_sin).count() >= cfg.min_points)
        .collect();
    li.sort_by(|&a, &b| {
        left[a]
            .chord_x_at_row(y_ref)
            .total_cmp(&left[b].chord_x_at_row(y_ref))
    });
    ri.sort_by(|&a, &b| {
        right[a]
            .chord_x_at_row(y_ref)
            .total_cmp(&right[b].chord_x_at_row(y_ref))
    });
    let pair: Vec<Vec<Option<PairScore>>> = li
        .iter()
        .map(|&a| {
            ri.iter()
                .map(|&b| score_pair(&left[a], &steep_left[a], &right[b], d_range, cfg))
                .collect()
        })
        .collect();
    let scores: Vec<Vec<Option<f64>>> = pair
        .iter()
        .map(|row| row.iter().map(|p| p.as_ref().map(|p| p.score)).collect())
        .collect();
    let assign = monotone_assignment(&scores);
    let mut pair = pair;
    let mut matched = Vec::new();
    for (i, j) in assign {
        let Some(ps) = pair[i][j].take() else {
            continue;
        };
        let mut pts = Vec::new();
        let mut covs = Vec::new();
        let mut pixels = Vec::new();
        for q in &ps.pixels {
            let Some(p) = rig.disparity_to_point_rect(q[0], q[1], q[2]) else {
                continue;
            };
            // Depth error from the disparity σ, lateral from ~0.3 px: covariance along the viewing ray.
            let z = p.z;
            let sz = z * cfg.sigma_disparity_px / q[2].max(1e-6);
            let sl = z * 0.3 / rig.focal_px();
            let ray = p.coords.normalize();
            let cov = ray * ray.transpose() * (sz * sz)
                + (Matrix3::identity() - ray * ray.transpose()) * (sl * sl);
            pts.push(p);
            covs.push(cov);
            pixels.push(*q);
        }
        if pts.len() >= cfg.min_points {
            matched.push(Conductor3d {
                left: li[i],
                right: ri[j],
                pixels,
                points_in_rect: pts,
                cov_rect: covs,
                disparity_rms_px: ps.rms,
            });
        }
    }
    PairConductors {
        left_curves: left,
        right_curves: right,
        matched,
    }
}

/// Both steps on one rectified pair.
pub fn conductors_in_pair(
    rig: &StereoRig,
    left_rect: &Mat,
    right_rect: &Mat,
    detector: &LineDetector,
    ridge_k_sigmas: &[f64],
    d_range: (f64, f64),
    cfg: &ConductorConfig,
) -> Result<PairConductors, VegetationError> {
    let l = curves_in_image(left_rect, detector, ridge_k_sigmas, cfg)?;
    let r = curves_in_image(right_rect, detector, ridge_k_sigmas, cfg)?;
    Ok(match_curves(rig, l, r, d_range, cfg))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ridge response along y = 300 + k (x − 600)² (Gaussian profile, σ 0.8 px, peak 50), cut between
    /// `gap.0` and `gap.1` in x.
    fn parabola_response(k: f64, gap: (f64, f64)) -> Mat {
        let (w, h) = (1200, 600);
        let mut m =
            Mat::new_rows_cols_with_default(h, w, cv::CV_32F, cv::Scalar::all(1.0)).unwrap();
        for x in 0..w {
            let xf = x as f64;
            if xf >= gap.0 && xf < gap.1 {
                continue;
            }
            let yc = 300.0 + k * (xf - 600.0).powi(2);
            for y in (yc.floor() as i32 - 4)..=(yc.ceil() as i32 + 4) {
                if (0..h).contains(&y) {
                    let v = 50.0 * (-0.5 * ((y as f64 - yc) / 0.8).powi(2)).exp();
                    *m.at_2d_mut::<f32>(y, x).unwrap() += v as f32;
                }
            }
        }
        m
    }

    /// The straight piece a Hough detection would give for x ∈ [500, 700].
    fn piece() -> Conductor {
        Conductor {
            theta_rad: std::f64::consts::FRAC_PI_2,
            rho_px: 301.0,
            segments: vec![[500.0, 301.0, 700.0, 301.0]],
            endpoints: [[500.0, 301.0], [700.0, 301.0]],
            coverage: 1.0,
            score: 1.0,
        }
    }

    fn x_extent(c: &Curve2d) -> (f64, f64) {
        let xs = c.points.iter().map(|p| p[0]);
        (
            xs.clone().fold(f64::MAX, f64::min),
            xs.fold(f64::MIN, f64::max),
        )
    }

    #[test]
    fn a_sagging_wire_is_traced_past_the_straight_piece() {
        let resp = parabola_response(2e-4, (2000.0, 2000.0));
        let cfg = ConductorConfig::default();
        let traced = refine_curve(&resp, 10.0, &piece(), &cfg).unwrap();
        let (x0, x1) = x_extent(&traced);
        // The wire leaves the piece's ±4 px search window ≈ 170 px from its middle; traced, it is followed
        // to both image borders (32 px below the piece there).
        assert!(x0 < 40.0 && x1 > 1160.0, "traced {x0:.0}..{x1:.0}");
        for p in &traced.points {
            let yc = 300.0 + 2e-4 * (p[0] - 600.0).powi(2);
            assert!(
                (p[1] - yc).abs() < 0.3,
                "{p:?} off the wire by {}",
                p[1] - yc
            );
        }
        let off = ConductorConfig {
            trace_max_gap_px: 0.0,
            ..cfg
        };
        let (x0, x1) = x_extent(&refine_curve(&resp, 10.0, &piece(), &off).unwrap());
        assert!(x0 >= 450.0 && x1 <= 750.0, "untraced {x0:.0}..{x1:.0}");
    }

    #[test]
    fn tracing_stops_at_a_gap_wider_than_its_limit() {
        // 60 px without ridge after x = 850 (the limit is 24 px): the far part is another object.
        let resp = parabola_response(2e-4, (850.0, 910.0));
        let c = refine_curve(&resp, 10.0, &piece(), &ConductorConfig::default()).unwrap();
        let (x0, x1) = x_extent(&c);
        assert!(x0 < 40.0, "{x0}");
        assert!((840.0..851.0).contains(&x1), "{x1}");
    }
}
