//! `linescout eval clearance`: arguments and the printed table (the work is `linescout::eval::clearance`).

use anyhow::{bail, Context, Result};
use linescout::eval::clearance::{evaluate, ClearanceOptions, TreeBoxMode};
use linescout::vegetation::{ClearanceSeverity, ClearanceTable, FeatureRegion, GroundSource};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct EvalClearanceArgs {
    /// A `linescout sim record` folder (ground_truth.json, manifest.json, flight.tlog, rig.yml, images).
    dir: PathBuf,
    /// Tree boxes: `truth` (oracle: the scene's tree solids projected through the rig) or `cnn`.
    #[arg(long, default_value = "truth")]
    tree_boxes: String,
    /// Ground under a point: `home` (plane through home) or `stereo` (terrain from the flight's stereo
    /// points; experimental, see docs/vegetation.md).
    #[arg(long, default_value = "stereo")]
    ground: String,
    /// Clearance table (TOML); default: the built-in assets/clearance/fac003.toml.
    #[arg(long)]
    table: Option<PathBuf>,
    /// Use the table's own utility margin instead of the scene's required clearance.
    #[arg(long)]
    table_margin: bool,
    /// Keep tree boxes on the line's towers (line.toml): the exclusion off, for comparison.
    #[arg(long)]
    no_tower_exclusion: bool,
    /// Sightings a tree needs before it can be a violation or raise an alarm (default 2).
    #[arg(long)]
    min_sightings: Option<usize>,
    /// Give the stage the recording's true poses instead of the tlog's (diagnostic: the telemetry's
    /// share of the errors).
    #[arg(long)]
    true_poses: bool,
    /// Keep SGBM's disparities on the ground (under the spans, around the tree feet) instead of the
    /// fitted disparity planes (for comparison; docs/vegetation.md, session 10).
    #[arg(long)]
    no_plane_refine: bool,
    /// Fit the refined ground tiles' disparity slopes instead of taking them from the ground's
    /// orientation (for comparison; docs/vegetation.md, session 11).
    #[arg(long)]
    free_plane_slopes: bool,
    /// Place each tree top at the median SGBM disparity of the crown's top rows instead of that
    /// disparity fitted to the images (for comparison; docs/vegetation.md, session 12).
    #[arg(long)]
    no_top_fit: bool,
    /// The smallest height (m) a tree box spans at its crown's range: nearer features are taken to lie
    /// on a wire or insulator in front of the tree (0: off, for comparison; docs/vegetation.md,
    /// session 13).
    #[arg(long, default_value_t = linescout::vegetation::trees::TreeConfig::default().min_box_height_m)]
    min_tree_box_m: f64,
    /// Keep a tree's top at its highest feature: no rise to the crown's silhouette in the dense
    /// disparities (the behaviour before session 15, for comparison; docs/vegetation.md).
    #[arg(long)]
    no_dense_top: bool,
    /// The dense top: rows the crown's dense silhouette top is moved down by (SGBM's window
    /// carries the crown's disparity into the rows just above it).
    #[arg(long, default_value_t = linescout::vegetation::trees::TreeConfig::default().dense_top_bleed_px)]
    dense_top_bleed_px: f64,
    /// The dense top: pixels around the wires (detected in the left image, or tracked and projected into
    /// it) that the silhouette walk ignores (0: off).
    #[arg(long, default_value_t = linescout::vegetation::trees::TreeConfig::default().dense_top_wire_px)]
    dense_top_wire_px: f64,
    /// The second run of the 2-D line detector: its ridge threshold (σ); 0 runs the detector once
    /// (session 16's behaviour).
    #[arg(long, default_value_t = linescout::vegetation::SECOND_LINE_K_SIGMA.unwrap_or(0.0))]
    second_line_k_sigma: f64,
    /// The dense top: do not check the rows it adds above the highest feature against the images.
    #[arg(long)]
    no_dense_top_verify: bool,
    /// The dense top: how far above its box (share of the box's height) the silhouette top may
    /// lie (a detector's box can stop short of a thin tip).
    #[arg(long, default_value_t = linescout::vegetation::trees::TreeConfig::default().dense_top_pad)]
    dense_top_pad: f64,
    /// The dense top: add the crown's dense pixels to the clearance's crown points (session 12's
    /// behaviour; off by default).
    #[arg(long)]
    dense_crown_points: bool,
    /// A tree's clearance is this quantile of its crown points' distances to the conductor (0.05 before
    /// session 13; docs/vegetation.md).
    #[arg(long, default_value_t = linescout::vegetation::CLEARANCE_QUANTILE)]
    clearance_quantile: f64,
    /// The flight's scene file, if the manifest's path does not resolve from here.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Farthest point used (m); bounds the disparity search.
    #[arg(long, default_value_t = 120.0)]
    max_range_m: f64,
    /// Where tree and ground features are detected: `regions` (padded tree boxes, the ground around
    /// their feet and under the spans' lowest points, and their epipolar bands) or `full` (whole images).
    #[arg(long, default_value = "regions")]
    features: String,
    /// Process every N-th frame only (quick runs).
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Process at most this many frames.
    #[arg(long)]
    max_frames: Option<usize>,
    /// With `--tree-boxes cnn`: the ONNX model (default assets/models/tree_detector/tree_detector.onnx).
    #[arg(long)]
    tree_model: Option<PathBuf>,
    /// With `--tree-boxes cnn`: the ONNX Runtime library (default: LINESCOUT_ORT_LIB, else .ort/).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

fn parse_features(s: &str) -> Result<FeatureRegion> {
    match s {
        "regions" => Ok(FeatureRegion::Regions),
        "full" => Ok(FeatureRegion::FullImage),
        _ => bail!("--features {s}: use `regions` or `full`"),
    }
}

fn f(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.3}")
    } else {
        "–".into()
    }
}

