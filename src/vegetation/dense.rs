//! Dense disparity (OpenCV StereoSGBM) on small crops of the rectified pair: around each tree box and on
//! the ground patches under span lowest points.
//!
//! Owns: the crop geometry (the right crop reaches left by the disparity range), the SGBM parameters, and
//! two measurements that sparse features cannot make — the crown's silhouette top (the highest row whose
//! pixels lie at the crown's depth; SIFT finds no keypoint on a conifer's thin tip) and many ground points
//! around a tree's foot and under a span (a terrain estimate there), whose disparities are refined to
//! per-tile disparity planes fitted to the images (`refine_ground_planes`). Must not touch: which regions are
//! searched or how the points are used (`mod.rs`, `ground.rs`).

use super::conductors::Curve2d;
use super::trees::RegionPx;
use super::VegetationError;
use opencv::calib3d;
use opencv::core::{Mat, Rect};
use opencv::prelude::*;
use rayon::prelude::*;

/// Disparities of one crop, in full-image pixel coordinates; `NaN` = no valid disparity.
#[derive(Debug, Clone)]
pub struct DenseCrop {
    /// The crop `[x0, y0, x1, y1)` the disparities cover (clipped to the image).
    pub region: RegionPx,
    pub disparity_px: Vec<f32>,
    /// SGBM's smallest searched disparity: it also gets whatever lies farther than the search reaches.
    pub min_disparity_px: f64,
}

impl DenseCrop {
    pub fn width(&self) -> i32 {
        self.region[2] - self.region[0]
    }

    /// Disparity at full-image pixel (x, y), `None` outside the crop or where SGBM gave none.
    pub fn at(&self, x: i32, y: i32) -> Option<f64> {
        let [x0, y0, x1, y1] = self.region;
        if x < x0 || x >= x1 || y < y0 || y >= y1 {
            return None;
        }
        let v = self.disparity_px[((y - y0) * (x1 - x0) + (x - x0)) as usize];
        v.is_finite().then_some(v as f64)
    }

    /// Every valid pixel as (x, y, disparity).
    pub fn pixels(&self) -> impl Iterator<Item = (i32, i32, f64)> + '_ {
        let [x0, y0, x1, _] = self.region;
        let w = x1 - x0;
        self.disparity_px
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(move |(i, v)| (x0 + i as i32 % w, y0 + i as i32 / w, *v as f64))
    }
}

/// SGBM on the crop `region` of a rectified grey pair, disparities searched in `[d_lo, d_hi]` px.
/// `None` when the crop is too small or the disparity range is empty.
pub fn dense_disparity(
    left_gray: &Mat,
    right_gray: &Mat,
    region: RegionPx,
    d_lo: f64,
    d_hi: f64,
    smooth: bool,
) -> Result<Option<DenseCrop>, VegetationError> {
    let (w, h) = (left_gray.cols(), left_gray.rows());
    let r = [
        region[0].max(0),
        region[1].max(0),
        region[2].min(w),
        region[3].min(h),
    ];
    if r[2] - r[0] < 8
        || r[3] - r[1] < 8
        || d_hi.is_nan()
        || d_lo.is_nan()
        || d_hi <= d_lo
        || d_lo < 0.0
    {
        return Ok(None);
    }
    let min_d = d_lo.floor() as i32;
    // SGBM wants a multiple of 16 disparities.
    let num = (((d_hi.ceil() as i32 - min_d + 1) + 15) / 16 * 16).max(16);
    // The crop reaches left far enough that every pixel of the region has its whole search range in it
    // (SGBM leaves the first min_d + num columns invalid).
    let xa = (r[0] - (min_d + num) - 2).max(0);
    let roi = Rect::new(xa, r[1], r[2] - xa, r[3] - r[1]);
    let (lc, rc) = (Mat::roi(left_gray, roi)?, Mat::roi(right_gray, roi)?);
    let bs = 5;
    // `smooth`: OpenCV's sample P1/P2 (for ground points: the smoothness fills weak grass texture); else
    // a twentieth of them, nearly winner-take-all (with the sample's, the crown's disparity spread 20 px
    // into the weakly textured grass behind it). No speckle filter: the crops are small.
    let (p1, p2, uniq) = if smooth {
        (8 * bs * bs, 32 * bs * bs, 10)
    } else {
        (bs * bs / 2, 2 * bs * bs, 15)
    };
    let mut sgbm = calib3d::StereoSGBM::create(
        min_d,
        num,
        bs,
        p1,
        p2,
        1,
        31,
        uniq,
        0,
        0,
        calib3d::StereoSGBM_MODE_SGBM,
    )?;
    let mut disp = Mat::default();
    sgbm.compute(&lc.try_clone()?, &rc.try_clone()?, &mut disp)?;
    let invalid = (min_d * 16) as i16;
    let (cw, ch) = (r[2] - r[0], r[3] - r[1]);
    let mut out = vec![f32::NAN; (cw * ch) as usize];
    for y in 0..ch {
        for x in 0..cw {
            let v = *disp.at_2d::<i16>(y, x + r[0] - xa)?;
            if v >= invalid && v as f64 / 16.0 <= d_hi + 1.0 {
                out[(y * cw + x) as usize] = v as f32 / 16.0;
            }
        }
    }
    Ok(Some(DenseCrop {
        region: r,
        disparity_px: out,
        min_disparity_px: min_d as f64,
    }))
}

