//! The vegetation/line stage as a pipeline thread, on a recorded simulator flight of the vegetation scene
//! (assets/scenes/veg_corridor.toml, 20 pairs at scale 0.4, rendered once into target/test-flights/ and
//! re-used): conductor spans and a tree clearance reach the journal and the report; a slow vegetation
//! stage takes only the newest pairs and never costs the insulator path a frame (counters, not timings).

#[path = "veg_flight/mod.rs"]
mod veg_flight;

use linescout::capture::Pace;
use linescout::journal::{self, FindingKind, Record};
use linescout::pipeline::replay::{replay, ReplayOptions};
use linescout::pipeline::vegetation::{TreeBoxChoice, TreeBoxFactory};
use linescout::pipeline::DropPolicy;
use linescout::vegetation::{TreeBox, TreeBoxSource, VegetationError};
use opencv::core::Mat;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

fn flight() -> PathBuf {
    veg_flight::veg_corridor_20()
}

/// Oracle tree boxes: each true tree's axis (ground to top) projected through the frame's true left
/// camera (ideal pinhole, the simulator's rig), widened to a crown. The CNN does not find the simulator's
/// trees (docs/trees.md), so the test measures the stage's plumbing with boxes it can trust.
struct Oracle {
    per_frame: HashMap<u64, Vec<TreeBox>>,
}

impl Oracle {
    fn load(dir: &Path) -> Self {
        let gt: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("ground_truth.json")).unwrap())
                .unwrap();
        let (f, cx, cy) = (
            gt["rig"]["focal_px"].as_f64().unwrap(),
            gt["rig"]["cx_px"].as_f64().unwrap(),
            gt["rig"]["cy_px"].as_f64().unwrap(),
        );
        let (w, h) = (
            gt["rig"]["image_width"].as_f64().unwrap(),
            gt["rig"]["image_height"].as_f64().unwrap(),
        );
        let v3 = |v: &serde_json::Value| -> [f64; 3] {
            let a = v.as_array().unwrap();
            [
                a[0].as_f64().unwrap(),
                a[1].as_f64().unwrap(),
                a[2].as_f64().unwrap(),
            ]
        };
        let trees: Vec<(usize, [f64; 3], f64)> = gt["trees"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(i, t)| (i, v3(&t["top_enu"]), t["height_m"].as_f64().unwrap()))
            .collect();
        let mut per_frame = HashMap::new();
        for fr in gt["frames"].as_array().unwrap() {
            let c = v3(&fr["left_camera"]["position_enu"]);
            let r: Vec<[f64; 3]> = fr["left_camera"]["enu_from_camera"]
                .as_array()
                .unwrap()
                .iter()
                .map(v3)
                .collect();
            let project = |p: [f64; 3]| -> Option<(f64, f64)> {
                let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                let q: Vec<f64> = (0..3)
                    .map(|j| (0..3).map(|k| r[k][j] * d[k]).sum())
                    .collect();
                (q[2] > 1.0).then(|| (f * q[0] / q[2] + cx, f * q[1] / q[2] + cy))
            };
            let mut boxes = Vec::new();
            for (i, top, ht) in &trees {
                let (Some(a), Some(b)) = (project(*top), project([top[0], top[1], top[2] - ht]))
                else {
                    continue;
                };
                let hp = (b.1 - a.1).abs();
                let half = 0.4 * hp;
                let rect = [
                    (a.0.min(b.0) - half).max(0.0),
                    (a.1.min(b.1) - 0.05 * hp).max(0.0),
                    (a.0.max(b.0) + half).min(w - 1.0),
                    a.1.max(b.1).min(h - 1.0),
                ];
                if rect[2] - rect[0] >= 12.0 && rect[3] - rect[1] >= 12.0 {
                    boxes.push(TreeBox {
                        rect_px: rect,
                        score: 1.0,
                        truth_id: Some(*i),
                    });
                }
            }
            per_frame.insert(fr["index"].as_u64().unwrap(), boxes);
        }
        Self { per_frame }
    }
}

impl TreeBoxSource for Oracle {
    fn boxes(&mut self, index: u64, _: u64, _: &Mat) -> Result<Vec<TreeBox>, VegetationError> {
        Ok(self.per_frame.get(&index).cloned().unwrap_or_default())
    }
    fn label(&self) -> String {
        "truth (oracle, test)".into()
    }
    fn is_oracle(&self) -> bool {
        true
    }
}

fn oracle(dir: &Path) -> TreeBoxChoice {
    let dir = dir.to_path_buf();
    TreeBoxChoice::Custom(TreeBoxFactory(Arc::new(move || {
        Box::new(Oracle::load(&dir)) as Box<dyn TreeBoxSource>
    })))
}

