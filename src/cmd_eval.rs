//! `linescout eval …`: accuracy evaluations on folders of real or simulated data. One variant per domain;
//! each handler lives in its domain's command module.

use clap::Subcommand;

#[derive(Subcommand)]
pub enum EvalCmd {
    /// Power-line detection on PLD-UAV-style folders: BSDS ODS/OIS F-measure.
    Lines(crate::cmd_lines::EvalLinesArgs),
    /// Insulator detection against Pascal VOC boxes (DIR/images, DIR/labels[/insulator]).
    Insulators(crate::cmd_detect::EvalInsulatorsArgs),
    /// Stereo + GPS positioning of the simulator's insulator strings (true boxes as detections).
    Positioning(EvalPositioningArgs),
    /// Vegetation on a simulator flight: tree heights, conductor lowest points, clearance violations.
    Clearance(crate::cmd_vegetation::EvalClearanceArgs),
    /// Tree detection (CNN) against boxes (roboflow_trees layout) or CamVid vegetation masks.
    Trees(crate::cmd_trees::EvalTreesArgs),
}

#[derive(clap::Args)]
pub struct EvalPositioningArgs {
    /// A `linescout sim record` folder (ground_truth.json, manifest.json, flight.tlog, rig.yml, images).
    dir: std::path::PathBuf,
    /// Farthest string used (m); also bounds the disparity search.
    #[arg(long, default_value_t = 60.0)]
    max_range_m: f64,
    #[arg(long)]
    json: bool,
}

fn eval_positioning(a: EvalPositioningArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let sel = linescout::eval::positioning::Selection {
        max_range_m: a.max_range_m,
        ..Default::default()
    };
    let r = linescout::eval::positioning::evaluate(&a.dir, &sel)
        .with_context(|| format!("evaluating {}", a.dir.display()))?;
    if a.json {
        // Top level: the run with the flight's own telemetry; the true-pose run nested.
        let mut v = serde_json::to_value(&r.telemetry)?;
        v["perfect"] = serde_json::to_value(&r.perfect)?;
        println!("{v}");
        return Ok(());
    }
    println!(
        "positioning of the simulator's insulator strings ({}), true boxes as detections",
        a.dir.display()
    );
    println!(
        "{:<26} {:>3} {:>6} {:>11} {:>11} {:>11} {:>11} {:>8} {:>8} {:>7} {:>7} {:>6} {:>6}",
        "poses",
        "n",
        "sights",
        "mean dlon°",
        "std dlon°",
        "mean dlat°",
        "std dlat°",
        "mean dalt",
        "std dalt",
        "RMS h",
        "RMS v",
        "≤1σ",
        "≤2σ"
    );
    for s in [&r.telemetry, &r.perfect] {
        println!(
            "{:<26} {:>3} {:>6} {:>11.3e} {:>11.3e} {:>11.3e} {:>11.3e} {:>8.3} {:>8.3} {:>7.3} {:>7.3} {:>6.2} {:>6.2}",
            s.poses, s.n, s.sightings, s.mean_dlon_deg, s.std_dlon_deg, s.mean_dlat_deg, s.std_dlat_deg, s.mean_dalt_m, s.std_dalt_m, s.rms_h_m, s.rms_v_m, s.within_1sigma, s.within_2sigma
        );
    }
    println!(
        "single sightings (telemetry): RMS h {:.3} m, v {:.3} m, {:.0} % within 2σ; {} boxes without a disparity, {} without a pose",
        r.telemetry.single_rms_h_m, r.telemetry.single_rms_v_m, 100.0 * r.telemetry.single_within_2sigma, r.telemetry.sightings_without_disparity, r.telemetry.sightings_without_pose
    );
    Ok(())
}

pub fn run(cmd: EvalCmd) -> anyhow::Result<()> {
    match cmd {
        EvalCmd::Lines(a) => crate::cmd_lines::eval_lines(a),
        EvalCmd::Insulators(a) => crate::cmd_detect::eval_insulators(a),
        EvalCmd::Positioning(a) => eval_positioning(a),
        EvalCmd::Clearance(a) => crate::cmd_vegetation::eval_clearance(a),
        EvalCmd::Trees(a) => crate::cmd_trees::eval_trees(a),
    }
}
