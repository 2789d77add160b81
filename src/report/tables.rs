//! The report's tables as data: columns, titles and formatted cells, built once from [`Model`] and drawn
//! by both the HTML page and the PDF, so the two media cannot disagree on what a table holds or how a
//! number is rounded. Only how a cell looks (a CSS class, a PDF colour, a thumbnail) is left to them.

use super::model::{attr, Item, Model};
use super::utc;
use crate::journal::{Finding, FindingKind, Severity};

/// Horizontal alignment of a column: numbers right, words left.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Align {
    Left,
    Right,
}

/// One column. `pdf_w` is its width on the A4 page in points; columns with 0 share what is left of the
/// line equally.
#[derive(Debug, Clone)]
pub struct Column {
    pub title: &'static str,
    /// A shorter title where the PDF column is narrow.
    pub short: &'static str,
    pub align: Align,
    pub pdf_w: f32,
}

const fn c(title: &'static str, align: Align, pdf_w: f32) -> Column {
    Column {
        title,
        short: title,
        align,
        pdf_w,
    }
}

/// A cell before it is drawn.
#[derive(Debug, Clone)]
pub enum Cell {
    Text(String),
    /// A severity word, coloured by the medium.
    Severity(Severity),
    /// An evidence image (relative to the flight folder) as a thumbnail; `None`: there is none.
    Evidence(Option<String>),
}

/// One table: `id` is the HTML element id (tests and scripts find tables by it).
#[derive(Debug, Clone)]
pub struct Table {
    pub id: &'static str,
    pub title: &'static str,
    pub columns: Vec<Column>,
    pub rows: Vec<Vec<Cell>>,
}

impl Table {
    /// Whether a row holds a thumbnail (the PDF gives such rows more height).
    pub fn has_evidence(&self) -> bool {
        self.rows
            .iter()
            .any(|r| r.iter().any(|c| matches!(c, Cell::Evidence(_))))
    }
}

/// A finding's best evidence: the crop if there is one, else the frame.
fn evidence_of(f: &Finding) -> Option<String> {
    f.best_evidence
        .as_ref()
        .and_then(|e| e.crop.clone().or(e.frame.clone()))
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "–".into(), |v| format!("{v:.digits$}"))
}

fn t(s: String) -> Cell {
    Cell::Text(s)
}

/// The summary cards: label, count and the severity that colours them (none for plain counts).
pub fn cards(m: &Model) -> Vec<(&'static str, usize, Option<Severity>)> {
    let sev = m.severity_table();
    let total = |s: Severity| sev.iter().find(|r| r.0 == s).map_or(0, |r| r.1[4]);
    let by = |k: FindingKind| m.of_kind(k).count();
    vec![
        (
            "Critical",
            total(Severity::Critical),
            Some(Severity::Critical),
        ),
        ("Warning", total(Severity::Warning), Some(Severity::Warning)),
        ("Insulators", by(FindingKind::Insulator), None),
        ("Conductors", by(FindingKind::Conductor), None),
        ("Vegetation", by(FindingKind::Vegetation), None),
        ("Alarms", m.alarms.len(), None),
    ]
}

/// Findings by severity and kind.
pub fn severity(m: &Model) -> Table {
    use Align::Right as R;
    let w = 0.0;
    Table {
        id: "severity",
        title: "Summary",
        columns: vec![
            c("Severity", Align::Left, w),
            c("Insulators", R, w),
            c("Conductors", R, w),
            c("Vegetation", R, w),
            c("Other alarms", R, w),
            c("Total", R, 0.0),
        ],
        rows: m
            .severity_table()
            .into_iter()
            .map(|(s, row)| {
                let mut r = vec![Cell::Severity(s)];
                r.extend(row.iter().map(|v| t(v.to_string())));
                r
            })
            .collect(),
    }
}

fn insulators(ins: &[&Item]) -> Table {
    use Align::{Left as L, Right as R};
    let mut conf = c("Confidence", R, 32.0);
    conf.short = "Conf.";
    Table {
        id: "insulators",
        title: "Insulators",
        columns: vec![
            c("#", R, 16.0),
            c("ID", L, 48.0),
            c("Tower/span", L, 56.0),
            c("Type", L, 60.0),
            c("Latitude", R, 50.0),
            c("Longitude", R, 50.0),
            c("Alt m", R, 36.0),
            c("±h m", R, 27.0),
            c("±v m", R, 27.0),
            c("Caps", R, 25.0),
            conf,
            c("Sightings", R, 44.0),
            c("Evidence", L, 0.0),
        ],
        rows: ins
            .iter()
            .map(|it| {
                let f = it.f;
                vec![
                    t(it.n.to_string()),
                    t(f.id.clone()),
                    t(Model::place_label(it)),
                    t(attr(f, &["type", "insulator_type"]).replace('_', " ")),
                    t(format!("{:.7}", f.lat_deg)),
                    t(format!("{:.7}", f.lon_deg)),
                    t(format!("{:.2}", f.alt_m)),
                    t(format!("{:.2}", f.sigma_h_m)),
                    t(format!("{:.2}", f.sigma_v_m)),
                    t(attr(f, &["caps", "cap_count"])),
                    t(format!("{:.2}", f.best_confidence)),
                    t(f.sightings.to_string()),
                    Cell::Evidence(evidence_of(f)),
                ]
            })
            .collect(),
    }
}

