//! A 10-minute accelerated replay with stable memory: a small recorded flight looped to 10 minutes of flight
//! time, offered at ×40 of its recorded pace with drop-oldest links (so the pipeline is overloaded and must
//! drop, not queue), every sink on (journal, overlay, log). VmRSS after warm-up vs at the end.
//!
//! Its own test binary: RSS is per process, and other tests running beside it would move it.

#[path = "sim_common/mod.rs"]
mod sim_common;

use linescout::capture::Pace;
use linescout::pipeline::replay::{replay, ReplayOptions};
use linescout::pipeline::DropPolicy;
use linescout::sim::{record, RecordOptions};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn vm_rss_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status (Linux only)");
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/self/status")
}

#[test]
fn ten_minutes_of_flight_at_x40_keep_memory_flat() {
    let tmp = tempfile::tempdir().unwrap();
    let flight = tmp.path().join("flight");
    // 40 pairs over the demo's 148 s flight at 10 % of the sensor size (245 × 205 px).
    record(&RecordOptions {
        scene: sim_common::demo_scene(),
        out: flight.clone(),
        scale: 0.1,
        frames: Some(40),
        seed: Some(11),
    })
    .expect("record the soak flight");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(flight.join("manifest.json")).unwrap())
            .unwrap();
    let stamps: Vec<u64> = manifest["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["t_us"].as_u64().unwrap())
        .collect();
    let step = (stamps[stamps.len() - 1] - stamps[0]) / (stamps.len() as u64 - 1);
    let span_s = ((stamps[stamps.len() - 1] - stamps[0]) + step) as f64 / 1e6;
    let loops = (600.0 / span_s).ceil() as u32;
    let speed = 40.0;

    let samples = Arc::new(Mutex::new(Vec::<(f64, u64)>::new()));
    let done = Arc::new(AtomicBool::new(false));
    let sampler = {
        let (samples, done) = (samples.clone(), done.clone());
        std::thread::spawn(move || {
            let t0 = Instant::now();
            while !done.load(Ordering::Acquire) {
                let v = vm_rss_kib();
                samples
                    .lock()
                    .unwrap()
                    .push((t0.elapsed().as_secs_f64(), v));
                std::thread::sleep(Duration::from_millis(250));
            }
        })
    };
    let opts = ReplayOptions {
        out: Some(tmp.path().join("run")),
        pace: Pace::Recorded { speed },
        policy: DropPolicy::DropOldest,
        overlay_every: 20,
        log_every: 0,
        loops,
        ..ReplayOptions::default()
    };
    let t = Instant::now();
    let o = replay(&flight, &opts, Arc::new(AtomicBool::new(false))).expect("soak replay");
    let wall = t.elapsed().as_secs_f64();
    done.store(true, Ordering::Release);
    sampler.join().unwrap();
    let s = &o.summary;
    let flight_s = s.captured as f64 * step as f64 / 1e6;
    let samples = samples.lock().unwrap().clone();
    // Warm-up: the first quarter of the run (detector/depth buffers, OpenCV pools, allocator arenas).
    let warm: Vec<u64> = samples
        .iter()
        .filter(|(t, _)| *t >= 0.25 * wall && *t < 0.5 * wall)
        .map(|x| x.1)
        .collect();
    let last: Vec<u64> = samples
        .iter()
        .filter(|(t, _)| *t >= 0.75 * wall)
        .map(|x| x.1)
        .collect();
    assert!(
        warm.len() >= 4 && last.len() >= 4,
        "too few RSS samples: {samples:?}"
    );
    let warm_max = *warm.iter().max().unwrap();
    let last_max = *last.iter().max().unwrap();
    let growth_mib = (last_max as f64 - warm_max as f64) / 1024.0;
    eprintln!(
        "soak: {loops} loops, {:.0} s of flight in {wall:.1} s wall (x{speed}); captured {} processed {} dropped {} {:?}; \
         VmRSS after warm-up {:.1} MiB, at the end {:.1} MiB, growth {growth_mib:+.1} MiB; queue bound {} per link",
        flight_s,
        s.captured,
        s.processed,
        s.dropped,
        s.dropped_per_link,
        warm_max as f64 / 1024.0,
        last_max as f64 / 1024.0,
        opts.queue_len
    );
    assert!(
        flight_s >= 600.0,
        "the soak must cover 10 minutes of flight time, covered {flight_s:.0} s"
    );
    assert_eq!(s.captured as usize, stamps.len() * loops as usize);
    assert_eq!(
        s.processed + s.dropped,
        s.captured,
        "every pair is processed or counted as dropped: {s:?}"
    );
    assert!(s.processed > 0);
    // A leak of one frame pair per processed frame (245 × 205 × 3 × 2 ≈ 300 kB) would add > 100 MiB over
    // this run; the bookkeeping that does grow (latency lists, the overlay's track) is a few hundred kB.
    assert!(
        growth_mib < 24.0,
        "VmRSS grew by {growth_mib:.1} MiB between warm-up and the end: a leak or an unbounded queue"
    );
    assert!(o.report_html.is_some(), "the report is written at the end");
}
