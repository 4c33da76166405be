//! The evaluation report: every method's scores plus free-form numbers and notes, written as
//! `metrics.json` (machine-readable, field names stable: scripts and the project's checks read
//! them) and `report.md` (one table per metric family, a row per method, the protocol named in
//! each table's title, as docs/METRICS.md asks).

use super::score::{Horizons, MethodScores};
use crate::io::durable::write_atomic;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::file_names::{EVAL_REPORT_JSON, REPORT_MD};

/// An evaluation report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct EvalReport {
    /// One entry per method (planner or baseline), in table order.
    pub methods: Vec<MethodScores>,
    /// Other numbers worth keeping (dataset sizes, timings …), by name.
    pub extra: BTreeMap<String, f64>,
    /// Sentences for the reader: dataset, protocol details, anything skipped and why.
    pub notes: Vec<String>,
    /// PDMS sub-scores (`nc`, `dac`, `ep`, `ttc`, `comfort`, `score`) computed from stand-ins
    /// rather than the dataset's own map (marked "≈" in the Markdown table).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub approximate: Vec<String>,
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}")).unwrap_or_else(|| "–".into())
}

fn horizon_cells(h: &Horizons, digits: usize) -> String {
    h.values().iter().map(|&v| cell(v, digits)).collect::<Vec<_>>().join(" | ")
}