fn conductors(con: &[&Item]) -> Table {
    use Align::{Left as L, Right as R};
    Table {
        id: "conductors",
        title: "Conductor heights",
        columns: vec![
            c("#", R, 22.0),
            c("ID", L, 60.0),
            c("Span", L, 110.0),
            c("Lowest point alt m", R, 90.0),
            c("Height above ground m", R, 105.0),
            c("±v m", R, 60.0),
            c("Sightings", R, 0.0),
        ],
        rows: con
            .iter()
            .map(|it| {
                let f = it.f;
                vec![
                    t(it.n.to_string()),
                    t(f.id.clone()),
                    t(Model::place_label(it)),
                    t(format!("{:.2}", f.alt_m)),
                    t(attr(f, &["height_m", "height_above_ground_m"])),
                    t(format!("{:.2}", f.sigma_v_m)),
                    t(f.sightings.to_string()),
                ]
            })
            .collect(),
    }
}

/// A tree's clearance, and what the cell must say when the true clearance may be smaller: a phase the
/// line file puts nearer was not seen beside the tree (`unseen_phase_m`, its predicted distance), or only
/// the far side's conductors were (`tree_side_observed` false).
fn distance_cell(f: &Finding) -> String {
    let d = attr(f, &["distance_m", "clearance_m"]);
    if let Some(u) = f.attrs.get("unseen_phase_m").and_then(|v| v.as_f64()) {
        return format!("{d} (unseen phase ≈ {u:.1})");
    }
    match f.attrs.get("tree_side_observed") {
        Some(serde_json::Value::Bool(false)) => format!("{d} (far side only)"),
        _ => d,
    }
}

fn vegetation(m: &Model, veg: &[&Item]) -> Table {
    use Align::{Left as L, Right as R};
    Table {
        id: "vegetation",
        title: "Vegetation",
        columns: vec![
            c("#", R, 20.0),
            c("ID", L, 56.0),
            c("Span", L, 66.0),
            c("Tree height m", R, 62.0),
            c("Distance to conductor m", R, 114.0),
            c("Required m", R, 56.0),
            c("Severity", L, 56.0),
            c("Evidence", L, 0.0),
        ],
        rows: veg
            .iter()
            .map(|it| {
                let f = it.f;
                vec![
                    t(it.n.to_string()),
                    t(f.id.clone()),
                    t(Model::place_label(it)),
                    t(attr(f, &["height_m"])),
                    t(distance_cell(f)),
                    t(m.required_m(f)),
                    Cell::Severity(it.severity),
                    Cell::Evidence(evidence_of(f)),
                ]
            })
            .collect(),
    }
}

/// The findings tables, one per kind that has findings, in the report's order.
pub fn findings(m: &Model) -> Vec<Table> {
    let of = |k| m.of_kind(k).collect::<Vec<&Item>>();
    let mut out = Vec::new();
    let ins = of(FindingKind::Insulator);
    if !ins.is_empty() {
        out.push(insulators(&ins));
    }
    let con = of(FindingKind::Conductor);
    if !con.is_empty() {
        out.push(conductors(&con));
    }
    let veg = of(FindingKind::Vegetation);
    if !veg.is_empty() {
        out.push(vegetation(m, &veg));
    }
    out
}

/// Alarms raised in flight (an empty table when there were none: the media say "None.").
pub fn alarms(m: &Model) -> Table {
    use Align::Left as L;
    Table {
        id: "alarms",
        title: "Alarms raised in flight",
        columns: vec![
            c("Time (UTC)", L, 92.0),
            c("Severity", L, 56.0),
            c("Finding", L, 60.0),
            c("Message", L, 0.0),
        ],
        rows: m
            .alarms
            .iter()
            .map(|a| {
                vec![
                    t(utc(a.t_us)),
                    Cell::Severity(a.severity),
                    t(a.finding.clone().unwrap_or_else(|| "–".into())),
                    t(a.text.clone()),
                ]
            })
            .collect(),
    }
}

/// Findings marked by hand in flight (an empty table when there were none).
pub fn marks(m: &Model) -> Table {
    use Align::{Left as L, Right as R};
    Table {
        id: "marks",
        title: "Operator marks",
        columns: vec![
            c("Time (UTC)", L, 92.0),
            c("Latitude", R, 56.0),
            c("Longitude", R, 56.0),
            c("Alt m", R, 40.0),
            c("Note", L, 0.0),
            c("Frame", L, 60.0),
        ],
        rows: m
            .marks
            .iter()
            .map(|k| {
                vec![
                    t(utc(k.t_us)),
                    t(opt(k.lat_deg, 7)),
                    t(opt(k.lon_deg, 7)),
                    t(opt(k.alt_m, 2)),
                    t(k.text.clone()),
                    Cell::Evidence(k.evidence.clone()),
                ]
            })
            .collect(),
    }
}
