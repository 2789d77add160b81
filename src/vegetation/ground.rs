//! The ground frame: a gravity-aligned local east-north-up frame anchored on the ground at home, the
//! transform of each frame's rectified-camera points into it, and the ground height under a point.
//!
//! Two ground models (docs/vegetation.md measures both on the simulator):
//! - [`GroundSource::HomePlane`]: the ground is the horizontal plane through home (the take-off point),
//!   whose altitude is the autopilot's `alt − relative_alt` minus the origin's height above the skids.
//!   It is the paper's ground coordinate system (one plane), and wrong by the terrain's relief.
//! - [`GroundSource::Stereo`]: a terrain estimate from the flight's own stereo points outside tree boxes,
//!   accumulated in the frame: the ground under (e, n) is the median height of the lowest points within a
//!   radius, falling back to the home plane where there are too few.

use super::VegetationError;
use crate::geo::{self, Geodetic, LocalFrame, MountConfig, UavPose};
use crate::stereo::StereoRig;
use nalgebra::{Matrix3, Point3, Vector3};

/// `ground_from_rect`: an affine map from the rectified left camera frame to the ground ENU frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundFromRect {
    pub rotation: Matrix3<f64>,
    pub translation_m: Vector3<f64>,
}

impl GroundFromRect {
    pub fn apply(&self, point_in_rect: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation * point_in_rect.coords + self.translation_m)
    }
    /// Camera centre in the ground frame.
    pub fn camera_in_ground(&self) -> Point3<f64> {
        Point3::from(self.translation_m)
    }
}

/// Gravity-aligned ENU frame (x east, y north, z up) with its origin at `origin` (on the ground).
#[derive(Debug, Clone, Copy)]
pub struct GroundFrame {
    pub origin: Geodetic,
    local: LocalFrame,
}

impl GroundFrame {
    pub fn new(origin: Geodetic) -> Self {
        Self {
            origin,
            local: LocalFrame::new(origin),
        }
    }

    pub fn enu_from_geodetic(&self, g: &Geodetic) -> Point3<f64> {
        let ned = self.local.ned_from_geodetic(g);
        Point3::new(ned.y, ned.x, -ned.z)
    }

    pub fn geodetic_from_enu(&self, p: &Point3<f64>) -> Geodetic {
        self.local.geodetic_from_ned(&Vector3::new(p.y, p.x, -p.z))
    }

    /// `ground_from_rect` for a drone pose: the geo chain (rectified camera → gimbal → body → NED → WGS-84)
    /// evaluated on four points, which determines the affine map exactly (the chain is rigid).
    pub fn ground_from_rect(
        &self,
        rig: &StereoRig,
        mount: &MountConfig,
        pose: &UavPose,
    ) -> Result<GroundFromRect, VegetationError> {
        let probe = [
            Point3::new(0.0, 0.0, 10.0),
            Point3::new(10.0, 0.0, 10.0),
            Point3::new(0.0, 10.0, 10.0),
            Point3::new(0.0, 0.0, 20.0),
        ];
        let mut out = [Point3::origin(); 4];
        for (k, p) in probe.iter().enumerate() {
            let l = geo::locate_point(rig, mount, pose, *p, 0.0)
                .map_err(|e| VegetationError::Pose(format!("{e}")))?;
            out[k] = self.enu_from_geodetic(&l.position);
        }
        let cx = (out[1] - out[0]) / 10.0;
        let cy = (out[2] - out[0]) / 10.0;
        let cz = (out[3] - out[0]) / 10.0;
        let rotation = Matrix3::from_columns(&[cx, cy, cz]);
        let translation_m = out[0].coords - rotation * probe[0].coords;
        Ok(GroundFromRect {
            rotation,
            translation_m,
        })
    }
}

/// How the ground height under a point is found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundSource {
    HomePlane,
    Stereo,
}

impl GroundSource {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "home" | "home-plane" | "home_plane" => Some(Self::HomePlane),
            "stereo" | "terrain" => Some(Self::Stereo),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct GroundConfig {
    /// Neighbourhood radius for the stereo terrain estimate (m).
    pub radius_m: f64,
    /// Fewest ground points needed in the radius.
    pub min_points: usize,
    /// Height percentile of the neighbourhood's points taken as the ground.
    pub percentile: f64,
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            radius_m: 8.0,
            min_points: 12,
            percentile: 0.15,
        }
    }
}

/// Terrain points on a 2-m grid (ENU metres) for radius queries.
#[derive(Debug, Default, Clone)]
pub struct GroundModel {
    cells: std::collections::HashMap<(i64, i64), Vec<f32>>,
    /// Ground altitude of the home plane in the frame (z of the ground at home; normally 0).
    pub home_z_m: f64,
    pub cfg: GroundConfig,
    n: usize,
}

const CELL_M: f64 = 2.0;

impl GroundModel {
    pub fn new(home_z_m: f64, cfg: GroundConfig) -> Self {
        Self {
            home_z_m,
            cfg,
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn add(&mut self, p: &Point3<f64>) {
        if !p.iter().all(|v| v.is_finite()) {
            return;
        }
        let key = ((p.x / CELL_M).floor() as i64, (p.y / CELL_M).floor() as i64);
        let cell = self.cells.entry(key).or_default();
        // Heights per cell are capped so that a long hover over one spot cannot grow memory without bound.
        if cell.len() < 400 {
            cell.push(p.z as f32);
            self.n += 1;
        }
    }

    /// Stereo terrain height under (e, n), or `None` where too few ground points are known.
    pub fn stereo_height(&self, e: f64, n: f64) -> Option<f64> {
        let r = self.cfg.radius_m;
        let (i0, i1) = (
            ((e - r) / CELL_M).floor() as i64,
            ((e + r) / CELL_M).floor() as i64,
        );
        let (j0, j1) = (
            ((n - r) / CELL_M).floor() as i64,
            ((n + r) / CELL_M).floor() as i64,
        );
        let mut zs: Vec<f32> = Vec::new();
        for i in i0..=i1 {
            for j in j0..=j1 {
                // Cell centre within the radius (a cell-level disc is enough at 2 m cells).
                let (ce, cn) = ((i as f64 + 0.5) * CELL_M, (j as f64 + 0.5) * CELL_M);
                if (ce - e).hypot(cn - n) > r + 0.5 * CELL_M * std::f64::consts::SQRT_2 {
                    continue;
                }
                if let Some(c) = self.cells.get(&(i, j)) {
                    zs.extend_from_slice(c);
                }
            }
        }
        if zs.len() < self.cfg.min_points {
            return None;
        }
        zs.sort_by(f32::total_cmp);
        // A low percentile: what is left in the cloud above the ground (crowns outside their boxes,
        // tower members) only lifts the upper part.
        Some(zs[((zs.len() as f64 * self.cfg.percentile) as usize).min(zs.len() - 1)] as f64)
    }

    /// Ground height under (e, n) with the chosen source; the stereo source falls back to the home plane.
    pub fn height(&self, source: GroundSource, e: f64, n: f64) -> (f64, GroundSource) {
        match source {
            GroundSource::HomePlane => (self.home_z_m, GroundSource::HomePlane),
            GroundSource::Stereo => match self.stereo_height(e, n) {
                Some(z) => (z, GroundSource::Stereo),
                None => (self.home_z_m, GroundSource::HomePlane),
            },
        }
    }
}