pub fn eval_clearance(a: EvalClearanceArgs) -> Result<()> {
    let Some(tree_boxes) = TreeBoxMode::parse(&a.tree_boxes) else {
        bail!("--tree-boxes {}: use `truth` or `cnn`", a.tree_boxes);
    };
    let Some(ground) = GroundSource::parse(&a.ground) else {
        bail!("--ground {}: use `stereo` or `home`", a.ground);
    };
    if !(0.0..=1.0).contains(&a.clearance_quantile) {
        bail!(
            "--clearance-quantile {}: use a quantile between 0 and 1 (default {})",
            a.clearance_quantile,
            linescout::vegetation::CLEARANCE_QUANTILE
        );
    }
    let table = match &a.table {
        Some(p) => ClearanceTable::load(p)?,
        None => ClearanceTable::default_fac003(),
    };
    let opt = ClearanceOptions {
        tree_boxes,
        ground,
        table,
        margin_from_truth: !a.table_margin,
        tower_exclusion: !a.no_tower_exclusion,
        min_sightings_alarm: a.min_sightings,
        true_poses: a.true_poses,
        plane_refine: !a.no_plane_refine,
        plane_shape: !a.free_plane_slopes,
        top_fit: !a.no_top_fit,
        min_box_height_m: a.min_tree_box_m,
        dense_top: !a.no_dense_top,
        dense_top_bleed_px: a.dense_top_bleed_px,
        dense_top_wire_px: a.dense_top_wire_px,
        dense_top_verify: !a.no_dense_top_verify,
        dense_top_pad: a.dense_top_pad,
        dense_crown_points: a.dense_crown_points,
        clearance_quantile: a.clearance_quantile,
        second_line_k_sigma: (a.second_line_k_sigma > 0.0).then_some(a.second_line_k_sigma),
        scene: a.scene.clone(),
        max_range_m: a.max_range_m,
        features: parse_features(&a.features)?,
        stride: a.stride,
        tree_model: a.tree_model.clone(),
        ort_lib: a.ort_lib.clone(),
        max_frames: a.max_frames,
        ..Default::default()
    };
    let r = evaluate(&a.dir, &opt).with_context(|| format!("evaluating {}", a.dir.display()))?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "vegetation clearance on {} ({} frames, {} without pose)",
        a.dir.display(),
        r.frames,
        r.frames_without_pose
    );
    println!(
        "tree boxes: {}{}; ground: {:?}; required clearance {:.2} m (MVCD {:.2} m + margin)",
        r.tree_boxes,
        if r.tree_boxes_oracle {
            " — ORACLE boxes, not a detector result"
        } else {
            ""
        },
        r.ground,
        r.required_m,
        r.mvcd_m
    );
    println!();
    println!("{:<40} {:>10}", "metric", "value");
    for (k, v) in [
        (
            "trees measured / true",
            format!("{} / {}", r.trees, r.trees_true),
        ),
        (
            "  true trees in view / of them measured",
            format!("{} / {}", r.trees_in_view, r.trees_in_view_measured),
        ),
        ("tree height RMSE m", f(r.tree_height_rmse_m)),
        (
            "tree height RMSE m (home-plane ground)",
            f(r.tree_height_rmse_home_plane_m),
        ),
        ("tree top altitude RMSE m", f(r.tree_top_z_rmse_m)),
        ("ground under trees RMSE m", f(r.ground_rmse_m)),
        ("conductor tracks", r.conductor_tracks.to_string()),
        (
            "conductors with observed lowest point",
            r.conductors.to_string(),
        ),
        (
            "conductor lowest-point height RMSE m",
            f(r.conductor_height_rmse_m),
        ),
        (
            "  same, home-plane ground",
            f(r.conductor_height_rmse_home_plane_m),
        ),
        (
            "conductor lowest-point altitude RMSE m",
            f(r.conductor_lowest_alt_rmse_m),
        ),
        ("clearance RMSE m (per span)", f(r.clearance_rmse_m)),
        (
            "tree distance RMSE m (trees within 15 m)",
            f(r.tree_distance_rmse_m),
        ),
        (
            "  taken to far-side conductors only",
            r.clearances_far_side_only.to_string(),
        ),
        (
            "  same, with unseen phases' predictions if nearer",
            f(r.tree_distance_rmse_nearest_m),
        ),
        (
            "  with an unseen phase predicted nearer (RMSE m)",
            format!(
                "{} ({})",
                r.clearances_unseen_phase,
                f(r.unseen_phase_rmse_m)
            ),
        ),
        (
            "  > 1 m too large / of them flagged",
            format!(
                "{} / {}",
                r.distance_overestimated, r.distance_overestimated_flagged
            ),
        ),
        ("violations true", r.violations_true.to_string()),
        ("violations found", r.violations_found.to_string()),
        ("violations missed", r.violations_missed.to_string()),
        (
            "  of them measured inside but too few sightings",
            r.violations_unconfirmed.to_string(),
        ),
        (
            "alarms raised (critical / warning)",
            format!("{} / {}", r.alarms_critical, r.alarms_warning),
        ),
        (
            "  of them in view of the flight (found / in view)",
            format!(
                "{} / {}",
                r.violations_true_in_view - r.violations_missed_in_view,
                r.violations_true_in_view
            ),
        ),
        ("false alarms", r.false_alarms.to_string()),
        ("ms per frame", format!("{:.0}", r.ms_per_frame)),
        (
            "  conductors / features / rest",
            format!(
                "{:.0} / {:.0} / {:.0}",
                r.ms_conductors_per_frame, r.ms_features_per_frame, r.ms_rest_per_frame
            ),
        ),
        ("stereo ground points", r.ground_points.points.to_string()),
        (
            "  median / p15 height above terrain m",
            format!(
                "{:.2} / {:.2}",
                r.ground_points.median_above_m, r.ground_points.p15_above_m
            ),
        ),
        (
            "  share on ground (±0.5) / >2 m above / >2 m below",
            format!(
                "{:.2} / {:.2} / {:.2}",
                r.ground_points.share_on_ground,
                r.ground_points.share_above_2m,
                r.ground_points.share_below_2m
            ),
        ),
    ] {
        println!("{k:<40} {v:>10}");
    }
    println!();
    println!(
        "{:>4} {:>5} {:>6} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>4} {:>9} {:>10}",
        "tree",
        "sight",
        "true h",
        "h",
        "h err",
        "top err",
        " ·range",
        " ·row",
        "gnd err",
        "range m",
        "cut",
        "dist m",
        "severity"
    );
    for t in &r.per_tree {
        let o = |v: Option<f64>| v.map_or("–".to_string(), |x| format!("{x:.2}"));
        println!(
            "{:>4} {:>5} {:>6.2} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>4} {:>9} {:>10}{}",
            t.truth_id,
            t.sightings,
            t.height_true_m,
            o(t.height_m),
            o(t.height_err_m),
            o(t.top_z_err_m),
            o(t.top_from_range_m),
            o(t.top_from_row_m),
            o(t.ground_err_m),
            t.range_m.map_or("–".to_string(), |r| format!("{r:.0}")),
            t.cut_bottom,
            o(t.distance_m),
            t.severity.map_or("–".into(), |s| format!("{s:?}")),
            if t.violating_true { "  (violates)" } else { "" }
        );
    }
    for u in &r.unmatched_trees {
        println!(
            "  estimate {} matches no true tree: {:.1} m high, top at ({:.1}, {:.1}, {:.1}) m ENU, {} sightings, \
             nearest true tree {:.1} m, nearest tower {:.1} m, clearance {}",
            u.estimate,
            u.height_m,
            u.top_enu[0],
            u.top_enu[1],
            u.top_enu[2],
            u.sightings,
            u.nearest_tree_m,
            u.nearest_tower_m,
            u.distance_m.map_or("–".into(), |d| format!(
                "{d:.2} m ({:?})",
                u.severity.unwrap_or(ClearanceSeverity::Ok)
            ))
        );
    }
    println!();
    println!(
        "{:>4} {:>5} {:>6} {:>7} {:>6} {:>9} {:>8} {:>8} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8}  ground / siblings",
        "span",
        "phase",
        "track",
        "points",
        "frames",
        "observed",
        "true h",
        "h err",
        "alt err",
        "gnd err",
        "offset",
        "along",
        "σ along",
        "step"
    );
    for c in &r.per_conductor {
        println!(
            "{:>4} {:>5} {:>6} {:>7} {:>6} {:>9} {:>8.2} {:>8.2} {:>9.2} {:>9.2} {:>8.2} {:>8.2} {:>8} {:>8.2}  {:?} / {:?}",
            c.span,
            c.phase,
            c.track,
            c.points,
            c.frames,
            c.lowest_observed,
            c.height_true_m,
            c.height_err_m,
            c.lowest_alt_err_m,
            c.ground_err_m,
            c.lowest_offset_m,
            c.lowest_offset_along_m,
            c.lowest_sigma_m.map_or_else(|| "–".into(), |v| format!("{v:.2}")),
            c.terrain_step_m,
            c.ground_source,
            c.lowest_from_tracks
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct BenchVegetationArgs {
    /// A `linescout sim record` folder (as for `eval clearance`).
    dir: PathBuf,
    /// Frames used (spread by --stride from the start).
    #[arg(long, default_value_t = 10)]
    frames: usize,
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// The flight's scene file, if the manifest's path does not resolve from here.
    #[arg(long)]
    scene: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

/// `linescout bench vegetation`: the stage with features in regions against the whole-image peer, same
/// frames, same run; ms per frame by part and the accuracy each gives.
pub fn bench_vegetation(a: BenchVegetationArgs) -> Result<()> {
    let run = |features: FeatureRegion| {
        let opt = ClearanceOptions {
            features,
            stride: a.stride,
            max_frames: Some(a.frames),
            scene: a.scene.clone(),
            ground: GroundSource::Stereo,
            ..Default::default()
        };
        evaluate(&a.dir, &opt).with_context(|| format!("benchmarking on {}", a.dir.display()))
    };
    let full = run(FeatureRegion::FullImage)?;
    let reg = run(FeatureRegion::Regions)?;
    let speedup = full.ms_per_frame / reg.ms_per_frame.max(1e-9);
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "frames": reg.frames,
                "ms_per_frame_full": full.ms_per_frame,
                "ms_per_frame_regions": reg.ms_per_frame,
                "speedup": speedup,
                "full": {
                    "ms_conductors": full.ms_conductors_per_frame,
                    "ms_features": full.ms_features_per_frame,
                    "ms_rest": full.ms_rest_per_frame,
                    "trees": full.trees,
                    "tree_top_z_rmse_m": full.tree_top_z_rmse_m,
                    "tree_height_rmse_m": full.tree_height_rmse_m,
                    "ground_points": full.ground_points.points,
                },
                "regions": {
                    "ms_conductors": reg.ms_conductors_per_frame,
                    "ms_features": reg.ms_features_per_frame,
                    "ms_rest": reg.ms_rest_per_frame,
                    "trees": reg.trees,
                    "tree_top_z_rmse_m": reg.tree_top_z_rmse_m,
                    "tree_height_rmse_m": reg.tree_height_rmse_m,
                    "ground_points": reg.ground_points.points,
                },
            })
        );
        return Ok(());
    }
    println!(
        "vegetation stage on {} ({} frames, stride {}; tree boxes {}; shared machine — compare the ratio)",
        a.dir.display(),
        reg.frames,
        a.stride,
        reg.tree_boxes
    );
    println!(
        "{:<22} {:>9} {:>11} {:>9} {:>7} {:>6} {:>11} {:>10} {:>9}",
        "features",
        "ms/frame",
        "conductors",
        "features",
        "rest",
        "trees",
        "top z RMSE",
        "h RMSE",
        "gnd pts"
    );
    for (name, r) in [("full image (peer)", &full), ("regions", &reg)] {
        println!(
            "{:<22} {:>9.0} {:>11.0} {:>9.0} {:>7.0} {:>6} {:>11} {:>10} {:>9}",
            name,
            r.ms_per_frame,
            r.ms_conductors_per_frame,
            r.ms_features_per_frame,
            r.ms_rest_per_frame,
            r.trees,
            f(r.tree_top_z_rmse_m),
            f(r.tree_height_rmse_m),
            r.ground_points.points
        );
    }
    println!("speed-up (full / regions): {speedup:.2}x");
    Ok(())
}
