//! Tree boxes and tree heights: the paper's highest matched feature point inside each box.
//!
//! Features (SIFT, as the paper) are detected on both rectified images and matched along the epipolar row
//! (|Δy| ≤ `row_band_px`, disparity in the working range, Lowe ratio, mutual best). Matches inside a tree
//! box are that tree's crown points; the rest feed the stereo ground model. Inside a box, points whose
//! range is far from the box's median range (background seen past the crown, a conductor or tower in
//! front) are dropped; the highest remaining point in the ground frame is the tree top.
//!
//! Boxes come from a [`TreeBoxSource`]: the CNN detector (`trees::boxes::CnnTreeBoxes`) or, on the
//! simulator, the oracle boxes projected from the scene's tree solids (`eval::clearance`). Stacked boxes
//! of one tree are joined here ([`merge_stacked_boxes`]); the colour check is [`excess_green_quantile`].
//! Must not touch: the ground model (`ground.rs`) or the conductors.

use super::VegetationError;
use opencv::core::{KeyPoint, Mat, Vector};
use opencv::features2d::{self, Feature2DTrait};
use opencv::prelude::*;
use serde::Serialize;

/// One tree box in the rectified left image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TreeBox {
    /// `[x0, y0, x1, y1]`, rectified left pixels.
    pub rect_px: [f64; 4],
    pub score: f32,
    /// Set only by oracle sources (the simulator's tree id), for scoring; never used by the measurement.
    pub truth_id: Option<usize>,
}

impl TreeBox {
    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.rect_px[0] && x <= self.rect_px[2] && y >= self.rect_px[1] && y <= self.rect_px[3]
    }
}

/// One measurement of a tree in one frame (diagnostics: `eval clearance` splits each tree's error into
/// its top's range and row parts and its ground's part from these).
#[derive(Debug, Clone, Serialize)]
pub struct TreeSighting {
    pub frame: u64,
    pub box_px: [f64; 4],
    /// The box reaches the image bottom: the foot is out of view.
    pub cut_bottom: bool,
    /// The top's pixel and the disparity it was placed at.
    pub top_px: [f64; 2],
    pub d_top_px: f64,
    pub top_enu: [f64; 3],
    pub camera_enu: [f64; 3],
    /// The foot, when measured in this frame, and how ("range" or "dense ground").
    pub foot_enu: Option<[f64; 3]>,
    pub foot_source: &'static str,
    /// The box's bottom centre at the trunk's range: with `cut_bottom`, the lowest part of the tree seen
    /// (its foot is below it).
    pub bottom_enu: Option<[f64; 3]>,
    /// Feature matches in the box; where the crown's depth came from ("features" or "dense").
    pub features: usize,
    pub crown_source: &'static str,
}

/// The `q`-quantile (0.5 = median) of the excess-green index (2G − R − B)/(R + G + B) of a BGR image at
/// the given pixels; `None` for a grey image or no pixel inside it.
pub fn excess_green_quantile(
    img: &Mat,
    pts: &[(i32, i32)],
    q: f64,
) -> Result<Option<f64>, VegetationError> {
    if img.channels() != 3 || img.depth() != opencv::core::CV_8U || pts.is_empty() {
        return Ok(None);
    }
    let mut v = Vec::with_capacity(pts.len());
    for &(x, y) in pts {
        if x < 0 || y < 0 || x >= img.cols() || y >= img.rows() {
            continue;
        }
        let p = img.at_2d::<opencv::core::Vec3b>(y, x)?;
        let (b, g, r) = (p[0] as f64, p[1] as f64, p[2] as f64);
        v.push((2.0 * g - r - b) / (r + g + b + 1.0));
    }
    if v.is_empty() {
        return Ok(None);
    }
    v.sort_by(f64::total_cmp);
    let k = ((v.len() as f64 * q.clamp(0.0, 1.0)) as usize).min(v.len() - 1);
    Ok(Some(v[k]))
}

/// What became of one tree box in one frame (diagnostics: why a tree in view was not measured).
#[derive(Debug, Clone, Serialize)]
pub struct BoxOutcome {
    pub frame: u64,
    pub truth_id: Option<usize>,
    pub box_px: [f64; 4],
    /// "measured", "too small", "cut by the image border", "too few matches", "not green",
    /// "no top", or "merged" (joined with a box stacked on it or nested in it).
    pub outcome: &'static str,
}

