//! The flight journal: association of re-sightings, resume, torn tails, evidence with GPS EXIF, and the
//! crash test — `kill -9` at 20 random moments across runs never loses a committed finding.

use linescout::journal::{self, exif, FindingKind, FlightInfo, Journal, Record, Sighting};
use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn sighting(east_m: f64, noise_m: f64, t_us: i64) -> Sighting {
    let (mlat, mlon) = journal::metres_per_degree(47.0);
    Sighting {
        t_us,
        frame: t_us as u64,
        kind: FindingKind::Insulator,
        lat_deg: 47.0 + noise_m / mlat,
        lon_deg: 8.0 + (east_m + noise_m) / mlon,
        alt_m: 450.0 + noise_m,
        sigma_h_m: 0.3,
        sigma_v_m: 0.4,
        confidence: 0.8,
        attrs: serde_json::json!({"caps": 12}),
        evidence: None,
    }
}

fn info() -> FlightInfo {
    FlightInfo {
        flight: "t".into(),
        t_us: 1,
        software: "test".into(),
        ..Default::default()
    }
}

#[test]
fn resightings_fuse_into_one_finding_with_stable_ids() {
    let dir = tempfile::tempdir().unwrap();
    let (mut j, rec) = Journal::open(dir.path(), info()).unwrap();
    assert_eq!(rec.records, 0);
    let a = j.add_sighting(sighting(0.0, 0.1, 1)).unwrap();
    let b = j.add_sighting(sighting(0.0, -0.2, 2)).unwrap();
    let c = j.add_sighting(sighting(6.0, 0.0, 3)).unwrap();
    assert_eq!(a, "INS-0001");
    assert_eq!(a, b, "a re-sighting 0.3 m away is the same insulator");
    assert_eq!(c, "INS-0002", "6 m away along the cross-arm is another one");
    let f = &j.findings()[0];
    assert_eq!(f.sightings, 2);
    assert!(
        (f.sigma_h_m - 0.3 / 2f64.sqrt()).abs() < 1e-9,
        "fused σ shrinks as 1/√n"
    );
    assert!(f.spread_h_m > 0.1 && f.spread_h_m < 0.3);
    drop(j);

    // Resume: findings rebuilt, IDs continue, a Resume record is written.
    let (mut j, rec) = Journal::open(dir.path(), info()).unwrap();
    assert_eq!(rec.records, 4);
    assert_eq!(j.findings().len(), 2);
    assert_eq!(j.add_sighting(sighting(12.0, 0.0, 4)).unwrap(), "INS-0003");
    assert_eq!(j.add_sighting(sighting(6.0, 0.1, 5)).unwrap(), "INS-0002");
    drop(j);
    let c = journal::read(dir.path()).unwrap();
    assert!(matches!(c.records[4], Record::Resume { records: 4, .. }));
    assert_eq!(c.findings.list.len(), 3);
    assert_eq!(c.recovery.torn_tail_bytes, 0);
}

#[test]
fn torn_tail_is_cut_and_earlier_records_survive() {
    let dir = tempfile::tempdir().unwrap();
    let (mut j, _) = Journal::open(dir.path(), info()).unwrap();
    for i in 0..10 {
        j.add_sighting(sighting(6.0 * i as f64, 0.0, i)).unwrap();
    }
    drop(j);
    // A power cut mid-record: half a frame at the end.
    let path = dir.path().join(journal::JOURNAL_FILE);
    let half = journal::frame::encode(
        b"{\"type\":\"alarm\",\"t_us\":1,\"severity\":\"critical\",\"text\":\"x\"}",
    );
    std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .unwrap()
        .write_all(&half[..half.len() / 2])
        .unwrap();
    let c = journal::read(dir.path()).unwrap();
    assert_eq!(c.findings.list.len(), 10);
    assert_eq!(c.recovery.torn_tail_bytes as usize, half.len() / 2);
    let (mut j, rec) = Journal::open(dir.path(), info()).unwrap();
    assert_eq!(rec.torn_tail_bytes as usize, half.len() / 2);
    j.add_sighting(sighting(60.0, 0.0, 99)).unwrap();
    drop(j);
    let c = journal::read(dir.path()).unwrap();
    assert_eq!(c.recovery.torn_tail_bytes, 0);
    assert_eq!(c.findings.list.len(), 11);
}

