//! Requests from the pilot window to the pipeline's output stage (a crossbeam channel: the window never
//! waits on the pipeline, the output thread serves them between frames and while idle).

use opencv::core::Mat;
use std::sync::Arc;

/// One request from the window.
pub enum Control {
    /// Mark a finding by hand at the frame the window shows.
    Mark {
        frame_index: u64,
        /// Capture instant of that frame (host µs): the pose is looked up there.
        t_us: u64,
        /// The composited frame the operator saw (journalled as the mark's evidence).
        frame: Option<Arc<Mat>>,
    },
    /// The layers changed: compose the last frame again for the video outputs (a paused replay or a
    /// finished run shows the change at once).
    Redraw,
}

/// An operator mark as the sinks receive it.
pub struct OperatorMark {
    /// 1, 2, … in this run.
    pub n: usize,
    pub frame_index: u64,
    pub t_us: u64,
    /// UAV position at `t_us` (the mark is "here, look at this"), `None` without a pose.
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
    pub alt_m: Option<f64>,
    pub pose_error: Option<String>,
    pub frame: Option<Arc<Mat>>,
}
