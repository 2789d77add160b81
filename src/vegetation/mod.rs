//! Vegetation encroachment: conductors in 3-D, tree heights, the ground frame, and clearance against the
//! clearance table (NERC FAC-003 MVCD + utility margin), per the vegetation paper (docs/vegetation.md).
//!
//! Owns: epipolar-line intersection matching of conductors and their per-span 3-D curves ([`conductors`],
//! [`span`]), tree heights from matched features in tree boxes and the [`TreeBoxSource`] interface
//! ([`trees`]), the ground frame and ground height ([`ground`]), the clearance table and severities
//! ([`clearance`]), and [`VegetationStage`], which turns a rectified pair + its `ground_from_rect` into
//! conductors, trees, clearances, alarms and journal sightings.
//! Must not touch: 2-D line detection (`lines`), the geo chain (`geo`), the pipeline's threads, the
//! journal file, or the simulator (oracle tree boxes are built in `eval::clearance`).

pub mod clearance;
pub mod conductors;
pub mod dense;
pub mod ground;
pub mod span;
pub mod trees;

pub use clearance::{ClearanceSeverity, ClearanceTable, Requirement};
pub use conductors::{ConductorConfig, Curve2d, PairConductors};
pub use ground::{
    GroundConfig, GroundFrame, GroundFromRect, GroundModel, GroundSource, LocalPlane,
};
pub use span::{SpanConfig, SpanCurve, SpanTracker};
pub use trees::{
    BoxOutcome, FeatureRegion, NoTreeBoxes, PixelBounds, StereoMatch, TreeBox, TreeBoxSource,
    TreeConfig, TreeSighting,
};

use crate::geo::{MountConfig, UavPose};
use crate::journal::{FindingKind, Severity, Sighting};
use crate::lines::{LineConfig, LineDetector};
use crate::pipeline::Alarm;
use crate::stereo::StereoRig;
use nalgebra::{Point3, Vector3};
use opencv::core::Mat;
use opencv::imgproc;
use opencv::prelude::*;
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum VegetationError {
    #[error("clearance table {origin}: {reason}")]
    Table { origin: String, reason: String },
    #[error("no clearance-table row for a {voltage_kv} kV line: {reason}; add a [[mvcd]] row from the standard")]
    NoClearanceRow { voltage_kv: f64, reason: String },
    #[error("line altitude {altitude_m:.0} m is above the clearance table's last altitude band ({top_m:.0} m); add the standard's column for it")]
    NoAltitudeBand { altitude_m: f64, top_m: f64 },
    #[error("pose: {0}")]
    Pose(String),
    #[error("input: {0}")]
    Input(String),
    #[error("tree boxes: {0}")]
    TreeBoxes(String),
    #[error(transparent)]
    Lines(#[from] crate::lines::LinesError),
    #[error("OpenCV: {0}")]
    Cv(#[from] opencv::Error),
}

/// Default [`VegetationConfig::lines_second_k_sigma`].
pub const SECOND_LINE_K_SIGMA: Option<f64> = Some(3.0);

/// Default [`VegetationConfig::clearance_quantile`].
pub const CLEARANCE_QUANTILE: f64 = 0.02;

/// Everything the stage needs besides the images.
#[derive(Debug, Clone)]
pub struct VegetationConfig {
    pub lines: LineConfig,
    /// The 2-D line detector runs a second time with this ridge threshold (σ) and the two runs' curves are
    /// pooled: at 4 σ faint far wires are missed in some frames, at 3 σ background ridges regroup some
    /// wires' Hough pieces so that others are lost (docs/vegetation.md, session 17). `None`: one run.
    pub lines_second_k_sigma: Option<f64>,
    pub conductors: ConductorConfig,
    pub spans: SpanConfig,
    pub trees: TreeConfig,
    pub ground: GroundConfig,
    pub ground_source: GroundSource,
    /// Working range: bounds the disparity search of conductors and tree features.
    pub min_range_m: f64,
    pub max_range_m: f64,
    pub line_voltage_kv: f64,
    /// Line altitude AMSL for the altitude correction; `None` = the ground frame origin's altitude.
    pub line_altitude_m: Option<f64>,
    pub table: ClearanceTable,
    /// How far a conductor curve is trusted beyond each observed stretch for clearances (m).
    pub curve_extend_m: f64,
    /// A tree's distance to a conductor is this quantile of its crown points' distances (a robust
    /// minimum). 0.02 since session 13 (0.05 before): with the matches on wires in front of crowns gone
    /// (`TreeConfig::min_box_height_m`), the 5 % quantile lay 0.19–0.38 m farther from the wire than the
    /// violating tree's true clearance on every recording (optimistic), 2 % within −0.02…+0.22 m.
    pub clearance_quantile: f64,
    /// Join a tree sighting to a known tree within this horizontal distance of its top (m).
    pub tree_join_m: f64,
    /// Stereo ground points farther than this are not used (their height error grows with range²).
    pub ground_max_range_m: f64,
    /// Half-size of the ground patches under the conductors (and, without `dense`, under a span's lowest
    /// point searched for features) (m).
    pub span_ground_half_m: f64,
    /// Dense ground patches under the conductors per frame, at most.
    pub max_ground_patches: usize,
    /// Dense disparity (SGBM) on the tree regions and span ground patches: the crown's silhouette top,
    /// boxes with few feature matches, and ground points around each foot and under each span.
    pub dense: bool,
    /// Span ground patches farther than this are not searched densely (m).
    pub dense_ground_max_range_m: f64,
    /// The dense ground's SGBM disparities (span ground patches, tree feet) replaced by per-tile
    /// disparity planes fitted to the images where they fit (`dense::refine_ground_planes`: SGBM's
    /// grazing-view bias removed).
    pub ground_plane_refine: bool,
    /// The refinement's tiles take their slopes from the ground's orientation (gravity's up in the
    /// rectified frame, [`dense::GroundShape`]) and fit only their disparity, gain and offset; off: the
    /// slopes are fitted too (session 10).
    pub ground_plane_shape: bool,
    /// Ground points around a tree's foot: within this horizontal distance (m).
    pub foot_radius_m: f64,
    /// SGBM's smoothness on the tree regions (see `dense::dense_disparity`).
    pub dense_smooth: bool,
    /// The line's towers (from its line file): a tree sighting whose top lies within
    /// `tower_exclusion_m` of a tower's axis, below its top, is the tower's lattice seen as a tree (the
    /// CNN boxes steel now and then) and is dropped. Empty: no exclusion.
    pub towers: Vec<KnownTower>,
    pub tower_exclusion_m: f64,
    /// Conductors and trees within this horizontal distance of the line's centre (between the towers) are
    /// "at the centre" for [`Clearance::tree_side_observed`] (m).
    pub line_centre_half_width_m: f64,
    /// An observed conductor is a candidate for a phase of the line file whose lateral offset is within
    /// this distance of its own (m); sag hypotheses within it agree ([`Clearance::unseen_phase`]).
    pub phase_match_m: f64,
    /// An unobserved phase is reported when predicted nearer than the measured clearance by more than
    /// this (m).
    pub unseen_phase_margin_m: f64,
    /// The largest mid-span sag taken as plausible, as a fraction of the span (transmission conductors
    /// sag 2–4 % of the span; 6 % leaves room for hot, heavily loaded lines).
    pub max_sag_span_fraction: f64,
    /// A tree seen fewer times than this raises no alarm and at most a warning-level clearance: a box
    /// seen once (a one-off detection on texture or steel) is not a violation until it is seen again.
    pub min_sightings_alarm: usize,
}

/// A tower of the inspected line, as its line file gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct KnownTower {
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Ground height at its base (m AMSL) and its height (m): with both, only sightings below its top are
    /// excluded.
    pub base_alt_m: Option<f64>,
    pub height_m: Option<f64>,
    /// Its conductors' attachment points (`LineFile::tower_phases`), in the same order on every tower;
    /// empty when the line file gives none. Used only with `base_alt_m`.
    pub phases: Vec<crate::report::line::LinePhase>,
}

impl VegetationConfig {
    /// The ridge thresholds (σ) the stage's 2-D line detector runs at: `lines`' own, then
    /// `lines_second_k_sigma`.
    pub fn line_k_sigmas(&self) -> Vec<f64> {
        std::iter::once(self.lines.ridge_k_sigma)
            .chain(self.lines_second_k_sigma)
            .collect()
    }

    pub fn new(line_voltage_kv: f64, table: ClearanceTable) -> Self {
        Self {
            lines: LineConfig::default(),
            lines_second_k_sigma: SECOND_LINE_K_SIGMA,
            conductors: ConductorConfig::default(),
            spans: SpanConfig::default(),
            trees: TreeConfig::default(),
            ground: GroundConfig::default(),
            // The flight's own ground (tree feet on dense ground points, the dense terrain estimate, anchor
            // planes): measured better than the home plane on tree and span heights (docs/vegetation.md).
            ground_source: GroundSource::Stereo,
            min_range_m: 4.0,
            max_range_m: 120.0,
            line_voltage_kv,
            line_altitude_m: None,
            table,
            curve_extend_m: 15.0,
            clearance_quantile: CLEARANCE_QUANTILE,
            tree_join_m: 5.0,
            ground_max_range_m: 70.0,
            span_ground_half_m: 8.0,
            max_ground_patches: 6,
            dense: true,
            dense_ground_max_range_m: 110.0,
            ground_plane_refine: true,
            ground_plane_shape: true,
            foot_radius_m: 8.0,
            dense_smooth: true,
            towers: Vec::new(),
            // The lattice body's half-width at crown heights (2–4 m) plus a single sighting's
            // horizontal error; the demo's false tree on tower 1 lay 1.3 m from its axis.
            tower_exclusion_m: 5.0,
            line_centre_half_width_m: 1.0,
            phase_match_m: 1.5,
            unseen_phase_margin_m: 0.5,
            max_sag_span_fraction: 0.06,
            min_sightings_alarm: 2,
        }
    }
}

/// One rectified pair and where its camera was.
pub struct FrameInput<'a> {
    pub index: u64,
    pub t_us: u64,
    pub left_rect: &'a Mat,
    pub right_rect: &'a Mat,
    /// Rectified left camera → ground ENU (from the pose: [`VegetationStage::ground_from_pose`]; on a tower:
    /// from the field calibration).
    pub ground_from_rect: GroundFromRect,
}

/// One tree as known so far (all its sightings).
#[derive(Debug, Clone, Serialize)]
pub struct TreeEstimate {
    pub id: usize,
    /// Median of the per-sighting highest points (ground ENU).
    pub top_enu: [f64; 3],
    pub ground_z_m: f64,
    pub ground_source: GroundSource,
    pub height_m: f64,
    pub sightings: usize,
    /// Oracle label of the box it was last seen in (scoring only).
    pub truth_id: Option<usize>,
}

/// Clearance of one tree to its nearest conductor.
#[derive(Debug, Clone, Serialize)]
pub struct Clearance {
    pub tree: usize,
    pub conductor_track: usize,
    /// Robust smallest 3-D distance between the crown points and the conductor curve (m).
    pub distance_m: f64,
    /// Conductor height above the tree top at the tree's position along the span (m).
    pub vertical_gap_m: Option<f64>,
    pub severity: ClearanceSeverity,
    pub inside_mvcd: bool,
    pub required_m: f64,
    pub closest_conductor_enu: [f64; 3],
    /// The tree was seen at least [`VegetationConfig::min_sightings_alarm`] times; an unconfirmed
    /// clearance is at most a warning and raises no alarm.
    pub confirmed: bool,
    /// A conductor on the tree's side of the line (or at its centre) was observed beside the tree. `false`:
    /// only the far side's phases were tracked there, so the nearest phase was not measured and the true
    /// clearance may be smaller than `distance_m` (inspect the tree from its side). `None` without the
    /// line's towers (no line file), where the sides are unknown.
    pub tree_side_observed: Option<bool>,
    /// A phase of the line that was not observed beside the tree, predicted from the line file's tower
    /// geometry (attachment points) and the sag of the phases that were observed, is nearer to the tree
    /// than `distance_m`: its predicted distance (m) and lateral offset from the line's centre (m, + right).
    /// The measured clearance may then be too large (inspect the tree from nearer that phase). `None`
    /// when every phase nearer than `distance_m` was observed, or without phases in the line file.
    pub unseen_phase: Option<UnseenPhase>,
}

