//! GIS exports of the findings: GeoJSON (RFC 7946: lon, lat, alt order; WGS-84), KML, CSV.

use super::line::Placement;
use crate::journal::Finding;

fn place(p: Option<&Placement>) -> (String, Option<f64>) {
    match p {
        Some(p) => (p.label.clone(), Some((p.chainage_m * 10.0).round() / 10.0)),
        None => (String::new(), None),
    }
}

fn kind(f: &Finding) -> &'static str {
    match f.kind {
        crate::journal::FindingKind::Insulator => "insulator",
        crate::journal::FindingKind::Conductor => "conductor",
        crate::journal::FindingKind::Vegetation => "vegetation",
    }
}

/// Findings (in report order, numbered from 1) with their line placement.
pub fn findings_geojson(findings: &[&Finding], places: &[Option<&Placement>]) -> String {
    let features: Vec<serde_json::Value> = findings
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let (tower_span, chainage_m) = place(places.get(k).copied().flatten());
            serde_json::json!({
                "type": "Feature",
                "id": f.id,
                "geometry": {"type": "Point", "coordinates": [f.lon_deg, f.lat_deg, f.alt_m]},
                "properties": {
                    "id": f.id, "n": k + 1, "kind": kind(f),
                    "tower_span": tower_span, "chainage_m": chainage_m,
                    "alt_m": f.alt_m, "sigma_h_m": f.sigma_h_m, "sigma_v_m": f.sigma_v_m,
                    "spread_h_m": f.spread_h_m, "sightings": f.sightings,
                    "confidence": f.best_confidence,
                    "first_utc": super::utc(f.first_t_us), "last_utc": super::utc(f.last_t_us),
                    "evidence": f.best_evidence.as_ref().and_then(|e| e.crop.clone().or(e.frame.clone())),
                    "attrs": f.attrs,
                }
            })
        })
        .collect();
    serde_json::json!({"type": "FeatureCollection", "features": features}).to_string()
}

pub fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
        .replace('\'', "&#39;")
}

pub fn findings_kml(findings: &[&Finding], places: &[Option<&Placement>]) -> String {
    let mut k = String::from(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<kml xmlns=\"http://www.opengis.net/kml/2.2\">\n<Document>\n<name>linescout findings</name>\n",
    );
    for (n, f) in findings.iter().enumerate() {
        let (ts, _) = place(places.get(n).copied().flatten());
        let ts = if ts.is_empty() {
            String::new()
        } else {
            format!("{} · ", xml_escape(&ts))
        };
        k.push_str(&format!(
            "<Placemark><name>{}. {}</name><description>{ts}{} · ±{:.2} m horizontal, ±{:.2} m vertical · {} sightings · confidence {:.2}</description><Point><altitudeMode>absolute</altitudeMode><coordinates>{:.8},{:.8},{:.3}</coordinates></Point></Placemark>\n",
            n + 1,
            xml_escape(&f.id),
            kind(f),
            f.sigma_h_m,
            f.sigma_v_m,
            f.sightings,
            f.best_confidence,
            f.lon_deg,
            f.lat_deg,
            f.alt_m
        ));
    }
    k.push_str("</Document>\n</kml>\n");
    k
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

pub fn findings_csv(findings: &[&Finding], places: &[Option<&Placement>]) -> String {
    let mut c = String::from("n,id,tower_span,chainage_m,kind,lat_deg,lon_deg,alt_m,sigma_h_m,sigma_v_m,sightings,confidence,first_utc,last_utc,evidence,attrs\n");
    for (n, f) in findings.iter().enumerate() {
        let (ts, ch) = place(places.get(n).copied().flatten());
        let ev = f
            .best_evidence
            .as_ref()
            .and_then(|e| e.crop.clone().or(e.frame.clone()))
            .unwrap_or_default();
        c.push_str(&format!(
            "{},{},{},{},{},{:.8},{:.8},{:.3},{:.3},{:.3},{},{:.3},{},{},{},{}\n",
            n + 1,
            csv_field(&f.id),
            csv_field(&ts),
            ch.map(|c| format!("{c:.1}")).unwrap_or_default(),
            kind(f),
            f.lat_deg,
            f.lon_deg,
            f.alt_m,
            f.sigma_h_m,
            f.sigma_v_m,
            f.sightings,
            f.best_confidence,
            super::utc(f.first_t_us),
            super::utc(f.last_t_us),
            csv_field(&ev),
            csv_field(&f.attrs.to_string())
        ));
    }
    c
}
