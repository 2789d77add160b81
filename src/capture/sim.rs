//! The simulator as a live camera: [`SimSource`] renders the scene's stereo pairs at their frame times
//! while the flight is flown, through the simulator's public entry point (`Simulation::render_pair`), and
//! hands them out like any camera — stamped with the instant they show, on the host clock.
//!
//! Owns only pacing, the choice of which pair to render and the stamps; the world, the flight, the
//! renderer and the telemetry stay in `crate::sim` (not touched here).
//!
//! A real camera does not wait for a slow consumer, and neither does this one: when rendering a pair takes
//! longer than the gap to the next frame time, the frames whose instant has passed are skipped (counted as
//! `late`) and the newest due one is rendered, so the stream keeps up with the flight's clock.

use super::{Next, Pace, StereoSource};
use crate::sim::Simulation;
use opencv::core::Mat;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Counters of a live simulator source, readable while it runs (the source itself moves to the capture
/// thread).
#[derive(Debug, Default)]
pub struct SimCounters {
    pub rendered: AtomicU64,
    /// Frames skipped because their instant had passed while an earlier pair was rendered.
    pub late: AtomicU64,
    pub render_us_sum: AtomicU64,
    pub render_us_max: AtomicU64,
}

/// What a live simulator source did.
#[derive(Debug, Clone, Serialize)]
pub struct SimStats {
    /// Frame times of the flight the source was given.
    pub frames: usize,
    pub rendered: u64,
    pub late: u64,
    pub render_ms_mean: f64,
    pub render_ms_max: f64,
    pub image_width: u32,
    pub image_height: u32,
}

pub struct SimSource {
    sim: Arc<Simulation>,
    /// Flight times (s after take-off) of the frames, ascending.
    times: Vec<f64>,
    pos: usize,
    pace: Pace,
    start: Option<Instant>,
    /// UNIX µs (the simulator's clock) released at `start`.
    rec0_us: u64,
    /// Stamp onto this live host clock (`host0 + (t − rec0)/speed`) instead of the simulator's clock.
    host0_us: Option<u64>,
    counters: Arc<SimCounters>,
    stop: Option<Arc<AtomicBool>>,
    end_wait: Option<Box<dyn Fn() -> bool + Send>>,
    /// The render error that ended the stream early, if any (shared: the source runs on its own thread).
    failure: Arc<Mutex<Option<String>>>,
}

/// The recording's frame index of flight time `t_s` (as `sim record` numbers its files).
fn frame_index(t_s: f64, fps: f64) -> u64 {
    (t_s * fps).round() as u64
}

impl SimSource {
    /// Render `sim`'s frames (`frames` pairs spread over the flight, `None` = all) at `pace`:
    /// `Recorded { speed }` releases each at its flight time ÷ speed after the first call (late ones
    /// skipped), `Fast` renders every one back to back.
    pub fn new(sim: Arc<Simulation>, frames: Option<usize>, pace: Pace) -> Self {
        let times = sim.frame_times(frames);
        let rec0_us = times.first().map_or(0, |&t| sim.clocks.unix_us(t));
        Self {
            sim,
            times,
            pos: 0,
            pace,
            start: None,
            rec0_us,
            host0_us: None,
            counters: Arc::default(),
            stop: None,
            end_wait: None,
            failure: Arc::default(),
        }
    }

    /// Release simulator instant `rec0_us` at `start`; with `host0_us`, stamp frames on that live clock
    /// (the one live telemetry from the same simulated vehicle is stamped with).
    pub fn clocked(mut self, start: Instant, rec0_us: u64, host0_us: Option<u64>) -> Self {
        self.start = Some(start);
        self.rec0_us = rec0_us;
        self.host0_us = host0_us;
        self
    }

    /// After the last frame, hold the end of the stream until `done()` (or a stop).
    pub fn wait_at_end_until(mut self, done: Box<dyn Fn() -> bool + Send>) -> Self {
        self.end_wait = Some(done);
        self
    }

    pub fn counters(&self) -> Arc<SimCounters> {
        self.counters.clone()
    }

    pub fn failure(&self) -> Arc<Mutex<Option<String>>> {
        self.failure.clone()
    }

    /// The stats of the source behind `counters`.
    pub fn stats(&self) -> SimStats {
        stats(&self.counters, self.times.len(), &self.sim)
    }

    fn speed(&self) -> f64 {
        match self.pace {
            Pace::Recorded { speed } => speed.max(1e-6),
            _ => 1.0,
        }
    }

    /// Wall time after `start` at which frame `k` is due (`None`: unpaced).
    fn due(&self, k: usize) -> Option<Duration> {
        let t_us = self.sim.clocks.unix_us(self.times[k]);
        let rel_s = t_us.saturating_sub(self.rec0_us) as f64 * 1e-6;
        match self.pace {
            Pace::Recorded { speed } => Some(Duration::from_secs_f64(rel_s / speed.max(1e-6))),
            Pace::RateHz(hz) => Some(Duration::from_secs_f64(k as f64 / hz.max(1e-6))),
            Pace::Fast => None,
        }
    }

    fn stopped(&self) -> bool {
        self.stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::Acquire))
    }

    /// The frame to render now: wait for the next one, or skip to the newest due one. `None` on a stop.
    fn pick(&mut self) -> Option<usize> {
        let start = *self.start.get_or_insert_with(Instant::now);
        loop {
            if self.stopped() {
                return None;
            }
            let Some(due) = self.due(self.pos) else {
                return Some(self.pos);
            };
            let now = start.elapsed();
            if now < due {
                std::thread::sleep((due - now).min(Duration::from_millis(50)));
                continue;
            }
            // The newest frame whose instant has passed; the ones before it are gone, as with a camera.
            let mut k = self.pos;
            while k + 1 < self.times.len() && self.due(k + 1).is_some_and(|d| d <= now) {
                k += 1;
            }
            let late = (k - self.pos) as u64;
            if late > 0 {
                self.counters.late.fetch_add(late, Ordering::Relaxed);
                tracing::debug!(
                    skipped = late,
                    "live simulator: rendering lags the flight, late frames skipped"
                );
            }
            return Some(k);
        }
    }

    fn render(&self, k: usize) -> Result<(Mat, Mat), opencv::Error> {
        let t_s = self.times[k];
        let index = frame_index(t_s, self.sim.world.cfg.flight.fps);
        // The recording's per-frame seed, so a live pair is the pair `sim record` would have written.
        let frame_seed = self
            .sim
            .world
            .cfg
            .seed
            .wrapping_mul(1_000_003)
            .wrapping_add(index);
        let (l, r, _) = self.sim.render_pair(t_s, frame_seed);
        Ok((l.to_bgr_mat()?, r.to_bgr_mat()?))
    }
}