/// Joins boxes of one frame that are stacked on one tree: a detector may give a tall tree as an upper
/// and a lower box (the demo's 12-m tree 2 in the tiled CNN's boxes: the lower box's "top" was the
/// tree's middle), or a second box inside the whole tree's (its upper part, a clump). Two boxes are
/// joined when they overlap horizontally by at least half the narrower width, touch or overlap
/// vertically (a gap of at most a tenth of the taller one's height), are stacked or nested, and
/// `same_depth(i, j)` says their crowns lie at one depth. Repeats until no pair joins; returns the
/// boxes and, per input box, the index of the output box it went into. The joined box keeps the
/// higher box's score and label (its top is the tree's).
pub fn merge_stacked_boxes(
    boxes: &[TreeBox],
    same_depth: &dyn Fn(usize, usize) -> bool,
) -> (Vec<TreeBox>, Vec<usize>) {
    // Groups of input indices; each group's union box.
    let mut groups: Vec<Vec<usize>> = (0..boxes.len()).map(|i| vec![i]).collect();
    let union = |g: &[usize]| {
        let mut r = boxes[g[0]].rect_px;
        for &i in &g[1..] {
            let q = boxes[i].rect_px;
            r = [
                r[0].min(q[0]),
                r[1].min(q[1]),
                r[2].max(q[2]),
                r[3].max(q[3]),
            ];
        }
        r
    };
    loop {
        let mut joined = false;
        'search: for a in 0..groups.len() {
            for b in a + 1..groups.len() {
                let (ra, rb) = (union(&groups[a]), union(&groups[b]));
                let overlap_x = ra[2].min(rb[2]) - ra[0].max(rb[0]);
                let narrower = (ra[2] - ra[0]).min(rb[2] - rb[0]);
                let gap_y = ra[1].max(rb[1]) - ra[3].min(rb[3]);
                let taller = (ra[3] - ra[1]).max(rb[3] - rb[1]);
                if overlap_x < 0.5 * narrower || gap_y > 0.1 * taller {
                    continue;
                }
                // Stacked (one box reaches clearly higher and the other clearly lower) or nested (one
                // inside the other, up to a twentieth of its size).
                let (hi, lo) = if ra[1] <= rb[1] { (ra, rb) } else { (rb, ra) };
                let stacked = lo[3] > hi[3] + 0.1 * taller && lo[1] > hi[1] + 0.1 * taller;
                let inside = |p: [f64; 4], q: [f64; 4]| {
                    let (mx, my) = (0.05 * (q[2] - q[0]), 0.05 * (q[3] - q[1]));
                    p[0] >= q[0] - mx && p[1] >= q[1] - my && p[2] <= q[2] + mx && p[3] <= q[3] + my
                };
                if !stacked && !inside(ra, rb) && !inside(rb, ra) {
                    continue;
                }
                if !groups[a]
                    .iter()
                    .any(|&i| groups[b].iter().any(|&j| same_depth(i, j)))
                {
                    continue;
                }
                let gb = groups.swap_remove(b);
                groups[a].extend(gb);
                joined = true;
                break 'search;
            }
        }
        if !joined {
            break;
        }
    }
    let mut out = Vec::with_capacity(groups.len());
    let mut into = vec![0; boxes.len()];
    for (k, g) in groups.iter().enumerate() {
        let top = *g
            .iter()
            .min_by(|a, b| boxes[**a].rect_px[1].total_cmp(&boxes[**b].rect_px[1]))
            .unwrap_or(&g[0]);
        out.push(TreeBox {
            rect_px: union(g),
            ..boxes[top]
        });
        for &i in g {
            into[i] = k;
        }
    }
    (out, into)
}

/// Bounds `[x0, y0, x1, y1]` of pixels, grown one pixel at a time (projected solids, ground patches).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelBounds(pub [f64; 4]);

impl PixelBounds {
    pub fn empty() -> Self {
        Self([f64::MAX, f64::MAX, f64::MIN, f64::MIN])
    }
    pub fn add(&mut self, x: f64, y: f64) {
        let b = &mut self.0;
        *b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
    }
}