/// How [`refine_ground_planes`] went on one crop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlaneRefineStats {
    /// Tiles with enough SGBM pixels to try.
    pub tried: usize,
    /// Tiles whose plane fit converged and passed the checks (their pixels now carry the plane).
    pub accepted: usize,
}

/// Tile size (px) of [`refine_ground_planes`]: a patch of ground small enough to be planar (24 rows at
/// 100 m are ≈ 3 m of ground along the view) and large enough for ≈ 0.02 px of disparity noise.
pub const PLANE_TILE_PX: i32 = 24;

/// The ground's orientation in the rectified left camera: with it, a tile's disparity plane has one
/// unknown instead of three. A plane n·X = k seen by a rectified pair has disparity
/// d(x, y) = (B / k)·n·(x − cx, y − cy, f), so across a tile d(x, y) = a · s(x, y) / s(x₀, y₀) with
/// s = n·(x − cx, y − cy, f): its slopes follow from its centre value. The terrain's own slope (n is
/// gravity's up here) changes them by B·Δn / k — 6·10⁻⁴ px/px for a 10 % slope seen from 40 m, 0.007 px
/// at a tile's corner — while fitted freely they came out ±0.05 px/px on the blurred, low-contrast
/// ground of the simulator's return legs (±2 m of height at a tile's corners from 60 m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundShape {
    /// The ground's normal in the rectified left frame (any length, either sign).
    pub normal_rect: [f64; 3],
    pub cx_px: f64,
    pub cy_px: f64,
    pub f_px: f64,
}

impl GroundShape {
    /// s(x, y) = n·(x − cx, y − cy, f).
    pub fn s(&self, x: f64, y: f64) -> f64 {
        let n = self.normal_rect;
        n[0] * (x - self.cx_px) + n[1] * (y - self.cy_px) + n[2] * self.f_px
    }
}

/// How [`refine_ground_planes`] fits and what it does with the tiles that fail.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlaneRefineOptions {
    /// The ground's orientation: the tiles' slopes follow from it (`None`: fitted).
    pub shape: Option<GroundShape>,
    /// Drop the SGBM values of tiles tried and not kept (else they stay).
    pub drop_failed: bool,
}

/// A refined tile's SGBM disparities within this of its plane are the plane's surface (px).
const PLANE_AGREE_PX: f64 = 1.0;

