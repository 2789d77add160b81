//! Conductor detection: thin-ridge response, probabilistic Hough, collinear grouping.
//!
//! Conductors in inspection images are long, thin (1–5 px), nearly straight and roughly parallel; the
//! background (roads, roofs, trees, terrain) has many short edges. So the detector looks for *thin ridges*
//! (dark or bright lines narrower than a few pixels: morphological black-hat / top-hat, which ignore wide
//! edges), keeps only long Hough segments, and merges collinear segments (same θ, same ρ within a tolerance
//! that absorbs a catenary's slight curve) into conductors scored by how much of their chord is supported.

use super::oriented_hough::{HoughParams, OrientedEdges};
use super::LinesError;
use opencv::core::{self as cv, Mat, Point, Scalar, Size, Vec4i, Vector, CV_8U};
use opencv::imgproc;
use opencv::prelude::*;

/// Detector parameters (defaults tuned for 360–700 px images; larger inputs are downscaled first).
#[derive(Debug, Clone)]
pub struct LineConfig {
    /// Longest image side processed; larger images are downscaled (results mapped back).
    pub max_side_px: i32,
    /// Structuring-element size for the ridge (black-hat/top-hat) response: lines thinner than this respond.
    pub ridge_kernel_px: i32,
    /// Ridge threshold in robust standard deviations above the median response.
    pub ridge_k_sigma: f64,
    /// Canny hysteresis thresholds (L2 gradient) for wire boundaries.
    pub canny_low: f64,
    pub canny_high: f64,
    /// Hough accumulator threshold (votes).
    pub hough_votes: i32,
    /// Minimum Hough segment length as a share of the shorter image side.
    pub min_segment_frac: f64,
    /// Largest gap bridged inside one Hough segment, px.
    pub max_gap_px: f64,
    /// Largest gap bridged along an orientation-consistent line (occlusions by leaves, broken edges), px.
    pub oriented_max_gap_px: f64,
    /// Collinear grouping tolerances.
    pub group_dtheta_deg: f64,
    pub group_drho_px: f64,
    /// Conductors whose supported share of the chord is below this are dropped.
    pub min_coverage: f64,
    /// Groups far from the dominant (length-weighted) direction are down-weighted by this factor.
    pub off_direction_weight: f64,
    pub dominant_tolerance_deg: f64,
}

impl Default for LineConfig {
    fn default() -> Self {
        Self {
            max_side_px: 720,
            ridge_kernel_px: 7,
            ridge_k_sigma: 4.0,
            canny_low: 20.0,
            canny_high: 50.0,
            hough_votes: 30,
            min_segment_frac: 0.12,
            max_gap_px: 6.0,
            oriented_max_gap_px: 25.0,
            group_dtheta_deg: 2.0,
            group_drho_px: 4.0,
            min_coverage: 0.15,
            off_direction_weight: 0.5,
            dominant_tolerance_deg: 6.0,
        }
    }
}

/// One conductor in image coordinates (of the input image).
#[derive(Debug, Clone)]
pub struct Conductor {
    /// Normal form: x cos θ + y sin θ = ρ, θ ∈ [0, π).
    pub theta_rad: f64,
    pub rho_px: f64,
    /// Supporting segments (x1, y1, x2, y2).
    pub segments: Vec<[f64; 4]>,
    /// Extreme supported points along the line.
    pub endpoints: [[f64; 2]; 2],
    /// Supported length / chord length inside the image.
    pub coverage: f64,
    /// Confidence in [0, 1].
    pub score: f64,
}

/// Detection result: conductors and a soft line map (CV_32F in [0, 1], input size).
pub struct LineDetection {
    pub conductors: Vec<Conductor>,
    pub soft_map: Mat,
}

pub struct LineDetector {
    pub cfg: LineConfig,
}

impl LineDetector {
    pub fn new(cfg: LineConfig) -> Self {
        Self { cfg }
    }

    /// Detect conductors in a BGR or grey image.
    pub fn detect(&self, img: &Mat) -> Result<LineDetection, LinesError> {
        let mut v = self.detect_at(img, &[self.cfg.ridge_k_sigma])?;
        v.pop().ok_or(LinesError::EmptyImage)
    }

