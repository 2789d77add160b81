//! The ground frame: a gravity-aligned local east-north-up frame anchored on the ground at home, the
//! transform of each frame's rectified-camera points into it, and the ground height under a point.
//!
//! Two ground models (docs/vegetation.md measures both on the simulator):
//! - [`GroundSource::HomePlane`]: the ground is the horizontal plane through home (the take-off point),
//!   whose altitude is the autopilot's `alt − relative_alt` minus the origin's height above the skids.
//!   It is the paper's ground coordinate system (one plane), and wrong by the terrain's relief.
//! - [`GroundSource::Stereo`]: a terrain estimate from the flight's own stereo points outside tree boxes,
//!   accumulated in the frame: the ground under (e, n) is a robust local plane through the lowest layer of
//!   the points within a radius, falling back to the home plane where there are too few. Under a tree
//!   whose foot is out of view, [`GroundModel::ground_under_crown`] (a wider, lowest-layer, level-unless-
//!   surrounded fit: the points near a crown are mostly crown).

use super::VegetationError;
use crate::geo::{self, Geodetic, LocalFrame, MountConfig, UavPose};
use crate::hash::splitmix64;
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
    /// A tree's own foot (its box bottom at the trunk's stereo range), median over its sightings.
    TreeFoot,
    /// A plane through the known ground anchors nearby (tree feet, home).
    Anchors,
}

impl GroundSource {
    /// The two user choices: `home` (the plane through home) and `stereo` (the flight's own stereo ground:
    /// tree feet, anchor planes, stereo ground points, in that order).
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
    /// Height percentile of the neighbourhood's points where the robust fit starts.
    pub percentile: f64,
    /// Points within this height of the starting level enter the first plane fit (m).
    pub start_band_m: f64,
    /// Ground anchors (tree feet, home) within this distance define the anchor plane (m).
    pub anchor_radius_m: f64,
    /// Start the robust fit at the densest height layer (`start_band_m` thick) instead of the percentile:
    /// dense ground points are mostly ground with a symmetric error, so a low percentile starts the fit
    /// below it (the lowest-layer start was made for sparse matches, 41 % of them on structure above).
    pub start_at_mode: bool,
    /// Use the stereo terrain estimate before the anchor plane where it has enough points (dense ground
    /// points make it the better of the two; sparse ones did not).
    pub terrain_first: bool,
    /// The ground under a tree whose foot is out of view ([`GroundModel::ground_under_crown`]): the
    /// points within this radius (m), a fit started at the lowest layer, tilted only where the points
    /// cover at least `crown_min_sectors` of the eight 45° sectors around the tree.
    pub crown_radius_m: f64,
    pub crown_min_sectors: usize,
    /// Fewest points within `crown_radius_m` for that answer (a few points at 100 m+ are no ground:
    /// seed 11's tree 3 had 11, 6 m below the terrain).
    pub crown_min_points: usize,
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            radius_m: 8.0,
            min_points: 12,
            percentile: 0.15,
            start_band_m: 1.0,
            anchor_radius_m: 80.0,
            terrain_first: true,
            start_at_mode: true,
            crown_radius_m: 16.0,
            crown_min_sectors: 5,
            crown_min_points: 100,
        }
    }
}

/// Terrain points (ENU metres) on a 2-m grid for radius queries.
#[derive(Debug, Clone)]
pub struct GroundModel {
    cells: std::collections::HashMap<(i64, i64), Cell>,
    /// Ground altitude of the home plane in the frame (z of the ground at home; normally 0).
    pub home_z_m: f64,
    pub cfg: GroundConfig,
    n: usize,
    /// Known ground points: home and one per tree (its median foot), by key.
    anchors: std::collections::BTreeMap<u64, [f64; 3]>,
    /// Points kept per cell ([`CELL_CAP`]; unbounded for [`Self::new_local`]).
    cell_cap: usize,
}

