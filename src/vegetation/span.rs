//! Conductor tracks across frames and the fitted 3-D curve of each span.
//!
//! A conductor hangs in the vertical plane through its two clamps, so its 3-D points (ground ENU) are
//! described by a horizontal line (direction `u`, lateral offset) and a height profile z(s) along it. Each
//! frame's triangulated conductor is joined to the track with the same horizontal line (angle, lateral
//! offset) and a consistent height; a new track starts otherwise. Per track the profile is fitted with a
//! parabola z = a s² + b s + c (iteratively reweighted, outliers > 3 robust σ dropped) — over a span's
//! sag-to-length ratio (3 % here) a parabola and a catenary differ by millimetres (docs/vegetation.md).
//! Its vertex is the lowest point; it is marked `observed` only when it lies inside the observed s-range.

use nalgebra::{Point3, Vector2};
use serde::Serialize;

#[derive(Debug, Clone, Copy)]
pub struct SpanConfig {
    /// Directions of a track and a new piece must agree within this (deg), or within
    /// atan(`join_lateral_m` / the piece's length) for a piece too short to know its direction better.
    pub join_angle_deg: f64,
    pub join_lateral_m: f64,
    pub join_height_m: f64,
    /// Without overlap, a join must fit one parabola with the track within this RMS (m) and lie within
    /// `join_max_gap_m` of the track's stretch (two short pieces far apart fit some parabola whatever they
    /// are; a span-0 and a span-1 piece 240 m apart did on veg_corridor).
    pub join_fit_rms_m: f64,
    pub join_max_gap_m: f64,
    /// With overlap, the track's and the new points must still fit one sagging parabola within this RMS
    /// (m), each side with `join_inlier_share` of its points inliers: the height gate alone let the next
    /// span's wire beyond a tower (the profile peaks at the clamp) and other phases' pieces into a track.
    /// Looser than `join_fit_rms_m`: overlapping views of one wire differ by the poses' attitude noise
    /// (≈ 1 m at 100 m range on the simulator).
    pub join_overlap_rms_m: f64,
    pub join_inlier_share: f64,
    /// A point is a joint fit's inlier within max(3 RMS, this) (m): one view's piece of a far wire bends
    /// by up to ≈ 0.8 m at its ends (2-D curve error amplified by the epipolar crossing), while other
    /// phases lie metres off (5 m vertically, 1.5 m laterally on the simulator's line).
    pub join_inlier_tol_m: f64,
    /// A joint fit may not bulge upwards by more than this over its extent (m): a ≥ 0 up to noise.
    pub join_max_hump_m: f64,
    /// A curve is trusted only along the stretches its frames' pieces cover (merged when within
    /// `stretch_join_m`) holding at least this many points: a short piece seen once is not evidence of a
    /// conductor there ([`observed_stretches`]).
    pub trust_min_points: usize,
    pub stretch_join_m: f64,
    /// A frame's conductor with at least this share of its points inside tree boxes is not a conductor
    /// (the crown's edges matched as a wire).
    pub max_share_in_tree_boxes: f64,
    /// Fewest frames and points before a track is reported.
    pub min_frames: usize,
    pub min_points: usize,
    /// Fewest metres of conductor covered (s-range) before a curve is fitted.
    pub min_length_m: f64,
    /// Cap on stored points per track (oldest thinned first).
    pub max_points: usize,
    /// A frame's 3-D conductor must be this flat (|dz/ds|, chord) and long: tower members and other straight
    /// edges that the 2-D detector also finds are steep or short.
    pub max_slope: f64,
    pub min_segment_m: f64,
    /// Sibling phases ([`pin_to_siblings`]): curves within this angle (deg) and lateral distance (m)
    /// whose observed extents overlap by half the shorter one and whose curvatures agree within this
    /// factor are phases of one span.
    pub sibling_angle_deg: f64,
    pub sibling_lateral_m: f64,
    pub sibling_curvature_ratio: f64,
    /// The refit with the shared vertex must keep its RMS within this factor of the free fit's.
    pub sibling_rms_factor: f64,
    /// Pinned to its siblings, a curve takes their (weighted) curvature too when that still fits its
    /// points: the phases of a span are strung to one sag, and a curve seen over a short stretch has a
    /// poorly known curvature, so a poorly known vertex height.
    pub sibling_curvature: bool,
}

impl Default for SpanConfig {
    fn default() -> Self {
        Self {
            join_angle_deg: 3.0,
            join_lateral_m: 1.2,
            join_height_m: 1.5,
            join_fit_rms_m: 0.3,
            join_max_gap_m: 60.0,
            join_overlap_rms_m: 0.6,
            join_inlier_share: 0.8,
            join_inlier_tol_m: 1.0,
            join_max_hump_m: 0.2,
            trust_min_points: 30,
            stretch_join_m: 5.0,
            max_share_in_tree_boxes: 0.8,
            min_frames: 2,
            min_points: 30,
            min_length_m: 20.0,
            max_points: 20_000,
            max_slope: 0.3,
            min_segment_m: 4.0,
            sibling_angle_deg: 3.0,
            sibling_lateral_m: 20.0,
            sibling_curvature_ratio: 2.0,
            sibling_rms_factor: 1.5,
            sibling_curvature: true,
        }
    }
}

/// The fitted conductor of one track.
#[derive(Debug, Clone, Serialize)]
pub struct SpanCurve {
    pub track: usize,
    /// Horizontal direction (east, north), unit.
    pub dir_en: [f64; 2],
    /// Horizontal line: points (e, n) = `lateral_m · normal + s · dir`, normal = (dir.n, −dir.e).
    pub lateral_m: f64,
    /// z = a s² + b s + c (ground ENU metres).
    pub abc: [f64; 3],
    pub s_min: f64,
    pub s_max: f64,
    pub points: usize,
    pub frames: usize,
    pub rms_m: f64,
    /// Lowest point of the fitted curve (ground ENU) and whether it lies in the observed range.
    pub lowest_enu: [f64; 3],
    pub lowest_observed: bool,
    /// 1-σ uncertainty of the lowest point's position along the span (m): the larger of the fit's
    /// least-squares σ and a jackknife over the track's frames ([`jackknife_vertex_sigma_m`]), or the
    /// combined σ once sibling phases share the vertex ([`pin_to_siblings`]). Near its flat bottom a
    /// parabola's vertex moves by the slope error / (2a) (0.5° of slope ≈ 10 m on a 300-m span);
    /// infinite without sag.
    pub lowest_sigma_m: f64,
    /// Tracks of the sibling phases whose lowest points placed this one's ([`pin_to_siblings`]);
    /// empty when the curve's own vertex stands.
    pub lowest_from_tracks: Vec<usize>,
    /// The stretches `[s0, s1]` where the curve is trusted (observed with `trust_min_points` points);
    /// `s_min..s_max` may hold unobserved gaps between them.
    pub observed_s: Vec<[f64; 2]>,
}