    /// [`Self::detect`] once per ridge threshold (σ, in place of `ridge_k_sigma`), sharing what does not
    /// depend on it: the grey image, the ridge response and the boundary (edge) segments.
    pub fn detect_at(
        &self,
        img: &Mat,
        ridge_k_sigmas: &[f64],
    ) -> Result<Vec<LineDetection>, LinesError> {
        let (w0, h0) = (img.cols(), img.rows());
        if w0 < 8 || h0 < 8 {
            return Err(LinesError::EmptyImage);
        }
        let mut gray = Mat::default();
        if img.channels() == 3 {
            imgproc::cvt_color_def(img, &mut gray, imgproc::COLOR_BGR2GRAY)?;
        } else if img.channels() == 1 {
            img.convert_to(&mut gray, CV_8U, 1.0, 0.0)?;
        } else {
            return Err(LinesError::Layout(format!(
                "unsupported image with {} channels",
                img.channels()
            )));
        }
        let s = (self.cfg.max_side_px as f64 / w0.max(h0) as f64).min(1.0);
        let work = if s < 1.0 {
            let mut m = Mat::default();
            imgproc::resize(&gray, &mut m, Size::new(0, 0), s, s, imgproc::INTER_AREA)?;
            m
        } else {
            gray
        };
        let (w, h) = (work.cols() as f64, work.rows() as f64);
        // Thin wires respond in the ridge map; the two boundaries of wide (near) wires in the edge map. Both
        // feed the same Hough/grouping, so a near wire yields its two boundary lines, as BSDS-style GT marks it.
        let (response, med, sigma) = ridge_response_stats(&work, self.cfg.ridge_kernel_px)?;
        let edges = OrientedEdges::new(&work, self.cfg.canny_low, self.cfg.canny_high)?;
        let edge_segs = edges.segments(&HoughParams {
            theta_step_deg: 0.5,
            vote_spread_deg: 5.0,
            min_votes: (self.cfg.min_segment_frac * w.min(h)) as u32,
            max_lines: 40,
            consistency_deg: 12.0,
            max_gap_px: self.cfg.oriented_max_gap_px,
            min_segment_px: self.cfg.min_segment_frac * w.min(h),
        });
        ridge_k_sigmas
            .iter()
            .map(|&k| {
                let ridge = ridge_mask(&response, med + k * sigma)?;
                let mut lines = Vector::<Vec4i>::new();
                imgproc::hough_lines_p(
                    &ridge,
                    &mut lines,
                    1.0,
                    std::f64::consts::PI / 360.0,
                    self.cfg.hough_votes,
                    self.cfg.min_segment_frac * w.min(h),
                    self.cfg.max_gap_px,
                )?;
                let mut segs: Vec<[f64; 4]> = lines
                    .iter()
                    .map(|l| [l[0] as f64, l[1] as f64, l[2] as f64, l[3] as f64])
                    .collect();
                segs.extend_from_slice(&edge_segs);
                self.conductors_from(&segs, w, h, s, w0, h0)
            })
            .collect()
    }

    /// Group one threshold's segments into conductors (working size `w` × `h`, scale `s` from the input's
    /// `w0` × `h0`) and draw the soft map.
    fn conductors_from(
        &self,
        segs: &[[f64; 4]],
        w: f64,
        h: f64,
        s: f64,
        w0: i32,
        h0: i32,
    ) -> Result<LineDetection, LinesError> {
        let mut conductors = group_segments(segs, w, h, &self.cfg);
        // Back to input coordinates.
        let inv = 1.0 / s;
        for c in &mut conductors {
            c.rho_px *= inv;
            for sgm in &mut c.segments {
                for v in sgm.iter_mut() {
                    *v *= inv;
                }
            }
            for e in &mut c.endpoints {
                e[0] *= inv;
                e[1] *= inv;
            }
        }
        let mut soft = Mat::new_rows_cols_with_default(h0, w0, cv::CV_32F, Scalar::all(0.0))?;
        // Draw weakest first so the strongest conductor wins where two overlap.
        let mut order: Vec<&Conductor> = conductors.iter().collect();
        order.sort_by(|a, b| a.score.total_cmp(&b.score));
        for c in order {
            for sg in &c.segments {
                imgproc::line(
                    &mut soft,
                    Point::new(sg[0].round() as i32, sg[1].round() as i32),
                    Point::new(sg[2].round() as i32, sg[3].round() as i32),
                    Scalar::all(c.score),
                    1,
                    imgproc::LINE_8,
                    0,
                )?;
            }
        }
        Ok(LineDetection {
            conductors,
            soft_map: soft,
        })
    }
}

/// Binary mask of thin ridges (dark or bright), thresholded robustly against the image's own response
/// (`response`: [`ridge_response`]).
fn ridge_mask(response: &Mat, t: f64) -> Result<Mat, LinesError> {
    let mut mask = Mat::default();
    imgproc::threshold(
        response,
        &mut mask,
        t.min(250.0),
        255.0,
        imgproc::THRESH_BINARY,
    )?;
    let mut mask8 = Mat::default();
    mask.convert_to(&mut mask8, CV_8U, 1.0, 0.0)?;
    Ok(mask8)
}