/// One grid cell's points: a uniform sample (reservoir) of at most [`CELL_CAP`] of the `seen` points
/// that fell into it.
#[derive(Debug, Default, Clone)]
struct Cell {
    pts: Vec<[f32; 3]>,
    seen: u64,
}

/// Points kept per cell.
pub const CELL_CAP: usize = 400;

/// Anchor key of home; trees use their id + 1.
pub const HOME_ANCHOR: u64 = 0;

const CELL_M: f64 = 2.0;

/// First and last cell index (along one axis) of the cells a disc of radius `r_m` around `c_m` touches.
fn cell_span(c_m: f64, r_m: f64) -> (i64, i64) {
    (
        ((c_m - r_m) / CELL_M).floor() as i64,
        ((c_m + r_m) / CELL_M).floor() as i64,
    )
}

impl GroundModel {
    pub fn new(home_z_m: f64, cfg: GroundConfig) -> Self {
        let mut anchors = std::collections::BTreeMap::new();
        anchors.insert(HOME_ANCHOR, [0.0, 0.0, home_z_m]);
        Self {
            cells: Default::default(),
            home_z_m,
            cfg,
            n: 0,
            anchors,
            cell_cap: CELL_CAP,
        }
    }

    /// A model of one frame's patch (a span's ground patch, a tree's foot), for a local fit and then
    /// dropped: every point is kept. Capped, its cells' samples decided the fit on the tower test's
    /// noisy foot (a tree 4.7 or 5.7 m tall by which points a cell kept).
    pub fn new_local(home_z_m: f64, cfg: GroundConfig) -> Self {
        Self {
            cell_cap: usize::MAX,
            ..Self::new(home_z_m, cfg)
        }
    }

    /// Set (or move) a ground anchor: a point known to be on the ground (ENU metres).
    pub fn set_anchor(&mut self, key: u64, p: &Point3<f64>) {
        if p.iter().all(|v| v.is_finite()) {
            self.anchors.insert(key, [p.x, p.y, p.z]);
        }
    }

    pub fn anchors(&self) -> impl Iterator<Item = &[f64; 3]> {
        self.anchors.values()
    }