/// Replaces SGBM's disparities of ground crops by a disparity plane per tile, fitted to the images
/// themselves. SGBM matches fronto-parallel windows at whole-pixel steps with parabola sub-pixel
/// interpolation; on ground seen at grazing angles its disparities are biased by up to 0.15 px (at 100 m
/// and 7 px of disparity, 2 % of range and 0.5 m of ground height; docs/vegetation.md). A planar surface
/// has exactly affine disparity d = a + b·(x − x₀) + c·(y − y₀) in a rectified pair, so each tile is
/// aligned directly: Gauss–Newton on Σ w·(L(x, y) − g·R(x − d, y) − o)² over (a, b, c, gain g, offset o)
/// (the two cameras' exposures differ), Huber weights w against the odd wire or branch, started at the
/// tile's median SGBM disparity, both images lightly smoothed (σ 0.7 px). A tile is kept when the fit
/// converges within 1 px of its start with a standard error of `a` under 0.1 px and 80 % of its SGBM
/// disparities lie within 1 px of the plane (one surface, not a crown's edge over the ground); those
/// pixels take the plane's value, the rest of the tile is dropped (not the plane's surface). Tiles that
/// fail keep SGBM's values unless `opt.drop_failed` (weak texture, a crown, a trunk: a tree foot keeps
/// them — dropping them could leave its ground with only crown points; the span ground drops them).
/// With `opt.shape` (the ground's orientation) the slopes b, c follow from a ([`GroundShape`]) and the
/// fit has three unknowns. `skip(x, y)`: pixels neither used nor changed (tree boxes).
pub fn refine_ground_planes(
    left_gray: &Mat,
    right_gray: &Mat,
    crop: &mut DenseCrop,
    skip: impl Fn(i32, i32) -> bool + Sync,
    opt: PlaneRefineOptions,
) -> Result<PlaneRefineStats, VegetationError> {
    let shape = opt.shape;
    let mut stats = PlaneRefineStats::default();
    let [x0, y0, x1, y1] = crop.region;
    let cw = x1 - x0;
    let d_max = crop
        .disparity_px
        .iter()
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, v| m.max(*v));
    // The rows that hold a usable pixel (a tree foot's skip mask leaves only the box's bottom rows):
    // only those are smoothed and tiled.
    let usable_row = |y: i32| (x0..x1).any(|x| crop.at(x, y).is_some() && !skip(x, y));
    let (Some(ry0), Some(ry1)) = (
        (y0..y1).find(|y| usable_row(*y)),
        (y0..y1).rev().find(|y| usable_row(*y)),
    ) else {
        return Ok(stats);
    };
    let Some(buf) = PairBuffers::new(left_gray, right_gray, [x0, ry0, x1, ry1 + 1], d_max as f64)?
    else {
        return Ok(stats);
    };
    let t = PLANE_TILE_PX;
    // The tile grid stays anchored at the crop's corner; rows of tiles without a usable row are left out.
    let tiles: Vec<(i32, i32)> = (y0..y1)
        .step_by(t as usize)
        .filter(|ty| ty + t > ry0 && *ty <= ry1)
        .flat_map(|ty| (x0..x1).step_by(t as usize).map(move |tx| (tx, ty)))
        .collect();
    // Tiles are independent: fitted in parallel, written back in order.
    let disp = &crop.disparity_px;
    let fits: Vec<TileFit> = tiles
        .par_iter()
        .map(|&(tx, ty)| {
            let (ex, ey) = ((tx + t).min(x1), (ty + t).min(y1));
            let mut px: Vec<(i32, i32, f64)> = Vec::with_capacity((t * t) as usize);
            for y in ty..ey {
                for x in tx..ex {
                    let d = disp[((y - y0) * cw + (x - x0)) as usize];
                    if d.is_finite() && !skip(x, y) {
                        px.push((x, y, d as f64));
                    }
                }
            }
            let full = ((ex - tx) * (ey - ty)) as usize;
            if px.len() * 2 < full || px.len() < 128 {
                return (false, None, px);
            }
            let (cx, cy) = (0.5 * (tx + ex) as f64, 0.5 * (ty + ey) as f64);
            let plane = fit_disparity_plane(
                &px,
                cx,
                cy,
                shape,
                |x, y| buf.left(x, y),
                |x, y| buf.right(x, y),
            )
            .map(|p| (p, cx, cy))
            .filter(|(p, cx, cy)| {
                // One surface: most of SGBM's disparities agree with the plane. A tile across a
                // crown's edge fits one blended plane that SGBM's two layers disagree with.
                let near = px
                    .iter()
                    .filter(|q| {
                        let d = p[0] + p[1] * (q.0 as f64 - cx) + p[2] * (q.1 as f64 - cy);
                        (d - q.2).abs() <= PLANE_AGREE_PX
                    })
                    .count();
                near * 10 >= px.len() * 8
            });
            (true, plane, px)
        })
        .collect();
    for (tried, plane, px) in fits {
        stats.tried += tried as usize;
        let Some((p, cx, cy)) = plane else {
            if tried && opt.drop_failed {
                for (x, y, _) in px {
                    crop.disparity_px[((y - y0) * cw + (x - x0)) as usize] = f32::NAN;
                }
            }
            continue;
        };
        stats.accepted += 1;
        for (x, y, d_sgbm) in px {
            let d = p[0] + p[1] * (x as f64 - cx) + p[2] * (y as f64 - cy);
            crop.disparity_px[((y - y0) * cw + (x - x0)) as usize] =
                if (d - d_sgbm).abs() <= PLANE_AGREE_PX {
                    d as f32
                } else {
                    f32::NAN
                };
        }
    }
    Ok(stats)
}

/// Both images, lightly smoothed (σ 0.7 px), over the rows `[y0, y1)` of a region `[x0, x1)` reaching
/// left by its largest disparity (the right image's matches), with a margin for the smoothing (its kernel
/// reaches 3 px, so the values inside are those of the whole image smoothed) and the interpolation.
struct PairBuffers {
    lb: Vec<f32>,
    rb: Vec<f32>,
    bx0: i32,
    bx1: i32,
    by0: i32,
    bw: i32,
}

impl PairBuffers {
    fn new(
        left_gray: &Mat,
        right_gray: &Mat,
        region: RegionPx,
        d_max: f64,
    ) -> Result<Option<Self>, VegetationError> {
        let [x0, y0, x1, y1] = region;
        let (w, h) = (left_gray.cols(), left_gray.rows());
        let m = 4;
        let bx0 = (x0 - d_max.ceil() as i32 - 2 - m).max(0);
        let bx1 = (x1 + m).min(w);
        let by0 = (y0 - m).max(0);
        let by1 = (y1 + m).min(h);
        if bx1 - bx0 < 8 || by1 - by0 < 8 {
            return Ok(None);
        }
        let roi = Rect::new(bx0, by0, bx1 - bx0, by1 - by0);
        let smooth = |img: &Mat| -> Result<Vec<f32>, VegetationError> {
            let mut f = Mat::default();
            Mat::roi(img, roi)?.convert_to(&mut f, opencv::core::CV_32F, 1.0, 0.0)?;
            let mut b = Mat::default();
            opencv::imgproc::gaussian_blur(
                &f,
                &mut b,
                opencv::core::Size::new(0, 0),
                0.7,
                0.7,
                opencv::core::BORDER_REPLICATE,
            )?;
            Ok(b.data_typed::<f32>()?.to_vec())
        };
        Ok(Some(Self {
            lb: smooth(left_gray)?,
            rb: smooth(right_gray)?,
            bx0,
            bx1,
            by0,
            bw: bx1 - bx0,
        }))
    }

