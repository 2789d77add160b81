//! The tower watch: schedule, journal, alarms POSTed to a local HTTP receiver, the outbox when it is down,
//! and the conductor stage on a synthetic pair seen by the field-calibrated rig.

use linescout::capture::{FlightFolder, Pace, StereoFrame};
use linescout::fieldcal::{
    run_field_calibration, simulate_poles, write_tower_pairs, FieldCalOptions, PoleSim,
    PoleSimTruth,
};
use linescout::journal::{self, FindingKind, Record, Severity};
use linescout::watch::{
    Delivery, GroundSighting, LineStage, LineStageConfig, Outbox, StageAlarm, StageOutput,
    TowerConfig, TowerGeometry, WatchError, WatchStage, Watcher,
};
use nalgebra::Point3;
use std::io::{Read, Write};
use std::net::TcpListener;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

/// Calibrated rig + ground files from the simulated pole set-up; returns the truth for drawing scenes.
fn calibrate(dir: &Path) -> PoleSimTruth {
    let (set, truth) = simulate_poles(&PoleSim::default());
    let r = run_field_calibration(&set, &FieldCalOptions::default()).unwrap();
    r.rig.save(&dir.join("rig.yml")).unwrap();
    r.ground.save(&dir.join("ground.json")).unwrap();
    truth
}

/// A pair folder with `n` frames of the simulated tower view; a conductor from `a` to `b` when given.
fn pair_folder(
    dir: &Path,
    n: usize,
    _truth: &PoleSimTruth,
    conductor: Option<(Point3<f64>, Point3<f64>)>,
) {
    write_tower_pairs(&PoleSim::default(), dir, n, conductor).unwrap();
}

fn config(dir: &Path, url: &str) -> TowerConfig {
    let text = format!(
        r#"
[site]
name = "tower-7"
lat_deg = 47.3
lon_deg = 8.5
alt_m = 420.0
y_axis_azimuth_deg = 30.0
[camera]
rig = "rig.yml"
ground = "ground.json"
[source]
kind = "folder"
path = "pairs"
[schedule]
interval_s = 0.05
captures = 0
[output]
dir = "site"
[alarm]
url = "{url}"
timeout_s = 0.5
attempts = 2
backoff_s = 0.01
[lines]
enabled = false
"#
    );
    let p = dir.join("tower.toml");
    std::fs::write(&p, text).unwrap();
    TowerConfig::load(&p).unwrap()
}

/// Raises one alarm on frame `on`, about a sighting 3 m high — a stand-in for the vegetation stage.
struct AlarmOn {
    on: u64,
}

impl WatchStage for AlarmOn {
    fn name(&self) -> &str {
        "test-alarm"
    }
    fn process(&mut self, f: &StereoFrame, _: &TowerGeometry) -> Result<StageOutput, WatchError> {
        let mut out = StageOutput::default();
        if f.index == self.on {
            out.sightings.push(GroundSighting {
                kind: FindingKind::Vegetation,
                point_ground_m: Point3::new(2.0, 30.0, 3.0),
                sigma_h_m: 0.2,
                sigma_v_m: 0.2,
                confidence: 0.9,
                attrs: serde_json::json!({"tree_height_m": 3.0}),
            });
            out.alarms.push(StageAlarm {
                severity: Severity::Critical,
                text: "vegetation inside the clearance".into(),
                sighting: Some(0),
                attrs: serde_json::json!({"clearance_m": 1.2}),
            });
        }
        Ok(out)
    }
}