    /// Ground under (e, n) from the anchors within `anchor_radius_m`: a plane weighted by 1/(d² + 10²)
    /// through at least three anchors that span an area, else their weighted mean; `None` without any.
    pub fn anchor_height(&self, e: f64, n: f64) -> Option<f64> {
        let near: Vec<([f64; 3], f64)> = self
            .anchors
            .values()
            .map(|a| (*a, (a[0] - e).hypot(a[1] - n)))
            .filter(|(_, d)| *d <= self.cfg.anchor_radius_m)
            .collect();
        if near.is_empty() {
            return None;
        }
        let w = |d: f64| 1.0 / (d * d + 100.0);
        if near.len() >= 3 {
            let pts: Vec<([f64; 3], f64)> = near
                .iter()
                .map(|(a, d)| ([a[0] - e, a[1] - n, a[2]], w(*d)))
                .collect();
            if let Some(p) = fit_plane_weighted(&pts) {
                return Some(p[0]);
            }
        }
        let sw: f64 = near.iter().map(|(_, d)| w(*d)).sum();
        Some(near.iter().map(|(a, d)| a[2] * w(*d)).sum::<f64>() / sw)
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
        // Points per cell are capped so that a long hover over one spot cannot grow memory without bound,
        // by reservoir sampling: a cell keeps a uniform sample of all the frames that saw it, not the
        // first frame's points (one frame at 50 m can fill a 2 m cell).
        cell.seen += 1;
        let q = [p.x as f32, p.y as f32, p.z as f32];
        if cell.pts.len() < self.cell_cap {
            cell.pts.push(q);
            self.n += 1;
        } else {
            // Deterministic (a re-run gives the same model): a hash of the cell and its count.
            let h = splitmix64(
                (key.0 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ (key.1 as u64).rotate_left(32)
                    ^ cell.seen,
            );
            let j = (h % cell.seen) as usize;
            if j < self.cell_cap {
                cell.pts[j] = q;
            }
        }
    }

    /// Whether the cells within `r_m` of (e, n) have each seen at least `per_cell` points (cells never
    /// seen count as 0): the ground there is known well enough that another patch adds little.
    pub fn well_seen(&self, e: f64, n: f64, r_m: f64, per_cell: u64) -> bool {
        let ((i0, i1), (j0, j1)) = (cell_span(e, r_m), cell_span(n, r_m));
        (i0..=i1)
            .all(|i| (j0..=j1).all(|j| self.cells.get(&(i, j)).is_some_and(|c| c.seen >= per_cell)))
    }

    /// Every stored ground point (ENU metres), for diagnostics.
    pub fn points(&self) -> impl Iterator<Item = &[f32; 3]> {
        self.cells.values().flat_map(|c| c.pts.iter())
    }

    /// Stereo terrain height under (e, n), or `None` where too few ground points are known.
    ///
    /// A robust local plane: start at a low height percentile of the points within the radius (what is
    /// left above the ground — crowns outside their boxes, tower members, wires — only lifts the upper
    /// part), fit a plane to the points within `start_band_m` of it, then refit twice on the points within
    /// 2.5 robust σ of the plane. A plane, not a level: on a slope a level's percentile is biased by the
    /// slope times the radius.
    pub fn stereo_height(&self, e: f64, n: f64) -> Option<f64> {
        self.stereo_plane(e, n).map(|p| p.at(e, n))
    }

    /// The robust local ground plane of [`Self::stereo_height`] around (e, n), to evaluate nearby.
    pub fn stereo_plane(&self, e: f64, n: f64) -> Option<LocalPlane> {
        let pts = self.local_points(e, n, self.cfg.radius_m);
        if pts.len() < self.cfg.min_points {
            return None;
        }
        Some(LocalPlane {
            origin_en: [e, n],
            coef: self.robust_plane(&pts, self.cfg.start_at_mode, true),
        })
    }

    /// The ground under a tree whose foot is out of view (its box cut at the image bottom), from the
    /// terrain estimate around it. Not [`Self::stereo_height`]: the points within its 8 m left after
    /// the crown's mask are mostly crown (SGBM's bleed and metres of range error at 60–100 m smear the
    /// crown's disparities past the mask), and they lie on one side of the tree, so the densest layer
    /// was the crown and the plane's tilt, extrapolated to the trunk, added metres (seed 11's trees 1
    /// and 2: +4.0 / +3.0 m). Here: the points within `crown_radius_m`, the fit started at the lowest
    /// layer (`percentile`; crowns only lie above the ground), and a level instead of a plane unless
    /// the points surround the tree (`crown_min_sectors` of 8 sectors). `None` with fewer than
    /// `crown_min_points`.
    pub fn ground_under_crown(&self, e: f64, n: f64) -> Option<f64> {
        let pts = self.local_points(e, n, self.cfg.crown_radius_m);
        if pts.len() < self.cfg.crown_min_points.max(self.cfg.min_points) {
            return None;
        }
        let mut sectors = [false; 8];
        for q in &pts {
            let a = q[1].atan2(q[0]) + std::f64::consts::PI;
            sectors[((a / std::f64::consts::FRAC_PI_4) as usize).min(7)] = true;
        }
        let tilt = sectors.iter().filter(|s| **s).count() >= self.cfg.crown_min_sectors;
        Some(self.robust_plane(&pts, false, tilt)[0])
    }

    /// The points within `r` (horizontally) of (e, n), relative to it: [e − e0, n − n0, z].
    fn local_points(&self, e: f64, n: f64, r: f64) -> Vec<[f64; 3]> {
        let ((i0, i1), (j0, j1)) = (cell_span(e, r), cell_span(n, r));
        let mut pts: Vec<[f64; 3]> = Vec::new();
        for i in i0..=i1 {
            for j in j0..=j1 {
                if let Some(c) = self.cells.get(&(i, j)) {
                    pts.extend(
                        c.pts
                            .iter()
                            .map(|q| [q[0] as f64 - e, q[1] as f64 - n, q[2] as f64])
                            .filter(|q| q[0].hypot(q[1]) <= r),
                    );
                }
            }
        }
        pts
    }

    /// Robust plane [c0, c1, c2] through local points (c0 = the height at the local origin): start at the
    /// densest layer (`start_at_mode`) or the `percentile` height, fit to the points within
    /// `start_band_m` of it, refit twice on the points within 2.5 robust σ. Without `tilt`, a level (the
    /// inliers' median) instead of a plane.
    fn robust_plane(&self, pts: &[[f64; 3]], start_at_mode: bool, tilt: bool) -> [f64; 3] {
        let mut zs: Vec<f64> = pts.iter().map(|q| q[2]).collect();
        zs.sort_by(f64::total_cmp);
        let z0 = if start_at_mode {
            densest_level(&zs, self.cfg.start_band_m)
        } else {
            zs[((zs.len() as f64 * self.cfg.percentile) as usize).min(zs.len() - 1)]
        };
        let mut inl: Vec<bool> = pts
            .iter()
            .map(|q| (q[2] - z0).abs() <= self.cfg.start_band_m)
            .collect();
        let mut plane = [z0, 0.0, 0.0];
        for _ in 0..3 {
            let sel: Vec<&[f64; 3]> = pts
                .iter()
                .zip(&inl)
                .filter(|(_, k)| **k)
                .map(|(q, _)| q)
                .collect();
            if sel.len() < 6 {
                break;
            }
            let level = || {
                let mut z: Vec<f64> = sel.iter().map(|q| q[2]).collect();
                z.sort_by(f64::total_cmp);
                [z[z.len() / 2], 0.0, 0.0]
            };
            plane = if tilt {
                fit_plane(&sel).unwrap_or_else(level)
            } else {
                level()
            };
            let res: Vec<f64> = pts
                .iter()
                .map(|q| q[2] - (plane[0] + plane[1] * q[0] + plane[2] * q[1]))
                .collect();
            let mut a: Vec<f64> = res
                .iter()
                .zip(&inl)
                .filter(|(_, k)| **k)
                .map(|(r, _)| r.abs())
                .collect();
            a.sort_by(f64::total_cmp);
            let sigma = (1.4826 * a[a.len() / 2]).max(0.1);
            inl = res.iter().map(|r| r.abs() <= 2.5 * sigma).collect();
        }
        plane
    }

    /// Remove the points within `radius_m` (horizontally) of (e, n): under a tree's crown the camera sees
    /// the crown, not the ground, and dense disparities there (and SGBM's bleed around the silhouette)
    /// are crown points that a patch collected before the tree was known.
    pub fn remove_within(&mut self, e: f64, n: f64, radius_m: f64) {
        let ((i0, i1), (j0, j1)) = (cell_span(e, radius_m), cell_span(n, radius_m));
        for i in i0..=i1 {
            for j in j0..=j1 {
                if let Some(c) = self.cells.get_mut(&(i, j)) {
                    let before = c.pts.len();
                    c.pts
                        .retain(|q| (q[0] as f64 - e).hypot(q[1] as f64 - n) > radius_m);
                    let removed = before - c.pts.len();
                    self.n -= removed;
                    c.seen = c.seen.saturating_sub(removed as u64);
                }
            }
        }
    }

    /// The ground points within `radius_m` (horizontally) of (e, n), ENU metres.
    pub fn points_within(&self, e: f64, n: f64, radius_m: f64) -> Vec<[f64; 3]> {
        let ((i0, i1), (j0, j1)) = (cell_span(e, radius_m), cell_span(n, radius_m));
        let mut out = Vec::new();
        for i in i0..=i1 {
            for j in j0..=j1 {
                if let Some(c) = self.cells.get(&(i, j)) {
                    out.extend(
                        c.pts
                            .iter()
                            .filter(|q| (q[0] as f64 - e).hypot(q[1] as f64 - n) <= radius_m)
                            .map(|q| [q[0] as f64, q[1] as f64, q[2] as f64]),
                    );
                }
            }
        }
        out
    }

    /// How many ground points lie within `radius_m` (horizontally) of (e, n).
    pub fn count_within(&self, e: f64, n: f64, radius_m: f64) -> usize {
        let ((i0, i1), (j0, j1)) = (cell_span(e, radius_m), cell_span(n, radius_m));
        let mut k = 0;
        for i in i0..=i1 {
            for j in j0..=j1 {
                if let Some(c) = self.cells.get(&(i, j)) {
                    k += c
                        .pts
                        .iter()
                        .filter(|q| (q[0] as f64 - e).hypot(q[1] as f64 - n) <= radius_m)
                        .count();
                }
            }
        }
        k
    }

    /// Ground height under (e, n) with the chosen source. `Stereo` (and the per-tree sources, which only
    /// a tree's own foot can answer) use the anchor plane where there are anchors besides home, then the
    /// stereo ground points, then the home plane.
    pub fn height(&self, source: GroundSource, e: f64, n: f64) -> (f64, GroundSource) {
        match source {
            GroundSource::HomePlane => (self.home_z_m, GroundSource::HomePlane),
            _ => {
                if self.cfg.terrain_first {
                    if let Some(z) = self.stereo_height(e, n) {
                        return (z, GroundSource::Stereo);
                    }
                }
                if self.anchors.len() > 1 {
                    if let Some(z) = self.anchor_height(e, n) {
                        return (z, GroundSource::Anchors);
                    }
                }
                match self.stereo_height(e, n) {
                    Some(z) => (z, GroundSource::Stereo),
                    None => (self.home_z_m, GroundSource::HomePlane),
                }
            }
        }
    }
}

/// The centre of the most populated height window `band_m` wide (`zs` sorted ascending, not empty);
/// ties go to the lowest window (ground is below what stands on it).
fn densest_level(zs: &[f64], band_m: f64) -> f64 {
    let (mut best, mut best_n, mut j) = (zs[0], 0usize, 0usize);
    for i in 0..zs.len() {
        while zs[j] < zs[i] - band_m {
            j += 1;
        }
        // Window (zs[i] − band, zs[i]]: points j..=i.
        if i + 1 - j > best_n {
            best_n = i + 1 - j;
            best = 0.5 * (zs[j] + zs[i]);
        }
    }
    best
}

/// A ground plane z = c0 + c1 (e − e0) + c2 (n − n0) fitted around (e0, n0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalPlane {
    pub origin_en: [f64; 2],
    pub coef: [f64; 3],
}

