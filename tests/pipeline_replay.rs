//! The pipeline end to end on a tiny recorded simulator flight: bounded queues, overlay frames, a journal
//! that verifies, the report; corrupt/missing frames skipped and counted; drop-oldest; clean stop.

#[path = "sim_common/mod.rs"]
mod sim_common;

use linescout::capture::Pace;
use linescout::journal::{self, Record};
use linescout::pipeline::replay::{replay, ReplayOptions};
use linescout::pipeline::{DropPolicy, Link, SuccessorHold};
use linescout::sim::{record, RecordOptions};
use opencv::imgcodecs;
use opencv::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

const FRAMES: usize = 5;

/// A tiny flight (5 pairs at 5 % of the sensor size), recorded once per test into its own folder.
fn recorded(tmp: &Path) -> PathBuf {
    let out = tmp.join("flight");
    record(&RecordOptions {
        scene: sim_common::demo_scene(),
        out: out.clone(),
        scale: 0.05,
        frames: Some(FRAMES),
        seed: Some(5),
    })
    .expect("record the test flight");
    out
}

fn fast() -> ReplayOptions {
    ReplayOptions {
        pace: Pace::Fast,
        policy: DropPolicy::Block,
        log_every: 0,
        ..ReplayOptions::default()
    }
}

fn no_stop() -> Arc<AtomicBool> {
    Arc::new(AtomicBool::new(false))
}

fn flight_end_reason(run: &Path) -> Option<String> {
    let c = journal::read(run).expect("journal reads back");
    assert_eq!(c.recovery.torn_tail_bytes, 0, "journal has a torn tail");
    assert_eq!(c.recovery.skipped_regions, 0, "journal has damaged regions");
    assert!(
        matches!(c.records.first(), Some(Record::FlightStart(_))),
        "journal must start with FlightStart"
    );
    c.records.iter().rev().find_map(|r| match r {
        Record::FlightEnd { reason, .. } => Some(reason.clone()),
        _ => None,
    })
}

#[test]
fn replay_runs_end_to_end_and_leaves_the_recording_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let flight = recorded(tmp.path());
    let before: Vec<_> = std::fs::read_dir(&flight)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    let o = replay(&flight, &fast(), no_stop()).expect("replay");
    let s = &o.summary;
    assert_eq!(s.captured, FRAMES as u64);
    assert_eq!(s.skipped, 0);
    assert_eq!(
        s.processed, FRAMES as u64,
        "lossless mode processes every pair: {s:?}"
    );
    assert_eq!(s.dropped, 0);
    assert_eq!(s.stop_reason, "end of recording");
    assert_eq!(s.stages["depth"].n, FRAMES);
    assert_eq!(s.end_to_end.n, FRAMES);
    assert!(s.end_to_end.p50_ms > 0.0);
    // One overlay per processed pair, each the 1280×720 video channel.
    assert_eq!(o.overlay_frames, FRAMES);
    for e in std::fs::read_dir(&o.overlay_dir).unwrap() {
        let p = e.unwrap().path();
        let m = imgcodecs::imread(&p, imgcodecs::IMREAD_COLOR).unwrap();
        assert_eq!(
            (m.cols(), m.rows()),
            (linescout::overlay::WIDTH, linescout::overlay::HEIGHT),
            "{}",
            p.display()
        );
        // The HUD is drawn: the bottom strip holds bright text on the dark background.
        let strip = Mat::roi(&m, opencv::core::Rect::new(0, 625, 640, 90)).unwrap();
        let mut grey = Mat::default();
        opencv::imgproc::cvt_color_def(&strip, &mut grey, opencv::imgproc::COLOR_BGR2GRAY).unwrap();
        let mut bright = Mat::default();
        opencv::imgproc::threshold(
            &grey,
            &mut bright,
            180.0,
            255.0,
            opencv::imgproc::THRESH_BINARY,
        )
        .unwrap();
        assert!(
            opencv::core::count_non_zero(&bright).unwrap() > 500,
            "no telemetry text in {}",
            p.display()
        );
    }
    // The recording stops before touchdown; the tlog has the landing, so the flight ends "landed" and the
    // landing report is written (a stop request, below, does not count as a landing).
    assert_eq!(flight_end_reason(&o.out).as_deref(), Some("landed"));
    let html = o
        .report_html
        .expect("report written at the end of the replay");
    assert!(std::fs::read_to_string(html).unwrap().contains("<html"));
    let after: Vec<_> = std::fs::read_dir(&flight)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n != "run")
        .collect();
    assert_eq!(
        before.len(),
        after.len(),
        "the recording gained files besides run/"
    );
    // A second replay into the same folder is refused rather than mixed into the first run's journal.
    let e = replay(&flight, &fast(), no_stop()).expect_err("second replay into run/ refused");
    assert!(e.to_string().contains("already exists"), "{e}");
}