impl SpanCurve {
    pub fn normal_en(&self) -> [f64; 2] {
        [self.dir_en[1], -self.dir_en[0]]
    }
    pub fn point_at(&self, s: f64) -> Point3<f64> {
        let nrm = self.normal_en();
        let [a, b, c] = self.abc;
        Point3::new(
            self.lateral_m * nrm[0] + s * self.dir_en[0],
            self.lateral_m * nrm[1] + s * self.dir_en[1],
            a * s * s + b * s + c,
        )
    }
    /// (s, lateral, height) of a point relative to this curve's plane.
    pub fn coords_of(&self, p: &Point3<f64>) -> (f64, f64) {
        let nrm = self.normal_en();
        (
            p.x * self.dir_en[0] + p.y * self.dir_en[1],
            p.x * nrm[0] + p.y * nrm[1],
        )
    }
    /// The trusted range: from the first observed stretch's start to the last one's end, extended by
    /// `extend_m` (between two observed stretches the parabola is pinned on both sides; beyond them it is
    /// extrapolated, which is only trusted a little); `None` without an observed stretch.
    pub fn trusted_range(&self, extend_m: f64) -> Option<(f64, f64)> {
        let (a, b) = (self.observed_s.first()?, self.observed_s.last()?);
        Some((a[0] - extend_m, b[1] + extend_m))
    }

    /// Whether the curve is trusted at `s` ([`Self::trusted_range`]).
    pub fn trusted_at(&self, s: f64, extend_m: f64) -> bool {
        self.trusted_range(extend_m)
            .is_some_and(|(s0, s1)| s >= s0 && s <= s1)
    }

    /// Smallest 3-D distance from `p` to the curve where it is trusted ([`Self::trusted_range`]), and the
    /// curve point where it is reached; infinite without a trusted stretch.
    ///
    /// The squared distance f(s) to a sagging parabola is convex in `s` for any point less than
    /// (1 + slope²) / (2a) (a kilometre) above it: Newton's method on f′ from the point's own `s`, kept
    /// inside the trusted range, converges in a few steps. Where it does not (f″ ≤ 0, no convergence), a
    /// coarse pass (≤ 2.5 m steps) brackets the minimum and a golden-section search refines it. This
    /// was a scan every 0.1 m (≈ 3000 curve points) and 43 % of the vegetation stage's CPU on the full
    /// corridor flight: a few thousand crown points against every curve each frame.
    pub fn distance_to(&self, p: &Point3<f64>, extend_m: f64) -> (f64, Point3<f64>) {
        let Some((s0, s1)) = self.trusted_range(extend_m) else {
            return (f64::INFINITY, Point3::origin());
        };
        let (s_p, _) = self.coords_of(p);
        let [a, b, c] = self.abc;
        let mut s = s_p.clamp(s0, s1);
        for _ in 0..30 {
            let dz = a * s * s + b * s + c - p.z;
            let slope = 2.0 * a * s + b;
            // f′/2 and f″/2.
            let (g, h) = (s - s_p + dz * slope, 1.0 + slope * slope + 2.0 * a * dz);
            if h <= 0.0 {
                break;
            }
            let next = (s - g / h).clamp(s0, s1);
            if (next - s).abs() < 1e-7 {
                let q = self.point_at(next);
                return ((q - p).norm(), q);
            }
            s = next;
        }
        self.distance_bracketed(p, s0, s1)
    }

    /// [`Self::distance_to`]'s fallback: the best of ≤ 2.5-m steps over `[s0, s1]`, refined by golden
    /// section between its neighbours.
    fn distance_bracketed(&self, p: &Point3<f64>, s0: f64, s1: f64) -> (f64, Point3<f64>) {
        let d2 = |s: f64| (self.point_at(s) - p).norm_squared();
        let n = (((s1 - s0) / 2.5).ceil() as usize).clamp(2, 4000);
        let step = (s1 - s0) / n as f64;
        let (mut k_best, mut f_best) = (0usize, f64::INFINITY);
        for k in 0..=n {
            let f = d2(s0 + step * k as f64);
            if f < f_best {
                (k_best, f_best) = (k, f);
            }
        }
        let (mut lo, mut hi) = (
            s0 + step * k_best.saturating_sub(1) as f64,
            (s0 + step * (k_best + 1) as f64).min(s1),
        );
        const INV_PHI: f64 = 0.618_033_988_749_894_9;
        let (mut a, mut b) = (hi - INV_PHI * (hi - lo), lo + INV_PHI * (hi - lo));
        let (mut fa, mut fb) = (d2(a), d2(b));
        while hi - lo > 1e-3 {
            if fa < fb {
                (hi, b, fb) = (b, a, fa);
                a = hi - INV_PHI * (hi - lo);
                fa = d2(a);
            } else {
                (lo, a, fa) = (a, b, fb);
                b = lo + INV_PHI * (hi - lo);
                fb = d2(b);
            }
        }
        // The bracket's ends are candidates too (the minimum at the trusted range's end).
        let s = [0.5 * (lo + hi), s0 + step * k_best as f64]
            .into_iter()
            .min_by(|x, y| d2(*x).total_cmp(&d2(*y)))
            .unwrap_or(lo);
        let q = self.point_at(s);
        ((q - p).norm(), q)
    }
}

#[derive(Debug, Clone)]
struct Track {
    dir: Vector2<f64>,
    lateral: f64,
    /// (s, z, frame)
    pts: Vec<(f64, f64, u64)>,
    frames: std::collections::BTreeSet<u64>,
    /// [`jackknife_vertex_sigma_m`] of `pts`, cleared when they change: `curves()` runs every frame, and
    /// most tracks get no new points in a frame.
    jackknife: std::cell::Cell<Option<f64>>,
}

impl Track {
    fn jackknife_sigma_m(&self) -> f64 {
        if let Some(v) = self.jackknife.get() {
            return v;
        }
        let v = jackknife_vertex_sigma_m(&self.pts, JACKKNIFE_BLOCKS);
        self.jackknife.set(Some(v));
        v
    }

    /// Each frame's piece as (s_lo, s_hi, points).
    fn pieces(&self) -> Vec<(f64, f64, usize)> {
        let mut by_frame: std::collections::BTreeMap<u64, (f64, f64, usize)> = Default::default();
        for &(s, _, f) in &self.pts {
            let e = by_frame.entry(f).or_insert((s, s, 0));
            *e = (e.0.min(s), e.1.max(s), e.2 + 1);
        }
        by_frame.into_values().collect()
    }

    /// RMS of one parabola through this track's points and `points` when it is a sagging conductor
    /// (no upward bulge beyond `cfg.join_max_hump_m` over the joint extent) within `max_rms_m` and at
    /// least `cfg.join_inlier_share` of the new points *and* of the track's points are its inliers
    /// (within max(3 RMS, `cfg.join_inlier_tol_m`)); `None` otherwise. Both sides count: a large new
    /// piece of another phase would otherwise take the fit over and leave a small track's points as its
    /// "outliers".
    fn joint_fit_rms(
        &self,
        points: &[Point3<f64>],
        max_rms_m: f64,
        cfg: &SpanConfig,
    ) -> Option<f64> {
        if self.pts.len() < 5 || points.len() < 5 {
            return None;
        }
        let new: Vec<(f64, f64)> = points
            .iter()
            .map(|p| (p.x * self.dir.x + p.y * self.dir.y, p.z))
            .collect();
        let mut sz: Vec<(f64, f64)> = self.pts.iter().map(|p| (p.0, p.1)).collect();
        sz.extend_from_slice(&new);
        let (abc, rms, _) = fit_parabola(&sz)?;
        let (s0, s1) = sz
            .iter()
            .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
        // Upward bulge over the extent: the chord minus the mid-point height = −a L² / 4.
        let hump_m = -abc[0] * (s1 - s0) * (s1 - s0) / 4.0;
        if hump_m > cfg.join_max_hump_m || rms > max_rms_m {
            return None;
        }
        let tol = (3.0 * rms).max(cfg.join_inlier_tol_m);
        let share = |v: &[(f64, f64)]| {
            v.iter()
                .filter(|(s, z)| (abc[0] * s * s + abc[1] * s + abc[2] - z).abs() <= tol)
                .count() as f64
                / v.len() as f64
        };
        let old_share = share(&sz[..self.pts.len()]);
        (share(&new) >= cfg.join_inlier_share && old_share >= cfg.join_inlier_share).then_some(rms)
    }
}