impl LocalPlane {
    pub fn at(&self, e: f64, n: f64) -> f64 {
        let [c0, c1, c2] = self.coef;
        c0 + c1 * (e - self.origin_en[0]) + c2 * (n - self.origin_en[1])
    }
}

/// Weighted least-squares plane z = c0 + c1 e + c2 n (weights per point); `None` when degenerate.
fn fit_plane_weighted(pts: &[([f64; 3], f64)]) -> Option<[f64; 3]> {
    let mut ata = Matrix3::<f64>::zeros();
    let mut atb = Vector3::<f64>::zeros();
    let mut sw = 0.0;
    for (q, w) in pts {
        let row = Vector3::new(1.0, q[0], q[1]);
        ata += row * row.transpose() * *w;
        atb += row * q[2] * *w;
        sw += w;
    }
    let (me, mn) = (ata[(0, 1)] / sw, ata[(0, 2)] / sw);
    let cov = nalgebra::Matrix2::new(
        ata[(1, 1)] / sw - me * me,
        ata[(1, 2)] / sw - me * mn,
        ata[(1, 2)] / sw - me * mn,
        ata[(2, 2)] / sw - mn * mn,
    );
    // Anchors nearly on a line (< 3 m spread across it) would extrapolate a tilt.
    if nalgebra::SymmetricEigen::new(cov).eigenvalues.min() <= 9.0 {
        return None;
    }
    let c = ata.lu().solve(&atb)?;
    Some([c[0], c[1], c[2]])
}