#[test]
fn corrupt_and_missing_frames_are_skipped_and_counted() {
    let tmp = tempfile::tempdir().unwrap();
    let flight = recorded(tmp.path());
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(flight.join("manifest.json")).unwrap())
            .unwrap();
    let fr = m["frames"].as_array().unwrap();
    // Frame 1: left image truncated to garbage; frame 3: right image deleted.
    std::fs::write(
        flight.join(fr[1]["left"].as_str().unwrap()),
        b"\xff\xd8 not a jpeg",
    )
    .unwrap();
    std::fs::remove_file(flight.join(fr[3]["right"].as_str().unwrap())).unwrap();
    let o = replay(&flight, &fast(), no_stop()).expect("replay goes on past bad frames");
    let s = &o.summary;
    assert_eq!(s.skipped, 2, "{s:?}");
    assert_eq!(s.captured, FRAMES as u64 - 2);
    assert_eq!(s.processed, FRAMES as u64 - 2);
    assert_eq!(o.overlay_frames, FRAMES - 2);
    assert!(o.report_html.is_some());
    flight_end_reason(&o.out);
}

#[test]
fn a_slow_stage_drops_the_oldest_frames_in_the_real_pipeline() {
    let tmp = tempfile::tempdir().unwrap();
    let flight = recorded(tmp.path());
    let opts = ReplayOptions {
        pace: Pace::RateHz(100.0),
        policy: DropPolicy::DropOldest,
        queue_len: 1,
        slow_depth_ms: 400,
        ..fast()
    };
    let o = replay(&flight, &opts, no_stop()).expect("replay");
    let s = &o.summary;
    assert_eq!(
        s.captured, FRAMES as u64,
        "capture never blocks: every pair was read"
    );
    assert!(
        s.dropped > 0,
        "a 400 ms stage behind a 100 Hz source must drop: {s:?}"
    );
    assert_eq!(
        s.processed + s.dropped,
        s.captured,
        "every pair is processed or counted as dropped"
    );
    assert_eq!(o.overlay_frames as u64, s.processed);
}

#[test]
fn drop_oldest_link_keeps_the_newest_and_never_blocks() {
    let (link, rx) = Link::<u32>::new(2, DropPolicy::DropOldest);
    let consumer = std::thread::spawn(move || {
        let mut got = Vec::new();
        for v in rx {
            // A deliberately slow fake stage.
            std::thread::sleep(std::time::Duration::from_millis(20));
            got.push(v);
        }
        got
    });
    for v in 0..50u32 {
        assert!(link.send(v));
        assert!(link.len() <= 2, "queue exceeded its bound");
    }
    let dropped = link.dropped().load(Ordering::Relaxed);
    drop(link);
    let got = consumer.join().unwrap();
    assert!(dropped > 0);
    assert_eq!(
        got.len() as u64 + dropped,
        50,
        "every item is delivered or counted"
    );
    assert!(got.windows(2).all(|w| w[0] < w[1]), "order kept: {got:?}");
    assert_eq!(got.last(), Some(&49), "the newest item survives");
}

#[test]
fn block_link_loses_nothing() {
    let (link, rx) = Link::<u32>::new(1, DropPolicy::Block);
    let consumer = std::thread::spawn(move || rx.iter().collect::<Vec<_>>());
    for v in 0..20u32 {
        assert!(link.send(v));
    }
    drop(link);
    assert_eq!(consumer.join().unwrap(), (0..20).collect::<Vec<_>>());
}