    fn at(&self, buf: &[f32], x: i32, y: i32) -> f64 {
        buf[((y - self.by0) * self.bw + (x - self.bx0)) as usize] as f64
    }

    /// L at pixel (x, y) of the region.
    fn left(&self, x: i32, y: i32) -> f64 {
        self.at(&self.lb, x, y)
    }

    /// R and ∂R/∂x at (x, y), x fractional; `None` too near the buffer's edge.
    fn right(&self, x: f64, y: i32) -> Option<(f64, f64)> {
        let xi = x.floor();
        if !(xi >= (self.bx0 + 1) as f64 && xi + 2.0 < self.bx1 as f64) {
            return None;
        }
        let (xi, fr) = (xi as i32, x - xi);
        let rb = &self.rb;
        let (a, b) = (self.at(rb, xi, y), self.at(rb, xi + 1, y));
        let g0 = 0.5 * (b - self.at(rb, xi - 1, y));
        let g1 = 0.5 * (self.at(rb, xi + 2, y) - a);
        Some((a + (b - a) * fr, g0 + (g1 - g0) * fr))
    }
}

/// The disparity of a small, roughly fronto-parallel patch (a crown's top rows), fitted to the images
/// like a ground tile ([`refine_ground_planes`]) with a constant disparity: Gauss–Newton on
/// Σ w·(L(x, y) − g·R(x − d, y) − o)² over (d, g, o) with Huber weights, started at the pixels' median
/// SGBM disparity. `px`: (x, y, SGBM disparity) of the patch's pixels. SGBM's own values come from
/// whole-pixel steps with parabola interpolation: their median over a crown's top locks to whole or half
/// pixels (8.0, 9.0, 7.125 px at ≈ 100 m, where 0.1 px is 1.4 m of range). `None` when there are
/// fewer than 64 usable pixels or the fit fails (no convergence within 1 px of its start, a standard
/// error of d ≥ 0.1 px, a gain outside 0.5–2).
pub fn fit_patch_disparity(
    left_gray: &Mat,
    right_gray: &Mat,
    px: &[(i32, i32, f64)],
) -> Result<Option<f64>, VegetationError> {
    if px.len() < 64 {
        return Ok(None);
    }
    let (mut x0, mut y0, mut x1, mut y1) = (i32::MAX, i32::MAX, i32::MIN, i32::MIN);
    let mut d_max = 0.0f64;
    for &(x, y, d) in px {
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1));
        d_max = d_max.max(d);
    }
    let (w, h) = (left_gray.cols(), left_gray.rows());
    if x0 < 0 || y0 < 0 || x1 > w || y1 > h {
        return Ok(None);
    }
    let Some(buf) = PairBuffers::new(left_gray, right_gray, [x0, y0, x1, y1], d_max + 1.0)? else {
        return Ok(None);
    };
    // Fronto-parallel: a plane whose normal is the optical axis has a constant disparity.
    let facing_camera = GroundShape {
        normal_rect: [0.0, 0.0, 1.0],
        cx_px: 0.0,
        cy_px: 0.0,
        f_px: 1.0,
    };
    let (cx, cy) = (0.5 * (x0 + x1) as f64, 0.5 * (y0 + y1) as f64);
    Ok(fit_disparity_plane(
        px,
        cx,
        cy,
        Some(facing_camera),
        |x, y| buf.left(x, y),
        |x, y| buf.right(x, y),
    )
    .map(|p| p[0]))
}

/// One tile of [`refine_ground_planes`]: whether it was tried, its plane (a, b, c about the centre
/// (cx, cy)) if kept, and its pixels (x, y, SGBM disparity).
type TileFit = (bool, Option<([f64; 3], f64, f64)>, Vec<(i32, i32, f64)>);

/// The Gauss–Newton fit of [`refine_ground_planes`] on one tile's pixels (x, y, SGBM disparity):
/// the plane (a, b, c) about (cx, cy), or `None` when it does not converge or fails the checks. With a
/// `shape`, b and c follow from a (`GroundShape`): three unknowns (a, gain, offset) instead of five.
fn fit_disparity_plane(
    px: &[(i32, i32, f64)],
    cx: f64,
    cy: f64,
    shape: Option<GroundShape>,
    left: impl Fn(i32, i32) -> f64,
    right: impl Fn(f64, i32) -> Option<(f64, f64)>,
) -> Option<[f64; 3]> {
    let mut ds: Vec<f64> = px.iter().map(|p| p.2).collect();
    ds.sort_by(f64::total_cmp);
    let d0 = ds[ds.len() / 2];
    match shape {
        None => fit_tile::<5>(px, cx, cy, d0, None, left, right),
        Some(sh) => {
            let s0 = sh.s(cx, cy);
            if s0.abs() < 1e-9 {
                return None;
            }
            // d = a·(1 + kx·dx + ky·dy), kx = n_x / s0, ky = n_y / s0.
            let k = [sh.normal_rect[0] / s0, sh.normal_rect[1] / s0];
            fit_tile::<3>(px, cx, cy, d0, Some(k), left, right)
        }
    }
}