fn canonical_dir(d: Vector2<f64>) -> Vector2<f64> {
    // One sign per line: the direction with angle in [0, π).
    if d.y < 0.0 || (d.y == 0.0 && d.x < 0.0) {
        -d
    } else {
        d
    }
}

/// Horizontal line fit (PCA) of ENU points: direction, lateral offset, and (s, z) per point.
fn horizontal_line(points: &[Point3<f64>]) -> Option<(Vector2<f64>, f64)> {
    if points.len() < 2 {
        return None;
    }
    let n = points.len() as f64;
    let (me, mn) = (
        points.iter().map(|p| p.x).sum::<f64>() / n,
        points.iter().map(|p| p.y).sum::<f64>() / n,
    );
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let (x, y) = (p.x - me, p.y - mn);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
    }
    let ang = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let dir = canonical_dir(Vector2::new(ang.cos(), ang.sin()));
    let nrm = Vector2::new(dir.y, -dir.x);
    Some((dir, me * nrm.x + mn * nrm.y))
}

/// A piece's s-range along `dir` and its heights at five evenly spaced s (debug logs).
fn piece_summary(points: &[Point3<f64>], dir: Vector2<f64>) -> (f64, f64, [f64; 5]) {
    let mut sz: Vec<(f64, f64)> = points
        .iter()
        .map(|p| (p.x * dir.x + p.y * dir.y, p.z))
        .collect();
    sz.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut zs = [f64::NAN; 5];
    if let (Some(a), Some(b)) = (sz.first(), sz.last()) {
        for (i, z) in zs.iter_mut().enumerate() {
            let k = (i * (sz.len() - 1)) / 4;
            *z = (sz[k].1 * 100.0).round() / 100.0;
        }
        return (a.0, b.0, zs);
    }
    (f64::NAN, f64::NAN, zs)
}