/// See [`Clearance::unseen_phase`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct UnseenPhase {
    pub distance_m: f64,
    pub offset_m: f64,
}

/// What one frame changed, plus the current state.
#[derive(Debug, Clone, Default, Serialize)]
pub struct VegetationOut {
    pub index: u64,
    pub t_us: u64,
    pub conductors_left: usize,
    pub conductors_right: usize,
    /// Matched and plausible (flat, long) in 3-D.
    pub conductors_matched: usize,
    pub tree_boxes: usize,
    /// Trees measured in this frame (ids into `trees`).
    pub trees_seen: Vec<usize>,
    pub spans: Vec<SpanCurve>,
    pub trees: Vec<TreeEstimate>,
    pub clearances: Vec<Clearance>,
    #[serde(skip)]
    pub alarms: Vec<Alarm>,
    #[serde(skip)]
    pub sightings: Vec<Sighting>,
    pub ms: f64,
    /// Where the time went: conductors (detection, refinement, matching; and the tree-box source),
    /// features (SIFT + matching),
    /// the rest (trees, ground, spans, clearances).
    pub ms_conductors: f64,
    pub ms_features: f64,
    pub ms_rest: f64,
    /// Stereo matches this frame, and how many became ground points.
    pub feature_matches: usize,
    pub ground_points: usize,
}

#[derive(Debug, Clone)]
struct TreeTrack {
    tops: Vec<Point3<f64>>,
    /// Per sighting: the box's bottom centre at the trunk's range (ground ENU).
    feet: Vec<Point3<f64>>,
    crown: Vec<Point3<f64>>,
    truth_id: Option<usize>,
    last_severity: ClearanceSeverity,
    /// A "possible violation" notice went out for this tree (inside the requirement, not yet confirmed).
    possible_noticed: bool,
    /// A "far side only" notice went out for this tree ([`Clearance::tree_side_observed`] false).
    far_side_noticed: bool,
    /// An "unseen phase" notice went out for this tree ([`Clearance::unseen_phase`]).
    unseen_phase_noticed: bool,
    /// Ground points within this distance of the top are not kept: the crown hides the ground there
    /// (1.5 crown radii + 1 m, the largest over its sightings).
    mask_r_m: f64,
    /// Every sighting (diagnostics).
    log: Vec<TreeSighting>,
}

/// The vegetation stage: call [`VegetationStage::process`] once per rectified pair, in capture order.
pub struct VegetationStage {
    pub cfg: VegetationConfig,
    rig: StereoRig,
    mount: MountConfig,
    frame: GroundFrame,
    requirement: Requirement,
    detector: LineDetector,
    /// [`VegetationConfig::line_k_sigmas`].
    line_k_sigmas: Vec<f64>,
    boxes: Box<dyn TreeBoxSource>,
    spans: SpanTracker,
    ground: GroundModel,
    trees: Vec<TreeTrack>,
    /// The span curves after the previous frame (ground regions under their lowest points).
    last_spans: Vec<SpanCurve>,
    /// What became of every tree box (diagnostics; capped).
    box_log: Vec<BoxOutcome>,
    /// The line's towers in the ground frame: axis base (at the ground frame's origin height when the
    /// line file has no base height) and top z (when base and height are known).
    towers_enu: Vec<(Point3<f64>, Option<f64>)>,
    /// Per tower, its phases' (offset m, attachment z in the ground frame); empty without the line
    /// file's phases or the tower's base height.
    phases_enu: Vec<Vec<(f64, f64)>>,
}

/// The nearest tower whose axis is within `radius_m` of `top` horizontally and whose top (when known) is
/// above it (2 m slack): (distance m, tower index). `towers`: axis base in the ground frame, top z.
fn tower_near(
    towers: &[(Point3<f64>, Option<f64>)],
    top: &Point3<f64>,
    radius_m: f64,
) -> Option<(f64, usize)> {
    towers
        .iter()
        .enumerate()
        .filter(|(_, (_, z_top))| z_top.is_none_or(|z| top.z <= z + 2.0))
        .map(|(i, (p, _))| ((p.x - top.x).hypot(p.y - top.y), i))
        .filter(|(d, _)| *d <= radius_m)
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

/// `p` against the segment from `a` to `b` (horizontally): (fraction along it, unclamped; signed offset,
/// m, + to the right looking from `a` to `b`; segment length m). `None` for a degenerate segment.
fn segment_frac_offset(
    a: &Point3<f64>,
    b: &Point3<f64>,
    p: &Point3<f64>,
) -> Option<(f64, f64, f64)> {
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let len = dx.hypot(dy);
    if len < 1e-6 {
        return None;
    }
    let (ux, uy) = (dx / len, dy / len);
    let (px, py) = (p.x - a.x, p.y - a.y);
    Some(((px * ux + py * uy) / len, px * uy - py * ux, len))
}

/// The tower-to-tower segment nearest `p` horizontally: (its index, `p`'s fraction along it clamped to
/// 0..1, signed offset m). `None` with fewer than two towers.
fn segment_coords(
    towers: &[(Point3<f64>, Option<f64>)],
    p: &Point3<f64>,
) -> Option<(usize, f64, f64)> {
    towers
        .windows(2)
        .enumerate()
        .filter_map(|(i, w)| {
            let (f, off, len) = segment_frac_offset(&w[0].0, &w[1].0, p)?;
            let fc = f.clamp(0.0, 1.0);
            // Distance to the segment: across it, plus along it beyond an end.
            let dist = off.hypot((f - fc) * len);
            Some((dist, i, fc, off))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, i, f, off)| (i, f, off))
}

/// Signed horizontal offset of `p` from the line's centre (m, + to the right looking from the first tower
/// to the last): from the tower-to-tower segment nearest `p` horizontally. `None` with fewer than two
/// towers.
fn line_offset_m(towers: &[(Point3<f64>, Option<f64>)], p: &Point3<f64>) -> Option<f64> {
    segment_coords(towers, p).map(|(_, _, off)| off)
}

/// Each phase's straight chord between its attachment points on towers `seg` and `seg + 1`, at fraction
/// `f` along the span: (offset m, z m). `None` unless both towers list the same phases.
fn phase_chords(phases_enu: &[Vec<(f64, f64)>], seg: usize, f: f64) -> Option<Vec<(f64, f64)>> {
    let (a, b) = (phases_enu.get(seg)?, phases_enu.get(seg + 1)?);
    if a.is_empty() || a.len() != b.len() {
        return None;
    }
    Some(
        a.iter()
            .zip(b)
            .map(|(pa, pb)| ((1.0 - f) * pa.0 + f * pb.0, (1.0 - f) * pa.1 + f * pb.1))
            .collect(),
    )
}

/// The nearest phase not observed beside a tree, predicted from the line's geometry
/// ([`Clearance::unseen_phase`]).
///
/// `observed`: (offset m, z m) of the conductors trusted beside the tree, at its position along the span.
/// Each is a candidate for every phase whose attachment offset is within `phase_match_m`, with the sag
/// (its phase's chord minus its height) that makes it that phase; the sag most observed conductors agree
/// on (every tied one, to be safe: one conductor alone cannot tell an upper phase from the lower one at
/// the same offset) says which phases were seen. Every other phase runs at its chord minus that sag,
/// scaled along the span as a parabola's (f (1 − f)). Its distance to the crown is the same low quantile
/// of the crown points' distances the measured clearance uses, taken across the line (lateral and
/// vertical: the conductor runs nearly straight along the span over a crown's width). The nearest such
/// phase is returned when it is nearer than `measured_m` by more than the margin.
#[allow(clippy::too_many_arguments)]
fn unseen_phase(
    towers: &[(Point3<f64>, Option<f64>)],
    phases_enu: &[Vec<(f64, f64)>],
    top: &Point3<f64>,
    crown: &[Point3<f64>],
    observed: &[(f64, f64)],
    measured_m: f64,
    quantile: f64,
    cfg: &VegetationConfig,
) -> Option<UnseenPhase> {
    let (seg, f, _) = segment_coords(towers, top)?;
    let chords = phase_chords(phases_enu, seg, f)?;
    let (a, b) = (&towers[seg].0, &towers[seg + 1].0);
    let span_m = (b.x - a.x).hypot(b.y - a.y);
    // A conductor hangs below its chord (1 m of slack for the fit), at mid-span by at most
    // `max_sag_span_fraction` of the span, and as a parabola f (1 − f) along it. This is what tells an
    // upper phase from the lower one at the same offset: taken for the other, a conductor would hang
    // a level's spacing (5 m per level in the simulator) higher or lower than its chord allows.
    let shape = |f: f64| (f * (1.0 - f)).max(1e-3);
    let max_sag_m = cfg.max_sag_span_fraction * span_m * shape(f) / 0.25 + 1.0;
    let plausible = |sag: f64| (-1.0..=max_sag_m).contains(&sag);
    let mut cand: Vec<(usize, usize, f64)> = Vec::new();
    for (ci, (o, z)) in observed.iter().enumerate() {
        for (k, (ok, zk)) in chords.iter().enumerate() {
            let sag = zk - z;
            if (o - ok).abs() <= cfg.phase_match_m && plausible(sag) {
                cand.push((ci, k, sag));
            }
        }
    }
    let tol = cfg.phase_match_m;
    let support = |sag: f64| {
        let mut cs: Vec<usize> = cand
            .iter()
            .filter(|c| (c.2 - sag).abs() <= tol)
            .map(|c| c.0)
            .collect();
        cs.sort_unstable();
        cs.dedup();
        cs.len()
    };
    let best = cand.iter().map(|c| support(c.2)).max()?;
    let mut out: Option<UnseenPhase> = None;
    for &(_, _, sag) in cand.iter().filter(|c| support(c.2) == best) {
        for (k, (ok, _)) in chords.iter().enumerate() {
            if cand.iter().any(|c| c.1 == k && (c.2 - sag).abs() <= tol) {
                continue;
            }
            // Phase k's attachment heights on the span's two towers (`phase_chords` checked both).
            let (za, zb) = (phases_enu[seg][k].1, phases_enu[seg + 1][k].1);
            let mut d: Vec<f64> = crown
                .iter()
                .filter_map(|p| {
                    let (fp, op, _) = segment_frac_offset(a, b, p)?;
                    let fp = fp.clamp(0.0, 1.0);
                    let z = (1.0 - fp) * za + fp * zb - sag * shape(fp) / shape(f);
                    Some((op - ok).hypot(p.z - z))
                })
                .collect();
            if d.is_empty() {
                continue;
            }
            d.sort_by(f64::total_cmp);
            let dist = d[((d.len() as f64 * quantile) as usize).min(d.len() - 1)];
            if dist < measured_m - cfg.unseen_phase_margin_m
                && out.is_none_or(|u| dist < u.distance_m)
            {
                out = Some(UnseenPhase {
                    distance_m: dist,
                    offset_m: *ok,
                });
            }
        }
    }
    tracing::debug!(
        "unseen phase: tree at ({:.1}, {:.1}, {:.1}), span {seg}: observed {observed:.2?} as (conductor, phase, sag) {cand:.2?}: {out:?} (measured {measured_m:.2} m)",
        top.x,
        top.y,
        top.z
    );
    out
}

/// Whether a conductor on the tree's side of the line was observed beside it (see
/// [`Clearance::tree_side_observed`]): `tree_off` the tree's [`line_offset_m`], `conductor_offs` those of
/// the conductors trusted at its position.
fn tree_side_observed(tree_off: f64, conductor_offs: &[f64], centre_m: f64) -> bool {
    if tree_off.abs() <= centre_m {
        // Under the centre both sides' outer phases are about as near: any conductor will do.
        return !conductor_offs.is_empty();
    }
    conductor_offs
        .iter()
        .any(|o| o.abs() <= centre_m || o.signum() == tree_off.signum())
}

fn to_gray(img: &Mat) -> Result<Mat, VegetationError> {
    let mut g = Mat::default();
    match img.channels() {
        1 => img.convert_to(&mut g, opencv::core::CV_8U, 1.0, 0.0)?,
        3 => imgproc::cvt_color_def(img, &mut g, imgproc::COLOR_BGR2GRAY)?,
        c => {
            return Err(VegetationError::Input(format!(
                "image with {c} channels (need grey or BGR)"
            )))
        }
    }
    Ok(g)
}

/// A crown top's fitted disparity is kept when its range lies within these multiples of the crown radius
/// in front of / behind the estimated trunk axis (crown range + 2/3 r). Measured on the simulator's
/// sightings (docs/vegetation.md, session 12): the true tops lie 1.75 r in front to 0.2 r behind it
/// (the 2/3 r correction overshoots for conifers); the one fit that matched the background lay 2.2 r
/// behind.
const TOP_FIT_FRONT_R: f64 = 2.5;
const TOP_FIT_BACK_R: f64 = 1.0;

/// A wire's ground patch is skipped when the cells around its centre have each seen this many points
/// (three full cells' worth, `ground::CELL_CAP`): several frames' patches already, so another costs an
/// SGBM run and adds little (`wire_ground_patches`).
const WELL_SEEN_PER_CELL: u64 = 3 * ground::CELL_CAP as u64;

/// What `dense_foot` found under a tree box.
enum DenseFoot {
    /// The ground at the tree's base.
    Ground(Point3<f64>),
    /// The foot crop's points are a crown's layers, not ground: the box's bottom is inside a crown.
    CrownLayer,
    /// Too few points for a local ground.
    TooFew,
}

/// The least share of a dense foot's points within 1 m of its level for it to be the ground
/// (`dense_foot`).
const FOOT_MIN_GROUND_SHARE: f64 = 0.4;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The crown's disparity from dense disparities alone (a box with too few feature matches): the peak of
/// the ranges (1 m bins) in the box's core (middle 60 % of its width, upper 75 % of its height), then the
/// median disparity within the crown's depth band around it. `None` with fewer than 30 pixels or 5 % of
/// the core.
fn dense_crown(
    c: &dense::DenseCrop,
    b: &TreeBox,
    crown_of: &dyn Fn(f64) -> (f64, f64),
    fb: f64,
) -> Option<(f64, f64, f64)> {
    let (bw, bh) = (b.rect_px[2] - b.rect_px[0], b.rect_px[3] - b.rect_px[1]);
    let core = |x: i32, y: i32| {
        let (x, y) = (x as f64, y as f64);
        x >= b.rect_px[0] + 0.2 * bw
            && x <= b.rect_px[2] - 0.2 * bw
            && y >= b.rect_px[1]
            && y <= b.rect_px[1] + 0.75 * bh
    };
    let ds: Vec<f64> = c
        .pixels()
        .filter(|(x, y, d)| core(*x, *y) && *d > 0.0)
        .map(|(_, _, d)| d)
        .collect();
    if (ds.len() as f64) < (0.05 * 0.6 * bw * 0.75 * bh).max(30.0) {
        return None;
    }
    let mut hist: std::collections::HashMap<i64, usize> = std::collections::HashMap::new();
    for d in &ds {
        *hist.entry((fb / d).floor() as i64).or_default() += 1;
    }
    let (peak_m, _) = hist.into_iter().max_by_key(|(k, n)| (*n, -*k))?;
    let (d_lo, d_hi) = crown_of(fb / (peak_m as f64 + 0.5));
    let mut inb: Vec<f64> = ds
        .into_iter()
        .filter(|d| *d >= d_lo && *d <= d_hi)
        .collect();
    if inb.len() < 30 {
        return None;
    }
    Some((median(&mut inb), d_lo, d_hi))
}

/// The median row of the box's dense pixels inside the crown's disparity band (a row on the crown's
/// body, where the top search starts when no feature gave one).
fn dense_core_row(c: &dense::DenseCrop, b: &TreeBox, band: (f64, f64)) -> Option<i32> {
    let mut rows: Vec<f64> = dense_in_box(c, b, band, 1).map(|(_, y)| y as f64).collect();
    (!rows.is_empty()).then(|| median(&mut rows) as i32)
}

/// The first image row of a tree box's foot region (its lowest fifth and below), where
/// `VegetationStage::dense_foot` looks for ground.
fn foot_rows_from(b: &TreeBox) -> i32 {
    let bh = b.rect_px[3] - b.rect_px[1];
    (b.rect_px[3] - 0.2 * bh).floor() as i32
}

/// The box's dense pixels (x, y) whose disparity lies in `band`, on every `stride`-th row and column.
fn dense_in_box<'a>(
    c: &'a dense::DenseCrop,
    b: &'a TreeBox,
    band: (f64, f64),
    stride: i32,
) -> impl Iterator<Item = (i32, i32)> + 'a {
    c.pixels()
        .filter(move |(x, y, d)| {
            x % stride == 0
                && y % stride == 0
                && *d >= band.0
                && *d <= band.1
                && b.contains(*x as f64, *y as f64)
        })
        .map(|(x, y, _)| (x, y))
}

