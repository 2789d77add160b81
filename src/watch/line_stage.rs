//! The conductor stage of the watch: conductors detected in both rectified images (`lines`), matched by the
//! paper's epipolar intersection (each rectified row crosses a conductor once in each image; the crossing
//! points are a match), triangulated, moved to the ground frame; the lowest point of each conductor is its
//! sighting, and an alarm is raised when it is lower than the configured height.
//!
//! Limits: a conductor within `min_epipolar_angle_deg` of the image rows is skipped (its crossing with a
//! row is ill-defined — the known blind spot of epipolar matching); left/right conductors are paired by
//! orientation and a disparity inside the configured range, the pair with the closest orientation winning.

use super::{GroundSighting, StageAlarm, StageOutput, TowerGeometry, WatchError, WatchStage};
use crate::capture::StereoFrame;
use crate::journal::{FindingKind, Severity};
use crate::lines::{Conductor, LineConfig, LineDetector};
use nalgebra::Point2;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LineStageConfig {
    pub enabled: bool,
    /// Alarm when a conductor's lowest point is below this height (ground-frame z, m).
    pub min_height_m: f64,
    /// Left/right conductors pair only if their orientations differ by at most this (deg).
    pub max_angle_diff_deg: f64,
    /// Conductors closer than this to the image rows are not triangulated (deg).
    pub min_epipolar_angle_deg: f64,
    /// Rows sampled along each conductor.
    pub samples: usize,
    pub min_range_m: f64,
    pub max_range_m: f64,
}

impl Default for LineStageConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            min_height_m: 8.0,
            max_angle_diff_deg: 15.0,
            min_epipolar_angle_deg: 10.0,
            samples: 24,
            min_range_m: 5.0,
            max_range_m: 300.0,
        }
    }
}

pub struct LineStage {
    cfg: LineStageConfig,
    detector: LineDetector,
}

impl LineStage {
    pub fn new(cfg: LineStageConfig) -> Self {
        Self {
            cfg,
            detector: LineDetector::new(LineConfig::default()),
        }
    }
}

/// x where the conductor crosses row y (None for a line along the rows).
fn x_at(c: &Conductor, y: f64) -> Option<f64> {
    let (s, co) = c.theta_rad.sin_cos();
    (co.abs() > 1e-6).then(|| (c.rho_px - y * s) / co)
}

fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).abs() % std::f64::consts::PI;
    d.min(std::f64::consts::PI - d)
}

impl WatchStage for LineStage {
    fn name(&self) -> &str {
        "lines"
    }

    fn process(
        &mut self,
        frame: &StereoFrame,
        geo: &TowerGeometry,
    ) -> Result<StageOutput, WatchError> {
        let err = |reason: String| WatchError::Stage {
            stage: "lines".into(),
            frame: frame.index,
            reason,
        };
        let (l, r) = geo.rectifier.rectify_pair(&frame.left, &frame.right)?;
        let dl = self.detector.detect(&l).map_err(|e| err(e.to_string()))?;
        let dr = self.detector.detect(&r).map_err(|e| err(e.to_string()))?;
        let fb = geo.rig.focal_px() * geo.rig.baseline_m();
        let (d_min, d_max) = (fb / self.cfg.max_range_m, fb / self.cfg.min_range_m);
        let mut out = StageOutput::default();
        for cl in &dl.conductors {
            // θ is the normal's angle: a conductor along the rows has θ ≈ 90°.
            let along_rows = angle_diff(cl.theta_rad, std::f64::consts::FRAC_PI_2);
            if along_rows < self.cfg.min_epipolar_angle_deg.to_radians() {
                continue;
            }
            let (y0, y1) = (
                cl.endpoints[0][1].min(cl.endpoints[1][1]),
                cl.endpoints[0][1].max(cl.endpoints[1][1]),
            );
            let n = self.cfg.samples.max(2);
            let rows: Vec<f64> = (0..n)
                .map(|i| y0 + (y1 - y0) * i as f64 / (n - 1) as f64)
                .collect();
            let best = dr
                .conductors
                .iter()
                .filter(|cr| {
                    angle_diff(cl.theta_rad, cr.theta_rad)
                        <= self.cfg.max_angle_diff_deg.to_radians()
                })
                .filter(|cr| {
                    rows.iter().all(|&y| match (x_at(cl, y), x_at(cr, y)) {
                        (Some(a), Some(b)) => (d_min..=d_max).contains(&(a - b)),
                        _ => false,
                    })
                })
                .min_by(|a, b| {
                    angle_diff(cl.theta_rad, a.theta_rad)
                        .total_cmp(&angle_diff(cl.theta_rad, b.theta_rad))
                });
            let Some(cr) = best else { continue };
            let mut pts = Vec::new();
            for &y in &rows {
                let (Some(xl), Some(xr)) = (x_at(cl, y), x_at(cr, y)) else {
                    continue;
                };
                if let Some(t) = geo
                    .rig
                    .triangulate_rectified(&Point2::new(xl, y), &Point2::new(xr, y))
                {
                    if t.in_front {
                        pts.push((
                            geo.ground_from_left_cam(&t.point_in_left_cam),
                            xl - xr,
                            t.point_in_rect.z,
                        ));
                    }
                }
            }
            let Some(&(low, disp, z_cam)) = pts.iter().min_by(|a, b| a.0.z.total_cmp(&b.0.z))
            else {
                continue;
            };
            // Depth 1-σ for a 0.5 px disparity error: σ_Z = Z² σ_d / (f b).
            let sigma_z = z_cam * z_cam * 0.5 / fb;
            let idx = out.sightings.len();
            out.sightings.push(GroundSighting {
                kind: FindingKind::Conductor,
                point_ground_m: low,
                sigma_h_m: sigma_z,
                sigma_v_m: sigma_z,
                confidence: cl.score.min(cr.score),
                attrs: serde_json::json!({
                    "lowest_height_m": low.z,
                    "points": pts.len(),
                    "disparity_px": disp,
                    "range_m": z_cam,
                }),
            });
            if low.z < self.cfg.min_height_m {
                out.alarms.push(StageAlarm {
                    severity: Severity::Critical,
                    text: format!(
                        "conductor lowest point {:.2} m above ground, below the {:.2} m limit",
                        low.z, self.cfg.min_height_m
                    ),
                    sighting: Some(idx),
                    attrs: serde_json::json!({"lowest_height_m": low.z, "limit_m": self.cfg.min_height_m}),
                });
            }
        }
        Ok(out)
    }
}