/// Least-squares plane z = c0 + c1 e + c2 n; `None` when the points do not span two directions.
fn fit_plane(pts: &[&[f64; 3]]) -> Option<[f64; 3]> {
    let mut ata = Matrix3::<f64>::zeros();
    let mut atb = Vector3::<f64>::zeros();
    for q in pts {
        let row = Vector3::new(1.0, q[0], q[1]);
        ata += row * row.transpose();
        atb += row * q[2];
    }
    // Degenerate footprints (points along a line, < 1 m spread across it) would extrapolate a tilt.
    let n = pts.len() as f64;
    let (me, mn) = (ata[(0, 1)] / n, ata[(0, 2)] / n);
    let cov = nalgebra::Matrix2::new(
        ata[(1, 1)] / n - me * me,
        ata[(1, 2)] / n - me * mn,
        ata[(1, 2)] / n - me * mn,
        ata[(2, 2)] / n - mn * mn,
    );
    if nalgebra::SymmetricEigen::new(cov).eigenvalues.min() <= 1.0 {
        return None;
    }
    let c = ata.lu().solve(&atb)?;
    Some([c[0], c[1], c[2]])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ground under a span's lowest point from dense points: a sloping terrain (z = 1 + 0.1 e) with
    /// ±0.5 m stereo noise, plus a crown's points 2–6 m above part of it (a tree beside the wire). The
    /// robust plane answers the terrain within 0.15 m at the query point, and points removed under the
    /// crown are gone.
    #[test]
    fn ground_under_span_from_noisy_dense_points() {
        let mut g = GroundModel::new(0.0, GroundConfig::default());
        let mut k = 0u64;
        let mut noise = || {
            k = k
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((k >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        let terrain = |e: f64| 1.0 + 0.1 * e;
        for i in 0..40 {
            for j in 0..40 {
                let (e, n) = (100.0 + i as f64 * 0.4 - 8.0, 50.0 + j as f64 * 0.4 - 8.0);
                g.add(&Point3::new(e, n, terrain(e) + noise()));
            }
        }
        // Crown: 600 points over a 4 m disc beside the query point.
        for i in 0..600 {
            let a = i as f64 * 0.37;
            let r = 2.0 * ((i % 10) as f64 / 10.0);
            let (e, n) = (103.0 + r * a.cos(), 52.0 + r * a.sin());
            g.add(&Point3::new(e, n, terrain(e) + 2.0 + 4.0 * (noise() + 0.5)));
        }
        let z = g.stereo_height(100.0, 50.0).unwrap();
        assert!(
            (z - terrain(100.0)).abs() < 0.15,
            "ground {z} vs {}",
            terrain(100.0)
        );
        let p = g.stereo_plane(100.0, 50.0).unwrap();
        assert!((p.coef[1] - 0.1).abs() < 0.03, "slope {:?}", p.coef);
        let before = g.len();
        g.remove_within(103.0, 52.0, 2.5);
        assert!(g.len() < before - 600);
        assert_eq!(g.count_within(103.0, 52.0, 2.5), 0);
    }

    /// A tree whose foot is out of view, seen from one side at 100 m: the terrain points around it lie
    /// south of it, 7–16 m away (as on seed 11's tree 1), with ±0.5 m noise, and the crown's points
    /// smeared past its mask lie 4–8 m from the trunk, 1.5–3.5 m up, and outnumber the ground there. The plain terrain
    /// query (8 m, densest layer, a tilted plane) is pushed up by them; the ground under the crown is
    /// not.
    #[test]
    fn ground_under_a_crown_is_not_pushed_up_by_crown_points() {
        let mut g = GroundModel::new(0.0, GroundConfig::default());
        let mut k = 7u64;
        let mut noise = || {
            k = k
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((k >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        let (te, tn) = (100.0, 80.0);
        let terrain = |e: f64, n: f64| -2.0 + 0.03 * (e - te) + 0.02 * (n - tn);
        // Ground: the southern half-annulus 7–16 m (angles −160°…−20°); nearer, the crown hides it.
        for i in 0..3000 {
            let a = (-160.0 + 140.0 * (i % 97) as f64 / 97.0).to_radians();
            let r = 7.0 + 9.0 * (i % 89) as f64 / 89.0;
            let (e, n) = (te + r * a.cos(), tn + r * a.sin());
            g.add(&Point3::new(e, n, terrain(e, n) + noise()));
        }
        // Crown points 4–8 m south of the trunk, 1.5–3.5 m above the ground: 600 of them.
        for i in 0..600 {
            let a = (-150.0 + 120.0 * (i % 53) as f64 / 53.0).to_radians();
            let r = 4.0 + 4.0 * (i % 31) as f64 / 31.0;
            let (e, n) = (te + r * a.cos(), tn + r * a.sin());
            g.add(&Point3::new(e, n, terrain(e, n) + 2.5 + 2.0 * noise()));
        }
        let truth = terrain(te, tn);
        let plain = g.stereo_height(te, tn).unwrap();
        let under = g.ground_under_crown(te, tn).unwrap();
        assert!(plain - truth > 1.0, "the plain query {plain} vs {truth}");
        assert!(
            (under - truth).abs() < 0.4,
            "under the crown {under} vs {truth}"
        );
        // Surrounded by ground on a steeper slope, it fits the tilt.
        let mut g = GroundModel::new(0.0, GroundConfig::default());
        let steep = |e: f64, n: f64| 5.0 + 0.15 * (e - te) - 0.1 * (n - tn);
        for i in 0..3000 {
            let a = (360.0 * (i % 97) as f64 / 97.0).to_radians();
            let r = 4.0 + 12.0 * (i % 89) as f64 / 89.0;
            let (e, n) = (te + r * a.cos(), tn + r * a.sin());
            g.add(&Point3::new(e, n, steep(e, n) + noise()));
        }
        let under = g.ground_under_crown(te, tn).unwrap();
        assert!((under - steep(te, tn)).abs() < 0.2, "{under}");
        assert_eq!(
            GroundModel::new(0.0, GroundConfig::default()).ground_under_crown(te, tn),
            None
        );
    }

    #[test]
    fn densest_level_finds_the_ground_layer() {
        // 60 points at 0 ± 0.3, 30 spread over 2..8 m (structure), 5 outliers far below.
        let mut zs: Vec<f64> = (0..60).map(|i| (i as f64 / 60.0 - 0.5) * 0.6).collect();
        zs.extend((0..30).map(|i| 2.0 + i as f64 * 0.2));
        zs.extend((0..5).map(|i| -6.0 - i as f64));
        zs.sort_by(f64::total_cmp);
        let z0 = densest_level(&zs, 1.0);
        assert!(z0.abs() < 0.3, "start level {z0}");
    }

    /// A cell seen by two frames keeps points of both (a uniform sample), not the first frame's only:
    /// 1000 points at z = 0, then 1000 at z = 1 in one 2 m cell leave a sample of the cap's size whose
    /// mean is ≈ 0.5, and a second model fed the same points holds the same sample.
    #[test]
    fn full_cells_keep_a_sample_of_every_frame() {
        let feed = || {
            let mut g = GroundModel::new(0.0, GroundConfig::default());
            for k in 0..2000 {
                let z = if k < 1000 { 0.0 } else { 1.0 };
                let (e, n) = (0.1 + (k % 37) as f64 * 0.05, 0.1 + (k % 29) as f64 * 0.06);
                g.add(&Point3::new(e, n, z));
            }
            g
        };
        let g = feed();
        assert_eq!(g.len(), CELL_CAP);
        let zs: Vec<f32> = g.points().map(|q| q[2]).collect();
        let mean = zs.iter().sum::<f32>() / zs.len() as f32;
        assert!((mean - 0.5).abs() < 0.1, "mean {mean}");
        let again: Vec<f32> = feed().points().map(|q| q[2]).collect();
        assert_eq!(zs, again);
    }
}
