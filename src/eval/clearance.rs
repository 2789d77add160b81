//! `linescout eval clearance`: the vegetation stage on a recorded simulator flight, scored against the
//! simulator's truth — tree heights, conductor lowest-point heights, clearances, violations.
//!
//! The stage runs as in flight: rectified pairs, poses interpolated from the flight's own tlog, the ground
//! frame anchored at home from telemetry (`alt − relative_alt` minus the origin's height above the ground
//! when landed). Tree boxes: `truth` = oracle boxes, the projections through the rig of the scene's tree
//! solids (crown primitives + trunk foot) at each frame's true camera pose — an oracle for the detector, so
//! that heights and clearances are measured alone, and labelled as such in every output; `cnn` = the
//! trained detector (branch `trees`, not merged yet: refused with a message).

use super::recording::{geodetic, num, Recording};
use super::{read_json, EvalError};
use crate::geo::{self, UavPose};
use crate::sim::geom::Shape;
use crate::sim::scene::{SceneConfig, World};
use crate::stereo::StereoRig;
use crate::telemetry::{tlog, Store, StoreConfig};
use crate::vegetation::{
    ClearanceSeverity, ClearanceTable, FeatureRegion, FrameInput, GroundFrame, GroundSource,
    PixelBounds, SpanCurve, TreeBox, TreeBoxSource, TreeSighting, VegetationConfig,
    VegetationError, VegetationStage,
};
use nalgebra::{Matrix3, Point2, Point3, Vector3};
use opencv::core::Mat;
use opencv::imgcodecs;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TreeBoxMode {
    Truth,
    Cnn,
}