/// Where tree boxes come from.
pub trait TreeBoxSource: Send {
    /// Boxes for one frame (`index` and `t_us` as the capture gave them).
    fn boxes(
        &mut self,
        index: u64,
        t_us: u64,
        left_rect: &Mat,
    ) -> Result<Vec<TreeBox>, VegetationError>;
    /// Label shown in outputs (e.g. "truth (oracle)" or "cnn").
    fn label(&self) -> String;
    /// Whether the boxes come from ground truth (outputs must say so).
    fn is_oracle(&self) -> bool;
}

/// No tree detector: conductors and clearance to known vegetation only.
pub struct NoTreeBoxes;

impl TreeBoxSource for NoTreeBoxes {
    fn boxes(&mut self, _: u64, _: u64, _: &Mat) -> Result<Vec<TreeBox>, VegetationError> {
        Ok(Vec::new())
    }
    fn label(&self) -> String {
        "none".into()
    }
    fn is_oracle(&self) -> bool {
        false
    }
}

#[derive(Debug, Clone, Copy)]
pub struct TreeConfig {
    pub max_features: i32,
    pub row_band_px: f32,
    pub ratio: f32,
    /// Keep crown points within this range band around the box's median range (m), widened for big boxes.
    pub range_band_m: f64,
    /// Fewest crown points for a height.
    pub min_points: usize,
    /// Boxes smaller than this (px, either side) are skipped.
    pub min_box_px: f64,
    pub feature_region: FeatureRegion,
    /// Tree regions: the box padded by this share of its size on every side, and widened below its bottom
    /// (the ground around the trunk foot) by `ground_band` of its height and `ground_side` of its width.
    pub box_pad: f64,
    pub ground_band: f64,
    pub ground_side: f64,
    /// Place the top and foot at the trunk axis's range (crown range + 2/3 of its radius).
    pub axis_depth_correction: bool,
    /// With dense disparities: the top at the median disparity of the crown's top rows instead.
    pub top_depth_from_top_rows: bool,
    /// The top rows' feature disparities alone when there are at least 5 (SGBM's pixels at the
    /// silhouette carry the background's depth). Off: it lowered the top RMSE on all six session-6 runs
    /// but, through the crown masks of the ground under the wires, moved seed 7's conductor ground
    /// (phase 4: +1.24 → +1.57 m, tests/eval_clearance.rs's bound is a median below 1.5 m).
    pub top_depth_features_first: bool,
    /// The top rows' dense pixels' disparity fitted to the images as one value
    /// (`dense::fit_patch_disparity`) instead of their median (kept when the fit fails).
    pub top_depth_fit: bool,
    /// With dense disparities: look for the crown's silhouette top above the highest feature, up to
    /// `dense_top_pad` of the box height above the box (on since session 15: a detector's boxes stop
    /// short of thin tips and the features miss them; docs/vegetation.md, sessions 12–15).
    pub dense_top: bool,
    pub dense_top_pad: f64,
    /// With `dense_top`: rows the dense silhouette's top is moved down by. SGBM's 5-pixel window gives
    /// the rows just above a crown (up to half a window) the crown's disparity where the window still
    /// holds crown texture, so the dense top lies above the true silhouette (session 13's dense tops:
    /// +0.11 m on average on 20 oracle tops, ≈ 1.4 px at their 50–106 m).
    pub dense_top_bleed_px: f64,
    /// With `dense_top`: the silhouette walk ignores pixels within this many pixels of a wire — one
    /// detected in this frame's left image or a tracked span curve projected into it (0: off). SGBM gives
    /// a wire at a crown's depth the crown's disparity.
    pub dense_top_wire_px: f64,
    /// With `dense_top`: the rows it adds above the highest feature must fit the images at the crown's
    /// depth (`dense::fit_patch_disparity`), else the top stays at the feature.
    pub dense_top_verify: bool,
    /// With `dense_top`: also add the crown's dense pixels (every 3rd) to its points for the clearance's
    /// robust minimum distance. Off: placed at the crown's one range they outnumber the features and
    /// moved the violating tree's 5th-percentile distance 0.13–0.35 m farther from the wire (session 13).
    pub dense_crown_points: bool,
    /// A box is vegetation only if the median excess-green index (2G − R − B)/(R + G + B) of the pixels
    /// at its crown's depth reaches this (colour images; grey ones are not checked). 0.055 (0.07 before
    /// session 6): the simulator's lattice-tower boxes reach 0.049, its trees 0.064 and more; on the
    /// real roboflow boxes (whole box, no depth) it passes a few more trees (tests/vegetation_exg.rs).
    pub min_excess_green: f64,
    /// Which quantile of the pixels' index is compared with `min_excess_green` (0.5 = the median).
    pub excess_green_quantile: f64,
    /// A box whose bottom lies within this share of its height above the image bottom is taken as cut
    /// there (its foot is not measured).
    pub cut_margin: f64,
    /// A tree box spans at least this height (m) at its crown's range: features nearer than that lie on
    /// something in front of the tree (a conductor or insulator crossing it) and are not the crown's;
    /// the box's dense search stops at the same depth. 0 turns the test off.
    pub min_box_height_m: f64,
}

