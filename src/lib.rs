//! linescout — onboard stereo-vision power-line inspection.
//!
//! The library holds every algorithm and device interface; the `linescout` binary (`src/main.rs`) is a thin
//! clap front end over it. One module per domain; each module's doc says what it owns and what it must not
//! touch. See `docs/architecture.md` for the pipeline these pieces form.

pub mod capture;
pub mod cvx;
pub mod demo;
pub mod depth;
pub mod detect;
pub mod eval;
pub mod fieldcal;
pub mod geo;
pub mod hash;
pub mod journal;
pub mod lines;
pub mod overlay;
pub mod pipeline;
pub mod report;
pub mod sim;
pub mod stats;
pub mod stereo;
pub mod telemetry;
pub mod trees;
pub mod vegetation;
pub mod video;
pub mod watch;