/// Thin-ridge response (CV_32F: the larger of the black and white top-hats of a lightly blurred image, with a
/// `k`-pixel elliptic kernel) and its robust detection threshold, median + `k_sigma` · 1.4826 · MAD of the
/// response. The 2-D detector and the vegetation stage's curve refinement share it, so both see the same ridges.
///
/// The response is kept in floating point: on 8-bit grey levels a textured background's MAD is 1 or 2
/// levels, and that step alone doubled the threshold between neighbouring frames of one flight (the wires of
/// one frame passed, the next frame's did not).
pub fn ridge_response(gray: &Mat, k: i32, k_sigma: f64) -> Result<(Mat, f64), LinesError> {
    let (r, med, sigma) = ridge_response_stats(gray, k)?;
    Ok((r, med + k_sigma * sigma))
}

/// The ridge response of [`ridge_response`] with its median and robust σ (1.4826 · MAD).
fn ridge_response_stats(gray: &Mat, k: i32) -> Result<(Mat, f64, f64), LinesError> {
    let mut grayf = Mat::default();
    gray.convert_to(&mut grayf, cv::CV_32F, 1.0, 0.0)?;
    let mut blur = Mat::default();
    imgproc::gaussian_blur_def(&grayf, &mut blur, Size::new(3, 3), 0.8)?;
    let kernel = imgproc::get_structuring_element_def(imgproc::MORPH_ELLIPSE, Size::new(k, k))?;
    let (mut bh, mut th, mut r) = (Mat::default(), Mat::default(), Mat::default());
    imgproc::morphology_ex_def(&blur, &mut bh, imgproc::MORPH_BLACKHAT, &kernel)?;
    imgproc::morphology_ex_def(&blur, &mut th, imgproc::MORPH_TOPHAT, &kernel)?;
    cv::max(&bh, &th, &mut r)?;
    let data = r.data_typed::<f32>()?;
    // Median and MAD from a regular subsample (every `step`-th pixel, ≥ 250 k of them): the same statistic
    // to well below a grey level, at a fraction of the selection's cost on full-resolution frames.
    let step = (data.len() / 250_000).max(1);
    let mut v: Vec<f32> = data.iter().step_by(step).copied().collect();
    if v.is_empty() {
        return Err(LinesError::EmptyImage);
    }
    let mid = v.len() / 2;
    let med = *v.select_nth_unstable_by(mid, f32::total_cmp).1;
    for x in &mut v {
        *x = (*x - med).abs();
    }
    // At least one grey level: on smooth frames (sky, the take-off pad) the MAD falls to a fraction of a
    // level and the sensor's noise would pass.
    let mad = (*v.select_nth_unstable_by(mid, f32::total_cmp).1 as f64).max(1.0);
    Ok((r, med as f64, 1.4826 * mad))
}

fn normal_form(s: &[f64; 4]) -> (f64, f64) {
    let (dx, dy) = (s[2] - s[0], s[3] - s[1]);
    // Normal direction perpendicular to the segment; θ in [0, π).
    let mut theta = dy.atan2(dx) + std::f64::consts::FRAC_PI_2;
    theta = theta.rem_euclid(std::f64::consts::PI);
    let rho = s[0] * theta.cos() + s[1] * theta.sin();
    (theta, rho)
}

fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::PI);
    d.min(std::f64::consts::PI - d)
}

/// Length of the line x cos θ + y sin θ = ρ inside the w × h image.
fn chord_length(theta: f64, rho: f64, w: f64, h: f64) -> f64 {
    let (c, s) = (theta.cos(), theta.sin());
    let mut pts = Vec::new();
    if s.abs() > 1e-9 {
        for x in [0.0, w] {
            let y = (rho - x * c) / s;
            if (0.0..=h).contains(&y) {
                pts.push((x, y));
            }
        }
    }
    if c.abs() > 1e-9 {
        for y in [0.0, h] {
            let x = (rho - y * s) / c;
            if (0.0..=w).contains(&x) {
                pts.push((x, y));
            }
        }
    }
    let mut best: f64 = 0.0;
    for i in 0..pts.len() {
        for j in i + 1..pts.len() {
            best = best.max(((pts[i].0 - pts[j].0).powi(2) + (pts[i].1 - pts[j].1).powi(2)).sqrt());
        }
    }
    best
}

fn seg_len(s: &[f64; 4]) -> f64 {
    ((s[2] - s[0]).powi(2) + (s[3] - s[1]).powi(2)).sqrt()
}