#[test]
fn stop_finishes_in_flight_frames_and_flushes_the_journal() {
    let tmp = tempfile::tempdir().unwrap();
    let flight = recorded(tmp.path());
    let stop = Arc::new(AtomicBool::new(false));
    let opts = ReplayOptions {
        // At recorded speed the next pair is due tens of seconds later: the stop lands in that wait.
        pace: Pace::Recorded { speed: 1.0 },
        ..fast()
    };
    let handle = {
        let (flight, stop) = (flight.clone(), stop.clone());
        std::thread::spawn(move || replay(&flight, &opts, stop))
    };
    // Stop once the first overlay frame exists.
    let overlay = flight.join("run").join("overlay");
    for _ in 0..600 {
        if std::fs::read_dir(&overlay)
            .map(|d| d.count() > 0)
            .unwrap_or(false)
        {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    stop.store(true, Ordering::Release);
    let o = handle.join().unwrap().expect("replay returns after a stop");
    let s = &o.summary;
    assert_eq!(s.stop_reason, "stopped");
    assert!(s.processed >= 1 && s.processed < FRAMES as u64, "{s:?}");
    assert_eq!(
        s.processed, s.captured,
        "frames in flight were finished, not abandoned"
    );
    assert_eq!(flight_end_reason(&o.out).as_deref(), Some("stopped"));
    assert!(o.report_html.is_some());
}

#[test]
fn the_one_thread_peer_gives_the_same_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let flight = recorded(tmp.path());
    let threaded = replay(
        &flight,
        &ReplayOptions {
            out: Some(tmp.path().join("a")),
            ..fast()
        },
        no_stop(),
    )
    .unwrap();
    let seq = replay(
        &flight,
        &ReplayOptions {
            out: Some(tmp.path().join("b")),
            sequential: true,
            ..fast()
        },
        no_stop(),
    )
    .unwrap();
    assert_eq!(seq.summary.processed, FRAMES as u64);
    assert_eq!(seq.overlay_frames, threaded.overlay_frames);
    assert_eq!(seq.summary.detections, threaded.summary.detections);
    assert_eq!(seq.summary.findings, threaded.summary.findings);
    assert!(seq.report_html.is_some());
}

/// The flight's telemetry, but with the landing moved to a chosen instant.
struct LandsAt(linescout::pipeline::ReplayTelemetry, u64);

impl linescout::pipeline::TelemetrySource for LandsAt {
    fn pose_at_host_us(
        &self,
        t_us: u64,
    ) -> Result<linescout::geo::UavPose, linescout::telemetry::PoseError> {
        self.0.pose_at_host_us(t_us)
    }
    fn strip_at(&self, t_us: u64) -> linescout::pipeline::TelemetryStrip {
        self.0.strip_at(t_us)
    }
    fn landing_t_us(&self) -> Option<u64> {
        Some(self.1)
    }
}

#[test]
fn landing_in_telemetry_writes_the_report_once() {
    use linescout::capture::FlightFolder;
    use linescout::pipeline::{
        JournalSink, Pipeline, PipelineConfig, ReplayTelemetry, Sink, TelemetrySource,
    };
    let tmp = tempfile::tempdir().unwrap();
    let flight = recorded(tmp.path());
    let source = FlightFolder::open(&flight, Pace::Fast).unwrap();
    let stamps = source.stamps_us();
    let tele = LandsAt(
        ReplayTelemetry::from_tlog(&flight.join("flight.tlog")).unwrap(),
        stamps[2],
    );
    assert_eq!(tele.landing_t_us(), Some(stamps[2]));
    let run = tmp.path().join("run");
    let journal = JournalSink::create(&run, Default::default()).unwrap();
    let sinks: Vec<Box<dyn Sink>> = vec![Box::new(journal)];
    let p = Pipeline {
        config: PipelineConfig {
            policy: DropPolicy::Block,
            ..PipelineConfig::default()
        },
        rig: Arc::new(linescout::stereo::StereoRig::load(&flight.join("rig.yml")).unwrap()),
        telemetry: Arc::new(tele),
        sinks,
        stop: no_stop(),
        slow_depth_ms: 0,
    };
    let (s, _) = p.run(Box::new(source)).unwrap();
    assert_eq!(s.processed, FRAMES as u64);
    let c = journal::read(&run).unwrap();
    let ends: Vec<_> = c
        .records
        .iter()
        .filter_map(|r| match r {
            Record::FlightEnd { reason, t_us } => Some((reason.clone(), *t_us)),
            _ => None,
        })
        .collect();
    assert_eq!(
        ends,
        vec![("landed".to_string(), stamps[2] as i64)],
        "one FlightEnd, at the landing"
    );
    assert!(run.join("report").join("report.html").exists());
}

#[test]
fn a_successor_hold_keeps_the_pair_after_the_one_in_work() {
    let hold = std::sync::Arc::new(SuccessorHold::<u32>::default());
    let (link, rx) = Link::<u32>::new(2, DropPolicy::DropOldest);
    let link = link.with_hold(hold.clone());
    // The consumer takes 0 and works on it; 1..=4 arrive meanwhile: 1 and 2 are dropped, and 1 — the
    // oldest waiting, 0's successor — is the one kept.
    assert!(link.send(0));
    assert_eq!(rx.recv().unwrap(), 0);
    hold.started();
    for v in 1..=4 {
        assert!(link.send(v));
    }
    assert_eq!(link.dropped().load(Ordering::Relaxed), 2);
    assert_eq!(hold.take(), Some(1));
    assert_eq!(hold.take(), None, "one item, taken once");
    // The consumer goes on with 3 (1 was not needed); 5 and 6 arrive: 4 (3's successor) is kept, not 5.
    assert_eq!(rx.recv().unwrap(), 3);
    hold.started();
    assert!(link.send(5));
    assert!(link.send(6));
    assert_eq!(hold.take(), Some(4));
    // Without a new start, later drops keep nothing more: what is kept is always a successor.
    assert!(link.send(7));
    assert_eq!(hold.take(), None);
    let rest: Vec<u32> = rx.try_iter().collect();
    assert_eq!(rest, vec![6, 7]);
}