/// A minimal HTTP receiver: every request body goes to the channel, answered 200.
fn receiver(listener: TcpListener) -> mpsc::Receiver<(String, Vec<u8>)> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(mut s) = conn else { return };
            let mut buf = Vec::new();
            let mut chunk = [0u8; 65536];
            let (head, body) = loop {
                let n = s.read(&mut chunk).unwrap_or(0);
                if n == 0 {
                    return;
                }
                buf.extend_from_slice(&chunk[..n]);
                if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
                    let head = String::from_utf8_lossy(&buf[..i]).to_string();
                    let len: usize = head
                        .lines()
                        .find_map(|l| {
                            l.to_ascii_lowercase()
                                .strip_prefix("content-length:")
                                .map(|v| v.trim().parse().unwrap())
                        })
                        .unwrap();
                    while buf.len() < i + 4 + len {
                        let n = s.read(&mut chunk).unwrap_or(0);
                        if n == 0 {
                            break;
                        }
                        buf.extend_from_slice(&chunk[..n]);
                    }
                    break (head, buf[i + 4..].to_vec());
                }
            };
            let _ =
                s.write_all(b"HTTP/1.1 200 OK\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
            if tx.send((head, body)).is_err() {
                return;
            }
        }
    });
    rx
}

fn count(dir: &Path, ext: &str) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == ext)
        })
        .count()
}

#[test]
fn alarm_is_posted_with_its_evidence_and_journalled() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let truth = calibrate(d);
    pair_folder(&d.join("pairs"), 3, &truth, None);
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/alarms", listener.local_addr().unwrap());
    let rx = receiver(listener);
    let cfg = config(d, &url);
    let mut src = FlightFolder::open(&d.join("pairs"), Pace::Fast).unwrap();
    let mut w = Watcher::new(cfg, vec![Box::new(AlarmOn { on: 1 })]).unwrap();
    let t0 = std::time::Instant::now();
    let sum = w.run(&mut src, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(
        (
            sum.captures,
            sum.alarms,
            sum.alarms_delivered,
            sum.alarms_waiting
        ),
        (3, 1, 1, 0),
        "{sum:?}"
    );
    // The schedule: three captures 50 ms apart.
    assert!(t0.elapsed() >= Duration::from_millis(100));

    let (head, body) = rx
        .recv_timeout(Duration::from_secs(5))
        .expect("the centre got the alarm");
    assert!(head.starts_with("POST /alarms HTTP/1.1"), "{head}");
    assert!(head.contains("multipart/form-data; boundary="), "{head}");
    let text = String::from_utf8_lossy(&body);
    assert!(
        text.contains("name=\"alarm\"") && text.contains("vegetation inside the clearance"),
        "alarm JSON part"
    );
    assert!(
        text.contains("name=\"evidence\"") && text.contains("image/jpeg"),
        "evidence part"
    );
    assert!(
        body.windows(3).any(|w| w == [0xFF, 0xD8, 0xFF]),
        "a JPEG in the body"
    );
    // The alarm JSON part parses and is located on the site.
    let start = text.find('{').unwrap();
    let end = text[start..].find("\r\n--").unwrap() + start;
    let rec: serde_json::Value = serde_json::from_str(&text[start..end]).unwrap();
    assert_eq!(rec["frame"], 1);
    assert_eq!(rec["site"], "tower-7");
    assert!((rec["lat_deg"].as_f64().unwrap() - 47.3).abs() < 0.001);
    assert!(
        (rec["alt_m"].as_f64().unwrap() - 423.0).abs() < 0.01,
        "site alt + 3 m: {}",
        rec["alt_m"]
    );

    let site = d.join("site");
    assert_eq!(
        count(&site.join("outbox"), "json"),
        0,
        "delivered alarms leave the outbox"
    );
    assert_eq!(count(&site.join("outbox/sent"), "json"), 1);
    assert_eq!(count(&site.join("outbox/sent"), "jpg"), 1);
    let j = journal::read(&site).unwrap();
    assert!(j.records.iter().any(|r| matches!(r, Record::Alarm { severity: Severity::Critical, text, finding_id: Some(_), .. } if text.contains("tower-7"))));
    assert_eq!(j.findings.list.len(), 1);
    assert!(site.join("report").exists(), "report written");
}

