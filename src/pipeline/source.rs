//! The replay source the commands use: a recorded flight folder read as fast as it can be, released on this
//! wrapper's own clock so that it can hold (pause), loop (long soak runs) and re-stamp frames onto a live
//! host clock (the demo, whose telemetry arrives live over UDP).
//!
//! Owns only pacing and stamps; reading and checking the images stays in `capture::FlightFolder`.

use crate::capture::{CaptureError, FlightFolder, Next, Pace, StereoSource};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Where released frames take their `t_us` from.
#[derive(Debug, Clone, Copy)]
pub enum Stamp {
    /// The recorded stamp (+ one loop span per loop).
    Recorded,
    /// A live host clock: `host0_us + (recorded − rec0_us) / speed` — the instant at which the frame is
    /// released, on the clock the live telemetry is stamped with.
    Live { host0_us: u64 },
}

pub struct ReplaySource {
    dir: PathBuf,
    inner: FlightFolder,
    stamps: Vec<u64>,
    /// Calls made on `inner` in this loop (one manifest entry each).
    pos: usize,
    pace: Pace,
    loops: u32,
    loop_k: u32,
    span_us: u64,
    /// Recorded instant released at `start` (default: the first frame's).
    rec0_us: u64,
    stamp: Stamp,
    start: Option<Instant>,
    released: u64,
    pause: Option<Arc<AtomicBool>>,
    paused_total: Duration,
    stop: Option<Arc<AtomicBool>>,
    /// At the end, wait until this holds (or a stop), e.g. until the live link reports the landing.
    end_wait: Option<Box<dyn Fn() -> bool + Send>>,
    skipped_before: u64,
}

impl ReplaySource {
    pub fn open(dir: &Path, pace: Pace) -> Result<Self, CaptureError> {
        let inner = FlightFolder::open(dir, Pace::Fast)?;
        let stamps = inner.stamps_us();
        let first = stamps.first().copied().unwrap_or(0);
        let last = stamps.last().copied().unwrap_or(0);
        // A loop lasts the recording plus one typical frame interval, so the seam keeps the frame rate.
        let step = if stamps.len() > 1 {
            (last - first) / (stamps.len() as u64 - 1)
        } else {
            1_000_000
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            inner,
            span_us: (last - first) + step.max(1),
            rec0_us: first,
            stamps,
            pos: 0,
            pace,
            loops: 1,
            loop_k: 0,
            stamp: Stamp::Recorded,
            start: None,
            released: 0,
            pause: None,
            paused_total: Duration::ZERO,
            stop: None,
            end_wait: None,
            skipped_before: 0,
        })
    }

    /// Play the recording `n` times back to back (stamps and indices keep increasing).
    pub fn looped(mut self, n: u32) -> Self {
        self.loops = n.max(1);
        self
    }

    /// Hold while `flag` is set (the window's pause).
    pub fn pausable(mut self, flag: Arc<AtomicBool>) -> Self {
        self.pause = Some(flag);
        self
    }

    /// Release recorded instant `rec0_us` at `start` and stamp frames with `stamp`.
    pub fn clocked(mut self, start: Instant, rec0_us: u64, stamp: Stamp) -> Self {
        self.start = Some(start);
        self.rec0_us = rec0_us;
        self.stamp = stamp;
        self
    }

    /// After the last frame, hold the end of the stream until `done()` (or a stop).
    pub fn wait_at_end_until(mut self, done: Box<dyn Fn() -> bool + Send>) -> Self {
        self.end_wait = Some(done);
        self
    }

    /// Recorded duration of one loop (µs) and its first recorded instant.
    pub fn loop_span_us(&self) -> (u64, u64) {
        (self.span_us, self.stamps.first().copied().unwrap_or(0))
    }

    pub fn stamps_us(&self) -> &[u64] {
        &self.stamps
    }

    fn stopped(&self) -> bool {
        self.stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::Acquire))
    }

    fn speed(&self) -> f64 {
        match self.pace {
            Pace::Recorded { speed } => speed.max(1e-6),
            _ => 1.0,
        }
    }

    /// Sleep in short slices until the frame recorded at `t_rec` is due, holding while paused (paused time
    /// does not count). False when a stop was requested meanwhile.
    fn wait_until_due(&mut self, t_rec: u64) -> bool {
        let start = *self.start.get_or_insert_with(Instant::now);
        let due = match self.pace {
            Pace::Fast => None,
            Pace::Recorded { speed } => Some(Duration::from_secs_f64(
                t_rec.saturating_sub(self.rec0_us) as f64 * 1e-6 / speed.max(1e-6),
            )),
            Pace::RateHz(hz) => Some(Duration::from_secs_f64(self.released as f64 / hz.max(1e-6))),
        };
        loop {
            if self.stopped() {
                return false;
            }
            if self
                .pause
                .as_ref()
                .is_some_and(|p| p.load(Ordering::Acquire))
            {
                let t = Instant::now();
                std::thread::sleep(Duration::from_millis(20));
                self.paused_total += t.elapsed();
                continue;
            }
            let Some(due) = due else { return true };
            let now = start.elapsed().saturating_sub(self.paused_total);
            if now >= due {
                return true;
            }
            std::thread::sleep((due - now).min(Duration::from_millis(50)));
        }
    }
}

impl StereoSource for ReplaySource {
    fn next(&mut self) -> Next {
        loop {
            if self.pos >= self.stamps.len() {
                if self.loop_k + 1 < self.loops {
                    match FlightFolder::open(&self.dir, Pace::Fast) {
                        Ok(f) => {
                            self.skipped_before += self.inner.skipped();
                            self.inner = f;
                            self.loop_k += 1;
                            self.pos = 0;
                            continue;
                        }
                        Err(e) => {
                            tracing::error!(
                                "cannot reopen {} for the next loop: {e}",
                                self.dir.display()
                            );
                            return Next::End;
                        }
                    }
                }
                if let Some(w) = &self.end_wait {
                    while !w() && !self.stopped() {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                }
                return Next::End;
            }
            let t_rec = self.stamps[self.pos] + self.loop_k as u64 * self.span_us;
            if !self.wait_until_due(t_rec) {
                return Next::End;
            }
            self.pos += 1;
            return match self.inner.next() {
                Next::Frame(mut f) => {
                    self.released += 1;
                    f.index += self.loop_k as u64 * self.stamps.len() as u64;
                    f.t_us = match self.stamp {
                        Stamp::Recorded => t_rec,
                        Stamp::Live { host0_us } => {
                            host0_us
                                + (t_rec.saturating_sub(self.rec0_us) as f64 / self.speed()) as u64
                        }
                    };
                    Next::Frame(f)
                }
                Next::End => {
                    self.pos = self.stamps.len();
                    continue;
                }
                other => other,
            };
        }
    }

    fn size(&self) -> Option<(u32, u32)> {
        self.inner.size()
    }

    fn skipped(&self) -> u64 {
        self.skipped_before + self.inner.skipped()
    }

    fn len_hint(&self) -> Option<usize> {
        Some(self.stamps.len() * self.loops as usize)
    }

    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        self.inner.set_stop(stop.clone());
        self.stop = Some(stop);
    }
}