#[test]
fn evidence_is_written_atomically_with_gps_exif() {
    let dir = tempfile::tempdir().unwrap();
    let (mut j, _) = Journal::open(dir.path(), info()).unwrap();
    let img = opencv::core::Mat::new_rows_cols_with_default(
        48,
        64,
        opencv::core::CV_8UC3,
        opencv::core::Scalar::new(30.0, 120.0, 200.0, 0.0),
    )
    .unwrap();
    let mut buf = opencv::core::Vector::<u8>::new();
    opencv::imgcodecs::imencode_def(".jpg", &img, &mut buf).unwrap();
    let gps = exif::GpsTag {
        lat_deg: 47.123456,
        lon_deg: 8.654321,
        alt_m: 512.25,
        t_us: 1_797_000_000_000_000,
    };
    let rel = j
        .write_evidence("INS-0001 crop", buf.as_slice(), Some(gps))
        .unwrap();
    assert!(
        rel.starts_with("evidence/") && rel.ends_with("_INS-0001_crop.jpg"),
        "{rel}"
    );
    let bytes = std::fs::read(dir.path().join(&rel)).unwrap();
    let (lat, lon, alt) = exif::read_gps(&bytes).unwrap();
    assert!(
        (lat - 47.123456).abs() < 1e-7
            && (lon - 8.654321).abs() < 1e-7
            && (alt - 512.25).abs() < 1e-3
    );
    // Still a JPEG OpenCV decodes.
    let back = opencv::imgcodecs::imdecode(
        &opencv::core::Vector::<u8>::from_slice(&bytes),
        opencv::imgcodecs::IMREAD_COLOR,
    )
    .unwrap();
    assert_eq!(opencv::prelude::MatTraitConst::cols(&back), 64);
    assert!(std::fs::read_dir(dir.path().join("evidence"))
        .unwrap()
        .all(|e| !e.unwrap().file_name().to_string_lossy().ends_with(".tmp")));
}

#[test]
fn missing_journal_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let e = journal::read(&dir.path().join("nope"))
        .err()
        .expect("error");
    assert!(e.to_string().contains("journal.lsj"), "{e}");
}

/// kill -9 at 20 random moments (one per run, same flight directory); every sighting whose ID the process
/// printed (i.e. `add_sighting` returned) must be in the final journal, under that ID, and the journal
/// must verify.
#[test]
fn kill_9_never_loses_a_committed_finding() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2026);
    let mut committed: Vec<(u64, u64, String)> = Vec::new(); // (run, i, id)
    for run in 0..20u64 {
        let mut child = Command::new(env!("CARGO_BIN_EXE_linescout"))
            .args([
                "journal",
                "simulate",
                "--count",
                "1000000",
                "--interval-ms",
                "1",
                "--seed",
            ])
            .arg((run + 1).to_string())
            .arg(dir.path())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn linescout");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        // Wait for the first commit so every run writes something, then kill at a random moment after it
        // (measured from the first commit, not from spawn: process start-up time varies with the load and
        // the linked libraries, and must not eat the writing window).
        let mut lines = vec![rx
            .recv_timeout(Duration::from_secs(60))
            .expect("first commit")];
        let deadline = Instant::now() + Duration::from_millis(rng.gen_range(30..400));
        while Instant::now() < deadline {
            if let Ok(l) = rx.recv_timeout(Duration::from_millis(5)) {
                lines.push(l);
            }
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        reader.join().unwrap();
        lines.extend(rx.try_iter());
        for l in lines {
            let mut p = l.split_whitespace();
            if let (Some("committed"), Some(i), Some(id)) = (p.next(), p.next(), p.next()) {
                committed.push((run, i.parse().unwrap(), id.to_string()));
            }
        }
    }
    assert!(
        committed.len() > 100,
        "too few commits to mean anything: {}",
        committed.len()
    );
    let c = journal::read(dir.path()).unwrap();
    assert_eq!(c.recovery.skipped_regions, 0);
    assert_eq!(c.recovery.undecodable, 0);
    // Sightings per run in order: the simulator's i-th commit is the i-th sighting after the run's start record.
    let mut runs: Vec<Vec<String>> = Vec::new();
    for r in &c.records {
        match r {
            Record::FlightStart(_) | Record::Resume { .. } => runs.push(Vec::new()),
            Record::Sighting { finding_id, .. } => {
                runs.last_mut().unwrap().push(finding_id.clone())
            }
            _ => {}
        }
    }
    assert_eq!(runs.len(), 20, "one start/resume record per run");
    let mut by_run: HashMap<u64, Vec<(u64, String)>> = HashMap::new();
    for (run, i, id) in committed {
        by_run.entry(run).or_default().push((i, id));
    }
    for (run, list) in by_run {
        let recorded = &runs[run as usize];
        for (i, id) in list {
            assert!(
                recorded.get(i as usize) == Some(&id),
                "run {run}: committed sighting {i} ({id}) missing or changed"
            );
        }
    }
    // And the IDs never repeat across resumes for different objects: every finding's sightings are close.
    for f in &c.findings.list {
        assert!(f.spread_h_m < 1.0, "{} spread {}", f.id, f.spread_h_m);
    }
}