impl VegetationStage {
    /// `frame` is the ground frame (origin on the ground at home); `mount` the camera's mounting (drone).
    pub fn new(
        rig: StereoRig,
        mount: MountConfig,
        frame: GroundFrame,
        cfg: VegetationConfig,
        boxes: Box<dyn TreeBoxSource>,
    ) -> Result<Self, VegetationError> {
        let alt = cfg.line_altitude_m.unwrap_or(frame.origin.alt_m);
        let requirement = cfg.table.requirement(cfg.line_voltage_kv, alt)?;
        let towers_enu = cfg
            .towers
            .iter()
            .map(|t| {
                let base = crate::geo::Geodetic::new(
                    t.lat_deg,
                    t.lon_deg,
                    t.base_alt_m.unwrap_or(frame.origin.alt_m),
                );
                let p = frame.enu_from_geodetic(&base);
                let top = t.base_alt_m.zip(t.height_m).map(|(_, h)| p.z + h);
                (p, top)
            })
            .collect();
        let phases_enu = cfg
            .towers
            .iter()
            .map(|t| match t.base_alt_m {
                Some(alt) => {
                    let base = frame
                        .enu_from_geodetic(&crate::geo::Geodetic::new(t.lat_deg, t.lon_deg, alt));
                    t.phases
                        .iter()
                        .map(|p| (p.offset_m, base.z + p.attach_height_m))
                        .collect()
                }
                None => Vec::new(),
            })
            .collect();
        Ok(Self {
            detector: LineDetector::new(cfg.lines.clone()),
            line_k_sigmas: cfg.line_k_sigmas(),
            spans: SpanTracker::new(cfg.spans),
            ground: GroundModel::new(0.0, cfg.ground),
            cfg,
            rig,
            mount,
            frame,
            requirement,
            boxes,
            trees: Vec::new(),
            last_spans: Vec::new(),
            box_log: Vec::new(),
            towers_enu,
            phases_enu,
        })
    }

    pub fn requirement(&self) -> &Requirement {
        &self.requirement
    }

    pub fn ground_frame(&self) -> &GroundFrame {
        &self.frame
    }

    pub fn ground_model(&self) -> &GroundModel {
        &self.ground
    }

    pub fn tree_box_label(&self) -> String {
        self.boxes.label()
    }

    /// `ground_from_rect` of a drone frame from its pose.
    pub fn ground_from_pose(&self, pose: &UavPose) -> Result<GroundFromRect, VegetationError> {
        self.frame.ground_from_rect(&self.rig, &self.mount, pose)
    }

    fn d_range(&self) -> (f64, f64) {
        let fb = self.rig.focal_px() * self.rig.baseline_m();
        (fb / self.cfg.max_range_m, fb / self.cfg.min_range_m)
    }