/// Gauss–Newton with Huber weights on one tile. `N` = 5: (a, b, c, gain, offset), d = a + b·dx + c·dy;
/// `N` = 3 with `slope = Some([kx, ky])`: (a, gain, offset), d = a·(1 + kx·dx + ky·dy).
fn fit_tile<const N: usize>(
    px: &[(i32, i32, f64)],
    cx: f64,
    cy: f64,
    d0: f64,
    slope: Option<[f64; 2]>,
    left: impl Fn(i32, i32) -> f64,
    right: impl Fn(f64, i32) -> Option<(f64, f64)>,
) -> Option<[f64; 3]> {
    use nalgebra::{SMatrix, SVector};
    // Per pixel once: offsets from the tile centre and the left value.
    let pts: Vec<(i32, f64, f64, f64, f64)> = px
        .iter()
        .map(|&(x, y, _)| (y, x as f64, x as f64 - cx, y as f64 - cy, left(x, y)))
        .collect();
    let mut p = SVector::<f64, N>::zeros();
    p[0] = d0;
    p[N - 2] = 1.0;
    let plane = |p: &SVector<f64, N>| -> [f64; 3] {
        match slope {
            Some(k) => [p[0], p[0] * k[0], p[0] * k[1]],
            None => [p[0], p[1], p[2]],
        }
    };
    // Huber threshold (grey levels): well above the sensor noise (≈ 1.5 levels), below a wire's contrast.
    let hk = 6.0;
    let mut converged = false;
    let mut last = None;
    let mut j = [0.0f64; N];
    for _ in 0..25 {
        // The normal equations' upper triangle and gradient, accumulated by hand: this loop is the
        // refinement's whole cost.
        let mut h = [[0.0f64; N]; N];
        let mut gv = SVector::<f64, N>::zeros();
        let (mut n, mut ss, mut sw) = (0usize, 0.0, 0.0);
        let [a, b, c] = plane(&p);
        let (gain, off) = (p[N - 2], p[N - 1]);
        for &(y, xf, dx, dy, lv) in &pts {
            let d = a + b * dx + c * dy;
            let Some((rv, rg)) = right(xf - d, y) else {
                continue;
            };
            let res = lv - gain * rv - off;
            let wgt = if res.abs() <= hk { 1.0 } else { hk / res.abs() };
            let gd = gain * rg;
            match slope {
                Some(k) => j[0] = gd * (1.0 + k[0] * dx + k[1] * dy),
                None => {
                    j[0] = gd;
                    j[1] = gd * dx;
                    j[2] = gd * dy;
                }
            }
            j[N - 2] = -rv;
            j[N - 1] = -1.0;
            for r in 0..N {
                let wj = wgt * j[r];
                for cc in r..N {
                    h[r][cc] += wj * j[cc];
                }
                gv[r] += wj * res;
            }
            n += 1;
            ss += wgt * res * res;
            sw += wgt;
        }
        if n < 64 {
            return None;
        }
        let mut hm = SMatrix::<f64, N, N>::zeros();
        for r in 0..N {
            for cc in r..N {
                hm[(r, cc)] = h[r][cc];
                hm[(cc, r)] = h[r][cc];
            }
        }
        let inv = hm.try_inverse()?;
        let step = -(inv * gv);
        p += step;
        last = Some((inv[(0, 0)], ss / sw.max(1.0), n));
        if !p.iter().all(|v| v.is_finite()) || (p[0] - d0).abs() > 1.0 {
            return None;
        }
        let slopes_still = slope.is_some() || (step[1].abs() < 1e-5 && step[2].abs() < 1e-5);
        if step[0].abs() < 1e-3 && slopes_still {
            converged = true;
            break;
        }
    }
    let (inv00, var, n) = last?;
    // Standard error of `a` from the weighted residual variance (residual dof n − N).
    let se_a = (var * n as f64 / (n as f64 - N as f64) * inv00).sqrt();
    let gain = p[N - 2];
    (converged && se_a < 0.1 && gain > 0.5 && gain < 2.0).then(|| plane(&p))
}