impl Default for TreeConfig {
    fn default() -> Self {
        Self {
            max_features: 4000,
            row_band_px: 1.0,
            ratio: 0.8,
            range_band_m: 6.0,
            min_points: 6,
            min_box_px: 12.0,
            feature_region: FeatureRegion::Regions,
            box_pad: 0.1,
            ground_band: 0.4,
            ground_side: 0.6,
            axis_depth_correction: true,
            top_depth_from_top_rows: true,
            top_depth_features_first: false,
            top_depth_fit: true,
            dense_top: true,
            dense_top_pad: 0.1,
            dense_top_bleed_px: 1.5,
            dense_top_wire_px: 8.0,
            dense_top_verify: true,
            dense_crown_points: false,
            min_excess_green: 0.055,
            excess_green_quantile: 0.5,
            cut_margin: 0.12,
            min_box_height_m: 2.0,
        }
    }
}

/// A stereo feature match in rectified pixels.
#[derive(Debug, Clone, Copy)]
pub struct StereoMatch {
    pub x: f64,
    pub y: f64,
    pub disparity_px: f64,
}

/// Keypoint positions, descriptors (row-major floats) and the descriptor length.
type SiftFeatures = (Vec<[f32; 2]>, Vec<f32>, usize);

fn sift_features(gray: &Mat, n: i32) -> Result<SiftFeatures, VegetationError> {
    let mut det: opencv::core::Ptr<features2d::Feature2D> =
        features2d::SIFT::create(n, 3, 0.02, 10.0, 1.6)?.into();
    let mut kps = Vector::<KeyPoint>::new();
    let mut desc = Mat::default();
    det.detect_and_compute(gray, &Mat::default(), &mut kps, &mut desc, false)?;
    let pts: Vec<[f32; 2]> = kps.iter().map(|k| [k.pt().x, k.pt().y]).collect();
    if pts.is_empty() || desc.empty() {
        return Ok((Vec::new(), Vec::new(), 128));
    }
    let desc = if desc.is_continuous() {
        desc
    } else {
        desc.try_clone()?
    };
    let stride = desc.cols() as usize;
    Ok((pts, desc.data_typed::<f32>()?.to_vec(), stride))
}

/// An axis-aligned pixel rectangle `[x0, y0, x1, y1)` (integers, exclusive end).
pub type RegionPx = [i32; 4];

/// Merge overlapping rectangles until none overlap (so that no keypoint is detected twice).
pub fn merge_regions(mut r: Vec<RegionPx>) -> Vec<RegionPx> {
    r.retain(|q| q[2] > q[0] && q[3] > q[1]);
    loop {
        let mut merged = false;
        'outer: for i in 0..r.len() {
            for j in i + 1..r.len() {
                let (a, b) = (r[i], r[j]);
                if a[0] < b[2] && b[0] < a[2] && a[1] < b[3] && b[1] < a[3] {
                    r[i] = [
                        a[0].min(b[0]),
                        a[1].min(b[1]),
                        a[2].max(b[2]),
                        a[3].max(b[3]),
                    ];
                    r.swap_remove(j);
                    merged = true;
                    break 'outer;
                }
            }
        }
        if !merged {
            return r;
        }
    }
}