/// Whether one frame's triangulated conductor is plausible: a flat, long enough chord (ground ENU points).
pub fn plausible_conductor(points: &[Point3<f64>], cfg: &SpanConfig) -> bool {
    let Some((dir, _)) = horizontal_line(points) else {
        return false;
    };
    let sz: Vec<(f64, f64)> = points
        .iter()
        .map(|p| (p.x * dir.x + p.y * dir.y, p.z))
        .collect();
    let (s0, s1) = sz
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    if s1 - s0 < cfg.min_segment_m {
        return false;
    }
    // Least-squares slope dz/ds.
    let n = sz.len() as f64;
    let (ms, mz) = (
        sz.iter().map(|p| p.0).sum::<f64>() / n,
        sz.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let (mut sss, mut ssz) = (0.0, 0.0);
    for p in &sz {
        sss += (p.0 - ms) * (p.0 - ms);
        ssz += (p.0 - ms) * (p.1 - mz);
    }
    sss > 0.0 && (ssz / sss).abs() <= cfg.max_slope
}

/// 1-σ of the vertex position of the fitted parabola `abc` (m along s). With z = c' + b'(s − s_v) +
/// a (s − s_v)², b' = 0 at the vertex s_v and a shift of b' by δ moves it by −δ / (2a), so σ_s =
/// σ_b' / (2a), σ_b' from the least-squares normal matrix of the inliers (|residual| ≤ 3 rms) and the
/// fit's rms.
pub fn vertex_sigma_m(sz: &[(f64, f64)], abc: [f64; 3], rms: f64) -> f64 {
    let [a, b, c] = abc;
    if a <= 1e-7 {
        return f64::INFINITY;
    }
    let sv = -b / (2.0 * a);
    let tol = 3.0 * rms.max(0.02);
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    for &(s, z) in sz {
        if (z - (a * s * s + b * s + c)).abs() > tol {
            continue;
        }
        let u = s - sv;
        let row = nalgebra::Vector3::new(1.0, u, u * u);
        ata += row * row.transpose();
    }
    match ata.try_inverse() {
        Some(inv) if inv[(1, 1)] > 0.0 => rms.max(0.02) * inv[(1, 1)].sqrt() / (2.0 * a),
        _ => f64::INFINITY,
    }
}

/// Blocks of frames for [`jackknife_vertex_sigma_m`], and the most points each refit uses.
const JACKKNIFE_BLOCKS: usize = 8;
const JACKKNIFE_MAX_POINTS: usize = 3000;

/// 1-σ of the vertex position from the frames themselves: a delete-a-block jackknife over up to
/// `blocks` consecutive groups of the track's frames (σ² = (n − 1)/n Σ (v_b − v̄)²). One view's piece
/// carries that view's attitude and range error in all its points, so the least-squares σ of
/// [`vertex_sigma_m`], which treats every point as independent, is too small by the square root of the
/// points per view: on the simulator's flights vertices sat 6–11 of those σ from the truth. 0 with fewer
/// than 3 frames (nothing to resample), infinite if a refit has no sag.
pub fn jackknife_vertex_sigma_m(pts: &[(f64, f64, u64)], blocks: usize) -> f64 {
    let frames: Vec<u64> = pts
        .iter()
        .map(|p| p.2)
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let n_f = frames.len();
    if n_f < 3 || blocks < 2 {
        return 0.0;
    }
    let nb = blocks.min(n_f);
    let block_of = |f: u64| frames.partition_point(|&x| x < f) * nb / n_f;
    let step = pts.len().div_ceil(JACKKNIFE_MAX_POINTS).max(1);
    let mut v = Vec::with_capacity(nb);
    for b in 0..nb {
        let sz: Vec<(f64, f64)> = pts
            .iter()
            .step_by(step)
            .filter(|p| block_of(p.2) != b)
            .map(|p| (p.0, p.1))
            .collect();
        match fit_parabola(&sz) {
            Some(([a, bb, _], _, _)) if a > 1e-7 => v.push(-bb / (2.0 * a)),
            _ => return f64::INFINITY,
        }
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    ((n - 1.0) / n * v.iter().map(|x| (x - m).powi(2)).sum::<f64>()).sqrt()
}

/// Robust parabola fit z(s); returns (abc, rms, inlier count).
pub fn fit_parabola(sz: &[(f64, f64)]) -> Option<([f64; 3], f64, usize)> {
    if sz.len() < 5 {
        return None;
    }
    let s_mid = sz.iter().map(|p| p.0).sum::<f64>() / sz.len() as f64;
    let scale = sz.iter().fold(1.0f64, |a, p| a.max((p.0 - s_mid).abs()));
    let mut w = vec![1.0f64; sz.len()];
    let mut c = nalgebra::Vector3::zeros();
    let mut rms = 0.0;
    for _ in 0..6 {
        let mut ata = nalgebra::Matrix3::<f64>::zeros();
        let mut atb = nalgebra::Vector3::<f64>::zeros();
        for (p, wi) in sz.iter().zip(&w) {
            if *wi <= 0.0 {
                continue;
            }
            let u = (p.0 - s_mid) / scale;
            let row = nalgebra::Vector3::new(1.0, u, u * u);
            ata += row * row.transpose() * *wi;
            atb += row * p.1 * *wi;
        }
        c = ata.lu().solve(&atb)?;
        let res: Vec<f64> = sz
            .iter()
            .map(|p| {
                let u = (p.0 - s_mid) / scale;
                p.1 - (c[0] + c[1] * u + c[2] * u * u)
            })
            .collect();
        let mut a: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        a.sort_by(f64::total_cmp);
        let sigma = (1.4826 * a[a.len() / 2]).max(0.02);
        for (wi, r) in w.iter_mut().zip(&res) {
            *wi = if r.abs() <= 3.0 * sigma { 1.0 } else { 0.0 };
        }
        let kept: Vec<f64> = res
            .iter()
            .zip(&w)
            .filter(|(_, w)| **w > 0.0)
            .map(|(r, _)| r * r)
            .collect();
        rms = (kept.iter().sum::<f64>() / kept.len().max(1) as f64).sqrt();
    }
    let n_in = w.iter().filter(|w| **w > 0.0).count();
    // Back to z = a s² + b s + c in unscaled s.
    let (c0, c1, c2) = (c[0], c[1] / scale, c[2] / (scale * scale));
    let a = c2;
    let b = c1 - 2.0 * c2 * s_mid;
    let cc = c0 - c1 * s_mid + c2 * s_mid * s_mid;
    Some(([a, b, cc], rms, n_in))
}

/// The stretches where a track was observed: each frame's piece covers `[s_lo, s_hi]` (one continuous
/// wire in that image, however sparse its points are along s at long range); pieces that overlap or are
/// within `join_m` of each other are merged, and merged stretches holding fewer than `min_points` points
/// are dropped (a short piece seen once is no evidence of a conductor). Input: `(s_lo, s_hi, points)`.
pub fn observed_stretches(
    pieces: &[(f64, f64, usize)],
    join_m: f64,
    min_points: usize,
) -> Vec<[f64; 2]> {
    let mut p: Vec<(f64, f64, usize)> = pieces
        .iter()
        .copied()
        .filter(|q| q.0.is_finite() && q.1.is_finite())
        .collect();
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out = Vec::new();
    let mut cur: Option<(f64, f64, usize)> = None;
    for q in p {
        cur = match cur {
            Some(c) if q.0 <= c.1 + join_m => Some((c.0, c.1.max(q.1), c.2 + q.2)),
            Some(c) => {
                if c.2 >= min_points {
                    out.push([c.0, c.1]);
                }
                Some(q)
            }
            None => Some(q),
        };
    }
    if let Some(c) = cur.filter(|c| c.2 >= min_points) {
        out.push([c.0, c.1]);
    }
    out
}

/// All conductor tracks of a flight.
#[derive(Debug, Clone, Default)]
pub struct SpanTracker {
    pub cfg: SpanConfig,
    tracks: Vec<Track>,
}

impl SpanTracker {
    pub fn new(cfg: SpanConfig) -> Self {
        Self {
            cfg,
            tracks: Vec::new(),
        }
    }

    /// Add one frame's triangulated conductor (ground ENU points). Returns the track index.
    pub fn add(&mut self, frame: u64, points: &[Point3<f64>]) -> Option<usize> {
        let (dir, lateral) = horizontal_line(points)?;
        // A short piece's direction is known only to about the lateral tolerance over its length (a 9 m
        // piece at 30 m range came out 4.4° off: its disparity errors tilt it), so the angle gate widens
        // for it; the lateral, height and one-parabola gates still separate the phases.
        let piece_m = {
            let ss = points.iter().map(|p| p.x * dir.x + p.y * dir.y);
            let (a, b) = ss.fold((f64::MAX, f64::MIN), |a, s| (a.0.min(s), a.1.max(s)));
            (b - a).max(1e-6)
        };
        let join_cos = self
            .cfg
            .join_angle_deg
            .to_radians()
            .max((self.cfg.join_lateral_m / piece_m).atan())
            .cos();
        let mut best: Option<(usize, f64)> = None;
        for (k, t) in self.tracks.iter().enumerate() {
            // The new points' offset measured along the track's own normal (an offset along their own
            // normal differs by s·Δθ far from the origin, and flips sign with the direction's sense).
            let tn = Vector2::new(t.dir.y, -t.dir.x);
            let lateral_t =
                points.iter().map(|p| p.x * tn.x + p.y * tn.y).sum::<f64>() / points.len() as f64;
            let _ = lateral;
            // A track's direction is known to about a degree from a short stretch: its offset far along
            // it is uncertain by the gap times that.
            let (ts0, ts1) = t
                .pts
                .iter()
                .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
            let gap_m = points
                .iter()
                .map(|p| {
                    let s = p.x * t.dir.x + p.y * t.dir.y;
                    (ts0 - s).max(s - ts1).max(0.0)
                })
                .fold(f64::MAX, f64::min);
            let lat_tol = self.cfg.join_lateral_m + 0.02 * gap_m;
            if t.dir.dot(&dir).abs() < join_cos || (t.lateral - lateral_t).abs() > lat_tol {
                continue;
            }
            // Height consistency where the two overlap in s (or at the nearest stored point).
            let mut dz = Vec::new();
            for p in points.iter().step_by((points.len() / 10).max(1)) {
                let s = p.x * t.dir.x + p.y * t.dir.y;
                if let Some(q) = t
                    .pts
                    .iter()
                    .min_by(|a, b| (a.0 - s).abs().total_cmp(&(b.0 - s).abs()))
                {
                    if (q.0 - s).abs() < 15.0 {
                        dz.push((q.1 - p.z).abs());
                    }
                }
            }
            // No stored point near the new stretch (views far apart along the span, a fast flight,
            // dropped frames): one conductor is one parabola, so the join must fit one — the track's and
            // the new points together, sagging, within `join_fit_rms_m`, the new points among its inliers.
            // A short stretch cannot be extrapolated (a line fitted at a span's end is metres off at its
            // middle); two phases do not fit one parabola.
            if dz.is_empty() {
                if gap_m > self.cfg.join_max_gap_m {
                    continue;
                }
                if let Some(rms) = t.joint_fit_rms(points, self.cfg.join_fit_rms_m, &self.cfg) {
                    // Ranked after any overlapping candidate (their score is a height difference).
                    let score = self.cfg.join_height_m + rms;
                    if best.is_none_or(|b| score < b.1) {
                        best = Some((k, score));
                    }
                }
                continue;
            }
            dz.sort_by(f64::total_cmp);
            let m = dz[dz.len() / 2];
            if m > self.cfg.join_height_m || best.is_some_and(|b| m >= b.1) {
                continue;
            }
            // Close in height is not enough: the join must keep the track one sagging parabola. The next
            // span's wire just beyond a tower starts at the same clamp height (the profile peaks there),
            // and a piece of another phase can lie within the gate near its ends.
            if t.joint_fit_rms(points, self.cfg.join_overlap_rms_m, &self.cfg)
                .is_some()
            {
                best = Some((k, m));
            } else {
                tracing::debug!(
                    frame,
                    track = k,
                    dz_m = m,
                    "span tracker: overlap join refused (not one parabola)"
                );
            }
        }
        {
            let (s0, s1, zs) = piece_summary(points, dir);
            tracing::debug!(
                frame,
                track = ?best.map(|b| b.0),
                score = ?best.map(|b| b.1),
                new_track = self.tracks.len(),
                n = points.len(),
                s0,
                s1,
                z = ?zs,
                lateral,
                "span tracker: conductor piece"
            );
        }
        let k = match best {
            Some((k, _)) => k,
            None => {
                self.tracks.push(Track {
                    dir,
                    lateral,
                    pts: Vec::new(),
                    frames: Default::default(),
                    jackknife: Default::default(),
                });
                self.tracks.len() - 1
            }
        };
        let t = &mut self.tracks[k];
        for p in points {
            t.pts.push((p.x * t.dir.x + p.y * t.dir.y, p.z, frame));
        }
        t.frames.insert(frame);
        // Keep the horizontal line current: refit on all points every time (cheap at these counts).
        let n = t.pts.len() as f64;
        let tn = Vector2::new(t.dir.y, -t.dir.x);
        let lat_new = points.iter().map(|p| p.x * tn.x + p.y * tn.y).sum::<f64>();
        t.lateral = (t.lateral * (n - points.len() as f64) + lat_new) / n;
        t.jackknife.set(None);
        if t.pts.len() > self.cfg.max_points {
            let keep: Vec<(f64, f64, u64)> = t.pts.iter().step_by(2).copied().collect();
            t.pts = keep;
        }
        Some(k)
    }

    /// Fitted curves of every track with enough support.
    pub fn curves(&self) -> Vec<SpanCurve> {
        let mut out = Vec::new();
        let mut profiles = Vec::new();
        for (k, t) in self.tracks.iter().enumerate() {
            if t.frames.len() < self.cfg.min_frames || t.pts.len() < self.cfg.min_points {
                continue;
            }
            let (s_min, s_max) = t
                .pts
                .iter()
                .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
            if s_max - s_min < self.cfg.min_length_m {
                continue;
            }
            let sz: Vec<(f64, f64)> = t.pts.iter().map(|p| (p.0, p.1)).collect();
            let Some((abc, rms, n_in)) = fit_parabola(&sz) else {
                continue;
            };
            let [a, b, c] = abc;
            let (s_low, observed) = if a > 1e-7 {
                let sv = -b / (2.0 * a);
                (sv, sv >= s_min && sv <= s_max)
            } else {
                // No sag visible: the lower end of the observed stretch is the lowest point seen.
                let z0 = a * s_min * s_min + b * s_min + c;
                let z1 = a * s_max * s_max + b * s_max + c;
                (if z0 < z1 { s_min } else { s_max }, false)
            };
            let mut curve = SpanCurve {
                track: k,
                dir_en: [t.dir.x, t.dir.y],
                lateral_m: t.lateral,
                abc,
                s_min,
                s_max,
                points: n_in,
                frames: t.frames.len(),
                rms_m: rms,
                lowest_enu: [0.0; 3],
                lowest_observed: observed,
                lowest_sigma_m: vertex_sigma_m(&sz, abc, rms).max(t.jackknife_sigma_m()),
                lowest_from_tracks: Vec::new(),
                observed_s: observed_stretches(
                    &t.pieces(),
                    self.cfg.stretch_join_m,
                    self.cfg.trust_min_points,
                ),
            };
            let lp = curve.point_at(s_low);
            curve.lowest_enu = [lp.x, lp.y, lp.z];
            out.push(curve);
            profiles.push(sz);
        }
        pin_to_siblings(&mut out, &profiles, &self.cfg);
        out
    }
}

/// z = a (s − s_v)² + c fitted with the vertex held at `s_v` (least squares over `sz`); (abc, rms).
fn fit_parabola_at_vertex(sz: &[(f64, f64)], s_v: f64) -> Option<([f64; 3], f64)> {
    let mut ata = nalgebra::Matrix2::<f64>::zeros();
    let mut atb = nalgebra::Vector2::<f64>::zeros();
    for &(s, z) in sz {
        let row = nalgebra::Vector2::new(1.0, (s - s_v) * (s - s_v));
        ata += row * row.transpose();
        atb += row * z;
    }
    let x = ata.lu().solve(&atb)?;
    let (c, a) = (x[0], x[1]);
    let rms = (sz
        .iter()
        .map(|&(s, z)| (z - (c + a * (s - s_v) * (s - s_v))).powi(2))
        .sum::<f64>()
        / sz.len().max(1) as f64)
        .sqrt();
    Some(([a, -2.0 * a * s_v, a * s_v * s_v + c], rms))
}

/// A parabola with vertex at s = `s_v` and curvature `a` given: only its height is fitted (the median
/// of z − a (s − s_v)²).
fn fit_parabola_at_vertex_curvature(
    sz: &[(f64, f64)],
    s_v: f64,
    a: f64,
) -> Option<([f64; 3], f64)> {
    if sz.is_empty() {
        return None;
    }
    let mut r: Vec<f64> = sz
        .iter()
        .map(|&(s, z)| z - a * (s - s_v) * (s - s_v))
        .collect();
    r.sort_by(f64::total_cmp);
    let c = r[r.len() / 2];
    let rms = (r.iter().map(|v| (v - c).powi(2)).sum::<f64>() / r.len() as f64).sqrt();
    Some(([a, -2.0 * a * s_v, a * s_v * s_v + c], rms))
}

/// The phases of one span hang between the same two towers, strung to one sag, so their lowest points
/// lie at one position along the span; a curve seen only over a short stretch near its flat bottom has
/// a vertex that a fraction of a degree of slope moves by metres (`lowest_sigma_m`), while a sibling
/// seen on both sides of its bottom pins it far better. So each curve's vertex position becomes the
/// σ-weighted mean of its own and its siblings' vertices, and the curve is refitted with the vertex held
/// there — with the siblings' weighted curvature too (`sibling_curvature`, session 11: one sag), else
/// with its own — if that fit's RMS stays within `sibling_rms_factor` of the free fit's (else the
/// siblings are not what they seem: kept as it was).
/// Siblings: parallel, laterally close, overlapping along s, similar curvature, their own lowest points
/// observed. `profiles[i]` are curve i's (s, z) points.
pub fn pin_to_siblings(curves: &mut [SpanCurve], profiles: &[Vec<(f64, f64)>], cfg: &SpanConfig) {
    let cos_max = cfg.sibling_angle_deg.to_radians().cos();
    let mut updates = Vec::new();
    for (i, ci) in curves.iter().enumerate() {
        if ci.abc[0] <= 1e-7 {
            continue;
        }
        let (mut sw, mut sws, mut from) = (0.0, 0.0, Vec::new());
        // Curvature weights: a parabola's curvature has variance ∝ rms² / (n · L⁴) over a stretch L.
        let wa = |c: &SpanCurve| {
            let l = (c.s_max - c.s_min).max(1.0);
            c.points as f64 * l.powi(4) / c.rms_m.max(0.02).powi(2)
        };
        let w_own = wa(ci);
        let (mut swa, mut swaa) = (w_own, w_own * ci.abc[0]);
        for (j, cj) in curves.iter().enumerate() {
            if j == i || !cj.lowest_observed || !cj.lowest_sigma_m.is_finite() {
                continue;
            }
            let dot = ci.dir_en[0] * cj.dir_en[0] + ci.dir_en[1] * cj.dir_en[1];
            let overlap = ci.s_max.min(cj.s_max) - ci.s_min.max(cj.s_min);
            let shorter = (ci.s_max - ci.s_min).min(cj.s_max - cj.s_min);
            let ratio = cj.abc[0] / ci.abc[0];
            let low_j = Point3::from(cj.lowest_enu);
            let (s_j, lat_j) = ci.coords_of(&low_j);
            if dot.abs() < cos_max
                || (lat_j - ci.lateral_m).abs() > cfg.sibling_lateral_m
                || overlap < 0.5 * shorter
                || !(1.0 / cfg.sibling_curvature_ratio..=cfg.sibling_curvature_ratio)
                    .contains(&ratio)
            {
                continue;
            }
            let w = 1.0 / cj.lowest_sigma_m.max(0.01).powi(2);
            sw += w;
            sws += w * s_j;
            swa += wa(cj);
            swaa += wa(cj) * cj.abc[0];
            from.push(cj.track);
        }
        if from.is_empty() {
            continue;
        }
        // The curve's own vertex counts with its own σ.
        if ci.lowest_sigma_m.is_finite() {
            let w = 1.0 / ci.lowest_sigma_m.max(0.01).powi(2);
            sw += w;
            sws += w * (-ci.abc[1] / (2.0 * ci.abc[0]));
        }
        let (s_g, sigma_g) = (sws / sw, 1.0 / sw.sqrt());
        // The free fit's inliers only (its outliers are other wires' or bad matches).
        let [a, b, c] = ci.abc;
        let tol = 3.0 * ci.rms_m.max(0.02);
        let inl: Vec<(f64, f64)> = profiles[i]
            .iter()
            .copied()
            .filter(|&(s, z)| (z - (a * s * s + b * s + c)).abs() <= tol)
            .collect();
        // First with the siblings' curvature too (one sag: only the height is the curve's own), else
        // with the curvature free; either must fit the curve's points about as well as its free fit.
        let fits = |abc: &[f64; 3], rms: f64| {
            abc[0] > 1e-7 && rms <= cfg.sibling_rms_factor * ci.rms_m.max(0.02)
        };
        let a_g = swaa / swa;
        let pinned = cfg
            .sibling_curvature
            .then(|| fit_parabola_at_vertex_curvature(&inl, s_g, a_g))
            .flatten()
            .filter(|(abc, rms)| fits(abc, *rms))
            .or_else(|| fit_parabola_at_vertex(&inl, s_g).filter(|(abc, rms)| fits(abc, *rms)));
        let Some((abc, rms)) = pinned else {
            tracing::debug!(
                track = ci.track,
                s_g,
                free_rms = ci.rms_m,
                "siblings' vertex does not fit"
            );
            continue;
        };
        updates.push((i, abc, rms, s_g, sigma_g, from));
    }
    for (i, abc, rms, s_g, sigma_g, from) in updates {
        let c = &mut curves[i];
        tracing::debug!(track = c.track, from = ?from, s_free = -c.abc[1] / (2.0 * c.abc[0]), s_g, "lowest point pinned to sibling phases");
        c.abc = abc;
        c.rms_m = rms;
        c.lowest_observed = s_g >= c.s_min && s_g <= c.s_max;
        c.lowest_sigma_m = sigma_g;
        c.lowest_from_tracks = from;
        let lp = c.point_at(s_g);
        c.lowest_enu = [lp.x, lp.y, lp.z];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cheap deterministic noise in ±amp/2 (a linear congruential step of the state `k`).
    fn lcg_noise(k: &mut u64, amp: f64) -> f64 {
        *k = k
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*k >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * amp
    }

    /// The vertex position's σ: small when the wire is seen on both sides of its lowest point, large when
    /// only a short stretch around it is; consistent with the scatter of the vertex over noise draws.
    #[test]
    fn vertex_sigma_follows_the_observed_stretch() {
        let noisy = |s0: f64, s1: f64, seed: u64| -> Vec<(f64, f64)> {
            let mut v = Vec::new();
            let (mut s, mut k) = (s0, seed);
            while s <= s1 {
                let e = lcg_noise(&mut k, 0.1);
                v.push((s, 5e-4 * (s - 120.0) * (s - 120.0) + 10.0 + e));
                s += 0.5;
            }
            v
        };
        let sig = |s0, s1, seed| {
            let sz = noisy(s0, s1, seed);
            let (abc, rms, _) = fit_parabola(&sz).unwrap();
            (vertex_sigma_m(&sz, abc, rms), -abc[1] / (2.0 * abc[0]))
        };
        let (wide, _) = sig(20.0, 220.0, 1);
        let (short, _) = sig(110.0, 130.0, 1);
        assert!(wide < 0.5, "wide {wide}");
        assert!(short > 5.0 * wide, "short {short} wide {wide}");
        // The σ of the short stretch matches the vertex's scatter over 40 noise draws (within 2×).
        let v: Vec<f64> = (0..40).map(|i| sig(110.0, 130.0, 100 + i).1).collect();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt();
        assert!(
            sd < 2.0 * short && sd > 0.5 * short,
            "scatter {sd} σ {short}"
        );
        assert!(vertex_sigma_m(&[(0.0, 1.0), (1.0, 1.0)], [0.0, 0.0, 1.0], 0.1).is_infinite());
    }

    /// Three phases of one span: two seen on both sides of their bottom, one only over a short stretch
    /// near it with a slight slope error (its free vertex metres off); the short one's lowest point is
    /// pinned by its siblings'. A wire of another sag beside them is left alone.
    #[test]
    fn short_phase_takes_its_siblings_lowest_point() {
        let gen = |s0: f64, s1: f64, lat: f64, z0: f64, a: f64, slope: f64, seed: u64| {
            let (mut v, mut s, mut k) = (Vec::new(), s0, seed);
            while s <= s1 {
                let e = lcg_noise(&mut k, 0.2);
                let z = a * (s - 120.0) * (s - 120.0) + z0 + slope * (s - 120.0) + e;
                v.push(Point3::new(s, lat, z));
                s += 0.25;
            }
            v
        };
        let track = |cfg: SpanConfig| {
            let mut t = SpanTracker::new(cfg);
            for f in 0..3u64 {
                t.add(f, &gen(20.0, 220.0, 0.0, 15.0, 5e-4, 0.0, 10 + f));
                t.add(f, &gen(20.0, 220.0, 6.0, 20.0, 5e-4, 0.0, 20 + f));
            }
            for f in 3..5u64 {
                t.add(f, &gen(105.0, 140.0, -7.5, 10.0, 5e-4, 0.003, 30 + f));
                // Another wire with twice the curvature: not a sibling.
                t.add(f, &gen(100.0, 140.0, 14.0, 12.0, 1e-3, 0.003, 40 + f));
            }
            t.curves()
        };
        let curve_at = |curves: &[SpanCurve], lat: f64| -> SpanCurve {
            curves
                .iter()
                .find(|c| (c.lateral_m.abs() - lat.abs()).abs() < 0.5)
                .unwrap_or_else(|| panic!("no curve at lateral {lat}: {curves:?}"))
                .clone()
        };
        let curves = track(SpanConfig::default());
        let at = |lat: f64| curve_at(&curves, lat);
        let short = at(-7.5);
        assert_eq!(short.lowest_from_tracks.len(), 2, "{short:?}");
        assert!((short.lowest_enu[0] - 120.0).abs() < 0.5, "{short:?}");
        assert!((short.lowest_enu[2] - 10.0).abs() < 0.1, "{short:?}");
        assert!(short.lowest_sigma_m < 0.5);
        // It takes their sag too (`sibling_curvature`): the well-seen phases' curvature, not its own.
        assert!((short.abc[0] - 5e-4).abs() < 2e-5, "{short:?}");
        let own_short = curve_at(
            &track(SpanConfig {
                sibling_curvature: false,
                ..SpanConfig::default()
            }),
            -7.5,
        );
        eprintln!(
            "short phase: curvature {:.3e} with the siblings' sag, {:.3e} with its own (true 5e-4); \
             vertex height {:.3} / {:.3} m (true 10)",
            short.abc[0], own_short.abc[0], short.lowest_enu[2], own_short.lowest_enu[2]
        );
        assert!(
            (short.abc[0] - 5e-4).abs() <= (own_short.abc[0] - 5e-4).abs() + 1e-6,
            "{} vs {}",
            short.abc[0],
            own_short.abc[0]
        );
        // Without the siblings its vertex is metres off (what the pinning fixes).
        let sz: Vec<(f64, f64)> = gen(105.0, 140.0, -7.5, 10.0, 5e-4, 0.003, 33)
            .iter()
            .map(|p| (p.x, p.z))
            .collect();
        let (abc, _, _) = fit_parabola(&sz).unwrap();
        assert!((-abc[1] / (2.0 * abc[0]) - 120.0).abs() > 2.0);
        let other = at(14.0);
        assert!(other.lowest_from_tracks.is_empty(), "{other:?}");
        // The two well-seen phases share their (right) vertex.
        for c in [at(0.0), at(6.0)] {
            assert!(!c.lowest_from_tracks.is_empty(), "{c:?}");
            assert!((c.lowest_enu[0] - 120.0).abs() < 0.3, "{c:?}");
        }
    }

    /// Errors shared by all points of one view (a per-view slope error) make the least-squares σ of the
    /// vertex far too small; the frame jackknife sees them. Without them both agree.
    #[test]
    fn jackknife_sigma_sees_per_view_errors() {
        let make = |slope_err: f64| {
            let mut pts = Vec::new();
            let mut k = 7u64;
            for f in 0..8u64 {
                let slope = slope_err * [1.0, -0.6, 0.3, -1.2, 0.8, -0.2, 1.1, -0.9][f as usize];
                let mut s: f64 = 60.0;
                while s <= 180.0 {
                    let e = lcg_noise(&mut k, 0.1);
                    pts.push((
                        s,
                        5e-4 * (s - 120.0).powi(2) + 10.0 + slope * (s - 120.0) + e,
                        f,
                    ));
                    s += 0.5;
                }
            }
            let sz: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, p.1)).collect();
            let (abc, rms, _) = fit_parabola(&sz).unwrap();
            (
                vertex_sigma_m(&sz, abc, rms),
                jackknife_vertex_sigma_m(&pts, 8),
            )
        };
        let (ls, jk) = make(0.002);
        assert!(jk > 3.0 * ls, "jackknife {jk} vs least squares {ls}");
        // Per-view slope errors of ±0.002 scatter the vertex by about 0.002 / 2a / √8 ≈ 0.6 m.
        assert!(jk > 0.2 && jk < 2.0, "jackknife {jk}");
        let (ls0, jk0) = make(0.0);
        assert!(
            jk0 < 3.0 * ls0 && jk0 > ls0 / 3.0,
            "jackknife {jk0} vs least squares {ls0}"
        );
        assert_eq!(
            jackknife_vertex_sigma_m(&[(0.0, 1.0, 0), (1.0, 1.0, 1)], 8),
            0.0
        );
    }

    /// A sagging conductor along east at 10 m lateral offset: z = 5e-4 (s − 120)² + 10.
    fn wire(s0: f64, s1: f64, step: f64) -> Vec<Point3<f64>> {
        let mut v = Vec::new();
        let mut s = s0;
        while s <= s1 {
            v.push(Point3::new(
                s,
                -10.0,
                5e-4 * (s - 120.0) * (s - 120.0) + 10.0,
            ));
            s += step;
        }
        v
    }

    #[test]
    fn stretches_merge_overlapping_pieces_and_drop_thin_ones() {
        let st = observed_stretches(
            &[(0.0, 20.0, 40), (18.0, 50.0, 40), (120.0, 130.0, 10)],
            5.0,
            30,
        );
        assert_eq!(st, vec![[0.0, 50.0]]);
        // Two thin pieces close together add up.
        let st = observed_stretches(&[(0.0, 10.0, 20), (12.0, 20.0, 20)], 5.0, 30);
        assert_eq!(st, vec![[0.0, 20.0]]);
        assert!(observed_stretches(&[], 5.0, 30).is_empty());
    }

    /// The curve is only trusted over (and a little beyond) what was observed: a point on the
    /// parabola's continuation 60 m past the observed end is not "0 m from the conductor".
    #[test]
    fn curve_not_trusted_beyond_its_observed_range() {
        let mut t = SpanTracker::new(SpanConfig::default());
        t.add(0, &wire(60.0, 90.0, 0.5));
        t.add(1, &wire(85.0, 115.0, 0.5));
        let c = t.curves();
        assert_eq!(c.len(), 1, "one track from two overlapping views");
        let c = &c[0];
        assert_eq!(c.observed_s.len(), 1);
        assert!(
            (c.observed_s[0][0] - 60.0).abs() < 1.0 && (c.observed_s[0][1] - 115.0).abs() < 1.0
        );
        let far = Point3::new(175.0, -10.0, 5e-4 * 55.0 * 55.0 + 10.0);
        assert!(!c.trusted_at(175.0, 10.0));
        let (d, q) = c.distance_to(&far, 10.0);
        assert!(
            d > 40.0,
            "distance {d} to a point beyond the trusted range (closest {q:?})"
        );
        // Inside the observed stretch the curve is trusted and exact.
        let near = Point3::new(100.0, -10.0, 5e-4 * 400.0 + 10.0);
        assert!(c.distance_to(&near, 10.0).0 < 0.05);
    }

    /// Newton's closest point and the bracketed golden-section fallback agree with sampling the curve
    /// every millimetre, for points below, beside and above a sagging curve and beyond its trusted ends.
    #[test]
    fn distance_to_matches_dense_sampling() {
        let c = SpanCurve {
            track: 0,
            dir_en: [0.6, 0.8],
            lateral_m: -7.4,
            abc: [4.0 * 7.5 / 300.0f64.powi(2), -0.02, 21.0],
            s_min: -140.0,
            s_max: 150.0,
            points: 100,
            frames: 5,
            rms_m: 0.05,
            lowest_enu: [0.0; 3],
            lowest_observed: true,
            lowest_sigma_m: 1.0,
            lowest_from_tracks: Vec::new(),
            observed_s: vec![[-120.0, -30.0], [10.0, 140.0]],
        };
        let nrm = c.normal_en();
        for (s, lat, dz) in [
            (0.0, 0.0, -5.0),
            (35.0, 3.0, -12.0),
            (-80.0, -6.0, 2.0),
            (100.0, 20.0, 15.0),
            (-200.0, 1.0, 0.0),
            (190.0, -4.0, -3.0),
            (145.0, 0.0, -0.5),
            // 2 km above the bottom: f is not convex there (Newton gives way to the bracket).
            (0.0, 0.0, 2000.0),
        ] {
            let on = c.point_at(s);
            let p = Point3::new(on.x + lat * nrm[0], on.y + lat * nrm[1], on.z + dz);
            let (s0, s1) = c.trusted_range(10.0).unwrap();
            let n = ((s1 - s0) / 0.001) as usize;
            let dense = (0..=n)
                .map(|k| (c.point_at(s0 + (s1 - s0) * k as f64 / n as f64) - p).norm())
                .fold(f64::INFINITY, f64::min);
            let (d, q) = c.distance_to(&p, 10.0);
            assert!((d - dense).abs() < 1e-3, "at s {s}: {d} vs {dense}");
            assert!(((q - p).norm() - d).abs() < 1e-9);
            let (d, _) = c.distance_bracketed(&p, s0, s1);
            assert!(
                (d - dense).abs() < 1e-3,
                "bracketed at s {s}: {d} vs {dense}"
            );
        }
    }

    /// One phase of a span along east at lateral offset −7.4 m (the seed-7 veg flight's near side,
    /// ground frame): vertex at s = `s_low`, height `z_low`, curvature `a` (4 · sag / span²), a few
    /// centimetres of deterministic noise and a per-view height offset `dz` (the pose's attitude noise).
    fn phase(
        s0: f64,
        s1: f64,
        (s_low, z_low, a): (f64, f64, f64),
        dz: f64,
        seed: f64,
    ) -> Vec<Point3<f64>> {
        let mut v = Vec::new();
        let mut s = s0;
        let mut k = 0.0;
        while s <= s1 {
            let noise = 0.05 * (k * 1.7 + seed).sin();
            v.push(Point3::new(
                s,
                7.4,
                a * (s - s_low) * (s - s_low) + z_low + dz + noise,
            ));
            s += 0.4;
            k += 1.0;
        }
        v
    }
    const SAG_A: f64 = 4.0 * 7.5 / (240.0 * 240.0);

    /// A piece as the tracker's debug log recorded it on the seed-7 veg flight: `n` points evenly along
    /// `s0..s1`, heights interpolated through the five logged samples.
    fn logged(s0: f64, s1: f64, n: usize, zs: [f64; 5]) -> Vec<Point3<f64>> {
        (0..n)
            .map(|i| {
                let f = i as f64 / (n - 1) as f64;
                let k = (f * 4.0).min(3.999);
                let (j, t) = (k.floor() as usize, k.fract());
                let z = zs[j] * (1.0 - t) + zs[j + 1] * t + 0.05 * (i as f64 * 1.7).sin();
                Point3::new(s0 + (s1 - s0) * f, 7.4, z)
            })
            .collect()
    }

    /// Two phases of one span hang in one vertical plane 10 m apart (the seed-7 flight's phases 3 and 5):
    /// a large piece of the lower one (frame 27), 47 m past a small piece of the upper one (frame 21),
    /// fits "some" parabola with most of the track's few points as its outliers (RMS 0.17 m, 80 % of all
    /// points inliers: the old rule joined them, and the track's lowest point came out 7.5 m low); it
    /// must start its own track, and the upper phase's later views must still find theirs.
    #[test]
    fn another_phase_in_the_same_plane_does_not_join() {
        let (upper, lower) = ((104.0, 19.0, SAG_A), (104.0, 9.0, SAG_A));
        let mut t = SpanTracker::new(SpanConfig::default());
        let a = t.add(
            21,
            &logged(96.79, 115.38, 48, [19.07, 19.0, 18.97, 18.98, 19.04]),
        );
        let b = t.add(
            27,
            &logged(162.12, 188.9, 139, [10.95, 10.91, 11.27, 12.05, 13.52]),
        );
        assert_ne!(a, b, "phase 5's piece joined phase 3's track");
        let b2 = t.add(27, &phase(198.0, 218.0, lower, 0.0, 2.0));
        assert_eq!(b, b2, "two pieces of one wire in one view");
        let a2 = t.add(70, &phase(81.0, 128.0, upper, 0.4, 3.0));
        let a3 = t.add(76, &phase(41.0, 56.0, upper, -0.3, 4.0));
        assert_eq!((a2, a3), (a, a), "the upper phase's later views");
        let lb = t.add(81, &phase(100.0, 150.0, lower, 0.3, 5.0));
        assert_eq!(lb, b, "the lower phase seen at its vertex");
        let c = t.curves();
        assert_eq!(c.len(), 2, "{c:?}");
        for (z_low, cv) in [(19.0, &c[0]), (9.0, &c[1])] {
            assert!(cv.lowest_observed);
            assert!(
                (cv.lowest_enu[2] - z_low).abs() < 0.4,
                "lowest point {:?} against {z_low} m",
                cv.lowest_enu
            );
        }
    }

    /// Beyond a tower the next span's wire leaves the same clamp downwards: within the height gate of the
    /// track's last points, but the two do not make one sagging parabola (the profile peaks at the
    /// clamp), so the next span gets its own track and each span its own lowest point.
    #[test]
    fn no_join_across_a_tower() {
        let tower_s = 220.0;
        let span0 = (104.0, 9.0, SAG_A);
        let a1 = 4.0 * 7.5 / (300.0 * 300.0);
        let clamp_z = SAG_A * (tower_s - 104.0) * (tower_s - 104.0) + 9.0;
        let span1 = (tower_s + 150.0, clamp_z - a1 * 150.0 * 150.0, a1);
        let mut t = SpanTracker::new(SpanConfig::default());
        let a = t.add(21, &phase(60.0, 120.0, span0, 0.0, 0.0));
        assert_eq!(t.add(27, &phase(162.0, 189.0, span0, 0.2, 1.0)), a);
        assert_eq!(t.add(27, &phase(198.0, 218.0, span0, 0.2, 2.0)), a);
        let b = t.add(32, &phase(230.0, 249.0, span1, 0.0, 3.0));
        assert_ne!(a, b, "the next span's wire joined across the tower");
        assert_eq!(t.add(38, &phase(258.0, 309.0, span1, -0.2, 4.0)), b);
        let c = t.curves();
        let c0 = c
            .iter()
            .find(|c| Some(c.track) == a)
            .expect("span 0's curve");
        assert!(
            c0.lowest_observed && (c0.lowest_enu[2] - 9.0).abs() < 0.3,
            "{c0:?}"
        );
        assert!((c0.lowest_enu[0] - 104.0).abs() < 10.0, "{c0:?}");
    }

    /// The stricter joins keep one wire in one track across views whose heights differ by the poses'
    /// noise (±0.3 m) and that overlap or follow each other along the span.
    #[test]
    fn one_wire_across_noisy_views_stays_one_track() {
        let w = (104.0, 14.0, SAG_A);
        let mut t = SpanTracker::new(SpanConfig::default());
        let views = [
            (87.0, 111.0, 0.0),
            (122.0, 154.0, 0.3),
            (154.0, 188.0, -0.3),
            (61.0, 121.0, 0.3),
            (30.0, 62.0, -0.2),
            (-4.0, 12.0, 0.2),
        ];
        let ids: Vec<Option<usize>> = views
            .iter()
            .enumerate()
            .map(|(i, (s0, s1, dz))| t.add(i as u64, &phase(*s0, *s1, w, *dz, i as f64)))
            .collect();
        assert!(ids.iter().all(|k| *k == ids[0]), "{ids:?}");
        let c = t.curves();
        assert_eq!(c.len(), 1);
        assert!((c[0].lowest_enu[2] - 14.0).abs() < 0.3, "{:?}", c[0]);
    }

    /// Pieces far apart along the line are not joined by the one-parabola rule (two short pieces fit
    /// some parabola whatever they are); within the gap limit they are.
    #[test]
    fn no_join_across_a_long_gap() {
        let mut t = SpanTracker::new(SpanConfig::default());
        let a = t.add(0, &wire(10.0, 40.0, 0.5));
        let b = t.add(1, &wire(180.0, 210.0, 0.5));
        assert_ne!(a, b, "pieces 140 m apart must not join");
        let mut t = SpanTracker::new(SpanConfig::default());
        let a = t.add(0, &wire(60.0, 90.0, 0.5));
        let b = t.add(1, &wire(130.0, 160.0, 0.5));
        assert_eq!(a, b, "pieces 40 m apart on one parabola join");
    }
}