fn opts(out: &Path, tree_boxes: TreeBoxChoice) -> ReplayOptions {
    ReplayOptions {
        out: Some(out.to_path_buf()),
        pace: Pace::Fast,
        policy: DropPolicy::Block,
        log_every: 0,
        overlay_every: 5,
        tree_boxes,
        ..ReplayOptions::default()
    }
}

#[test]
fn vegetation_stage_journals_spans_and_a_clearance_and_the_report_lists_them() {
    let dir = flight();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    // Every pair through the vegetation stage too (an evaluation of the recording, as eval clearance).
    let o = replay(
        &dir,
        &ReplayOptions {
            vegetation_lossless: true,
            ..opts(&out, oracle(&dir))
        },
        Arc::new(AtomicBool::new(false)),
    )
    .expect("replay");
    let s = &o.summary;
    let v = s.vegetation.as_ref().expect("vegetation stage ran");
    assert_eq!(s.processed, 20, "{s:?}");
    assert_eq!(
        v.frames, 20,
        "lossless: every pair through the stage: {v:?}"
    );
    assert_eq!(v.dropped, 0);
    assert!(v.tree_boxes.contains("oracle"), "{v:?}");
    assert!(v.spans >= 1, "no conductor span: {v:?}");
    assert!(v.clearances >= 1, "no clearance: {v:?}");

    let c = journal::read(&out).expect("journal reads back");
    let conductors = c
        .findings
        .list
        .iter()
        .filter(|f| f.kind == FindingKind::Conductor)
        .count();
    assert!(conductors >= 1, "no conductor finding in the journal");
    let clearance = c.records.iter().find_map(|r| match r {
        Record::Sighting { sighting, .. }
            if sighting.kind == FindingKind::Vegetation
                && sighting.attrs["distance_m"].is_number() =>
        {
            Some(sighting.clone())
        }
        _ => None,
    });
    let clearance = clearance.expect("a tree sighting with its clearance in the journal");
    let d = clearance.attrs["distance_m"].as_f64().unwrap();
    assert!((0.0..200.0).contains(&d), "{d}");
    assert!(clearance.attrs["required_m"].as_f64().unwrap() > 0.0);
    assert_eq!(v.conductor_sightings + v.tree_sightings, {
        c.records
            .iter()
            .filter(|r| {
                matches!(r, Record::Sighting { sighting, .. }
                if matches!(sighting.kind, FindingKind::Conductor | FindingKind::Vegetation))
            })
            .count()
    });
    // Vegetation alarms reach the journal as alarms.
    let veg_alarms = c
        .records
        .iter()
        .filter(|r| matches!(r, Record::Alarm { text, .. } if text.starts_with("vegetation")))
        .count();
    assert_eq!(veg_alarms, v.alarms);

    let html = std::fs::read_to_string(o.report_html.as_ref().expect("report written")).unwrap();
    let veg_id = c
        .findings
        .list
        .iter()
        .find(|f| f.kind == FindingKind::Vegetation)
        .map(|f| f.id.clone())
        .expect("a vegetation finding");
    let con_id = c
        .findings
        .list
        .iter()
        .find(|f| f.kind == FindingKind::Conductor)
        .map(|f| f.id.clone())
        .unwrap();
    assert!(html.contains(&veg_id), "report lacks {veg_id}");
    assert!(html.contains(&con_id), "report lacks {con_id}");
}

#[test]
fn a_slow_vegetation_stage_drops_pairs_and_costs_the_insulator_path_nothing() {
    let dir = flight();
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str, veg: bool, slow_ms: u64| {
        replay(
            &dir,
            &ReplayOptions {
                vegetation: veg,
                slow_vegetation_ms: slow_ms,
                ..opts(&tmp.path().join(name), TreeBoxChoice::None)
            },
            Arc::new(AtomicBool::new(false)),
        )
        .expect("replay")
        .summary
    };
    let off = run("off", false, 0);
    let slow = run("slow", true, 5000);
    assert!(off.vegetation.is_none());
    // The insulator path of a lossless replay processes every pair with or without the stage.
    assert_eq!(off.processed, 20);
    assert_eq!(slow.processed, off.processed, "{slow:?}");
    assert_eq!(slow.dropped, 0);
    assert_eq!(slow.detections, off.detections);
    assert_eq!(slow.sightings, off.sightings);
    let v = slow.vegetation.as_ref().unwrap();
    // Every pair is accounted for once: processed by the stage, or dropped (oldest first) at its queue.
    assert_eq!(v.frames + v.dropped + v.no_pose + v.failed, 20, "{v:?}");
    assert!(v.frames >= 1, "{v:?}");
    assert!(
        v.dropped >= 1,
        "a 5 s per pair stage must have skipped pairs: {v:?}"
    );
    assert_eq!(v.tree_boxes, "none");
}