impl TreeBoxMode {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "truth" => Some(Self::Truth),
            "cnn" => Some(Self::Cnn),
            _ => None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct ClearanceOptions {
    pub tree_boxes: TreeBoxMode,
    pub ground: GroundSource,
    pub table: ClearanceTable,
    /// Use the scene's own required clearance (truth `spans[].clearance.required_m`) as MVCD + margin, so
    /// violations mean the same thing on both sides.
    pub margin_from_truth: bool,
    /// The scene file, when the manifest's path does not resolve from the working directory.
    pub scene: Option<PathBuf>,
    /// Height of the UAV origin above the ground when landed (the sim's is 0.3 m).
    pub home_agl_m: f64,
    pub max_range_m: f64,
    /// Where tree/ground features are detected (regions = padded boxes and ground patches).
    pub features: FeatureRegion,
    /// Process every `stride`-th frame only, and at most `max_frames` (quick runs and benchmarks).
    pub stride: usize,
    pub max_frames: Option<usize>,
    /// With `--tree-boxes cnn`: the model (default `crate::trees::DEFAULT_MODEL`) and the ONNX runtime
    /// library (default as `crate::trees::ort_lib_path`).
    pub tree_model: Option<PathBuf>,
    pub ort_lib: Option<PathBuf>,
    /// Drop tree boxes on the towers of the recording's `line.toml` (the product's default).
    pub tower_exclusion: bool,
    /// Override of [`VegetationConfig::min_sightings_alarm`].
    pub min_sightings_alarm: Option<usize>,
    /// Feed the stage the recording's true poses instead of the tlog's (a diagnostic: what the
    /// telemetry's noise and timing add to the geometry).
    pub true_poses: bool,
    /// [`VegetationConfig::ground_plane_refine`] (on by default; off for comparison).
    pub plane_refine: bool,
    /// [`VegetationConfig::ground_plane_shape`] (on by default; off: the tiles' slopes are fitted).
    pub plane_shape: bool,
    /// [`TreeConfig::top_depth_fit`](crate::vegetation::trees::TreeConfig::top_depth_fit) (on by
    /// default; off: the top rows' median SGBM disparity).
    pub top_fit: bool,
    /// [`TreeConfig::min_box_height_m`](crate::vegetation::trees::TreeConfig::min_box_height_m)
    /// (2 m by default; 0: off).
    pub min_box_height_m: f64,
    /// [`TreeConfig::dense_top`](crate::vegetation::trees::TreeConfig::dense_top) (on by default since session 15).
    pub dense_top: bool,
    /// [`TreeConfig::dense_top_bleed_px`](crate::vegetation::trees::TreeConfig::dense_top_bleed_px).
    pub dense_top_bleed_px: f64,
    /// [`TreeConfig::dense_top_wire_px`](crate::vegetation::trees::TreeConfig::dense_top_wire_px).
    pub dense_top_wire_px: f64,
    /// [`TreeConfig::dense_top_verify`](crate::vegetation::trees::TreeConfig::dense_top_verify).
    pub dense_top_verify: bool,
    /// [`TreeConfig::dense_top_pad`](crate::vegetation::trees::TreeConfig::dense_top_pad).
    pub dense_top_pad: f64,
    /// [`TreeConfig::dense_crown_points`](crate::vegetation::trees::TreeConfig::dense_crown_points).
    pub dense_crown_points: bool,
    /// [`VegetationConfig::clearance_quantile`] (0.02 by default).
    pub clearance_quantile: f64,
    /// [`VegetationConfig::lines_second_k_sigma`] (3 σ by default; `None`: one detector run).
    pub second_line_k_sigma: Option<f64>,
}

impl Default for ClearanceOptions {
    fn default() -> Self {
        Self {
            tree_boxes: TreeBoxMode::Truth,
            ground: GroundSource::Stereo,
            table: ClearanceTable::default_fac003(),
            margin_from_truth: true,
            scene: None,
            home_agl_m: 0.3,
            max_range_m: 120.0,
            features: FeatureRegion::Regions,
            stride: 1,
            max_frames: None,
            tree_model: None,
            ort_lib: None,
            tower_exclusion: true,
            min_sightings_alarm: None,
            true_poses: false,
            plane_refine: true,
            plane_shape: true,
            top_fit: true,
            min_box_height_m: crate::vegetation::trees::TreeConfig::default().min_box_height_m,
            dense_top: crate::vegetation::trees::TreeConfig::default().dense_top,
            dense_top_bleed_px: crate::vegetation::trees::TreeConfig::default().dense_top_bleed_px,
            dense_top_wire_px: crate::vegetation::trees::TreeConfig::default().dense_top_wire_px,
            dense_top_verify: crate::vegetation::trees::TreeConfig::default().dense_top_verify,
            dense_top_pad: crate::vegetation::trees::TreeConfig::default().dense_top_pad,
            dense_crown_points: crate::vegetation::trees::TreeConfig::default().dense_crown_points,
            clearance_quantile: crate::vegetation::CLEARANCE_QUANTILE,
            second_line_k_sigma: crate::vegetation::SECOND_LINE_K_SIGMA,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct TreeScore {
    pub truth_id: usize,
    pub estimate: Option<usize>,
    pub sightings: usize,
    pub height_true_m: f64,
    pub height_m: Option<f64>,
    pub height_err_m: Option<f64>,
    /// With the home-plane ground instead.
    pub height_home_plane_err_m: Option<f64>,
    pub top_z_err_m: Option<f64>,
    pub ground_err_m: Option<f64>,
    pub distance_m: Option<f64>,
    /// The tree's true least distance to any conductor of the line (`ground_truth.json` trees'
    /// `min_distance_to_conductor_m`; absent in recordings older than it) and the measured one's error.
    pub distance_true_m: Option<f64>,
    pub distance_err_m: Option<f64>,
    /// How far the conductor point the measured clearance was taken to lies from the true closest one
    /// (metres; a large value: measured against another conductor, or the right one seen elsewhere).
    pub closest_conductor_offset_m: Option<f64>,
    pub severity: Option<ClearanceSeverity>,
    /// The stage's [`crate::vegetation::Clearance::tree_side_observed`] for this tree.
    pub tree_side_observed: Option<bool>,
    /// The stage's [`crate::vegetation::Clearance::unseen_phase`] for this tree: predicted distance and
    /// offset of the phase.
    pub unseen_phase_m: Option<f64>,
    pub unseen_phase_offset_m: Option<f64>,
    pub violating_true: bool,
    /// Diagnostics of a measured tree (session 6). Frames it was measured in, the median distance from
    /// the camera to its true top then, and how many of those sightings had the box cut at the image
    /// bottom (foot out of view) or measured a foot.
    pub frames: Vec<u64>,
    pub range_m: Option<f64>,
    pub cut_bottom: usize,
    pub feet: usize,
    pub ground_source: Option<GroundSource>,
    /// The top's error split along its viewing ray (medians over sightings): the part from its range
    /// (the estimated top against the true top's foot point on the same ray) and the part from the
    /// ray itself (the pixel row: the true top not seen, or the highest feature below it), also in
    /// pixels. `top_z_err_m` ≈ their sum.
    pub top_from_range_m: Option<f64>,
    pub top_from_row_m: Option<f64>,
    pub top_row_err_px: Option<f64>,
    /// The terrain estimate's points within 8 m of the true trunk: how many, their median height above
    /// the true terrain and the share more than 1 m above it (crown points taken for ground).
    pub ground_points_near: usize,
    pub ground_points_near_median_above_m: Option<f64>,
    pub ground_points_near_above_1m: Option<f64>,
    /// Processed frames with this tree in an oracle box (in view, within the working range), and what
    /// became of the boxes labelled with it (oracle boxes only; a CNN box carries no label):
    /// outcome → count ("measured", "cut by the image border", "too few matches", "not green", …).
    pub frames_in_view: usize,
    pub box_outcomes: BTreeMap<String, usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ConductorScore {
    pub span: usize,
    pub phase: usize,
    pub track: usize,
    pub points: usize,
    pub frames: usize,
    pub lowest_observed: bool,
    /// The fit's 1-σ of the lowest point's position along the span (m; `None` without sag).
    pub lowest_sigma_m: Option<f64>,
    /// Sibling phases' tracks that placed the lowest point (`SpanCurve::lowest_from_tracks`).
    pub lowest_from_tracks: Vec<usize>,
    pub height_true_m: f64,
    pub height_m: f64,
    pub height_err_m: f64,
    pub height_home_plane_err_m: f64,
    pub lowest_alt_err_m: f64,
    /// Where the ground under the estimated lowest point came from, and its error against the true
    /// terrain there (the ground model's part of `height_err_m`).
    pub ground_source: GroundSource,
    pub ground_err_m: f64,
    /// Horizontal distance from the estimated to the true lowest point (a sagging wire is flat near its
    /// vertex, so this is metres while the altitude is centimetres; over sloping terrain it costs height).
    pub lowest_offset_m: f64,
    /// That offset split along the fitted span (signed, + in the curve's `dir_en`) and across it.
    pub lowest_offset_along_m: f64,
    pub lowest_offset_across_m: f64,
    /// The true terrain's height difference between the estimated and the true lowest points' positions.
    pub terrain_step_m: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SpanClearanceScore {
    pub span: usize,
    pub tree: usize,
    pub min_distance_true_m: f64,
    pub distance_m: Option<f64>,
    pub err_m: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ClearanceEval {
    pub tree_boxes: String,
    pub tree_boxes_oracle: bool,
    pub ground: GroundSource,
    /// `telemetry` (the tlog, as in flight) or `true` (`--true-poses`).
    pub poses: String,
    /// Whether the dense ground's disparities were plane-refined (`ClearanceOptions::plane_refine`).
    pub ground_plane_refine: bool,
    /// Whether the refined tiles' slopes came from the ground's orientation (`plane_shape`).
    pub ground_plane_shape: bool,
    /// Whether the tree tops' disparities were fitted to the images (`top_fit`).
    pub tree_top_fit: bool,
    /// The smallest height (m) a tree box spans at its crown's range (`min_box_height_m`; 0: off).
    pub tree_min_box_height_m: f64,
    /// Whether the tops could rise to the crown's dense silhouette (`dense_top`).
    pub tree_dense_top: bool,
    /// Rows the dense top is moved down by (`dense_top_bleed_px`).
    pub tree_dense_top_bleed_px: f64,
    /// Pixels around detected wires the dense top ignores (`dense_top_wire_px`).
    pub tree_dense_top_wire_px: f64,
    /// Whether the rows the dense top adds were checked against the images (`dense_top_verify`).
    pub tree_dense_top_verify: bool,
    /// How far above its box (share of the box height) a tree's dense top may lie (`dense_top_pad`).
    pub tree_dense_top_pad: f64,
    /// The quantile of the crown points' distances taken as a tree's clearance (`clearance_quantile`).
    pub clearance_quantile: f64,
    pub second_line_k_sigma: Option<f64>,
    pub frames: usize,
    pub frames_without_pose: usize,
    /// Trees measured (matched to a true tree).
    pub trees: usize,
    pub trees_true: usize,
    pub tree_height_rmse_m: f64,
    pub tree_height_rmse_home_plane_m: f64,
    pub tree_top_z_rmse_m: f64,
    pub ground_rmse_m: f64,
    /// Lowest points inside the observed stretch, matched to a true conductor.
    pub conductors: usize,
    pub conductor_tracks: usize,
    pub conductor_height_rmse_m: f64,
    pub conductor_height_rmse_home_plane_m: f64,
    /// Altitude error of the observed lowest points (independent of the ground model).
    pub conductor_lowest_alt_rmse_m: f64,
    pub clearance_rmse_m: f64,
    /// Every measured tree's distance to the nearest conductor against the truth (trees within 15 m of
    /// a conductor, where the clearance decides something; NaN for recordings without per-tree truth).
    pub tree_distance_rmse_m: f64,
    /// Measured trees (within 15 m of a conductor) whose clearance was taken to the far side's conductors
    /// only (`tree_side_observed` false), and of the measured trees whose distance is more than 1 m too
    /// large (against another phase than the nearest), how many were so flagged: the flag's recall.
    pub clearances_far_side_only: usize,
    /// Measured trees (within 15 m of a conductor) with an unseen phase predicted nearer
    /// ([`crate::vegetation::Clearance::unseen_phase`]); `distance_overestimated_flagged` counts either
    /// flag. `unseen_phase_rmse_m`: those predictions against the true distance.
    pub clearances_unseen_phase: usize,
    pub unseen_phase_rmse_m: f64,
    /// `tree_distance_rmse_m` with each distance the smaller of the measured one and the unseen phase's
    /// prediction (what the crew is told to expect at worst).
    pub tree_distance_rmse_nearest_m: f64,
    pub distance_overestimated: usize,
    pub distance_overestimated_flagged: usize,
    pub violations_true: usize,
    pub violations_found: usize,
    pub violations_missed: usize,
    /// Of the missed: measured inside the required clearance, but in fewer sightings than an alarm
    /// needs (shown as warnings).
    pub violations_unconfirmed: usize,
    /// Alarms the stage raised over the flight (what the crew hears): violation alarms, and warnings
    /// (clearances worsening to the warning band, possible violations seen too few times).
    pub alarms_critical: usize,
    pub alarms_warning: usize,
    pub false_alarms: usize,
    pub mvcd_m: f64,
    pub required_m: f64,
    pub ms_per_frame: f64,
    pub ms_conductors_per_frame: f64,
    pub ms_features_per_frame: f64,
    pub ms_rest_per_frame: f64,
    pub features: FeatureRegion,
    /// The stereo ground points against the true terrain under them.
    pub ground_points: GroundPointsScore,
    pub per_tree: Vec<TreeScore>,
    pub per_conductor: Vec<ConductorScore>,
    pub per_span: Vec<SpanClearanceScore>,
    /// Violating trees that were ever inside the working range in a processed frame's view (an oracle
    /// box): the violations this flight could find at all; and those of them missed.
    pub violations_true_in_view: usize,
    pub violations_missed_in_view: usize,
    /// Tree estimates that match no true tree (what a false alarm was raised on, if any).
    pub unmatched_trees: Vec<UnmatchedTree>,
    /// True trees in an oracle box in at least one processed frame, and how many of them were measured.
    pub trees_in_view: usize,
    pub trees_in_view_measured: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct UnmatchedTree {
    pub estimate: usize,
    pub top_enu: [f64; 3],
    pub height_m: f64,
    pub sightings: usize,
    pub distance_m: Option<f64>,
    pub severity: Option<ClearanceSeverity>,
    /// Horizontal distance from the top to the nearest true tree and the nearest tower (m).
    pub nearest_tree_m: f64,
    pub nearest_tower_m: f64,
}

/// Height of the stereo ground points above the true terrain (diagnostic of the terrain estimate).
#[derive(Debug, Clone, Default, Serialize)]
pub struct GroundPointsScore {
    pub points: usize,
    pub median_above_m: f64,
    pub p15_above_m: f64,
    /// Shares within ±0.5 m of the terrain, more than 2 m above it, more than 2 m below it.
    pub share_on_ground: f64,
    pub share_above_2m: f64,
    pub share_below_2m: f64,
}

/// The simulator's true terrain height (ground frame z) under a ground-frame point.
fn true_terrain_z(gframe: &GroundFrame, world: &World, p: &Point3<f64>) -> f64 {
    let g = gframe.geodetic_from_enu(p);
    let w = world.frame.enu_from_geodetic(&crate::sim::geo::Geodetic {
        lat_deg: g.lat_deg,
        lon_deg: g.lon_deg,
        alt_m: g.alt_m,
    });
    let tz = world.terrain.height(w.x, w.y);
    let tg = world.frame.geodetic_from_enu(&Vector3::new(w.x, w.y, tz));
    gframe
        .enu_from_geodetic(&geo::Geodetic::new(tg.lat_deg, tg.lon_deg, tg.alt_m))
        .z
}

fn ground_points_score(
    stage: &VegetationStage,
    gframe: &GroundFrame,
    world: &World,
) -> GroundPointsScore {
    let mut d: Vec<f64> = stage
        .ground_model()
        .points()
        .map(|q| {
            let p = Point3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            p.z - true_terrain_z(gframe, world, &p)
        })
        .filter(|v| v.is_finite())
        .collect();
    if d.is_empty() {
        return GroundPointsScore::default();
    }
    d.sort_by(f64::total_cmp);
    let n = d.len() as f64;
    let share = |f: &dyn Fn(f64) -> bool| d.iter().filter(|v| f(**v)).count() as f64 / n;
    GroundPointsScore {
        points: d.len(),
        median_above_m: d[d.len() / 2],
        p15_above_m: d[(d.len() as f64 * 0.15) as usize],
        share_on_ground: share(&|v| v.abs() <= 0.5),
        share_above_2m: share(&|v| v > 2.0),
        share_below_2m: share(&|v| v < -2.0),
    }
}

/// Surface samples of a tree's solids (world ENU), for its oracle box.
fn tree_samples(world: &World, i: usize) -> Vec<Point3<f64>> {
    let t = &world.trees[i];
    let mut pts = vec![t.base];
    let ring = |c: Point3<f64>, ax: Vector3<f64>, r: f64, out: &mut Vec<Point3<f64>>| {
        let a = if ax.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let e1 = ax.cross(&a).normalize();
        let e2 = ax.cross(&e1);
        for k in 0..32 {
            let th = k as f64 * std::f64::consts::TAU / 32.0;
            out.push(c + r * (th.cos() * e1 + th.sin() * e2));
        }
    };
    for s in &t.crown {
        match *s {
            Shape::Spheroid {
                c,
                axis,
                r_eq,
                r_pol,
            } => {
                for k in 0..=16 {
                    let ph = k as f64 * std::f64::consts::PI / 16.0;
                    ring(
                        c + axis * (r_pol * ph.cos()),
                        axis,
                        r_eq * ph.sin(),
                        &mut pts,
                    );
                }
            }
            Shape::Cone {
                apex,
                height,
                r_base,
            } => {
                pts.push(apex);
                ring(apex - Vector3::z() * height, Vector3::z(), r_base, &mut pts);
            }
            Shape::Cylinder { a, b, r } => {
                let ax = (b - a).normalize();
                ring(a, ax, r, &mut pts);
                ring(b, ax, r, &mut pts);
            }
        }
    }
    pts
}

/// Oracle boxes precomputed per frame index.
struct TruthBoxes {
    per_frame: HashMap<u64, Vec<TreeBox>>,
}

impl TreeBoxSource for TruthBoxes {
    fn boxes(&mut self, index: u64, _: u64, _: &Mat) -> Result<Vec<TreeBox>, VegetationError> {
        Ok(self.per_frame.get(&index).cloned().unwrap_or_default())
    }
    fn label(&self) -> String {
        "truth (oracle: projected scene solids)".into()
    }
    fn is_oracle(&self) -> bool {
        true
    }
}

fn truth_boxes(
    world: &World,
    rig: &StereoRig,
    frame: &serde_json::Value,
    max_range_m: f64,
) -> Vec<TreeBox> {
    let cam = &frame["left_camera"];
    let (Some(c), Some(r)) = (
        cam["position_enu"].as_array(),
        cam["enu_from_camera"].as_array(),
    ) else {
        return Vec::new();
    };
    let c = Vector3::new(
        c.first().and_then(|v| v.as_f64()).unwrap_or(0.0),
        c.get(1).and_then(|v| v.as_f64()).unwrap_or(0.0),
        c.get(2).and_then(|v| v.as_f64()).unwrap_or(0.0),
    );
    let mut m = Matrix3::zeros();
    for i in 0..3 {
        for j in 0..3 {
            m[(i, j)] = r
                .get(i)
                .and_then(|row| row.get(j))
                .and_then(|v| v.as_f64())
                .unwrap_or(0.0);
        }
    }
    let cam_from_enu = m.transpose();
    let (w, h) = (rig.image_width as f64, rig.image_height as f64);
    let mut out = Vec::new();
    for i in 0..world.trees.len() {
        let top = world.tree_top(i);
        if (top.coords - c).norm() > max_range_m {
            continue;
        }
        let mut bounds = PixelBounds::empty();
        let mut ok = true;
        for p in tree_samples(world, i) {
            let pc = cam_from_enu * (p.coords - c);
            if pc.z < 0.5 {
                ok = false;
                break;
            }
            let Some(px) = rig
                .project_left(&Point3::from(pc))
                .and_then(|q| rig.rectify_left_pixel(&Point2::new(q.x, q.y)))
            else {
                ok = false;
                break;
            };
            bounds.add(px.x, px.y);
        }
        if !ok {
            continue;
        }
        let b = bounds.0;
        let area = (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0);
        let cb = [
            b[0].max(0.0),
            b[1].max(0.0),
            b[2].min(w - 1.0),
            b[3].min(h - 1.0),
        ];
        let carea = (cb[2] - cb[0]).max(0.0) * (cb[3] - cb[1]).max(0.0);
        // Mostly inside the image: a CNN sees such trees; slivers at the border are left out.
        if area <= 0.0 || carea < 0.5 * area {
            continue;
        }
        out.push(TreeBox {
            rect_px: cb,
            score: 1.0,
            truth_id: Some(world.trees[i].id),
        });
    }
    out
}

fn median_of(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    v.sort_by(f64::total_cmp);
    (!v.is_empty()).then(|| v[v.len() / 2])
}

/// Fills a measured tree's diagnostics from its sightings: per sighting, the estimated top E seen from
/// the camera C along the ray u = (E − C)/|E − C|; P = C + u ((T − C)·u) is the point of that ray
/// nearest the true top T. E.z − P.z is the top's error from its range, P.z − T.z the ray's (its pixel
/// row; converted to pixels at T's distance with the focal length).
fn tree_diagnostics(s: &mut TreeScore, log: &[TreeSighting], top_true: &Point3<f64>, f_px: f64) {
    s.frames = log.iter().map(|l| l.frame).collect();
    s.cut_bottom = log.iter().filter(|l| l.cut_bottom).count();
    s.feet = log.iter().filter(|l| l.foot_enu.is_some()).count();
    let (mut range, mut from_range, mut from_row, mut row_px) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for l in log {
        let c = Point3::from(l.camera_enu);
        let e = Point3::from(l.top_enu);
        let Some(u) = (e - c).try_normalize(1e-9) else {
            continue;
        };
        let dist = (top_true - c).norm();
        let p = c + u * (top_true - c).dot(&u);
        range.push(dist);
        from_range.push(e.z - p.z);
        from_row.push(p.z - top_true.z);
        row_px.push((p.z - top_true.z) * f_px / dist.max(1e-6));
    }
    s.range_m = median_of(range);
    s.top_from_range_m = median_of(from_range);
    s.top_from_row_m = median_of(from_row);
    s.top_row_err_px = median_of(row_px);
}

fn rmse(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// Run the vegetation stage on a recorded simulator flight and score it.
pub fn evaluate(dir: &Path, opt: &ClearanceOptions) -> Result<ClearanceEval, EvalError> {
    let rec = Recording::open(dir)?;
    let truth = &rec.truth;
    let manifest = read_json(&dir.join("manifest.json"))?;
    let bad = |reason: String| rec.bad(reason);
    let (rig, mount) = (rec.rig.clone(), rec.mount);

    // The scene (tree solids for the oracle boxes, line voltage).
    let scene_path = match &opt.scene {
        Some(p) => p.clone(),
        None => PathBuf::from(manifest["scene_file"].as_str().unwrap_or("")),
    };
    let mut scene_cfg = SceneConfig::load(&scene_path).map_err(|e| EvalError::Flight {
        path: scene_path.clone(),
        reason: format!(
            "cannot load the flight's scene ({e}); run from the repository root or give --scene FILE"
        ),
    })?;
    // The recording's own seed (`sim record --seed` overrides the scene's; it moves the trees' crowns).
    if let Some(seed) = manifest["seed"].as_u64() {
        scene_cfg.seed = seed;
    }
    let world = World::build(scene_cfg);
    let t_trees = truth["trees"]
        .as_array()
        .ok_or_else(|| bad("no trees[]".into()))?;
    if t_trees.len() != world.trees.len()
        || t_trees.iter().enumerate().any(|(i, t)| {
            let top = world.tree_top(i);
            let te = &t["top_enu"];
            (0..3).any(|k| (te[k].as_f64().unwrap_or(f64::NAN) - top[k]).abs() > 0.05)
        })
    {
        return Err(EvalError::Flight {
            path: scene_path,
            reason:
                "its trees differ from the recording's ground_truth.json (scene edited since?); \
                     give the scene the flight was recorded with (--scene)"
                    .into(),
        });
    }

    // Telemetry.
    let (records, _) = tlog::read_tlog(&dir.join("flight.tlog"))?;
    let mut store = Store::new(StoreConfig::default());
    for rec in &records {
        store.ingest(rec.t_us, &rec.frame);
    }
    let frames = truth["frames"]
        .as_array()
        .ok_or_else(|| bad("no frames[]".into()))?;
    let first_t = frames
        .first()
        .and_then(|f| f["t_us"].as_u64())
        .ok_or_else(|| bad("no frames".into()))?;
    let home_pos = store.snapshot(first_t).position.ok_or_else(|| {
        bad("no GLOBAL_POSITION_INT at the first frame: cannot anchor the ground frame".into())
    })?;
    let origin = geo::Geodetic::new(
        home_pos.lat_deg,
        home_pos.lon_deg,
        home_pos.alt_m - home_pos.rel_alt_m - opt.home_agl_m,
    );
    let gframe = GroundFrame::new(origin);

    // Clearance requirement: the table's MVCD; the margin from the scene when asked.
    let voltage = world.cfg.line.voltage_kv;
    let mut table = opt.table.clone();
    let req0 = table
        .requirement(voltage, origin.alt_m)
        .map_err(|e| bad(format!("{e}")))?;
    let t_spans = truth["spans"]
        .as_array()
        .ok_or_else(|| bad("no spans[]".into()))?;
    if opt.margin_from_truth {
        if let Some(r) = t_spans
            .first()
            .and_then(|s| num(&s["clearance"], "required_m"))
        {
            table.utility_margin_m = (r - req0.mvcd_m).max(0.0);
        }
    }
    let mut cfg = VegetationConfig::new(voltage, table);
    cfg.ground_source = opt.ground;
    cfg.ground_plane_refine = opt.plane_refine;
    cfg.ground_plane_shape = opt.plane_shape;
    cfg.trees.top_depth_fit = opt.top_fit;
    cfg.trees.min_box_height_m = opt.min_box_height_m;
    cfg.trees.dense_top = opt.dense_top;
    cfg.trees.dense_top_bleed_px = opt.dense_top_bleed_px;
    cfg.trees.dense_top_wire_px = opt.dense_top_wire_px;
    cfg.trees.dense_top_verify = opt.dense_top_verify;
    cfg.trees.dense_top_pad = opt.dense_top_pad;
    cfg.trees.dense_crown_points = opt.dense_crown_points;
    cfg.clearance_quantile = opt.clearance_quantile;
    cfg.lines_second_k_sigma = opt.second_line_k_sigma;
    cfg.max_range_m = opt.max_range_m;
    cfg.trees.feature_region = opt.features;
    cfg.line_altitude_m = Some(origin.alt_m);
    if let Some(n) = opt.min_sightings_alarm {
        cfg.min_sightings_alarm = n;
    }
    // The recording's line file, as a flight would have it (not the truth): towers for the exclusion.
    let line_file = dir.join("line.toml");
    if opt.tower_exclusion && line_file.is_file() {
        let line =
            crate::report::line::LineFile::load(&line_file).map_err(|e| bad(format!("{e}")))?;
        cfg.towers = crate::pipeline::vegetation::known_towers(&line);
    }

    let mut per_frame = HashMap::new();
    for f in frames {
        let idx = f["index"].as_u64().unwrap_or(0);
        per_frame.insert(idx, truth_boxes(&world, &rig, f, opt.max_range_m));
    }
    // Trees in view (an oracle box) in at least one processed frame: coverage, whatever the box source.
    let mut in_view_frames: BTreeMap<usize, usize> = BTreeMap::new();
    for id in frames
        .iter()
        .step_by(opt.stride.max(1))
        .take(opt.max_frames.unwrap_or(usize::MAX))
        .filter_map(|f| per_frame.get(&f["index"].as_u64().unwrap_or(0)))
        .flatten()
        .filter_map(|b| b.truth_id)
    {
        *in_view_frames.entry(id).or_default() += 1;
    }
    let in_view: BTreeSet<usize> = in_view_frames.keys().copied().collect();
    // The product's own detector, or the oracle (to measure the geometry apart from the detector).
    let boxes: Box<dyn TreeBoxSource> = match opt.tree_boxes {
        TreeBoxMode::Truth => Box::new(TruthBoxes { per_frame }),
        TreeBoxMode::Cnn => {
            let model = opt
                .tree_model
                .clone()
                .unwrap_or_else(|| PathBuf::from(crate::trees::DEFAULT_MODEL));
            let lib = crate::trees::ort_lib_path(opt.ort_lib.as_deref());
            Box::new(
                crate::trees::boxes::CnnTreeBoxes::load(&model, &lib).map_err(|e| {
                    EvalError::Flight {
                        path: model.clone(),
                        reason: format!(
                            "--tree-boxes cnn: the tree detector does not load ({e}); run `make setup` \
                             (installs the ONNX runtime) or give --ort-lib, or use --tree-boxes truth"
                        ),
                    }
                })?,
            )
        }
    };
    let label = boxes.label();
    let oracle = boxes.is_oracle();
    let mut stage = VegetationStage::new(rig.clone(), mount, gframe, cfg, boxes)
        .map_err(|e| bad(format!("{e}")))?;
    let rectifier = rig.rectifier()?;

    let (mut n_frames, mut no_pose, mut ms) = (0usize, 0usize, 0.0);
    let (mut alarms_critical, mut alarms_warning) = (0usize, 0usize);
    let mut ms_parts = [0.0; 3];
    let mut last = None;
    let picked = frames
        .iter()
        .step_by(opt.stride.max(1))
        .take(opt.max_frames.unwrap_or(usize::MAX));
    for f in picked {
        let t_us = f["t_us"]
            .as_u64()
            .ok_or_else(|| bad("frame without t_us".into()))?;
        let idx = f["index"].as_u64().unwrap_or(0);
        let pose = if opt.true_poses {
            rec.true_pose(f).map_err(|e| e.to_string())
        } else {
            store.pose_at_host_us(t_us, 0.0).map_err(|e| e.to_string())
        };
        let pose: UavPose = match pose {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!(frame = idx, "no pose: {e}");
                no_pose += 1;
                continue;
            }
        };
        let read = |k: &str| rec.read_image(f, k, imgcodecs::IMREAD_COLOR);
        let (l, r) = rectifier.rectify_pair(&read("left")?, &read("right")?)?;
        let g = stage
            .ground_from_pose(&pose)
            .map_err(|e| bad(format!("frame {idx}: {e}")))?;
        let out = stage
            .process(&FrameInput {
                index: idx,
                t_us,
                left_rect: &l,
                right_rect: &r,
                ground_from_rect: g,
            })
            .map_err(|e| bad(format!("frame {idx}: {e}")))?;
        for a in &out.alarms {
            tracing::debug!(frame = idx, severity = ?a.severity, text = %a.text, "vegetation alarm");
            match a.severity {
                crate::journal::Severity::Critical => alarms_critical += 1,
                crate::journal::Severity::Warning => alarms_warning += 1,
                crate::journal::Severity::Info => {}
            }
        }
        tracing::debug!(
            frame = idx,
            left = out.conductors_left,
            right = out.conductors_right,
            matched = out.conductors_matched,
            boxes = out.tree_boxes,
            trees = out.trees_seen.len(),
            ms = out.ms,
            "vegetation frame"
        );
        ms += out.ms;
        ms_parts[0] += out.ms_conductors;
        ms_parts[1] += out.ms_features;
        ms_parts[2] += out.ms_rest;
        n_frames += 1;
        last = Some(out);
    }
    let last = last.ok_or_else(|| bad("no frame could be processed".into()))?;
    for sp in &last.spans {
        tracing::debug!(track = sp.track, s_min = sp.s_min, s_max = sp.s_max, observed = ?sp.observed_s, lowest = ?sp.lowest_enu, points = sp.points, rms_m = sp.rms_m, frames = sp.frames, "final conductor curve");
    }
    for c in &last.clearances {
        tracing::debug!(tree = c.tree, track = c.conductor_track, distance_m = c.distance_m, closest = ?c.closest_conductor_enu, "final clearance");
    }
    for t in &last.trees {
        tracing::debug!(tree = t.id, top = ?t.top_enu, "final tree");
    }
    let req = *stage.requirement();

    // Trees: match estimates to true trees by the horizontal position of the top (≤ 5 m, nearest).
    let violating: BTreeSet<usize> = t_spans
        .iter()
        .flat_map(|s| {
            s["clearance"]["violating_trees"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|v| v.as_u64())
                        .map(|v| v as usize)
                        .collect::<Vec<_>>()
                })
                .unwrap_or_default()
        })
        .collect();
    let gm = stage.ground_model();
    let mut per_tree = Vec::new();
    let mut used: BTreeMap<usize, usize> = BTreeMap::new();
    for (ti, t) in t_trees.iter().enumerate() {
        let top = geodetic(&t["top"]).ok_or_else(|| bad(format!("tree {ti} without top")))?;
        let top_enu = gframe.enu_from_geodetic(&top);
        let ground_alt = num(t, "ground_alt_m").unwrap_or(f64::NAN);
        let ground_z = gframe
            .enu_from_geodetic(&geo::Geodetic::new(top.lat_deg, top.lon_deg, ground_alt))
            .z;
        let h_true = num(t, "height_m").unwrap_or(f64::NAN);
        let est = last
            .trees
            .iter()
            .map(|e| {
                (
                    e,
                    (e.top_enu[0] - top_enu.x).hypot(e.top_enu[1] - top_enu.y),
                )
            })
            .filter(|(_, d)| *d <= 5.0)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(e, _)| e.clone());
        let mut s = TreeScore {
            truth_id: ti,
            estimate: None,
            sightings: 0,
            height_true_m: h_true,
            height_m: None,
            height_err_m: None,
            height_home_plane_err_m: None,
            top_z_err_m: None,
            ground_err_m: None,
            distance_m: None,
            distance_true_m: num(t, "min_distance_to_conductor_m"),
            distance_err_m: None,
            closest_conductor_offset_m: None,
            severity: None,
            tree_side_observed: None,
            unseen_phase_m: None,
            unseen_phase_offset_m: None,
            violating_true: violating.contains(&ti),
            frames: Vec::new(),
            range_m: None,
            cut_bottom: 0,
            feet: 0,
            ground_source: None,
            top_from_range_m: None,
            top_from_row_m: None,
            top_row_err_px: None,
            ground_points_near: 0,
            ground_points_near_median_above_m: None,
            ground_points_near_above_1m: None,
            frames_in_view: in_view_frames.get(&ti).copied().unwrap_or(0),
            box_outcomes: BTreeMap::new(),
        };
        for o in stage
            .box_outcomes()
            .iter()
            .filter(|o| o.truth_id == Some(ti))
        {
            *s.box_outcomes.entry(o.outcome.to_string()).or_default() += 1;
        }
        if let Some(e) = est {
            if used.insert(e.id, ti).is_none() {
                s.estimate = Some(e.id);
                s.sightings = e.sightings;
                s.height_m = Some(e.height_m);
                s.height_err_m = Some(e.height_m - h_true);
                let (gh, _) = gm.height(GroundSource::HomePlane, e.top_enu[0], e.top_enu[1]);
                s.height_home_plane_err_m = Some(e.top_enu[2] - gh - h_true);
                s.top_z_err_m = Some(e.top_enu[2] - top_enu.z);
                s.ground_err_m = Some(e.ground_z_m - ground_z);
                s.ground_source = Some(e.ground_source);
                tree_diagnostics(&mut s, stage.tree_sightings(e.id), &top_enu, rig.focal_px());
                if let Some(c) = last.clearances.iter().find(|c| c.tree == e.id) {
                    s.distance_m = Some(c.distance_m);
                    s.distance_err_m = s.distance_true_m.map(|d| c.distance_m - d);
                    s.closest_conductor_offset_m = geodetic(&t["closest_conductor"]).map(|q| {
                        (Point3::from(c.closest_conductor_enu) - gframe.enu_from_geodetic(&q))
                            .norm()
                    });
                    s.severity = Some(c.severity);
                    s.tree_side_observed = c.tree_side_observed;
                    s.unseen_phase_m = c.unseen_phase.map(|u| u.distance_m);
                    s.unseen_phase_offset_m = c.unseen_phase.map(|u| u.offset_m);
                }
            }
        }
        // The terrain estimate around the true trunk (whether measured or not).
        let mut near: Vec<f64> = gm
            .points_within(top_enu.x, top_enu.y, 8.0)
            .iter()
            .map(|q| {
                let p = Point3::new(q[0], q[1], q[2]);
                p.z - true_terrain_z(&gframe, &world, &p)
            })
            .filter(|v| v.is_finite())
            .collect();
        s.ground_points_near = near.len();
        if !near.is_empty() {
            s.ground_points_near_above_1m =
                Some(near.iter().filter(|v| **v > 1.0).count() as f64 / near.len() as f64);
            near.sort_by(f64::total_cmp);
            s.ground_points_near_median_above_m = Some(near[near.len() / 2]);
        }
        per_tree.push(s);
    }
    let measured: Vec<&TreeScore> = per_tree.iter().filter(|s| s.estimate.is_some()).collect();
    let col = |f: &dyn Fn(&TreeScore) -> Option<f64>| -> Vec<f64> {
        measured.iter().filter_map(|s| f(s)).collect()
    };
    let found: BTreeSet<usize> = per_tree
        .iter()
        .filter(|s| s.severity == Some(ClearanceSeverity::Violation))
        .map(|s| s.truth_id)
        .collect();
    // True violations measured closer than required but seen too few times to raise the alarm
    // (`min_sightings_alarm`): reported as warnings, not counted as found.
    let unconfirmed = per_tree
        .iter()
        .filter(|s| s.violating_true && s.severity != Some(ClearanceSeverity::Violation))
        .filter(|s| s.distance_m.is_some_and(|d| d < req.required_m))
        .count();
    // A violation on an estimate that matches no true tree is a false alarm too.
    let unmatched_violations = last
        .clearances
        .iter()
        .filter(|c| c.severity == ClearanceSeverity::Violation && !used.contains_key(&c.tree))
        .count();

    let towers_enu: Vec<Point3<f64>> = truth["towers"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|t| geodetic(&t["base"]))
        .map(|g| gframe.enu_from_geodetic(&g))
        .collect();
    let true_tops: Vec<Point3<f64>> = t_trees
        .iter()
        .filter_map(|t| geodetic(&t["top"]))
        .map(|g| gframe.enu_from_geodetic(&g))
        .collect();
    let nearest = |pts: &[Point3<f64>], e: &[f64; 3]| {
        pts.iter()
            .map(|p| (p.x - e[0]).hypot(p.y - e[1]))
            .fold(f64::INFINITY, f64::min)
    };
    let unmatched_trees: Vec<UnmatchedTree> = last
        .trees
        .iter()
        .filter(|e| !used.contains_key(&e.id))
        .map(|e| {
            let c = last.clearances.iter().find(|c| c.tree == e.id);
            UnmatchedTree {
                estimate: e.id,
                top_enu: e.top_enu,
                height_m: e.height_m,
                sightings: e.sightings,
                distance_m: c.map(|c| c.distance_m),
                severity: c.map(|c| c.severity),
                nearest_tree_m: nearest(&true_tops, &e.top_enu),
                nearest_tower_m: nearest(&towers_enu, &e.top_enu),
            }
        })
        .collect();

    // Conductors: each fitted curve against the true lowest point of each (span, phase).
    let curves: Vec<SpanCurve> = last.spans.clone();
    let mut per_conductor: Vec<ConductorScore> = Vec::new();
    for (si, s) in t_spans.iter().enumerate() {
        for c in s["conductors"].as_array().into_iter().flatten() {
            let Some(p) = geodetic(&c["point"]) else {
                continue;
            };
            let phase = c["phase"].as_u64().unwrap_or(0) as usize;
            let lp = gframe.enu_from_geodetic(&p);
            let h_true = num(c, "height_above_ground_m").unwrap_or(f64::NAN);
            // The curve through this lowest point (within 1.5 m there) with the most support.
            let best = curves
                .iter()
                .filter(|cv| {
                    let (s_t, lat) = cv.coords_of(&lp);
                    (lat - cv.lateral_m).abs() < 1.5
                        && s_t >= cv.s_min - 30.0
                        && s_t <= cv.s_max + 30.0
                        && (cv.point_at(s_t).z - lp.z).abs() < 1.5
                })
                .max_by_key(|cv| cv.points);
            if let Some(cv) = best {
                let low = Point3::from(cv.lowest_enu);
                let (gz, g_src) = gm.height(opt.ground, low.x, low.y);
                let (gh, _) = gm.height(GroundSource::HomePlane, low.x, low.y);
                let tz_est = true_terrain_z(&gframe, &world, &low);
                per_conductor.push(ConductorScore {
                    span: si,
                    phase,
                    track: cv.track,
                    points: cv.points,
                    frames: cv.frames,
                    lowest_observed: cv.lowest_observed,
                    lowest_sigma_m: cv.lowest_sigma_m.is_finite().then_some(cv.lowest_sigma_m),
                    lowest_from_tracks: cv.lowest_from_tracks.clone(),
                    height_true_m: h_true,
                    height_m: low.z - gz,
                    height_err_m: low.z - gz - h_true,
                    height_home_plane_err_m: low.z - gh - h_true,
                    lowest_alt_err_m: low.z - lp.z,
                    ground_source: g_src,
                    ground_err_m: gz - tz_est,
                    lowest_offset_m: (low.x - lp.x).hypot(low.y - lp.y),
                    lowest_offset_along_m: (low.x - lp.x) * cv.dir_en[0]
                        + (low.y - lp.y) * cv.dir_en[1],
                    lowest_offset_across_m: (low.x - lp.x) * cv.normal_en()[0]
                        + (low.y - lp.y) * cv.normal_en()[1],
                    terrain_step_m: tz_est - (lp.z - h_true),
                });
            }
        }
    }
    let observed: Vec<&ConductorScore> =
        per_conductor.iter().filter(|c| c.lowest_observed).collect();

    // Clearance per span: the span's closest true tree, if we measured it.
    let mut per_span = Vec::new();
    for (si, s) in t_spans.iter().enumerate() {
        let cl = &s["clearance"];
        let (Some(tree), Some(d_true)) = (cl["tree"].as_u64(), num(cl, "min_distance_m")) else {
            continue;
        };
        let d = per_tree.get(tree as usize).and_then(|t| t.distance_m);
        per_span.push(SpanClearanceScore {
            span: si,
            tree: tree as usize,
            min_distance_true_m: d_true,
            distance_m: d,
            err_m: d.map(|d| d - d_true),
        });
    }
    let cl_err: Vec<f64> = per_span.iter().filter_map(|s| s.err_m).collect();
    // Trees where the clearance decides something (the distance RMSE's set).
    let near: Vec<&TreeScore> = per_tree
        .iter()
        .filter(|t| t.distance_true_m.is_some_and(|d| d <= 15.0))
        .collect();
    let over: Vec<&TreeScore> = near
        .iter()
        .copied()
        .filter(|t| t.distance_err_m.is_some_and(|e| e > 1.0))
        .collect();

    Ok(ClearanceEval {
        tree_boxes: label,
        tree_boxes_oracle: oracle,
        ground: opt.ground,
        poses: if opt.true_poses { "true" } else { "telemetry" }.into(),
        ground_plane_refine: opt.plane_refine,
        ground_plane_shape: opt.plane_shape,
        tree_top_fit: opt.top_fit,
        tree_min_box_height_m: opt.min_box_height_m,
        tree_dense_top: opt.dense_top,
        tree_dense_top_bleed_px: opt.dense_top_bleed_px,
        tree_dense_top_wire_px: opt.dense_top_wire_px,
        tree_dense_top_verify: opt.dense_top_verify,
        tree_dense_top_pad: opt.dense_top_pad,
        clearance_quantile: opt.clearance_quantile,
        second_line_k_sigma: opt.second_line_k_sigma,
        frames: n_frames,
        frames_without_pose: no_pose,
        trees: measured.len(),
        trees_true: per_tree.len(),
        tree_height_rmse_m: rmse(&col(&|s| s.height_err_m)),
        tree_height_rmse_home_plane_m: rmse(&col(&|s| s.height_home_plane_err_m)),
        tree_top_z_rmse_m: rmse(&col(&|s| s.top_z_err_m)),
        ground_rmse_m: rmse(&col(&|s| s.ground_err_m)),
        conductors: observed.len(),
        conductor_tracks: curves.len(),
        conductor_height_rmse_m: rmse(&observed.iter().map(|c| c.height_err_m).collect::<Vec<_>>()),
        conductor_height_rmse_home_plane_m: rmse(
            &observed
                .iter()
                .map(|c| c.height_home_plane_err_m)
                .collect::<Vec<_>>(),
        ),
        conductor_lowest_alt_rmse_m: rmse(
            &observed
                .iter()
                .map(|c| c.lowest_alt_err_m)
                .collect::<Vec<_>>(),
        ),
        clearance_rmse_m: rmse(&cl_err),
        tree_distance_rmse_m: rmse(
            &near
                .iter()
                .filter_map(|t| t.distance_err_m)
                .collect::<Vec<_>>(),
        ),
        clearances_far_side_only: near
            .iter()
            .filter(|t| t.distance_m.is_some() && t.tree_side_observed == Some(false))
            .count(),
        clearances_unseen_phase: near.iter().filter(|t| t.unseen_phase_m.is_some()).count(),
        unseen_phase_rmse_m: rmse(
            &near
                .iter()
                .filter_map(|t| Some(t.unseen_phase_m? - t.distance_true_m?))
                .collect::<Vec<_>>(),
        ),
        tree_distance_rmse_nearest_m: rmse(
            &near
                .iter()
                .filter_map(|t| {
                    let d = t.distance_m?.min(t.unseen_phase_m.unwrap_or(f64::INFINITY));
                    Some(d - t.distance_true_m?)
                })
                .collect::<Vec<_>>(),
        ),
        distance_overestimated: over.len(),
        distance_overestimated_flagged: over
            .iter()
            .filter(|t| t.tree_side_observed == Some(false) || t.unseen_phase_m.is_some())
            .count(),
        violations_true: violating.len(),
        violations_found: found.intersection(&violating).count(),
        violations_missed: violating.difference(&found).count(),
        violations_unconfirmed: unconfirmed,
        alarms_critical,
        alarms_warning,
        false_alarms: found.difference(&violating).count() + unmatched_violations,
        mvcd_m: req.mvcd_m,
        required_m: req.required_m,
        ms_per_frame: ms / n_frames.max(1) as f64,
        ms_conductors_per_frame: ms_parts[0] / n_frames.max(1) as f64,
        ms_features_per_frame: ms_parts[1] / n_frames.max(1) as f64,
        ms_rest_per_frame: ms_parts[2] / n_frames.max(1) as f64,
        features: opt.features,
        ground_points: ground_points_score(&stage, &gframe, &world),
        violations_true_in_view: violating.intersection(&in_view).count(),
        violations_missed_in_view: violating
            .intersection(&in_view)
            .filter(|t| !found.contains(t))
            .count(),
        unmatched_trees,
        trees_in_view: in_view.len(),
        trees_in_view_measured: measured
            .iter()
            .filter(|t| in_view.contains(&t.truth_id))
            .count(),
        per_tree,
        per_conductor,
        per_span,
    })
}