/// The crown's top row inside `cols = [x0, x1)`: starting at `start_row` (a row on the crown body), go up
/// while a row (or the one above it: one-row gaps are noise) has at least `min_px` pixels whose disparity
/// lies in `[d_lo, d_hi]`; stop at `stop_row`. A wire or another object at the crown's depth above the
/// crown is separated from it by rows of background and does not extend the crown. Returns the top row
/// and the mean column of its crown pixels.
pub fn crown_top(
    crop: &DenseCrop,
    cols: (i32, i32),
    start_row: i32,
    stop_row: i32,
    band: (f64, f64),
    min_px: usize,
) -> Option<(i32, f64)> {
    let row = |y: i32| -> (usize, f64) {
        let (mut n, mut sx) = (0usize, 0.0);
        for x in cols.0..cols.1 {
            if let Some(d) = crop.at(x, y) {
                if d >= band.0 && d <= band.1 {
                    n += 1;
                    sx += x as f64;
                }
            }
        }
        (n, if n > 0 { sx / n as f64 } else { f64::NAN })
    };
    let stop = stop_row.max(crop.region[1]);
    let mut y = start_row.min(crop.region[3] - 1);
    let (n0, mut x_top) = row(y);
    if n0 < min_px {
        return None;
    }
    while y > stop {
        let (n1, x1) = row(y - 1);
        if n1 >= min_px {
            y -= 1;
            x_top = x1;
            continue;
        }
        if y - 2 >= stop {
            let (n2, x2) = row(y - 2);
            if n2 >= min_px {
                y -= 2;
                x_top = x2;
                continue;
            }
        }
        break;
    }
    Some((y, x_top))
}

/// Blank (no disparity) every pixel of `crop` within `radius_px` of a wire: `wires` are image polylines
/// (left image pixels). SGBM gives a wire in front of or just above a crown the crown's disparity, and
/// the crown's silhouette walk would climb it.
pub fn blank_wires(crop: &mut DenseCrop, wires: &[Vec<[f64; 2]>], radius_px: f64) {
    let [x0, y0, x1, y1] = crop.region;
    let w = x1 - x0;
    let r = radius_px.max(0.0);
    let ri = r.ceil() as i32;
    let mut blank_at = |px: f64, py: f64| {
        if px < (x0 - ri) as f64
            || px >= (x1 + ri) as f64
            || py < (y0 - ri) as f64
            || py >= (y1 + ri) as f64
        {
            return;
        }
        let (cx, cy) = (px.round() as i32, py.round() as i32);
        for y in (cy - ri).max(y0)..(cy + ri + 1).min(y1) {
            for x in (cx - ri).max(x0)..(cx + ri + 1).min(x1) {
                if (x as f64 - px).hypot(y as f64 - py) <= r {
                    crop.disparity_px[((y - y0) * w + (x - x0)) as usize] = f32::NAN;
                }
            }
        }
    };
    for line in wires {
        for seg in line.windows(2) {
            let (a, b) = (seg[0], seg[1]);
            let n = ((b[0] - a[0]).hypot(b[1] - a[1]) / 0.5)
                .ceil()
                .clamp(1.0, 1e5) as usize;
            for k in 0..=n {
                let f = k as f64 / n as f64;
                blank_at(a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]));
            }
        }
    }
}