#[test]
fn centre_down_keeps_the_alarm_in_the_outbox_until_it_is_back() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let truth = calibrate(d);
    pair_folder(&d.join("pairs"), 2, &truth, None);
    // A port with nobody listening.
    let addr = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    let url = format!("http://{addr}/alarms");
    let cfg = config(d, &url);
    let mut src = FlightFolder::open(&d.join("pairs"), Pace::Fast).unwrap();
    let mut w = Watcher::new(cfg, vec![Box::new(AlarmOn { on: 0 })]).unwrap();
    let sum = w.run(&mut src, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(
        (sum.alarms, sum.alarms_delivered, sum.alarms_waiting),
        (1, 0, 1),
        "{sum:?}"
    );
    let outbox = d.join("site/outbox");
    assert_eq!(count(&outbox, "json"), 1);
    assert_eq!(count(&outbox, "jpg"), 1);
    drop(w);

    // The centre comes back on the same address: the next flush delivers.
    let rx = receiver(TcpListener::bind(addr).unwrap());
    let ob = Outbox::open(
        &outbox,
        Some(Delivery {
            url,
            timeout: Duration::from_secs(2),
            attempts: 2,
            backoff: Duration::from_millis(10),
        }),
    )
    .unwrap();
    let rep = ob.flush();
    assert_eq!((rep.delivered, rep.waiting), (1, 0), "{rep:?}");
    let (_, body) = rx.recv_timeout(Duration::from_secs(5)).unwrap();
    assert!(body.windows(3).any(|w| w == [0xFF, 0xD8, 0xFF]));
    assert_eq!(count(&outbox, "json"), 0);
    assert_eq!(count(&outbox.join("sent"), "json"), 1);
}

#[test]
fn bad_config_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("tower.toml");
    std::fs::write(&p, "[site]\nname = 1\n").unwrap();
    let e = TowerConfig::load(&p).unwrap_err().to_string();
    assert!(
        e.contains("tower.toml") && e.contains("tower.example.toml"),
        "{e}"
    );
    // The shipped example parses.
    let ex = Path::new(env!("CARGO_MANIFEST_DIR")).join("tower.example.toml");
    TowerConfig::load(&ex).unwrap();
}

#[test]
fn conductor_stage_measures_the_lowest_point_in_the_ground_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let truth = calibrate(d);
    // A conductor rising away from the tower, 9 m high at its far end, 5 m at its near end (it must cross
    // the image rows at more than 10°: epipolar matching is blind along the rows).
    let (b, a) = (Point3::new(-2.0, 26.0, 5.0), Point3::new(3.0, 46.0, 9.0));
    pair_folder(&d.join("pairs"), 1, &truth, Some((a, b)));
    let cfg = config(d, "");
    let rig = linescout::stereo::StereoRig::load(&d.join("rig.yml")).unwrap();
    let ground = linescout::fieldcal::GroundTransform::load(&d.join("ground.json")).unwrap();
    let geo = TowerGeometry::new(rig, ground, &cfg.site).unwrap();
    let mut src = FlightFolder::open(&d.join("pairs"), Pace::Fast).unwrap();
    let linescout::capture::Next::Frame(f) = linescout::capture::StereoSource::next(&mut src)
    else {
        panic!("no frame")
    };
    let mut stage = LineStage::new(LineStageConfig::default());
    let out = stage.process(&f, &geo).unwrap();
    assert!(
        !out.sightings.is_empty(),
        "the conductor is found and triangulated"
    );
    let s = &out.sightings[0];
    eprintln!("lowest point {:?}", s.point_ground_m);
    // The drawn end points may be cut by a few pixels; the lowest point is near the near end.
    assert!(
        (s.point_ground_m.z - b.z).abs() < 0.6,
        "lowest {:?} vs {b:?}",
        s.point_ground_m
    );
    assert!(
        (s.point_ground_m - b).norm() < 2.0,
        "lowest {:?} vs {b:?}",
        s.point_ground_m
    );
    assert_eq!(out.alarms.len(), 1, "5 m is below the 8 m default limit");
}
