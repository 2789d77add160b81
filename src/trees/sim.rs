//! Does the detector (trained on real photos) find the simulator's rendered trees? A domain-gap check on a
//! `linescout sim record` folder.
//!
//! Truth per frame: each tree's axis (ground point to `top_enu`) projected through the true left camera
//! (`frames[].left_camera`, pinhole `focal_px`/`cx_px`/`cy_px` of `ground_truth.json`; lens distortion
//! ignored). A tree counts as visible when its axis midpoint is in the image, in front of the camera and the
//! axis spans at least `min_height_px`; it is found when a box at the threshold contains that midpoint.
//! A box containing no visible tree's midpoint is a false alarm (crowns of trees out of frame or below the
//! size floor make this an upper bound).

use super::{TreeDetector, TreesError};
use opencv::imgcodecs;
use opencv::prelude::*;
use serde::Serialize;
use serde_json::Value;
use std::path::Path;

#[derive(Debug, Clone, Serialize)]
pub struct SimCheck {
    pub frames: usize,
    pub trees_visible: usize,
    pub trees_found: usize,
    pub detections: usize,
    pub false_alarms: usize,
    pub recall: f64,
    pub threshold: f32,
    pub min_height_px: f64,
    pub ms_per_image: f64,
}

fn bad(path: &Path, msg: impl Into<String>) -> TreesError {
    TreesError::Data {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn num(v: &Value, path: &Path, what: &str) -> Result<f64, TreesError> {
    v.as_f64()
        .ok_or_else(|| bad(path, format!("{what} is not a number")))
}

fn vec3(v: &Value, path: &Path, what: &str) -> Result<[f64; 3], TreesError> {
    let a = v
        .as_array()
        .filter(|a| a.len() == 3)
        .ok_or_else(|| bad(path, format!("{what} is not a 3-vector")))?;
    Ok([
        num(&a[0], path, what)?,
        num(&a[1], path, what)?,
        num(&a[2], path, what)?,
    ])
}

/// Runs the check over every frame of a simulator flight folder.
pub fn check_flight(
    det: &TreeDetector,
    dir: &Path,
    min_height_px: f64,
) -> Result<SimCheck, TreesError> {
    let gt_path = dir.join("ground_truth.json");
    let text = std::fs::read_to_string(&gt_path).map_err(|e| TreesError::Io {
        path: gt_path.clone(),
        source: e,
    })?;
    let gt: Value = serde_json::from_str(&text).map_err(|e| {
        bad(
            &gt_path,
            format!("not JSON: {e} (record the flight with `linescout sim record`)"),
        )
    })?;
    let rig = &gt["rig"];
    let f = num(&rig["focal_px"], &gt_path, "rig.focal_px")?;
    let cx = num(&rig["cx_px"], &gt_path, "rig.cx_px")?;
    let cy = num(&rig["cy_px"], &gt_path, "rig.cy_px")?;
    let trees: Vec<([f64; 3], [f64; 3])> = gt["trees"]
        .as_array()
        .ok_or_else(|| bad(&gt_path, "no trees[]"))?
        .iter()
        .map(|t| {
            let top = vec3(&t["top_enu"], &gt_path, "trees[].top_enu")?;
            let h = num(&t["height_m"], &gt_path, "trees[].height_m")?;
            Ok((top, [top[0], top[1], top[2] - h]))
        })
        .collect::<Result<_, TreesError>>()?;
    let frames = gt["frames"]
        .as_array()
        .ok_or_else(|| bad(&gt_path, "no frames[]"))?;
    let mut out = SimCheck {
        frames: 0,
        trees_visible: 0,
        trees_found: 0,
        detections: 0,
        false_alarms: 0,
        recall: 0.0,
        threshold: det.config.score_threshold,
        min_height_px,
        ms_per_image: 0.0,
    };
    let mut total_ms = 0.0;
    for fr in frames {
        let left = fr["left"]
            .as_str()
            .ok_or_else(|| bad(&gt_path, "frames[].left is not a path"))?;
        let cam = &fr["left_camera"];
        let c = vec3(&cam["position_enu"], &gt_path, "left_camera.position_enu")?;
        let rows = cam["enu_from_camera"]
            .as_array()
            .filter(|r| r.len() == 3)
            .ok_or_else(|| bad(&gt_path, "left_camera.enu_from_camera is not 3x3"))?;
        let mut r = [[0.0; 3]; 3];
        for (i, row) in rows.iter().enumerate() {
            r[i] = vec3(row, &gt_path, "enu_from_camera row")?;
        }
        let img_path = dir.join(left);
        let img = imgcodecs::imread(&img_path, imgcodecs::IMREAD_COLOR)?;
        if img.empty() {
            return Err(bad(&img_path, "missing or unreadable frame image"));
        }
        let (w, h) = (img.cols() as f64, img.rows() as f64);
        // camera_from_enu = enu_from_camera^T
        let project = |p: &[f64; 3]| -> Option<(f64, f64)> {
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            let x = r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2];
            let y = r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2];
            let z = r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2];
            (z > 1.0).then(|| (f * x / z + cx, f * y / z + cy))
        };
        let visible: Vec<(f64, f64)> = trees
            .iter()
            .filter_map(|(top, base)| {
                let (ut, vt) = project(top)?;
                let (ub, vb) = project(base)?;
                let (um, vm) = ((ut + ub) / 2.0, (vt + vb) / 2.0);
                let inside = um >= 0.0 && um < w && vm >= 0.0 && vm < h;
                let tall = ((ut - ub).powi(2) + (vt - vb).powi(2)).sqrt() >= min_height_px;
                (inside && tall).then_some((um, vm))
            })
            .collect();
        let t = std::time::Instant::now();
        let boxes = det.detect(&img)?;
        total_ms += t.elapsed().as_secs_f64() * 1e3;
        out.frames += 1;
        out.trees_visible += visible.len();
        out.trees_found += visible
            .iter()
            .filter(|(u, v)| boxes.iter().any(|b| b.contains(*u, *v)))
            .count();
        out.detections += boxes.len();
        out.false_alarms += boxes
            .iter()
            .filter(|b| !visible.iter().any(|(u, v)| b.contains(*u, *v)))
            .count();
    }
    if out.frames > 0 {
        out.ms_per_image = total_ms / out.frames as f64;
    }
    if out.trees_visible > 0 {
        out.recall = out.trees_found as f64 / out.trees_visible as f64;
    }
    Ok(out)
}