/// Merge collinear segments into conductors, longest first.
fn group_segments(segs: &[[f64; 4]], w: f64, h: f64, cfg: &LineConfig) -> Vec<Conductor> {
    let mut order: Vec<usize> = (0..segs.len()).collect();
    order.sort_by(|&a, &b| seg_len(&segs[b]).total_cmp(&seg_len(&segs[a])));
    struct G {
        theta: f64,
        rho: f64,
        members: Vec<usize>,
    }
    let mut groups: Vec<G> = Vec::new();
    let dth = cfg.group_dtheta_deg.to_radians();
    for i in order {
        let s = &segs[i];
        let (th, _) = normal_form(s);
        let mid = ((s[0] + s[2]) * 0.5, (s[1] + s[3]) * 0.5);
        let found = groups.iter_mut().find(|g| {
            let rho_mid = mid.0 * g.theta.cos() + mid.1 * g.theta.sin();
            angle_diff(g.theta, th) < dth && (rho_mid - g.rho).abs() < cfg.group_drho_px
        });
        match found {
            Some(g) => g.members.push(i),
            None => {
                let (theta, rho) = normal_form(s);
                groups.push(G {
                    theta,
                    rho,
                    members: vec![i],
                });
            }
        }
    }
    // Dominant direction (length-weighted, on the doubled angle so θ and θ+π agree).
    let (mut sx, mut sy) = (0.0, 0.0);
    for g in &groups {
        let l: f64 = g.members.iter().map(|&i| seg_len(&segs[i])).sum();
        sx += l * (2.0 * g.theta).cos();
        sy += l * (2.0 * g.theta).sin();
    }
    let dominant = 0.5 * sy.atan2(sx);
    let mut out = Vec::new();
    for g in groups {
        let segments: Vec<[f64; 4]> = g.members.iter().map(|&i| segs[i]).collect();
        // Supported length along the line: union of projected intervals (overlaps count once).
        let dir = (-g.theta.sin(), g.theta.cos());
        let mut iv: Vec<(f64, f64)> = segments
            .iter()
            .map(|s| {
                let a = s[0] * dir.0 + s[1] * dir.1;
                let b = s[2] * dir.0 + s[3] * dir.1;
                (a.min(b), a.max(b))
            })
            .collect();
        iv.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut covered = 0.0;
        let mut cur = iv[0];
        for &(a, b) in &iv[1..] {
            if a <= cur.1 {
                cur.1 = cur.1.max(b);
            } else {
                covered += cur.1 - cur.0;
                cur = (a, b);
            }
        }
        covered += cur.1 - cur.0;
        let (tmin, tmax) = (iv[0].0, iv.iter().map(|v| v.1).fold(f64::MIN, f64::max));
        let chord = chord_length(g.theta, g.rho, w, h).max(1.0);
        let coverage = (covered / chord).min(1.0);
        if coverage < cfg.min_coverage {
            continue;
        }
        let on_dir = angle_diff(g.theta, dominant) < cfg.dominant_tolerance_deg.to_radians();
        let score = coverage
            * if on_dir {
                1.0
            } else {
                cfg.off_direction_weight
            };
        let n = (g.theta.cos(), g.theta.sin());
        let at = |t: f64| [g.rho * n.0 + t * dir.0, g.rho * n.1 + t * dir.1];
        out.push(Conductor {
            theta_rad: g.theta,
            rho_px: g.rho,
            segments,
            endpoints: [at(tmin), at(tmax)],
            coverage,
            score,
        });
    }
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chord_of_horizontal_and_diagonal_lines() {
        assert!(
            (chord_length(std::f64::consts::FRAC_PI_2, 50.0, 200.0, 100.0) - 200.0).abs() < 1e-9
        );
        let d = chord_length(std::f64::consts::FRAC_PI_4 * 3.0, 0.0, 100.0, 100.0);
        assert!((d - 100.0 * 2f64.sqrt()).abs() < 1e-6, "{d}");
    }

    #[test]
    fn collinear_pieces_merge_and_parallel_lines_stay_apart() {
        let segs = [
            [0.0, 50.0, 90.0, 50.5],
            [110.0, 50.6, 200.0, 51.0],
            [0.0, 80.0, 200.0, 80.0],
        ];
        let g = group_segments(&segs, 200.0, 100.0, &LineConfig::default());
        assert_eq!(g.len(), 2);
        let top = g.iter().find(|c| c.rho_px < 65.0).unwrap();
        assert_eq!(top.segments.len(), 2);
        assert!(
            top.coverage > 0.85 && top.coverage < 0.95,
            "{}",
            top.coverage
        );
    }
}