/// SIFT on each region's crop (coordinates back in the full image). The feature budget is shared out by
/// area (at least 100 per region) so that the density matches a full-image run.
fn sift_in_regions(
    gray: &Mat,
    regions: &[RegionPx],
    n_full: i32,
) -> Result<SiftFeatures, VegetationError> {
    let area_full = (gray.cols() as f64 * gray.rows() as f64).max(1.0);
    let (mut pts, mut desc, mut stride) = (Vec::new(), Vec::new(), 128);
    for r in regions {
        let roi = opencv::core::Rect::new(r[0], r[1], r[2] - r[0], r[3] - r[1]);
        if roi.width < 16 || roi.height < 16 {
            continue;
        }
        let crop = Mat::roi(gray, roi)?.try_clone()?;
        let share = roi.width as f64 * roi.height as f64 / area_full;
        let n = ((n_full as f64 * share).ceil() as i32).max(100);
        let (p, d, st) = sift_features(&crop, n)?;
        stride = st;
        pts.extend(p.iter().map(|q| [q[0] + r[0] as f32, q[1] + r[1] as f32]));
        desc.extend_from_slice(&d);
    }
    Ok((pts, desc, stride))
}

/// Where features are detected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureRegion {
    /// Both whole images (the first version; kept as the benchmark peer).
    FullImage,
    /// Only the given left regions (padded tree boxes, ground patches) and their epipolar bands in the
    /// right image.
    Regions,
}

fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>()
}

/// SIFT matches along epipolar rows with ratio test and mutual check, on the whole images.
pub fn stereo_matches(
    left_gray: &Mat,
    right_gray: &Mat,
    d_range: (f64, f64),
    cfg: &TreeConfig,
) -> Result<Vec<StereoMatch>, VegetationError> {
    let l = sift_features(left_gray, cfg.max_features)?;
    let r = sift_features(right_gray, cfg.max_features)?;
    Ok(match_features(left_gray.rows(), l, r, d_range, cfg))
}

/// The same, with features only inside `left_regions` and, in the right image, inside each region's
/// epipolar band (its rows ± `row_band_px`, its columns shifted by the disparity range).
pub fn stereo_matches_in_regions(
    left_gray: &Mat,
    right_gray: &Mat,
    d_range: (f64, f64),
    cfg: &TreeConfig,
    left_regions: &[RegionPx],
) -> Result<Vec<StereoMatch>, VegetationError> {
    let (w, h) = (left_gray.cols(), left_gray.rows());
    let clip = |r: RegionPx| [r[0].max(0), r[1].max(0), r[2].min(w), r[3].min(h)];
    let left = merge_regions(left_regions.iter().map(|r| clip(*r)).collect());
    let band = cfg.row_band_px.ceil() as i32 + 1;
    let right = merge_regions(
        left.iter()
            .map(|r| {
                clip([
                    r[0] - d_range.1.ceil() as i32 - 1,
                    r[1] - band,
                    r[2] - d_range.0.floor() as i32 + 1,
                    r[3] + band,
                ])
            })
            .collect(),
    );
    let l = sift_in_regions(left_gray, &left, cfg.max_features)?;
    let r = sift_in_regions(right_gray, &right, cfg.max_features)?;
    Ok(match_features(h, l, r, d_range, cfg))
}