impl EvalReport {
    /// The Markdown report.
    pub fn markdown(&self) -> String {
        let mut md = String::from("# Planning evaluation\n\n");
        let _ = writeln!(md, "## L2 (m)\n");
        md.push_str("ST-P3/VAD (default): mean of L2 over the waypoints up to T. UniAD: L2 at T.\n\n");
        md.push_str("| method | samples | ST-P3 1s | ST-P3 2s | ST-P3 3s | ST-P3 avg | UniAD 1s | UniAD 2s | UniAD 3s | UniAD avg |\n");
        md.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        for m in &self.methods {
            let _ = writeln!(md, "| {} | {} | {} | {} |", m.method, m.samples, horizon_cells(&m.l2_m.default, 3), horizon_cells(&m.l2_m.uniad, 3));
        }
        let _ = writeln!(md, "\n## Collision rate (%)\n");
        md.push_str("ST-P3/VAD (default): mean over the steps up to T, vehicles and pedestrians. UniAD: the rate at T, vehicles only.\n\n");
        md.push_str("| method | samples | ST-P3 1s | ST-P3 2s | ST-P3 3s | ST-P3 avg | UniAD 1s | UniAD 2s | UniAD 3s | UniAD avg |\n");
        md.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        for m in &self.methods {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} |",
                m.method,
                m.samples,
                horizon_cells(&m.collision_pct.default, 2),
                horizon_cells(&m.collision_pct.uniad, 2)
            );
        }
        if self.methods.iter().any(|m| m.pdms.is_some()) {
            let _ = writeln!(md, "\n## NAVSIM PDM score (v1.1)\n");
            md.push_str("PDMS = NC · DAC · (5·EP + 5·TTC + 2·C) / 12, averaged over scenes.\n\n");
            let col = |key: &str, name: &str| if self.approximate.iter().any(|a| a == key) { format!("{name} ≈") } else { name.to_string() };
            let _ = writeln!(
                md,
                "| method | scenes | {} | {} | {} | {} | {} | {} |\n|---|---|---|---|---|---|---|---|",
                col("nc", "NC"), col("dac", "DAC"), col("ep", "EP"), col("ttc", "TTC"), col("comfort", "Comfort"), col("score", "PDMS")
            );
            for m in &self.methods {
                match &m.pdms {
                    Some(p) => {
                        let _ = writeln!(
                            md,
                            "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                            m.method, p.scenes, p.nc, p.dac, p.ep, p.ttc, p.comfort, p.score
                        );
                    }
                    None => {
                        let _ = writeln!(md, "| {} | – | – | – | – | – | – | – |", m.method);
                    }
                }
            }
        }
        if !self.extra.is_empty() {
            md.push_str("\n## Other numbers\n\n| name | value |\n|---|---|\n");
            for (k, v) in &self.extra {
                let _ = writeln!(md, "| {k} | {v} |");
            }
        }
        if !self.approximate.is_empty() {
            let _ = writeln!(md, "\n≈: approximate (computed from stand-ins for the map; see the notes).");
        }
        if !self.notes.is_empty() {
            md.push_str("\n## Notes\n\n");
            for n in &self.notes {
                let _ = writeln!(md, "- {n}");
            }
        }
        md
    }

    /// One line per method with the chosen protocol's L2 and collision averages and the PDMS.
    pub fn headline(&self, protocol: &str) -> Result<String> {
        let mut lines = Vec::new();
        for m in &self.methods {
            let l2 = m.l2_m.pick(protocol)?;
            let col = m.collision_pct.pick(protocol)?;
            let mut line = format!(
                "{}: L2 ({protocol}) 1s/2s/3s/avg {} m, collision {} %",
                m.method,
                l2.values().map(|v| cell(v, 3)).join("/"),
                col.values().map(|v| cell(v, 2)).join("/")
            );
            if let Some(p) = &m.pdms {
                let _ = write!(line, ", PDMS {:.3}", p.score);
            }
            lines.push(line);
        }
        Ok(lines.join("\n"))
    }

    /// Writes `metrics.json` and `report.md` into `dir` (created if needed), each atomically;
    /// returns both paths.
    pub fn write(&self, dir: &Path) -> Result<(PathBuf, PathBuf)> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create the report folder {}", dir.display()))?;
        let json = dir.join(EVAL_REPORT_JSON);
        let md = dir.join(REPORT_MD);
        write_atomic(&json, serde_json::to_string_pretty(self)?.as_bytes())?;
        write_atomic(&md, self.markdown().as_bytes())?;
        Ok((json, md))
    }

    /// Reads a `metrics.json` back.
    pub fn read(path: &Path) -> Result<EvalReport> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not an evaluation report", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::score::{PdmsScores, ProtocolPair};

    fn method(name: &str, l2: f64, pdms: bool) -> MethodScores {
        let h = |v: f64| Horizons { s1: Some(v), s2: Some(2.0 * v), s3: Some(3.0 * v), avg: Some(2.0 * v) };
        MethodScores {
            method: name.into(),
            samples: 10,
            full_samples: 9,
            l2_m: ProtocolPair { default: h(l2), uniad: h(1.5 * l2) },
            collision_pct: ProtocolPair { default: h(0.1), uniad: Horizons { s1: None, ..h(0.2) } },
            pdms: pdms.then_some(PdmsScores { score: 0.9, nc: 1.0, dac: 0.95, ep: 0.8, ttc: 0.97, comfort: 1.0, scenes: 10 }),
        }
    }

    #[test]
    fn markdown_has_a_row_per_method_and_json_round_trips() {
        let mut r = EvalReport { methods: vec![method("constant velocity", 1.25, false), method("pwm", 0.5, true)], ..Default::default() };
        r.extra.insert("cases".into(), 10.0);
        r.notes.push("synthetic world".into());
        let md = r.markdown();
        assert!(md.contains("| constant velocity | 10 | 1.250 | 2.500 | 3.750 | 2.500 | 1.875 |"), "{md}");
        assert!(md.contains("| pwm | 10 | 1.000 | 0.950 | 0.800 | 0.970 | 1.000 | 0.900 |"), "{md}");
        assert!(md.contains("| constant velocity | – | –"), "a method without PDMS gets dashes");
        assert!(md.contains("| 0.10 | 0.20 | 0.30 | 0.20 | – | 0.40 |"), "missing values are dashes: {md}");
        assert!(md.contains("- synthetic world") && md.contains("| cases | 10 |"));
        let line = r.headline("uniad").unwrap();
        assert!(line.contains("pwm: L2 (uniad) 1s/2s/3s/avg 0.750/1.500/2.250/1.500 m") && line.contains("PDMS 0.900"), "{line}");
        assert!(r.headline("nope").is_err());
        let dir = tempfile::tempdir().unwrap();
        let (json, mdp) = r.write(&dir.path().join("eval")).unwrap();
        assert_eq!(EvalReport::read(&json).unwrap(), r);
        assert_eq!(std::fs::read_to_string(mdp).unwrap(), md);
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(v["methods"][1]["pdms"]["dac"], 0.95);
        assert!(v["methods"][0]["collision_pct"]["uniad"]["1s"].is_null());
    }
}