    /// Process one pair.
    pub fn process(&mut self, inp: &FrameInput) -> Result<VegetationOut, VegetationError> {
        let t0 = std::time::Instant::now();
        let (w, h) = (self.rig.image_width as i32, self.rig.image_height as i32);
        for (name, m) in [("left", inp.left_rect), ("right", inp.right_rect)] {
            if m.cols() != w || m.rows() != h {
                return Err(VegetationError::Input(format!(
                    "frame {}: {name} image is {}x{}, the rig is {w}x{h} (wrong rig file or scale?)",
                    inp.index,
                    m.cols(),
                    m.rows()
                )));
            }
        }
        let g = inp.ground_from_rect;
        let d_range = self.d_range();
        let mut out = VegetationOut {
            index: inp.index,
            t_us: inp.t_us,
            ..Default::default()
        };

        // Conductors.
        let pc = conductors::conductors_in_pair(
            &self.rig,
            inp.left_rect,
            inp.right_rect,
            &self.detector,
            &self.line_k_sigmas,
            d_range,
            &self.cfg.conductors,
        )?;
        out.conductors_left = pc.left_curves.len();
        out.conductors_right = pc.right_curves.len();
        // Trees and ground points.
        let (boxes, small): (Vec<TreeBox>, Vec<TreeBox>) = self
            .boxes
            .boxes(inp.index, inp.t_us, inp.left_rect)?
            .into_iter()
            .partition(|b| {
                b.rect_px[2] - b.rect_px[0] >= self.cfg.trees.min_box_px
                    && b.rect_px[3] - b.rect_px[1] >= self.cfg.trees.min_box_px
            });
        for b in &small {
            self.log_box(inp.index, b, "too small");
        }
        out.tree_boxes = boxes.len();
        // A "conductor" lying mostly inside a tree box is the crown's edges matched as a wire (a conifer's
        // flanks gave a false track through tree 6 on veg_corridor and the demo); a real wire crossing a
        // crown runs on across the image.
        let in_boxes = |c: &conductors::Conductor3d| {
            let n_in = c
                .points_in_rect
                .iter()
                .filter_map(|p| self.rig.project_rect_left(p))
                .filter(|px| boxes.iter().any(|b| b.contains(px.x, px.y)))
                .count();
            n_in as f64 >= self.cfg.spans.max_share_in_tree_boxes * c.points_in_rect.len() as f64
        };
        // Each matched conductor's points in the ground frame, and whether it is plausible, once: the
        // tracks, the ground candidates' wire test and the wire ground patches all use them.
        let wires_in_ground: Vec<(Vec<Point3<f64>>, bool)> = pc
            .matched
            .iter()
            .map(|c| {
                let pts: Vec<Point3<f64>> = c.points_in_rect.iter().map(|p| g.apply(p)).collect();
                let plausible = span::plausible_conductor(&pts, &self.cfg.spans);
                (pts, plausible)
            })
            .collect();
        let mut tracks_seen = Vec::new();
        for (c, (pts, plausible)) in pc.matched.iter().zip(&wires_in_ground) {
            if *plausible && !in_boxes(c) {
                out.conductors_matched += 1;
                tracks_seen.extend(self.spans.add(inp.index, pts));
            }
        }

        let t1 = std::time::Instant::now();
        out.ms_conductors = (t1 - t0).as_secs_f64() * 1e3;
        let (lg, rg) = (to_gray(inp.left_rect)?, to_gray(inp.right_rect)?);
        let tc = &self.cfg.trees;
        let padded: Vec<TreeBox> = boxes
            .iter()
            .map(|b| {
                let (bw, bh) = (b.rect_px[2] - b.rect_px[0], b.rect_px[3] - b.rect_px[1]);
                TreeBox {
                    rect_px: [
                        b.rect_px[0] - tc.box_pad * bw,
                        b.rect_px[1] - tc.box_pad * bh,
                        b.rect_px[2] + tc.box_pad * bw,
                        b.rect_px[3] + tc.box_pad * bh,
                    ],
                    ..*b
                }
            })
            .collect();
        let matches = match tc.feature_region {
            FeatureRegion::FullImage => trees::stereo_matches(&lg, &rg, d_range, tc)?,
            FeatureRegion::Regions => {
                let regions = self.feature_regions(&boxes, &g);
                trees::stereo_matches_in_regions(&lg, &rg, d_range, tc, &regions)?
            }
        };
        let t2 = std::time::Instant::now();
        out.ms_features = (t2 - t1).as_secs_f64() * 1e3;
        // The span curves with this frame's conductors added: nothing below changes the tracks, so the
        // summary reuses them. Projected into this frame they are the dense top's known wires (the
        // detector misses some wires in some frames, the demo's above tree 0 at frame 27).
        let curves = self.spans.curves();
        let known_wires: Vec<Vec<[f64; 2]>> = if self.cfg.trees.dense_top
            && self.cfg.trees.dense_top_wire_px > 0.0
            && !boxes.is_empty()
        {
            let rect_from_ground = g.rotation.transpose();
            let mut lines = Vec::new();
            for cv in &curves {
                let n = ((cv.s_max - cv.s_min) / 0.5).ceil().clamp(1.0, 1e4) as usize;
                let mut line: Vec<[f64; 2]> = Vec::new();
                for k in 0..=n {
                    let s = cv.s_min + (cv.s_max - cv.s_min) * k as f64 / n as f64;
                    let p = cv.point_at(s);
                    let q = Point3::from(rect_from_ground * (p.coords - g.translation_m));
                    // A piece behind (or at) the camera ends the polyline: no segment across it.
                    match (q.z > 0.5)
                        .then(|| self.rig.project_rect_left(&q))
                        .flatten()
                    {
                        Some(px) => line.push([px.x, px.y]),
                        None if !line.is_empty() => lines.push(std::mem::take(&mut line)),
                        None => {}
                    }
                }
                if !line.is_empty() {
                    lines.push(line);
                }
            }
            lines
        } else {
            Vec::new()
        };
        out.feature_matches = matches.len();
        // Matches per box as (u, v, d). Ground candidates: outside every padded box, below the camera,
        // near enough for a useful height, and not on this frame's conductors (a wire crossing textured
        // background gives a feature at the wire's depth).
        let fb = self.rig.focal_px() * self.rig.baseline_m();
        // One tree given as stacked boxes (an upper and a lower part) is measured as one box: the lower
        // part's highest feature is the tree's middle, and its bottom the upper part's "foot".
        let boxes = {
            let med_d: Vec<Option<f64>> = boxes
                .iter()
                .map(|b| {
                    let mut ds: Vec<f64> = matches
                        .iter()
                        .filter(|m| b.contains(m.x, m.y))
                        .map(|m| m.disparity_px)
                        .collect();
                    (ds.len() >= 3).then(|| median(&mut ds))
                })
                .collect();
            let same_depth = |i: usize, j: usize| match (med_d[i], med_d[j]) {
                (Some(a), Some(b)) => {
                    let (za, zb) = (fb / a.max(1e-6), fb / b.max(1e-6));
                    let w = (boxes[i].rect_px[2] - boxes[i].rect_px[0])
                        .max(boxes[j].rect_px[2] - boxes[j].rect_px[0]);
                    let w_m = w * za.min(zb) / self.rig.focal_px();
                    (za - zb).abs() <= self.cfg.trees.range_band_m.max(0.6 * w_m)
                }
                _ => false,
            };
            let (merged, into) = trees::merge_stacked_boxes(&boxes, &same_depth);
            for (i, b) in boxes.iter().enumerate() {
                if into.iter().filter(|k| **k == into[i]).count() > 1 {
                    self.log_box(inp.index, b, "merged");
                }
            }
            merged
        };
        let mut in_box: Vec<Vec<[f64; 3]>> = vec![Vec::new(); boxes.len()];
        let cam_z = g.camera_in_ground().z;
        let wire_pts: Vec<Point3<f64>> = wires_in_ground
            .iter()
            .flat_map(|(pts, _)| pts.iter().copied())
            .collect();
        for m in &matches {
            for (k, b) in boxes.iter().enumerate() {
                if b.contains(m.x, m.y) {
                    in_box[k].push([m.x, m.y, m.disparity_px]);
                }
            }
            if padded.iter().any(|b| b.contains(m.x, m.y))
                || m.disparity_px < fb / self.cfg.ground_max_range_m
            {
                continue;
            }
            let Some(p_rect) = self.rig.disparity_to_point_rect(m.x, m.y, m.disparity_px) else {
                continue;
            };
            let p = g.apply(&p_rect);
            if p.z > cam_z - 1.0 || wire_pts.iter().any(|w| (w - p).norm() < 2.0) {
                continue;
            }
            // With dense ground points, sparse matches outside boxes are not ground evidence: 41 % of
            // them were > 2 m above the terrain (towers, crowns outside boxes, wires; docs/vegetation.md).
            if !self.cfg.dense {
                self.ground.add(&p);
                out.ground_points += 1;
            }
        }
        let n_ground_before = self.ground.len();
        let (iw, ih) = (w as f64, h as f64);
        if self.cfg.dense {
            let pieces: Vec<Vec<Point3<f64>>> = wires_in_ground
                .iter()
                .filter(|(_, plausible)| *plausible)
                .map(|(pts, _)| pts.clone())
                .collect();
            self.dense_wire_ground(&lg, &rg, &g, &pieces, &padded)?;
        }
        for (k, b) in boxes.iter().enumerate() {
            // A box cut by the top or a side of the image may have lost its top: it only masks ground
            // points. One cut only at the bottom has lost its foot: its top and crown (the clearance) are
            // measured, its ground comes from the terrain estimate.
            // A detector's box edge is loose: a box ending just above the image bottom (within
            // `cut_margin` of its height) may have lost its foot too (the demo's CNN boxes on trees the
            // oracle cuts there end 18–35 px, 5–10 % of their height, above it; their feet, measured on
            // the trunk, were 2–5 m high).
            let bh0 = b.rect_px[3] - b.rect_px[1];
            let cut_bottom = b.rect_px[3] > ih - 3.0 - self.cfg.trees.cut_margin * bh0;
            if b.rect_px[0] < 2.0 || b.rect_px[1] < 2.0 || b.rect_px[2] > iw - 3.0 {
                tracing::debug!(frame = inp.index, tree = ?b.truth_id, box_px = ?b.rect_px.map(|v| v.round()), "tree box cut by the image border");
                self.log_box(inp.index, b, "cut by the image border");
                continue;
            }
            let (bw, bh) = (b.rect_px[2] - b.rect_px[0], b.rect_px[3] - b.rect_px[1]);
            // The nearest depth at which the box still spans a tree (`min_box_height_m`): features
            // nearer lie on something in front of it. The veg flight's CNN boxes on trees that a
            // conductor 6–20 m from the camera crosses had their crowns at the wire's depth: boxes
            // spanning 0.6–1.9 m, "trees" in the air beside it (the oracle boxes span 4.4 m and more).
            let min_h_m = self.cfg.trees.min_box_height_m;
            let d_max_box = if min_h_m > 0.0 {
                bh * self.rig.baseline_m() / min_h_m
            } else {
                f64::INFINITY
            };
            let px_all = &in_box[k];
            let px: Vec<[f64; 3]> = px_all
                .iter()
                .filter(|q| q[2] <= d_max_box)
                .copied()
                .collect();
            if px.len() < px_all.len() {
                tracing::debug!(frame = inp.index, tree = ?b.truth_id, dropped = px_all.len() - px.len(), kept = px.len(), d_max_box, "tree box: features too near for a tree of its size dropped");
            }
            let px = &px;
            // Dense disparity over the tree's region, searched around the features' depth, or where they
            // are too few, over the depths at which a 3–40 m tree fills the box's height.
            let dense = if self.cfg.dense {
                let (s_lo, s_hi) = if px.len() >= 3 {
                    let mut ds: Vec<f64> = px.iter().map(|q| q[2]).collect();
                    let d = median(&mut ds);
                    (d / 1.6, d * 1.6)
                } else {
                    (
                        bh * self.rig.baseline_m() / 40.0,
                        bh * self.rig.baseline_m() / 3.0,
                    )
                };
                let (s_lo, s_hi) = (s_lo.max(d_range.0), s_hi.min(d_range.1).min(d_max_box));
                dense::dense_disparity(
                    &lg,
                    &rg,
                    self.tree_region(b),
                    s_lo,
                    s_hi,
                    self.cfg.dense_smooth,
                )?
            } else {
                None
            };
            // The crown's depth: the median of the features' disparities (sub-pixel keypoints), else the
            // dense disparities' peak in the box's core.
            let crown_of = |d_med: f64| {
                let z_med = fb / d_med.max(1e-6);
                let box_w_m = bw * z_med / self.rig.focal_px();
                let band_m = self.cfg.trees.range_band_m.max(0.6 * box_w_m);
                (fb / (z_med + band_m), fb / (z_med - band_m).max(0.5))
            };
            let mut crown_src = "features";
            let sift_crown = (px.len() >= self.cfg.trees.min_points)
                .then(|| {
                    let mut ds: Vec<f64> = px.iter().map(|q| q[2]).collect();
                    let (d_lo, d_hi) = crown_of(median(&mut ds));
                    let mut crown_d: Vec<f64> = px
                        .iter()
                        .map(|q| q[2])
                        .filter(|d| *d >= d_lo && *d <= d_hi)
                        .collect();
                    (crown_d.len() >= self.cfg.trees.min_points)
                        .then(|| (median(&mut crown_d), d_lo, d_hi))
                })
                .flatten();
            let crown = match sift_crown {
                Some(c) => Some(c),
                None => {
                    crown_src = "dense";
                    dense
                        .as_ref()
                        .and_then(|c| dense_crown(c, b, &crown_of, fb))
                }
            };
            let Some((d_crown, d_lo, d_hi)) = crown else {
                tracing::debug!(frame = inp.index, tree = ?b.truth_id, points = px.len(), "tree box: too few matches in the crown's depth band");
                self.log_box(inp.index, b, "too few matches");
                continue;
            };
            // SGBM gives its smallest disparity to whatever lies farther than its search reaches: a
            // dense crown there is beyond the search (the far end of `max_range_m`, or the features'
            // depth band), not at it (the veg flight's CNN boxes on trees 130 m away became 5.6 m
            // "trees" at 120 m, one of them a false violation beside a conductor).
            let dense_d_min = dense.as_ref().map_or(f64::NAN, |c| c.min_disparity_px);
            if crown_src == "dense" && d_crown < dense_d_min + 0.5 {
                tracing::debug!(frame = inp.index, tree = ?b.truth_id, d_crown, dense_d_min, "tree box: its dense crown lies at the search's far end (farther than searched)");
                self.log_box(inp.index, b, "beyond the search range");
                continue;
            }
            // The matched points lie on the crown's near surface; the top (apex) and the foot are on the
            // trunk axis, about 2/3 of the crown radius farther (the mean depth of a sphere's visible
            // hemisphere is 2r/3 in front of its centre). r from the box width at the crown's range.
            let z_crown = fb / d_crown.max(1e-6);
            let r_crown = 0.5 * bw * z_crown / self.rig.focal_px();
            let d_axis = if self.cfg.trees.axis_depth_correction {
                fb / (z_crown + 2.0 / 3.0 * r_crown)
            } else {
                d_crown
            };
            let in_band = |d: f64| d >= d_lo && d <= d_hi;
            // Is what lies at the crown's depth vegetation? The excess-green index of those pixels (a
            // lattice tower, the CNN's false positive in the demo, is grey).
            let exg = {
                let mut pts: Vec<(i32, i32)> = px
                    .iter()
                    .filter(|q| in_band(q[2]))
                    .map(|q| (q[0].round() as i32, q[1].round() as i32))
                    .collect();
                if let Some(c) = &dense {
                    pts.extend(dense_in_box(c, b, (d_lo, d_hi), 2));
                }
                let q = |q: f64| trees::excess_green_quantile(inp.left_rect, &pts, q);
                tracing::debug!(frame = inp.index, tree = ?b.truth_id, exg50 = ?q(0.5)?, exg75 = ?q(0.75)?, exg90 = ?q(0.9)?, box_px = ?b.rect_px.map(|v| v.round()), "tree box colour");
                q(self.cfg.trees.excess_green_quantile)?
            };
            if let Some(e) = exg {
                if e < self.cfg.trees.min_excess_green {
                    tracing::debug!(frame = inp.index, tree = ?b.truth_id, exg = e, box_px = ?b.rect_px.map(|v| v.round()), "tree box: what lies at its depth is not green (not vegetation)");
                    self.log_box(inp.index, b, "not green");
                    continue;
                }
            }
            // One depth per crown and frame (the median): a single point's depth is metres off at 100 m,
            // the median of tens is not; heights then come from the rows.
            let mut crown: Vec<Point3<f64>> = px
                .iter()
                .filter(|q| in_band(q[2]))
                .filter_map(|q| self.rig.disparity_to_point_rect(q[0], q[1], d_crown))
                .map(|p| g.apply(&p))
                .collect();
            // The highest crown point: the highest feature, or higher, the crown's silhouette top in the
            // dense disparities (features miss thin tips), placed on the trunk axis's range.
            let mut top_px = px
                .iter()
                .filter(|q| in_band(q[2]))
                .min_by(|a, b| a[1].total_cmp(&b[1]))
                .map(|q| (q[0], q[1]));
            if let Some(c) = dense.as_ref().filter(|_| self.cfg.trees.dense_top) {
                let (x0, x1) = (b.rect_px[0].floor() as i32, b.rect_px[2].ceil() as i32);
                let core_row = dense_core_row(c, b, (d_lo, d_hi));
                let start = top_px.map(|t| t.1.round() as i32).or(core_row);
                let stop = (b.rect_px[1] - self.cfg.trees.dense_top_pad * bh).floor() as i32;
                // The silhouette walk must not climb a wire at the crown's depth (a conductor above
                // the veg corridor's tree 0 lifted its top 0.5 m, session 14).
                let unwired;
                let c_top = if self.cfg.trees.dense_top_wire_px > 0.0 {
                    let mut m = c.clone();
                    let ext = bw.max(bh);
                    let seen: Vec<Vec<[f64; 2]>> = pc
                        .left_curves
                        .iter()
                        .map(|k| dense::curve_polyline(k, ext))
                        .collect();
                    let r_px = self.cfg.trees.dense_top_wire_px;
                    dense::blank_wires(&mut m, &seen, r_px);
                    dense::blank_wires(&mut m, &known_wires, r_px);
                    unwired = m;
                    &unwired
                } else {
                    c
                };
                if let Some((row, x)) =
                    start.and_then(|s| dense::crown_top(c_top, (x0, x1), s, stop, (d_lo, d_hi), 2))
                {
                    let row_f = row as f64 + self.cfg.trees.dense_top_bleed_px;
                    // What the walk added above the highest feature must match the images at the
                    // crown's depth: SGBM carries a crown's disparity into weak grass texture above it
                    // (the line flight's poplar 13 at 119 m: 1.6 m too high), where a fit to the images
                    // leaves the crown's band or fails. Strips too small to fit are kept.
                    let added_ok = match top_px {
                        Some((_, y_feat)) if self.cfg.trees.dense_top_verify => {
                            let strip: Vec<(i32, i32, f64)> = c_top
                                .pixels()
                                .filter(|(x, y, d)| {
                                    *y >= row
                                        && (*y as f64) < y_feat
                                        && *x >= x0
                                        && *x < x1
                                        && in_band(*d)
                                })
                                .collect();
                            if strip.len() < 64 {
                                true
                            } else {
                                match dense::fit_patch_disparity(&lg, &rg, &strip) {
                                    Ok(Some(d)) => in_band(d),
                                    Ok(None) => false,
                                    Err(e) => {
                                        tracing::warn!(error = %e, "dense top check failed: top not raised");
                                        false
                                    }
                                }
                            }
                        }
                        _ => true,
                    };
                    if !added_ok {
                        tracing::debug!(frame = inp.index, tree = ?b.truth_id, row, "dense top above the features does not fit the images at the crown's depth: not used");
                    }
                    if added_ok && top_px.is_none_or(|t| row_f < t.1) {
                        top_px = Some((x, row_f));
                    }
                }
                // Dense crown points (every 3rd pixel) for the clearance's robust minimum distance.
                if self.cfg.trees.dense_crown_points {
                    crown.extend(
                        dense_in_box(c, b, (d_lo, d_hi), 3)
                            .filter_map(|(x, y)| {
                                self.rig
                                    .disparity_to_point_rect(x as f64, y as f64, d_crown)
                            })
                            .map(|p| g.apply(&p)),
                    );
                }
            }
            // The top's range: the disparities of the crown's own top rows (the apex of a cone, the
            // silhouette of a crown seen from above lie there); the trunk-axis range when too few.
            let z_axis = fb / d_axis.max(1e-6);
            let on_axis = |d: f64| {
                let z = fb / d.max(1e-6);
                z >= z_axis - TOP_FIT_FRONT_R * r_crown && z <= z_axis + TOP_FIT_BACK_R * r_crown
            };
            let d_top = top_px
                .and_then(|(_, y_top)| {
                    let y_end = y_top + (0.08 * bh).max(5.0);
                    let in_top = |x: f64, y: f64| y >= y_top && y <= y_end && b.contains(x, y);
                    let mut ds: Vec<f64> = px
                        .iter()
                        .filter(|q| in_band(q[2]) && in_top(q[0], q[1]))
                        .map(|q| q[2])
                        .collect();
                    if ds.len() >= 5
                        && self.cfg.trees.top_depth_from_top_rows
                        && self.cfg.trees.top_depth_features_first
                    {
                        return Some(median(&mut ds));
                    }
                    if let Some(c) = &dense {
                        let top_rows: Vec<(i32, i32, f64)> = c
                            .pixels()
                            .filter(|(x, y, d)| in_band(*d) && in_top(*x as f64, *y as f64))
                            .collect();
                        // SGBM's values, fitted to the images as one disparity (its median locks
                        // to whole and half pixels: metres of range at 100 m).
                        if self.cfg.trees.top_depth_from_top_rows && self.cfg.trees.top_depth_fit {
                            match dense::fit_patch_disparity(&lg, &rg, &top_rows) {
                                // The apex is on the trunk axis: a fit metres behind it (or far in
                                // front of the crown) matched the background behind the crown's tip.
                                Ok(Some(d)) if on_axis(d) => return Some(d),
                                Ok(Some(d)) => tracing::debug!(
                                    frame = inp.index,
                                    tree = ?b.truth_id,
                                    d_fit = d,
                                    "crown top fit off the trunk axis: not used"
                                ),
                                Ok(None) => {}
                                Err(e) => {
                                    tracing::warn!(error = %e, "crown top fit failed: not used")
                                }
                            }
                        }
                        ds.extend(top_rows.iter().map(|q| q.2));
                    }
                    (ds.len() >= 10 && self.cfg.trees.top_depth_from_top_rows)
                        .then(|| median(&mut ds))
                })
                .unwrap_or(d_axis);
            let Some(top) = top_px
                .and_then(|(x, y)| self.rig.disparity_to_point_rect(x, y, d_top))
                .map(|p| g.apply(&p))
            else {
                self.log_box(inp.index, b, "no top");
                continue;
            };
            // The foot: the box's bottom centre (the trunk base) at the same range; with dense ground
            // points around it, the bottom-centre ray meets the local ground fitted through them.
            let (xc, yb) = (0.5 * (b.rect_px[0] + b.rect_px[2]), b.rect_px[3]);
            let bottom = self
                .rig
                .disparity_to_point_rect(xc, yb, d_axis)
                .map(|p| g.apply(&p));
            let mut foot = bottom.filter(|_| !cut_bottom);
            let mut foot_src = "range";
            if let (Some(c), Some(f0)) = (&dense, foot) {
                // The foot's ground on plane-refined disparities (the crown and trunk tiles drop out:
                // a copy, the crown's measurements above keep SGBM's).
                let refined;
                let c = if self.cfg.ground_plane_refine {
                    let mut r = c.clone();
                    let y_lo = foot_rows_from(b);
                    dense::refine_ground_planes(
                        &lg,
                        &rg,
                        &mut r,
                        |_, y| y < y_lo,
                        dense::PlaneRefineOptions {
                            shape: self.ground_shape(&g),
                            drop_failed: false,
                        },
                    )?;
                    refined = r;
                    &refined
                } else {
                    c
                };
                match self.dense_foot(c, b, &g, &f0) {
                    DenseFoot::Ground(f) => {
                        foot = Some(f);
                        foot_src = "dense ground";
                    }
                    // The box's bottom is inside a crown: not the tree's base either.
                    DenseFoot::CrownLayer => {
                        foot = None;
                        foot_src = "none (crown at the box's bottom)";
                    }
                    DenseFoot::TooFew => {}
                }
            }
            tracing::debug!(
                frame = inp.index,
                tree = ?b.truth_id,
                features = px.len(),
                crown = crown_src,
                foot = foot_src,
                d_crown,
                exg,
                d_top,
                d_axis,
                box_px = ?b.rect_px.map(|v| v.round()),
                top_px = ?top_px.map(|t| (t.0.round(), t.1.round())),
                top_z = top.z,
                foot_z = foot.map(|f| f.z),
                "tree sighting"
            );
            // A "tree" on a tower's axis is its lattice (seen below the tower's top).
            if let Some((d, _)) = tower_near(&self.towers_enu, &top, self.cfg.tower_exclusion_m) {
                tracing::debug!(frame = inp.index, tree = ?b.truth_id, tower_m = d, "box on a tower dropped");
                self.log_box(inp.index, b, "on a tower");
                continue;
            }
            // Join to a known tree by the horizontal position of its top.
            let id = self
                .trees
                .iter()
                .enumerate()
                .filter_map(|(i, t)| {
                    let mut e: Vec<f64> = t.tops.iter().map(|q| q.x).collect();
                    let mut n: Vec<f64> = t.tops.iter().map(|q| q.y).collect();
                    let d = (median(&mut e) - top.x).hypot(median(&mut n) - top.y);
                    (d <= self.cfg.tree_join_m).then_some((i, d))
                })
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(i, _)| i);
            let id = match id {
                Some(i) => i,
                None => {
                    self.trees.push(TreeTrack {
                        tops: Vec::new(),
                        feet: Vec::new(),
                        crown: Vec::new(),
                        truth_id: None,
                        last_severity: ClearanceSeverity::Ok,
                        possible_noticed: false,
                        far_side_noticed: false,
                        unseen_phase_noticed: false,
                        mask_r_m: 0.0,
                        log: Vec::new(),
                    });
                    self.trees.len() - 1
                }
            };
            // The ground model keeps no points under the crown (1.5 crown radii around the top, + 1 m;
            // SGBM bleeds the crown's disparity past its silhouette).
            let mask_r_m = 1.5 * r_crown + 1.0;
            self.ground.remove_within(top.x, top.y, mask_r_m);
            let t = &mut self.trees[id];
            t.mask_r_m = t.mask_r_m.max(mask_r_m);
            let cam = g.camera_in_ground();
            t.log.push(TreeSighting {
                frame: inp.index,
                box_px: b.rect_px,
                cut_bottom,
                top_px: top_px.map_or([f64::NAN; 2], |t| [t.0, t.1]),
                d_top_px: d_top,
                top_enu: [top.x, top.y, top.z],
                camera_enu: [cam.x, cam.y, cam.z],
                foot_enu: foot.map(|f| [f.x, f.y, f.z]),
                bottom_enu: bottom.map(|f| [f.x, f.y, f.z]),
                foot_source: if foot.is_some() { foot_src } else { "none" },
                features: px.len(),
                crown_source: crown_src,
            });
            t.tops.push(top);
            if let Some(f) = foot {
                t.feet.push(f);
                let mut fz: Vec<f64> = t.feet.iter().map(|q| q.z).collect();
                let mut fe: Vec<f64> = t.feet.iter().map(|q| q.x).collect();
                let mut fnn: Vec<f64> = t.feet.iter().map(|q| q.y).collect();
                let anchor = Point3::new(median(&mut fe), median(&mut fnn), median(&mut fz));
                self.ground.set_anchor(id as u64 + 1, &anchor);
            }
            if t.crown.len() < 5000 {
                t.crown.extend(crown.iter().copied());
            }
            if b.truth_id.is_some() {
                t.truth_id = b.truth_id;
            }
            out.trees_seen.push(id);
            self.log_box(inp.index, b, "measured");
        }
        if self.cfg.dense {
            out.ground_points += self.ground.len().saturating_sub(n_ground_before);
        }
        self.summarise(&mut out, &tracks_seen, curves);
        self.last_spans = out.spans.clone();
        out.ms = t0.elapsed().as_secs_f64() * 1e3;
        out.ms_rest = t2.elapsed().as_secs_f64() * 1e3;
        Ok(out)
    }

    /// The left-image region searched around a tree box: the box padded, widened over the ground
    /// around its foot (below and to both sides).
    fn tree_region(&self, b: &TreeBox) -> trees::RegionPx {
        let tc = &self.cfg.trees;
        let (bw, bh) = (b.rect_px[2] - b.rect_px[0], b.rect_px[3] - b.rect_px[1]);
        let side = tc.ground_side.max(tc.box_pad) * bw + 8.0;
        [
            (b.rect_px[0] - side).floor() as i32,
            (b.rect_px[1] - tc.box_pad * bh - 8.0).floor() as i32,
            (b.rect_px[2] + side).ceil() as i32,
            (b.rect_px[3] + tc.ground_band * bh + 8.0).ceil() as i32,
        ]
    }

    /// The ground patch ±`span_ground_half_m` around `centre` (e, n), projected at the current ground
    /// estimate there, as a left-image region (clipped to the image) with its depth range (m). `None`
    /// when the centre is behind the camera or beyond `max_range_m`, a corner is behind the camera, or
    /// less than 16 × 8 px of it is in the image (the ground under a near wire is below the image).
    fn ground_patch(
        &self,
        g: &GroundFromRect,
        centre: [f64; 2],
        max_range_m: f64,
    ) -> Option<(trees::RegionPx, f64, f64)> {
        let (w, h) = (self.rig.image_width as f64, self.rig.image_height as f64);
        let rect_from_ground =
            |p: &Point3<f64>| Point3::from(g.rotation.transpose() * (p.coords - g.translation_m));
        let r = self.cfg.span_ground_half_m;
        let (gz, _) = self
            .ground
            .height(self.cfg.ground_source, centre[0], centre[1]);
        let c = rect_from_ground(&Point3::new(centre[0], centre[1], gz));
        if c.z < 1.0 || c.z > max_range_m {
            return None;
        }
        let mut bounds = PixelBounds::empty();
        let (mut zmin, mut zmax) = (f64::MAX, f64::MIN);
        for (de, dn) in [(-r, -r), (r, -r), (-r, r), (r, r)] {
            let pc = rect_from_ground(&Point3::new(centre[0] + de, centre[1] + dn, gz));
            if pc.z < 1.0 {
                return None;
            }
            let px = self.rig.project_rect_left(&pc)?;
            bounds.add(px.x, px.y);
            (zmin, zmax) = (zmin.min(pc.z), zmax.max(pc.z));
        }
        let b = bounds.0;
        let reg = [
            b[0].max(0.0).floor() as i32,
            b[1].max(0.0).floor() as i32,
            b[2].min(w).ceil() as i32,
            b[3].min(h).ceil() as i32,
        ];
        (reg[2] - reg[0] >= 16 && reg[3] - reg[1] >= 8).then_some((reg, zmin, zmax))
    }

    /// Where the ground under the conductors is sought this frame: ground patches (centre (e, n), left
    /// region, depth range) around the known spans' lowest points first, then around this frame's
    /// conductor points, lowest first (a span's lowest point lies somewhere along the wires seen; once a
    /// span is known its lowest point may no longer be in view with the ground under it — from a low
    /// camera the ground under a near wire is below the image — so the ground is collected wherever the
    /// wires are seen, and queried later). Only patches in view count: a centre within 1.5 patch
    /// half-sizes of one looked at before is left out, and so is one whose ground is already well seen (every
    /// cell within half a patch size has seen `WELL_SEEN_PER_CELL` points: the cells keep a sample of
    /// `CELL_CAP`); at most `max_ground_patches` are taken per frame.
    /// (Until session 14 the known spans' lowest points took the slots before the view was checked: with
    /// more known lowest points than slots, none of them in view, a frame got no ground at all — the line
    /// flight's whole outbound pass along spans 1 and 2.)
    fn wire_ground_patches(
        &self,
        g: &GroundFromRect,
        wire_pieces: &[Vec<Point3<f64>>],
    ) -> Vec<([f64; 2], trees::RegionPx, f64, f64)> {
        let sep = 1.5 * self.cfg.span_ground_half_m;
        let mut cand: Vec<[f64; 2]> = self
            .last_spans
            .iter()
            .map(|s| [s.lowest_enu[0], s.lowest_enu[1]])
            .collect();
        let mut wire: Vec<&Point3<f64>> = wire_pieces.iter().flatten().collect();
        wire.sort_by(|a, b| a.z.total_cmp(&b.z));
        cand.extend(wire.iter().map(|p| [p.x, p.y]));
        let mut out: Vec<([f64; 2], trees::RegionPx, f64, f64)> = Vec::new();
        // Every centre looked at (taken or not): its neighbours within `sep` are not looked at again
        // (a patch's projection needs the ground height there, a robust local fit).
        let mut tried: Vec<[f64; 2]> = Vec::new();
        for c in cand {
            if out.len() >= self.cfg.max_ground_patches {
                break;
            }
            if tried.iter().any(|o| (o[0] - c[0]).hypot(o[1] - c[1]) < sep) {
                continue;
            }
            tried.push(c);
            if self.ground.well_seen(
                c[0],
                c[1],
                0.5 * self.cfg.span_ground_half_m,
                WELL_SEEN_PER_CELL,
            ) {
                continue;
            }
            if let Some((reg, zmin, zmax)) =
                self.ground_patch(g, c, self.cfg.dense_ground_max_range_m)
            {
                out.push((c, reg, zmin, zmax));
            }
        }
        out
    }

    /// The ground under each known span's lowest point as left-image regions (the sparse-feature ground
    /// of `dense = false`).
    fn span_ground_regions(&self, g: &GroundFromRect, max_range_m: f64) -> Vec<trees::RegionPx> {
        self.last_spans
            .iter()
            .filter_map(|s| self.ground_patch(g, [s.lowest_enu[0], s.lowest_enu[1]], max_range_m))
            .map(|r| r.0)
            .collect()
    }

    /// Left-image regions for features: each tree's region ([`Self::tree_region`]), and without dense
    /// ground the ground under each known span's lowest point (with it, matches outside the boxes are not
    /// used, so they are not searched for).
    fn feature_regions(&self, boxes: &[TreeBox], g: &GroundFromRect) -> Vec<trees::RegionPx> {
        let mut out: Vec<trees::RegionPx> = boxes.iter().map(|b| self.tree_region(b)).collect();
        if !self.cfg.dense {
            out.extend(self.span_ground_regions(g, self.cfg.ground_max_range_m));
        }
        out
    }

    /// The ground's orientation for the plane refinement: the ground frame's up in the rectified
    /// camera (`None` with `ground_plane_shape` off).
    fn ground_shape(&self, g: &GroundFromRect) -> Option<dense::GroundShape> {
        if !self.cfg.ground_plane_shape {
            return None;
        }
        let up_rect = g.rotation.transpose() * Vector3::z();
        let (cx_px, cy_px) = self.rig.principal_point_rect();
        Some(dense::GroundShape {
            normal_rect: [up_rect.x, up_rect.y, up_rect.z],
            cx_px,
            cy_px,
            f_px: self.rig.focal_px(),
        })
    }

    /// Dense ground points under the conductors ([`Self::wire_ground_patches`]): SGBM over each
    /// projected patch, pixels outside the (padded) tree boxes triangulated, a robust local plane
    /// (lowest layer, as [`GroundModel::stereo_plane`]) through them, and the points within 1 m of it kept
    /// in the terrain estimate (crowns, tower members and wires in the patch are above that layer).
    fn dense_wire_ground(
        &mut self,
        lg: &Mat,
        rg: &Mat,
        g: &GroundFromRect,
        wire_pieces: &[Vec<Point3<f64>>],
        tree_boxes: &[TreeBox],
    ) -> Result<(), VegetationError> {
        let fb = self.rig.focal_px() * self.rig.baseline_m();
        let cam_z = g.camera_in_ground().z;
        let r = 1.5 * self.cfg.span_ground_half_m;
        // Known trees' crowns (their tops, mask radii): not ground, whether or not boxed in this frame.
        let crowns: Vec<([f64; 2], f64)> = self
            .trees
            .iter()
            .filter(|t| !t.tops.is_empty())
            .map(|t| {
                let mut e: Vec<f64> = t.tops.iter().map(|q| q.x).collect();
                let mut n: Vec<f64> = t.tops.iter().map(|q| q.y).collect();
                ([median(&mut e), median(&mut n)], t.mask_r_m)
            })
            .collect();
        for (en, reg, zmin, zmax) in self.wire_ground_patches(g, wire_pieces) {
            let Some(mut c) =
                dense::dense_disparity(lg, rg, reg, fb / (zmax * 1.3), fb / (zmin / 1.3), true)?
            else {
                continue;
            };
            let in_box = |x: i32, y: i32| tree_boxes.iter().any(|b| b.contains(x as f64, y as f64));
            let refined = if self.cfg.ground_plane_refine {
                Some(dense::refine_ground_planes(
                    lg,
                    rg,
                    &mut c,
                    in_box,
                    // Tiles that fail here (a wire across them, weak texture, a shadow) are dropped: kept,
                    // their SGBM values (a wire's disparity spread over the ground behind it) put points
                    // 1–3 m above the terrain near seed 7's lowest points; a span's patch has tiles enough.
                    dense::PlaneRefineOptions {
                        shape: self.ground_shape(g),
                        drop_failed: true,
                    },
                )?)
            } else {
                None
            };
            let mut local = GroundModel::new_local(self.ground.home_z_m, self.cfg.ground);
            let mut pts = Vec::new();
            for (x, y, d) in c.pixels() {
                if x % 2 != 0 || y % 2 != 0 || in_box(x, y) {
                    continue;
                }
                let Some(p) = self.rig.disparity_to_point_rect(x as f64, y as f64, d) else {
                    continue;
                };
                let p = g.apply(&p);
                if p.z > cam_z - 1.0
                    || (p.x - en[0]).hypot(p.y - en[1]) > r
                    || crowns
                        .iter()
                        .any(|(c, m)| (p.x - c[0]).hypot(p.y - c[1]) <= *m)
                {
                    continue;
                }
                local.add(&p);
                pts.push(p);
            }
            let Some(plane) = local.stereo_plane(en[0], en[1]) else {
                continue;
            };
            let before = self.ground.len();
            for p in pts
                .iter()
                .filter(|p| (p.z - plane.at(p.x, p.y)).abs() <= 1.0)
            {
                self.ground.add(p);
            }
            tracing::debug!(
                centre = ?en.map(|v| v.round()),
                region = ?reg,
                points = pts.len(),
                kept = self.ground.len() - before,
                ?refined,
                z_m = plane.at(en[0], en[1]),
                "ground under the wires"
            );
        }
        Ok(())
    }

    /// A tree's foot on dense ground points: the crop's pixels from the box's lowest fifth down,
    /// triangulated, within `foot_radius_m` of the range-placed foot `f0`; a robust local plane through
    /// them; the foot is where the box's bottom-centre ray meets it (or `f0`'s position on it when the ray
    /// is too shallow). The points near that ground join the terrain estimate.
    fn dense_foot(
        &mut self,
        c: &dense::DenseCrop,
        b: &TreeBox,
        g: &GroundFromRect,
        f0: &Point3<f64>,
    ) -> DenseFoot {
        let y_lo = foot_rows_from(b);
        let (dmin, dmax) = self.d_range();
        let cam = g.camera_in_ground();
        // The foot's crop holds the trunk and the crown's lower part above the ground: the fit starts at
        // the lowest layer there (the densest layer may be the crown).
        let mut local = GroundModel::new_local(
            self.ground.home_z_m,
            GroundConfig {
                start_at_mode: false,
                ..self.cfg.ground
            },
        );
        let mut pts = Vec::new();
        for (x, y, d) in c.pixels() {
            if y < y_lo || x % 2 != 0 || y % 2 != 0 || d < dmin || d > dmax {
                continue;
            }
            let Some(p) = self.rig.disparity_to_point_rect(x as f64, y as f64, d) else {
                continue;
            };
            let p = g.apply(&p);
            if p.z > cam.z - 1.0 || (p.x - f0.x).hypot(p.y - f0.y) > self.cfg.foot_radius_m {
                continue;
            }
            local.add(&p);
            pts.push(p);
        }
        let Some(z0) = local.stereo_height(f0.x, f0.y) else {
            return DenseFoot::TooFew;
        };
        let v = f0 - cam;
        let mut foot = Point3::new(f0.x, f0.y, z0);
        if v.z < -0.05 * v.norm() {
            let mut z = z0;
            for _ in 0..2 {
                let q = cam + v * ((z - cam.z) / v.z);
                z = local.stereo_height(q.x, q.y).unwrap_or(z);
                foot = Point3::new(q.x, q.y, z);
            }
        }
        // The ground at a tree's base holds most of the foot crop's points within a metre (the
        // trunk and the lower crown the rest: ≥ 52 % on every oracle box of the five evaluation flights).
        // Less, and the "ground" is a layer of a crown: a detector's box on a tree's upper part (the line
        // flight's tree 13 in a CNN box inside the whole tree's: 28 %) put crown points 8 m up into the
        // terrain estimate (that tree's ground +8.3 m).
        let near: Vec<&Point3<f64>> = pts.iter().filter(|p| (p.z - foot.z).abs() <= 1.0).collect();
        if (near.len() as f64) < FOOT_MIN_GROUND_SHARE * pts.len() as f64 {
            tracing::debug!(
                tree = ?b.truth_id,
                foot_z = foot.z,
                share = near.len() as f64 / pts.len() as f64,
                box_px = ?b.rect_px.map(|v| v.round()),
                "dense foot on a crown layer, not ground: not used"
            );
            return DenseFoot::CrownLayer;
        }
        for p in near {
            self.ground.add(p);
        }
        DenseFoot::Ground(foot)
    }

    fn log_box(&mut self, frame: u64, b: &TreeBox, outcome: &'static str) {
        // Diagnostics only: a long flight's log stops growing (a day at 1 fps and a few boxes a frame).
        if self.box_log.len() < 200_000 {
            self.box_log.push(BoxOutcome {
                frame,
                truth_id: b.truth_id,
                box_px: b.rect_px,
                outcome,
            });
        }
    }

    /// What became of every tree box so far, in order.
    pub fn box_outcomes(&self) -> &[BoxOutcome] {
        &self.box_log
    }

    /// Every sighting of tree `id` (ids as in [`TreeEstimate::id`]); empty for an unknown id.
    pub fn tree_sightings(&self, id: usize) -> &[TreeSighting] {
        self.trees.get(id).map_or(&[], |t| t.log.as_slice())
    }

    /// Current estimates of every tree.
    pub fn tree_estimates(&self) -> Vec<TreeEstimate> {
        self.trees
            .iter()
            .enumerate()
            .map(|(id, t)| {
                let mut e: Vec<f64> = t.tops.iter().map(|q| q.x).collect();
                let mut n: Vec<f64> = t.tops.iter().map(|q| q.y).collect();
                let mut z: Vec<f64> = t.tops.iter().map(|q| q.z).collect();
                let top = [median(&mut e), median(&mut n), median(&mut z)];
                let stereo = self.cfg.ground_source != GroundSource::HomePlane;
                // A tree never seen with its foot in view stands on the terrain estimate around it,
                // robust to the crown points near it (`GroundModel::ground_under_crown`).
                let under_crown = || {
                    (stereo && self.cfg.ground.terrain_first)
                        .then(|| self.ground.ground_under_crown(top[0], top[1]))
                        .flatten()
                };
                // A foot above the lowest part of the tree seen in a sighting cut at the image
                // bottom (the trunk goes on below that) is not the trunk's base: a box on a crown part
                // (the demo's CNN gave one on tree 2's upper crown, its "foot" 15 m up).
                let lowest_cut = t
                    .log
                    .iter()
                    .filter(|l| l.cut_bottom)
                    .filter_map(|l| l.bottom_enu.map(|p| p[2]))
                    .fold(f64::INFINITY, f64::min);
                let mut fz: Vec<f64> = t
                    .feet
                    .iter()
                    .map(|q| q.z)
                    .filter(|z| *z <= lowest_cut)
                    .collect();
                let (gz, src) = if stereo && !fz.is_empty() {
                    (median(&mut fz), GroundSource::TreeFoot)
                } else if let Some(z) = under_crown() {
                    (z, GroundSource::Stereo)
                } else {
                    self.ground.height(self.cfg.ground_source, top[0], top[1])
                };
                TreeEstimate {
                    id,
                    top_enu: top,
                    ground_z_m: gz,
                    ground_source: src,
                    height_m: top[2] - gz,
                    sightings: t.tops.len(),
                    truth_id: t.truth_id,
                }
            })
            .collect()
    }

    /// Clearance of each tree to its nearest conductor curve.
    pub fn clearances(&self, curves: &[SpanCurve], trees: &[TreeEstimate]) -> Vec<Clearance> {
        let mut out = Vec::new();
        for t in trees {
            let track = &self.trees[t.id];
            let top = Point3::from(t.top_enu);
            let mut best: Option<Clearance> = None;
            // (lateral offset, z) of each conductor trusted beside the tree, at its position.
            let mut observed: Vec<(f64, f64)> = Vec::new();
            for c in curves {
                let (s, _) = c.coords_of(&top);
                let ext = self.cfg.curve_extend_m;
                // Only a conductor observed beside the tree (within `ext` along it) is compared with it.
                if !c.trusted_at(s, ext) {
                    continue;
                }
                let q = c.point_at(s);
                observed.extend(line_offset_m(&self.towers_enu, &q).map(|o| (o, q.z)));
                // Robust minimum: a low quantile of the crown points' distances
                // (`clearance_quantile`; single mismatches are not the crown).
                let mut d: Vec<(f64, Point3<f64>)> =
                    track.crown.iter().map(|p| c.distance_to(p, ext)).collect();
                if d.is_empty() {
                    continue;
                }
                d.sort_by(|a, b| a.0.total_cmp(&b.0));
                let k = (d.len() as f64 * self.cfg.clearance_quantile) as usize;
                let (dist, q) = d[k.min(d.len() - 1)];
                if !dist.is_finite() {
                    continue;
                }
                let gap = Some(c.point_at(s).z - t.top_enu[2]);
                let confirmed = t.sightings >= self.cfg.min_sightings_alarm;
                let mut severity = self.requirement.classify(dist);
                if !confirmed {
                    severity = severity.min(ClearanceSeverity::Warning);
                }
                if best.as_ref().is_none_or(|b| dist < b.distance_m) {
                    best = Some(Clearance {
                        tree: t.id,
                        conductor_track: c.track,
                        distance_m: dist,
                        vertical_gap_m: gap,
                        severity,
                        confirmed,
                        inside_mvcd: self.requirement.inside_mvcd(dist),
                        required_m: self.requirement.required_m,
                        closest_conductor_enu: [q.x, q.y, q.z],
                        tree_side_observed: None,
                        unseen_phase: None,
                    });
                }
            }
            if let Some(b) = best.as_mut() {
                b.tree_side_observed = line_offset_m(&self.towers_enu, &top).map(|o| {
                    let offsets: Vec<f64> = observed.iter().map(|c| c.0).collect();
                    tree_side_observed(o, &offsets, self.cfg.line_centre_half_width_m)
                });
                b.unseen_phase = unseen_phase(
                    &self.towers_enu,
                    &self.phases_enu,
                    &top,
                    &track.crown,
                    &observed,
                    b.distance_m,
                    self.cfg.clearance_quantile,
                    &self.cfg,
                );
            }
            out.extend(best);
        }
        out
    }

    /// `curves`: the span tracker's curves after this frame's conductors (`SpanTracker::curves`).
    fn summarise(
        &mut self,
        out: &mut VegetationOut,
        tracks_seen: &[usize],
        curves: Vec<SpanCurve>,
    ) {
        out.spans = curves;
        out.trees = self.tree_estimates();
        out.clearances = self.clearances(&out.spans, &out.trees);
        // Alarms when a tree's clearance gets worse than it was; sightings for what this frame updated.
        for c in out.clearances.iter().filter(|c| c.confirmed) {
            let t = &mut self.trees[c.tree];
            if c.severity > t.last_severity {
                let sev = match c.severity {
                    ClearanceSeverity::Violation => Severity::Critical,
                    ClearanceSeverity::Warning => Severity::Warning,
                    ClearanceSeverity::Ok => Severity::Info,
                };
                let te = &out.trees[c.tree];
                out.alarms.push(Alarm {
                    t_us: out.t_us,
                    severity: sev,
                    text: format!(
                        "vegetation {}: tree {:.1} m high is {:.1} m from a conductor (required {:.1} m){}",
                        match c.severity {
                            ClearanceSeverity::Violation => "VIOLATION",
                            _ => "warning",
                        },
                        te.height_m,
                        c.distance_m,
                        c.required_m,
                        if c.inside_mvcd { ", inside the FAC-003 MVCD" } else { "" }
                    ),
                });
            }
            t.last_severity = t.last_severity.max(c.severity);
        }
        // A tree measured inside the requirement but seen too few times to raise the alarm: the crew
        // hears of it while still on site (pass it again to confirm), once per tree.
        for c in out.clearances.iter().filter(|c| !c.confirmed) {
            let t = &mut self.trees[c.tree];
            if c.distance_m >= c.required_m
                || t.possible_noticed
                || t.last_severity == ClearanceSeverity::Violation
            {
                continue;
            }
            t.possible_noticed = true;
            let te = &out.trees[c.tree];
            out.alarms.push(Alarm {
                t_us: out.t_us,
                severity: Severity::Warning,
                text: format!(
                    "vegetation: possible violation, tree {:.1} m high is {:.1} m from a conductor (required {:.1} m), seen {} of the {} times an alarm needs: pass it again to confirm",
                    te.height_m,
                    c.distance_m,
                    c.required_m,
                    te.sightings,
                    self.cfg.min_sightings_alarm
                ),
            });
        }
        // A phase the line file puts nearer the tree than the conductors measured, but not seen beside
        // it, near enough to change the tree's severity: the crew hears of it once per tree while a pass
        // nearer that phase can still measure it.
        // Information, not a warning, even when the prediction lies inside the requirement: it is a
        // prediction, and on the line flight the CNN's boxes on cross-arms (steel beside the
        // attachment points) drew two such predictions with the tree detector. Where it can be made it
        // says more than the far-side notice below, which is then not sent.
        for c in out.clearances.iter() {
            let Some(u) = c.unseen_phase else { continue };
            let t = &mut self.trees[c.tree];
            // Only a prediction that changes the severity is worth the crew's attention in flight (the
            // report shows every one).
            if t.unseen_phase_noticed
                || t.last_severity == ClearanceSeverity::Violation
                || self.requirement.classify(u.distance_m) <= c.severity
            {
                continue;
            }
            t.unseen_phase_noticed = true;
            let te = &out.trees[c.tree];
            let inside = u.distance_m < c.required_m;
            out.alarms.push(Alarm {
                t_us: out.t_us,
                severity: Severity::Info,
                text: format!(
                    "vegetation: tree {:.1} m high measured {:.1} m from the conductors seen beside it, but the line file's tower geometry puts the phase at {:+.1} m from the line's centre, not seen there, {:.1} m from it{}: pass nearer that phase to measure it",
                    te.height_m,
                    c.distance_m,
                    u.offset_m,
                    u.distance_m,
                    if inside {
                        format!(", inside the required {:.1} m", c.required_m)
                    } else {
                        String::new()
                    }
                ),
            });
        }
        // A clearance taken to the far side's conductors only says little about the tree's own side: the
        // crew hears of it (information, once per tree) while a pass on that side can still measure it —
        // unless the line file's phases predict that side's conductors (above), which says more.
        for c in out
            .clearances
            .iter()
            .filter(|c| c.tree_side_observed == Some(false))
        {
            let t = &mut self.trees[c.tree];
            let top = Point3::from(out.trees[c.tree].top_enu);
            let predicted = segment_coords(&self.towers_enu, &top)
                .and_then(|(seg, f, _)| phase_chords(&self.phases_enu, seg, f))
                .is_some();
            if t.far_side_noticed || predicted {
                continue;
            }
            t.far_side_noticed = true;
            let te = &out.trees[c.tree];
            out.alarms.push(Alarm {
                t_us: out.t_us,
                severity: Severity::Info,
                text: format!(
                    "vegetation: tree {:.1} m high measured only against the far side's conductors ({:.1} m): its own side's phases were not seen beside it, pass on the tree's side to measure its clearance",
                    te.height_m, c.distance_m
                ),
            });
        }
        let conf = |n: usize| (1.0 - 1.0 / (1.0 + n as f64)).min(0.99);
        for &id in &out.trees_seen {
            let te = &out.trees[id];
            let c = out.clearances.iter().find(|c| c.tree == id);
            let g = self.frame.geodetic_from_enu(&Point3::from(te.top_enu));
            out.sightings.push(Sighting {
                t_us: out.t_us as i64,
                frame: out.index,
                kind: FindingKind::Vegetation,
                lat_deg: g.lat_deg,
                lon_deg: g.lon_deg,
                alt_m: g.alt_m,
                sigma_h_m: 0.5,
                sigma_v_m: 0.3,
                confidence: conf(te.sightings),
                attrs: serde_json::json!({
                    "span": c.map(|c| format!("C{}", c.conductor_track)),
                    "height_m": te.height_m,
                    "distance_m": c.map(|c| c.distance_m),
                    "vertical_gap_m": c.and_then(|c| c.vertical_gap_m),
                    "required_m": c.map(|c| c.required_m),
                    "severity": c.map_or("ok", |c| c.severity.journal_str()),
                    "confirmed": c.map(|c| c.confirmed),
                    "tree_side_observed": c.and_then(|c| c.tree_side_observed),
                    "unseen_phase_m": c.and_then(|c| c.unseen_phase).map(|u| u.distance_m),
                    "unseen_phase_offset_m": c.and_then(|c| c.unseen_phase).map(|u| u.offset_m),
                    "ground": te.ground_source,
                    "tree_boxes": self.boxes.label(),
                }),
                evidence: None,
            });
        }
        for s in out.spans.iter().filter(|s| tracks_seen.contains(&s.track)) {
            let lp = Point3::from(s.lowest_enu);
            let (gz, src) = self.ground.height(self.cfg.ground_source, lp.x, lp.y);
            let g = self.frame.geodetic_from_enu(&lp);
            out.sightings.push(Sighting {
                t_us: out.t_us as i64,
                frame: out.index,
                kind: FindingKind::Conductor,
                lat_deg: g.lat_deg,
                lon_deg: g.lon_deg,
                alt_m: g.alt_m,
                sigma_h_m: 1.0,
                sigma_v_m: s.rms_m.max(0.05),
                confidence: if s.lowest_observed { 0.9 } else { 0.4 },
                attrs: serde_json::json!({
                    "span": format!("C{}", s.track),
                    "height_m": lp.z - gz,
                    "lowest_observed": s.lowest_observed,
                    "ground": src,
                    "points": s.points,
                }),
                evidence: None,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Scalar, Vec3b, CV_8UC3};

    /// The side of the line: offsets from the nearest tower-to-tower segment, + to the right looking
    /// along the line; a tree beside the right-hand phases is "seen from its side" only with a conductor
    /// on the right (or at the centre).
    #[test]
    fn the_trees_side_of_the_line_is_judged_from_the_towers() {
        // An L-shaped line: east 300 m, then north 300 m.
        let towers = [
            (Point3::new(0.0, 0.0, 0.0), None),
            (Point3::new(300.0, 0.0, 0.0), None),
            (Point3::new(300.0, 300.0, 0.0), None),
        ];
        let off = |x: f64, y: f64| line_offset_m(&towers, &Point3::new(x, y, 12.0)).unwrap();
        // South of the first (eastward) span is to its right.
        assert!((off(150.0, -6.0) - 6.0).abs() < 1e-9);
        assert!((off(150.0, 4.5) + 4.5).abs() < 1e-9);
        // East of the second (northward) span is to its right.
        assert!((off(306.0, 200.0) - 6.0).abs() < 1e-9);
        assert_eq!(line_offset_m(&towers[..1], &Point3::origin()), None);
        // A tree 9.5 m left with only the right-hand phases (+4.5, +6) beside it: the near side unseen.
        assert!(!tree_side_observed(-9.5, &[4.5, 6.0], 1.0));
        assert!(tree_side_observed(-9.5, &[4.5, -4.6], 1.0));
        // A centre phase counts for either side; a tree under the centre needs any conductor.
        assert!(tree_side_observed(-9.5, &[0.3], 1.0));
        assert!(tree_side_observed(0.5, &[6.0], 1.0));
        assert!(!tree_side_observed(0.5, &[], 1.0));
    }

    /// A tree left of the line under the lower left-hand phase, with that phase not tracked: the line
    /// file's attachment points and the sag of the phases seen put it 2.5 m from the crown, where the
    /// measured clearance (to the upper phase) is 12 m.
    #[test]
    fn an_unseen_nearer_phase_is_predicted_from_the_line_geometry() {
        // A 200-m span due east; right of it is south (−y). Phases (offset, height above base): upper
        // and lower on each side at ±4.5 m, attached at 30 and 20 m; 6 m of sag at mid-span.
        let towers = [
            (Point3::new(0.0, 0.0, 0.0), None),
            (Point3::new(200.0, 0.0, 0.0), None),
        ];
        let ph = vec![(-4.5, 30.0), (-4.5, 20.0), (4.5, 30.0), (4.5, 20.0)];
        let phases = vec![ph.clone(), ph];
        let cfg = VegetationConfig::new(220.0, ClearanceTable::default_fac003());
        // The crown: its top 6 m left of the centre (y = +6) at 12 m, and points below and around it.
        let crown: Vec<Point3<f64>> = (0..50)
            .map(|i| {
                let a = i as f64 * 0.3;
                Point3::new(
                    100.0 + 2.0 * a.cos(),
                    6.0 + 2.0 * a.sin(),
                    12.0 - 0.1 * i as f64,
                )
            })
            .chain(std::iter::once(Point3::new(100.0, 6.0, 12.0)))
            .collect();
        let top = Point3::new(100.0, 6.0, 12.0);
        // Seen at mid-span: upper left, upper right, lower right (offset, z).
        let seen = [(-4.5, 24.0), (4.5, 24.0), (4.5, 14.0)];
        let u = unseen_phase(&towers, &phases, &top, &crown, &seen, 11.6, 0.0, &cfg)
            .expect("the lower left-hand phase is predicted nearer");
        assert!((u.offset_m + 4.5).abs() < 1e-9, "{u:?}");
        // Nearest crown point to (offset −4.5, z 14): the circle's point nearest the phase.
        assert!(u.distance_m > 1.5 && u.distance_m < 2.6, "{u:?}");
        // With that phase seen too, nothing is unseen; nor when the unseen phases are farther.
        let all = [(-4.5, 24.0), (-4.5, 14.0), (4.5, 24.0), (4.5, 14.0)];
        assert_eq!(
            unseen_phase(&towers, &phases, &top, &crown, &all, 2.4, 0.0, &cfg),
            None
        );
        assert_eq!(
            unseen_phase(&towers, &phases, &top, &crown, &seen, 2.0, 0.0, &cfg),
            None
        );
        // Without the phases' geometry, or with no conductor matching a phase: no prediction.
        assert_eq!(
            unseen_phase(&towers, &[], &top, &crown, &seen, 11.6, 0.0, &cfg),
            None
        );
        assert_eq!(
            unseen_phase(
                &towers,
                &phases,
                &top,
                &crown,
                &[(0.0, 24.0)],
                11.6,
                0.0,
                &cfg
            ),
            None
        );
    }

    /// A "tree" on a tower's lattice (the demo's CNN box 1.3 m from tower 1's axis, 7 m up) is dropped; a
    /// tree beside the tower, or above its top, is not.
    #[test]
    fn sightings_on_a_tower_axis_are_recognised() {
        let towers = [
            (Point3::new(0.0, 0.0, 0.0), Some(30.0)),
            (Point3::new(300.0, 0.0, 0.0), None),
        ];
        let r = 5.0;
        assert_eq!(
            tower_near(&towers, &Point3::new(1.3, 0.2, 7.0), r).map(|t| t.1),
            Some(0)
        );
        assert_eq!(tower_near(&towers, &Point3::new(6.0, 0.0, 7.0), r), None);
        assert_eq!(tower_near(&towers, &Point3::new(1.0, 0.0, 33.0), r), None);
        // A tower without a known height excludes at any height.
        assert_eq!(
            tower_near(&towers, &Point3::new(298.0, 2.0, 60.0), r).map(|t| t.1),
            Some(1)
        );
        assert_eq!(tower_near(&[], &Point3::new(0.0, 0.0, 1.0), r), None);
    }

    /// Foliage green passes the vegetation check, a grey lattice tower and brown soil do not.
    #[test]
    fn excess_green_separates_foliage_from_steel() {
        let mut img = Mat::new_rows_cols_with_default(2, 3, CV_8UC3, Scalar::all(0.0)).unwrap();
        // BGR: a sim crown's green, tower grey, soil brown.
        for (x, c) in [
            (0, [40u8, 110, 60]),
            (1, [128, 130, 127]),
            (2, [40, 70, 110]),
        ] {
            *img.at_2d_mut::<Vec3b>(0, x).unwrap() = Vec3b::from(c);
        }
        let cfg = TreeConfig::default();
        let e = |x: i32| {
            trees::excess_green_quantile(&img, &[(x, 0)], 0.5)
                .unwrap()
                .unwrap()
        };
        assert!(e(0) >= cfg.min_excess_green, "green {}", e(0));
        assert!(e(1) < cfg.min_excess_green, "grey {}", e(1));
        assert!(e(2) < cfg.min_excess_green, "brown {}", e(2));
        // Out-of-image pixels are ignored; a grey image is not checked.
        assert_eq!(
            trees::excess_green_quantile(&img, &[(9, 9)], 0.5).unwrap(),
            None
        );
        let grey =
            Mat::new_rows_cols_with_default(2, 2, opencv::core::CV_8U, Scalar::all(9.0)).unwrap();
        assert_eq!(
            trees::excess_green_quantile(&grey, &[(0, 0)], 0.5).unwrap(),
            None
        );
    }
}