fn match_features(
    rows: i32,
    (lp, ld, st): SiftFeatures,
    (rp, rd, _): SiftFeatures,
    d_range: (f64, f64),
    cfg: &TreeConfig,
) -> Vec<StereoMatch> {
    if lp.is_empty() || rp.is_empty() {
        return Vec::new();
    }
    let h = rows.max(1) as usize;
    let bucket = |pts: &[[f32; 2]]| {
        let mut rows: Vec<Vec<usize>> = vec![Vec::new(); h];
        for (i, p) in pts.iter().enumerate() {
            rows[(p[1].max(0.0) as usize).min(h - 1)].push(i);
        }
        rows
    };
    let (lrows, rrows) = (bucket(&lp), bucket(&rp));
    let band = cfg.row_band_px;
    let (dmin, dmax) = (d_range.0 as f32, d_range.1 as f32);
    let best_two = |q: [f32; 2],
                    qd: &[f32],
                    rows: &Vec<Vec<usize>>,
                    pts: &[[f32; 2]],
                    dd: &[f32],
                    lo: f32,
                    hi: f32| {
        let r0 = (q[1] - band).floor().max(0.0) as usize;
        let r1 = ((q[1] + band).ceil() as usize).min(h - 1);
        let (mut b, mut bd, mut sd) = (usize::MAX, f32::INFINITY, f32::INFINITY);
        for row in rows.iter().take(r1 + 1).skip(r0) {
            for &j in row {
                let p = pts[j];
                if (p[1] - q[1]).abs() > band || p[0] < lo || p[0] > hi {
                    continue;
                }
                let d = l2(qd, &dd[j * st..(j + 1) * st]);
                if d < bd {
                    sd = bd;
                    bd = d;
                    b = j;
                } else if d < sd {
                    sd = d;
                }
            }
        }
        (b != usize::MAX).then_some((b, bd, sd))
    };
    let r2 = cfg.ratio * cfg.ratio; // distances are squared
    let mut out = Vec::new();
    for (i, q) in lp.iter().enumerate() {
        let qd = &ld[i * st..(i + 1) * st];
        let Some((j, bd, sd)) = best_two(*q, qd, &rrows, &rp, &rd, q[0] - dmax, q[0] - dmin) else {
            continue;
        };
        if !(bd < r2 * sd || sd.is_infinite()) {
            continue;
        }
        let p = rp[j];
        let pd = &rd[j * st..(j + 1) * st];
        let Some((back, _, _)) = best_two(p, pd, &lrows, &lp, &ld, p[0] + dmin, p[0] + dmax) else {
            continue;
        };
        if back != i {
            continue;
        }
        out.push(StereoMatch {
            x: q[0] as f64,
            y: 0.5 * (q[1] + p[1]) as f64,
            disparity_px: (q[0] - p[0]) as f64,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tb(r: [f64; 4]) -> TreeBox {
        TreeBox {
            rect_px: r,
            score: 0.5,
            truth_id: None,
        }
    }

    /// A tall tree given as an upper and a lower box is one box, and so is a box nested in another at
    /// its depth; a box beside it and a stacked box at another depth (a tree behind) are not joined.
    #[test]
    fn stacked_boxes_of_one_tree_are_joined() {
        let boxes = [
            tb([375.0, 211.0, 624.0, 609.0]), // upper part (the demo's frame 5)
            tb([392.0, 429.0, 616.0, 784.0]), // lower part
            tb([700.0, 300.0, 800.0, 500.0]), // another tree beside
        ];
        let (out, into) = merge_stacked_boxes(&boxes, &|_, _| true);
        assert_eq!(out.len(), 2, "{out:?}");
        assert_eq!(into[0], into[1]);
        assert_ne!(into[0], into[2]);
        assert_eq!(out[into[0]].rect_px, [375.0, 211.0, 624.0, 784.0]);
        // At different depths (a crown behind the other): kept apart.
        let (out, _) = merge_stacked_boxes(&boxes, &|_, _| false);
        assert_eq!(out.len(), 3);
        // A box inside another at its depth (a clump of the crown, or the upper part of a tree the
        // other box holds whole: the line flight's tree 13 in the CNN's boxes) is the same tree.
        let nested = [
            tb([647.0, 417.0, 819.0, 802.0]),
            tb([661.0, 414.0, 771.0, 596.0]),
        ];
        let (out, _) = merge_stacked_boxes(&nested, &|_, _| true);
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].rect_px, [647.0, 414.0, 819.0, 802.0]);
        let (out, _) = merge_stacked_boxes(&nested, &|_, _| false);
        assert_eq!(out.len(), 2, "a tree in front of another is its own");
        // Overlapping by more than half the narrower width but neither stacked nor nested (offset
        // sideways, the other's top and bottom within a tenth of the height): not joined.
        let beside = [
            tb([100.0, 100.0, 300.0, 500.0]),
            tb([150.0, 150.0, 350.0, 480.0]),
        ];
        let (out, _) = merge_stacked_boxes(&beside, &|_, _| true);
        assert_eq!(out.len(), 2);
        // Far apart vertically (a gap of more than a tenth of the height): not joined.
        let apart = [
            tb([100.0, 100.0, 200.0, 300.0]),
            tb([100.0, 360.0, 200.0, 560.0]),
        ];
        let (out, _) = merge_stacked_boxes(&apart, &|_, _| true);
        assert_eq!(out.len(), 2);
    }
}
