//! `eval clearance` on a short rendering of the vegetation flight (assets/scenes/veg_corridor.toml): the
//! CLI's JSON has the documented keys, the oracle is labelled, trees are measured, and at least one of
//! the scene's violating trees (trees 0 and 1 of span 0) is found. Renders 20 pairs at scale 0.4 once into
//! target/test-flights/ (the same recording tests/pipeline_vegetation.rs uses).

#[path = "veg_flight/mod.rs"]
mod veg_flight;

use std::path::Path;
use std::process::Command;

#[test]
fn eval_clearance_reports_the_keys_and_finds_a_violating_tree() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = veg_flight::veg_corridor_20();
    let o = Command::new(env!("CARGO_BIN_EXE_linescout"))
        .current_dir(root)
        .args(["eval", "clearance", "--json"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    assert_eq!(
        text.trim().lines().count(),
        1,
        "exactly one JSON object: {text}"
    );
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    for k in [
        "trees",
        "tree_height_rmse_m",
        "conductor_height_rmse_m",
        "violations_true",
        "violations_found",
        "violations_missed",
        "false_alarms",
    ] {
        assert!(v.get(k).is_some(), "missing key {k}: {v}");
    }
    assert_eq!(v["tree_boxes_oracle"], true);
    assert!(v["tree_boxes"].as_str().unwrap().contains("oracle"));
    // Each tree's distance against the truth's per-tree clearance (a fresh recording has it), and what
    // the crew heard: the violation found raised a critical alarm.
    let near: Vec<&serde_json::Value> = v["per_tree"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["distance_m"].is_f64())
        .collect();
    assert!(
        near.iter().all(|t| t["distance_true_m"].is_f64()),
        "per-tree true distance missing: {near:?}"
    );
    assert!(v["tree_distance_rmse_m"].is_f64(), "{v}");
    assert!(v["violations_unconfirmed"].is_u64(), "{v}");
    assert!(
        v["alarms_critical"].as_u64().unwrap() >= v["violations_found"].as_u64().unwrap(),
        "{v}"
    );
    assert_eq!(v["violations_true"], 3, "{v}");
    assert!(v["trees"].as_u64().unwrap() >= 2, "{v}");
    assert!(
        v["violations_found"].as_u64().unwrap() >= 1,
        "no violating tree found: {}",
        serde_json::to_string_pretty(&v["per_tree"]).unwrap()
    );
    assert_eq!(
        v["violations_found"].as_u64().unwrap() + v["violations_missed"].as_u64().unwrap(),
        3
    );
    // Tree 10 (span 2) is never in view of this flight (it inspects tower 1 only): the coverage keys say
    // which violations the flight could find at all.
    let in_view = v["violations_true_in_view"].as_u64().unwrap();
    assert!((1..=2).contains(&in_view), "{v}");
    assert!(v["violations_missed_in_view"].as_u64().unwrap() <= in_view);
    // The default ground is the flight's own (dense stereo ground, tree feet); with oracle boxes the tree
    // heights were 0.74 m RMSE when written (1.55 m before the dense ground, 2.09 m on the home plane).
    assert_eq!(v["ground"], "stereo");
    let rmse = v["tree_height_rmse_m"].as_f64().unwrap();
    assert!(rmse < 1.2, "tree height RMSE {rmse} m");
    // The tops' altitude alone: 0.144 m RMSE when written with their range fitted to the images
    // (`tree_top_fit`), 0.380 m at the top rows' median SGBM disparity (`--no-top-fit`).
    assert_eq!(v["tree_top_fit"], true);
    let top_rmse = v["tree_top_z_rmse_m"].as_f64().unwrap();
    assert!(top_rmse < 0.3, "tree top altitude RMSE {top_rmse} m");
    // The violating tree's clearance, the 2 % quantile of its crown points' distances: 0.11 m off when
    // written (1.74 m against 1.63 m true; the 5 % quantile: 2.01 m, 0.38 m optimistic).
    assert_eq!(v["clearance_quantile"], 0.02);
    let clr = v["clearance_rmse_m"].as_f64().unwrap();
    assert!(clr < 0.25, "clearance error {clr} m");
    // The conductors' lowest points: heights above ground 0.28 m RMSE on this recording when written
    // (0.30 m on seed 11, 0.53 m on the demo flight; 4.87 m while one track mixed phases 3 and 5 and ran
    // on across tower 1 into span 1 — the joins now keep a track one sagging parabola). Their altitude
    // alone (no ground model) was 0.07 m RMSE (3.75 m with the mixed track).
    assert!(v["conductors"].as_u64().unwrap() >= 3, "{v}");
    let h_rmse = v["conductor_height_rmse_m"].as_f64().unwrap();
    assert!(
        h_rmse < 0.8,
        "conductor lowest-point height RMSE {h_rmse} m: {}",
        serde_json::to_string_pretty(&v["per_conductor"]).unwrap()
    );
    let alt_rmse = v["conductor_lowest_alt_rmse_m"].as_f64().unwrap();
    assert!(alt_rmse < 0.3, "lowest-point altitude RMSE {alt_rmse} m");
    // They stand on the ground collected under the wires: the ground there against the true terrain
    // (median |error| 0.2 m on OUTPUT_VERSION 6, 0.33 m on 7 when written; 1.9–2.8 m when the only ground
    // patch was a sliver with a crown in it).
    // No false alarm: a curve is only trusted where it was observed, no join across a long gap, no
    // "conductor" inside a crown (v6's tree 6 was reported 0.65 m from a track joined through it).
    let mut g_err: Vec<f64> = v["per_conductor"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["lowest_observed"] == true)
        .filter_map(|c| c["ground_err_m"].as_f64())
        .map(f64::abs)
        .collect();
    g_err.sort_by(f64::total_cmp);
    assert!(!g_err.is_empty(), "{v}");
    let g_med = g_err[g_err.len() / 2];
    assert!(
        g_med < 1.5,
        "ground under the lowest points: median |error| {g_med} m ({g_err:?})"
    );
    assert_eq!(
        v["false_alarms"],
        0,
        "unmatched or non-violating trees reported as violations: {}",
        serde_json::to_string_pretty(&v["per_tree"]).unwrap()
    );
    // Per-tree diagnostics (session 6): the top's error split into its range and row parts, the ground's
    // source, what became of the tree's boxes; the counts of trees in view.
    for t in v["per_tree"].as_array().unwrap() {
        for k in [
            "top_z_err_m",
            "top_from_range_m",
            "top_from_row_m",
            "ground_err_m",
            "ground_source",
            "range_m",
            "frames",
            "cut_bottom",
            "box_outcomes",
            "frames_in_view",
        ] {
            assert!(t.get(k).is_some(), "per_tree lacks {k}: {t}");
        }
    }
    let in_view = v["trees_in_view"].as_u64().unwrap();
    assert!(
        v["trees_in_view_measured"].as_u64().unwrap() <= in_view,
        "{v}"
    );
    assert!(v["trees"].as_u64().unwrap() >= 2 && in_view >= 2, "{v}");
    for c in v["per_conductor"].as_array().unwrap() {
        for k in [
            "ground_source",
            "ground_err_m",
            "lowest_offset_m",
            "terrain_step_m",
        ] {
            assert!(c.get(k).is_some(), "per_conductor lacks {k}: {c}");
        }
    }

    // The product's own tree detector runs too (its recall on the simulator's trees is the domain gap
    // docs/trees.md measures); a runtime that does not load is a clear error naming the fix.
    let o = Command::new(env!("CARGO_BIN_EXE_linescout"))
        .current_dir(root)
        .args(["eval", "clearance", "--tree-boxes", "cnn", "--json"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8(o.stdout).unwrap().trim()).unwrap();
    assert_eq!(v["tree_boxes"], "cnn");
    assert_eq!(v["tree_boxes_oracle"], false);
    // The CNN finds tree 0's violation (3 sightings when written) and raises none on its one-off boxes:
    // an estimate seen once is at most a warning (here a 0.74 m "tree" 4.2 m from a conductor, reported a
    // violation before the rule).
    assert!(v["violations_found"].as_u64().unwrap() >= 1, "{v}");
    assert_eq!(
        v["false_alarms"],
        0,
        "{}",
        serde_json::to_string_pretty(&v["unmatched_trees"]).unwrap()
    );
    for u in v["unmatched_trees"].as_array().unwrap() {
        if u["sightings"] == 1 {
            assert_ne!(u["severity"], "violation", "{u}");
        }
    }
    // Nor any warning: the CNN's boxes on trees that a conductor crosses (their features on the wire,
    // 6–8 m from the camera) and on trees beyond the search's reach (a dense crown at its smallest
    // disparity) put three "trees" beside the wires before the two rules, one of them a warning.
    assert_eq!(v["tree_min_box_height_m"], 2.0);
    let warned: Vec<&serde_json::Value> = v["unmatched_trees"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|u| u["severity"] == "warning" || u["severity"] == "violation")
        .collect();
    assert!(warned.is_empty(), "{warned:?}");
    let o = Command::new(env!("CARGO_BIN_EXE_linescout"))
        .current_dir(root)
        .args([
            "eval",
            "clearance",
            "--tree-boxes",
            "cnn",
            "--ort-lib",
            "/nonexistent/libonnxruntime.so",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--tree-boxes truth"));
    let o = Command::new(env!("CARGO_BIN_EXE_linescout"))
        .args(["eval", "clearance"])
        .arg(out.join("nope"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nope"));
}