/// Stats from a source's counters (after it has moved to the capture thread).
pub fn stats(c: &SimCounters, frames: usize, sim: &Simulation) -> SimStats {
    let n = c.rendered.load(Ordering::Relaxed);
    SimStats {
        frames,
        rendered: n,
        late: c.late.load(Ordering::Relaxed),
        render_ms_mean: if n > 0 {
            c.render_us_sum.load(Ordering::Relaxed) as f64 / n as f64 / 1e3
        } else {
            0.0
        },
        render_ms_max: c.render_us_max.load(Ordering::Relaxed) as f64 / 1e3,
        image_width: sim.rig.image_width,
        image_height: sim.rig.image_height,
    }
}

impl StereoSource for SimSource {
    fn next(&mut self) -> Next {
        if self.pos >= self.times.len() {
            if let Some(w) = &self.end_wait {
                while !w() && !self.stopped() {
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
            return Next::End;
        }
        let Some(k) = self.pick() else {
            return Next::End;
        };
        self.pos = k + 1;
        let t = Instant::now();
        let (left, right) = match self.render(k) {
            Ok(p) => p,
            Err(e) => {
                let msg = format!(
                    "live simulator: frame at t = {:.1} s could not be made into an image: {e}",
                    self.times[k]
                );
                tracing::error!("{msg}");
                *self.failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(msg);
                return Next::End;
            }
        };
        let us = t.elapsed().as_micros() as u64;
        self.counters.rendered.fetch_add(1, Ordering::Relaxed);
        self.counters.render_us_sum.fetch_add(us, Ordering::Relaxed);
        self.counters.render_us_max.fetch_max(us, Ordering::Relaxed);
        let t_sim_us = self.sim.clocks.unix_us(self.times[k]);
        let t_us = match self.host0_us {
            None => t_sim_us,
            Some(h0) => h0 + (t_sim_us.saturating_sub(self.rec0_us) as f64 / self.speed()) as u64,
        };
        Next::Frame(super::StereoFrame {
            index: frame_index(self.times[k], self.sim.world.cfg.flight.fps),
            t_us,
            left: Arc::new(left),
            right: Arc::new(right),
        })
    }

    fn size(&self) -> Option<(u32, u32)> {
        Some((self.sim.rig.image_width, self.sim.rig.image_height))
    }

    fn skipped(&self) -> u64 {
        0
    }

    fn len_hint(&self) -> Option<usize> {
        Some(self.times.len())
    }

    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        self.stop = Some(stop);
    }
}