/// A wire detected in the left image as a polyline, its curve extended by `extend_px` past both ends
/// (a detector often loses a wire where it crosses a textured crown).
pub fn curve_polyline(c: &Curve2d, extend_px: f64) -> Vec<[f64; 2]> {
    let (t0, t1) = (c.t_min - extend_px, c.t_max + extend_px);
    let n = ((t1 - t0) / 4.0).ceil().clamp(1.0, 1e4) as usize;
    (0..=n)
        .map(|k| c.at(t0 + (t1 - t0) * k as f64 / n as f64))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Scalar, CV_8U};

    /// Plane waves (kx, ky, phase, amplitude): `n` of them, wavelengths and amplitudes drawn from the
    /// ranges, directions uniform.
    fn random_waves(
        rng: &mut rand_chacha::ChaCha8Rng,
        n: usize,
        wavelength_px: std::ops::Range<f64>,
        amplitude: std::ops::Range<f64>,
    ) -> Vec<(f64, f64, f64, f64)> {
        use rand::Rng;
        (0..n)
            .map(|_| {
                let wl = rng.gen_range(wavelength_px.clone());
                let th = rng.gen_range(0.0..std::f64::consts::PI);
                let k = 2.0 * std::f64::consts::PI / wl;
                (
                    k * th.cos(),
                    k * th.sin(),
                    rng.gen_range(0.0..6.3),
                    rng.gen_range(amplitude.clone()),
                )
            })
            .collect()
    }

    /// The waves' sum at (x, y): a smooth texture the right image can be sampled from exactly.
    fn wave_sum(ws: &[(f64, f64, f64, f64)], x: f64, y: f64) -> f64 {
        ws.iter()
            .map(|(kx, ky, ph, amp)| amp * (kx * x + ky * y + ph).sin())
            .sum()
    }

    /// A slanted plane seen by a pair with a gain and offset between the cameras: d = 9 + 0.004·x +
    /// 0.03·y (the vertical slope of ground seen at a grazing angle) on a band-limited random texture.
    /// The plane-refined disparities are within 0.03 px of the truth at the median (0.005 when
    /// written; SGBM's own 0.13, 95th percentile 0.26) with the slopes fitted, within 0.02 px (0.003)
    /// with them from the plane's orientation; nearly every tile is kept, and the pixels in the skip
    /// mask keep SGBM's values.
    #[test]
    fn plane_refinement_recovers_a_slanted_plane() {
        use rand::SeedableRng;
        let (w, h) = (320, 200);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Sum of sinusoids, wavelengths 3–24 px: smooth, so the right image can be sampled exactly.
        let waves = random_waves(&mut rng, 40, 3.0..24.0, 4.0..12.0);
        let tex = |x: f64, y: f64| -> f64 { 128.0 + wave_sum(&waves, x, y) };
        let (a, b, c) = (9.0, 0.004, 0.03);
        let d_true = |x: f64, y: f64| a + b * x + c * y;
        let mut left = Mat::new_rows_cols_with_default(h, w, CV_8U, Scalar::all(0.0)).unwrap();
        let mut right = left.clone();
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                *left.at_2d_mut::<u8>(y, x).unwrap() = tex(xf, yf).round().clamp(0.0, 255.0) as u8;
                // Right pixel x' shows the left point x with x − d(x, y) = x'.
                let xl = (xf + a + c * yf) / (1.0 - b);
                let v = 0.93 * tex(xl, yf) + 4.0;
                *right.at_2d_mut::<u8>(y, x).unwrap() = v.round().clamp(0.0, 255.0) as u8;
            }
        }
        let region = [60, 20, 300, 188];
        let crop = dense_disparity(&left, &right, region, 4.0, 20.0, true)
            .unwrap()
            .unwrap();
        let sgbm_err: Vec<f64> = crop
            .pixels()
            .map(|(x, y, d)| (d - d_true(x as f64, y as f64)).abs())
            .collect();
        let skip = |x: i32, y: i32| (100..130).contains(&x) && (50..70).contains(&y);
        let sgbm = crop;
        // Fitted slopes, and slopes from the plane's orientation: d = (B/k)·n·(x − cx, y − cy, f) with
        // cx = cy = 0, f = 1000 gives n ∝ (b, c, a / 1000).
        let shape = GroundShape {
            normal_rect: [b, c, a / 1000.0],
            cx_px: 0.0,
            cy_px: 0.0,
            f_px: 1000.0,
        };
        for (opt, med_max) in [
            (PlaneRefineOptions::default(), 0.03),
            (
                PlaneRefineOptions {
                    shape: Some(shape),
                    drop_failed: true,
                },
                0.02,
            ),
        ] {
            let mut crop = sgbm.clone();
            let st = refine_ground_planes(&left, &right, &mut crop, skip, opt).unwrap();
            assert!(st.tried >= 60, "{st:?}");
            assert!(st.accepted * 10 >= st.tried * 9, "{st:?}");
            let mut err = Vec::new();
            for (x, y, d) in crop.pixels() {
                if skip(x, y) {
                    assert_eq!(
                        Some(d),
                        sgbm.at(x, y),
                        "a skipped pixel changed at ({x}, {y})"
                    );
                } else {
                    err.push((d - d_true(x as f64, y as f64)).abs());
                }
            }
            assert!(
                err.len() * 10 >= sgbm_err.len() * 8,
                "{} of {}",
                err.len(),
                sgbm_err.len()
            );
            err.sort_by(f64::total_cmp);
            let med = err[err.len() / 2];
            let p95 = err[err.len() * 95 / 100];
            eprintln!("{opt:?}: median |error| {med:.4} px, 95th percentile {p95:.4} px");
            assert!(med < med_max, "{opt:?}: median |error| {med} px");
            assert!(p95 < 0.1, "{opt:?}: 95th percentile |error| {p95} px");
        }
    }

    /// A crown's tip: a narrowing wedge at a fractional disparity (7.3 px) in front of a background at
    /// 4.8 px, both with smooth textures, a gain and offset between the cameras. The tip rows' SGBM
    /// pixels, fitted as one disparity, give it within 0.03 px (7.2989 when written; their median
    /// 7.25, locked to a quarter pixel). Too few pixels give `None`.
    #[test]
    fn patch_fit_recovers_a_crown_tip_disparity() {
        use rand::SeedableRng;
        let (w, h) = (300, 160);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let wf = random_waves(&mut rng, 30, 3.0..16.0, 3.0..10.0);
        let wb = random_waves(&mut rng, 30, 3.0..16.0, 3.0..10.0);
        let tex = wave_sum;
        let (d_tip, d_bg) = (7.3, 4.8);
        // The wedge: apex at (180, 40), half-width 0.45 px per row below it.
        let in_tip = |x: f64, y: f64| y >= 40.0 && (x - 180.0).abs() <= 0.45 * (y - 40.0);
        let mut left = Mat::new_rows_cols_with_default(h, w, CV_8U, Scalar::all(0.0)).unwrap();
        let mut right = left.clone();
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                let l = if in_tip(xf, yf) {
                    100.0 + tex(&wf, xf, yf)
                } else {
                    140.0 + tex(&wb, xf, yf)
                };
                *left.at_2d_mut::<u8>(y, x).unwrap() = l.round().clamp(0.0, 255.0) as u8;
                // Right pixel x' shows the left point x' + d: the wedge where it covers it.
                let r = if in_tip(xf + d_tip, yf) {
                    100.0 + tex(&wf, xf + d_tip, yf)
                } else {
                    140.0 + tex(&wb, xf + d_bg, yf)
                };
                *right.at_2d_mut::<u8>(y, x).unwrap() =
                    (0.93 * r + 4.0).round().clamp(0.0, 255.0) as u8;
            }
        }
        let crop = dense_disparity(&left, &right, [120, 20, 240, 120], 3.0, 12.0, false)
            .unwrap()
            .unwrap();
        let tip: Vec<(i32, i32, f64)> = crop
            .pixels()
            .filter(|(_, y, d)| (40..70).contains(y) && (6.3..=8.3).contains(d))
            .collect();
        assert!(tip.len() >= 100, "{} tip pixels", tip.len());
        let mut ds: Vec<f64> = tip.iter().map(|p| p.2).collect();
        ds.sort_by(f64::total_cmp);
        let d = fit_patch_disparity(&left, &right, &tip).unwrap().unwrap();
        eprintln!(
            "tip: {} pixels, SGBM median {:.4} px, fitted {d:.4} px (true {d_tip})",
            tip.len(),
            ds[ds.len() / 2]
        );
        assert!((d - d_tip).abs() < 0.03, "fitted {d} px, true {d_tip}");
        assert_eq!(
            fit_patch_disparity(&left, &right, &tip[..40]).unwrap(),
            None
        );
    }

    /// A random texture pair with a block at disparity 12 in front of a background at disparity 5:
    /// SGBM recovers both, and the block's top row is found within 2 px.
    #[test]
    fn crop_disparity_and_crown_top() {
        use rand::{Rng, SeedableRng};
        let (w, h) = (240, 160);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let bg: Vec<u8> = (0..w * h).map(|_| rng.gen_range(0..=255u8)).collect();
        let fg: Vec<u8> = (0..w * h).map(|_| rng.gen_range(0..=255u8)).collect();
        let mut left = Mat::new_rows_cols_with_default(h, w, CV_8U, Scalar::all(0.0)).unwrap();
        let mut right = left.clone();
        // Block occupies left-image columns 120..170, rows 60..130.
        let in_block = |x: i32, y: i32| (120..170).contains(&x) && (60..130).contains(&y);
        for y in 0..h {
            for x in 0..w {
                let l = if in_block(x, y) {
                    fg[(y * w + x) as usize]
                } else {
                    bg[(y * w + x) as usize]
                };
                *left.at_2d_mut::<u8>(y, x).unwrap() = l;
                // Right pixel x' shows left pixel x' + d.
                let xl_fg = x + 12;
                let r = if xl_fg < w && in_block(xl_fg, y) {
                    fg[(y * w + xl_fg) as usize]
                } else if x + 5 < w {
                    bg[(y * w + x + 5) as usize]
                } else {
                    0
                };
                *right.at_2d_mut::<u8>(y, x).unwrap() = r;
            }
        }
        let crop = dense_disparity(&left, &right, [100, 30, 200, 150], 2.0, 20.0, true)
            .unwrap()
            .unwrap();
        let d_fg = crop.at(145, 95).unwrap();
        let d_bg = crop.at(110, 40).unwrap();
        assert!((d_fg - 12.0).abs() < 0.5, "block disparity {d_fg}");
        assert!((d_bg - 5.0).abs() < 0.5, "background disparity {d_bg}");
        let (top, x) = crown_top(&crop, (120, 170), 100, 30, (11.0, 13.0), 2).unwrap();
        assert!((top - 60).abs() <= 2, "top row {top}");
        // The mean column of the top row's crown pixels lies on the block.
        assert!((120.0..=170.0).contains(&x), "top column {x}");
    }

    #[test]
    fn wires_are_blanked_within_their_radius_only() {
        let (w, h) = (60, 40);
        let mut crop = DenseCrop {
            region: [100, 200, 100 + w, 200 + h],
            disparity_px: vec![5.0; (w * h) as usize],
            min_disparity_px: 1.0,
        };
        // A wire from the crop's upper left, through it, out past its right edge.
        blank_wires(
            &mut crop,
            &[vec![[90.0, 195.0], [130.0, 215.0], [200.0, 250.0]]],
            3.0,
        );
        assert_eq!(crop.at(110, 205), None, "on the wire");
        assert_eq!(crop.at(130, 218), None, "2.7 px beside it");
        assert_eq!(crop.at(130, 222), Some(5.0), "6.3 px beside it");
        assert_eq!(crop.at(101, 238), Some(5.0), "far from it");
        // A polyline of a detected curve runs past its ends by the extension.
        let c = Curve2d {
            origin: [0.0, 0.0],
            dir: [1.0, 0.0],
            normal: [0.0, 1.0],
            coeffs: [0.0, 0.0, 0.0],
            t_min: 10.0,
            t_max: 20.0,
            points: Vec::new(),
            rms_px: 0.0,
            angle_rad: 0.0,
        };
        let line = curve_polyline(&c, 5.0);
        assert_eq!(line.first().copied(), Some([5.0, 0.0]));
        assert_eq!(line.last().copied(), Some([25.0, 0.0]));
    }
}
