//! `cdp curves REPORTS... --by KEY --curve NAME [--curve NAME ...] --out FILE.png`:
//! learning curves from a folder of reports (`eval.json`), one line per
//! case, its seeds averaged.
//!
//! ```text
//! curve            x                            y
//! exploration      exploration env steps        true return of the exploration episodes
//! skill_learning   skill-learning env steps     true return of the skill-learning episodes
//! reward_accuracy  labels used                  r_hat against the true reward (reward_fitted.true_accuracy)
//! label_accuracy   labels used                  r_hat on its own labels (reward_fitted.report.accuracy)
//! ```
//!
//! A report's returns are smoothed by a running mean over its last
//! [`SMOOTH`] episodes. Reports with the same `--by` setting (e.g.
//! `teacher.kind`) are the seeds of one case: each seed's curve is drawn
//! thin, and their mean, at [`GRID`] evenly spaced x up to where the case's
//! shortest curve ends (linear between a seed's points), thick. The table
//! gives per case the seeds and the mean and standard deviation of the
//! curve's last value.

use std::path::PathBuf;

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;
use serde_json::Value;

use crate::plot::{chart, err, legend, place_legend, register_font};
use crate::sweep::{named_cases, read_reports, settings, stats};

/// Episodes in the running mean of a return curve.
const SMOOTH: usize = 20;
/// Points of a case's mean curve.
const GRID: usize = 60;

pub struct CurvesArgs {
    pub reports: Vec<PathBuf>,
    pub by: String,
    pub curves: Vec<String>,
    pub out: PathBuf,
}

/// The curves `cdp curves` draws.
const CURVES: [(&str, &str, &str); 4] = [
    ("exploration", "exploration env steps", "true return (running mean)"),
    ("skill_learning", "skill-learning env steps", "true return (running mean)"),
    ("reward_accuracy", "labels used", "r_hat against the true reward"),
    ("label_accuracy", "labels used", "r_hat on its labels"),
];

/// One report's curve, as (x, y) in increasing x.
fn curve(report: &Value, name: &str) -> Result<Vec<(f64, f64)>> {
    let pts: Vec<(f64, f64)> = match name {
        "exploration" | "skill_learning" => {
            let raw: Vec<(f64, f64)> = serde_json::from_value(report["returns"][name].clone()).with_context(|| format!("its returns.{name} is not a list of [step, return]"))?;
            (0..raw.len()).map(|i| (raw[i].0, raw[i.saturating_sub(SMOOTH - 1)..=i].iter().map(|p| p.1).sum::<f64>() / (i + 1).min(SMOOTH) as f64)).collect()
        }
        "reward_accuracy" | "label_accuracy" => report["events"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|e| e["event"] == "reward_fitted")
            .filter_map(|e| {
                let y = if name == "reward_accuracy" { e["true_accuracy"].as_f64() } else { e["report"]["accuracy"].as_f64() };
                Some((e["labels_used"].as_f64()?, y?))
            })
            .collect(),
        other => bail!("no curve {other:?}; the curves are {}", CURVES.map(|c| c.0).join(", ")),
    };
    Ok(pts)
}

/// `pts` at `x`, linear between neighbours (None outside them).
fn at(pts: &[(f64, f64)], x: f64) -> Option<f64> {
    let i = pts.iter().position(|p| p.0 >= x)?;
    if i == 0 {
        return (pts[0].0 == x).then_some(pts[0].1);
    }
    let ((x0, y0), (x1, y1)) = (pts[i - 1], pts[i]);
    Some(if x1 > x0 { y0 + (y1 - y0) * (x - x0) / (x1 - x0) } else { y1 })
}

/// One case: its setting and its seeds' curves (one list per --curve).
struct Case {
    by: String,
    seeds: Vec<Vec<Vec<(f64, f64)>>>,
}

impl Case {
    /// The mean over seeds of curve `c` on the grid where every seed has a value.
    fn mean(&self, c: usize) -> Vec<(f64, f64)> {
        let curves: Vec<&Vec<(f64, f64)>> = self.seeds.iter().map(|s| &s[c]).filter(|s| !s.is_empty()).collect();
        let (Some(lo), Some(hi)) = (
            curves.iter().map(|s| s[0].0).max_by(f64::total_cmp),
            curves.iter().map(|s| s[s.len() - 1].0).min_by(f64::total_cmp),
        ) else {
            return Vec::new();
        };
        if curves.len() == 1 || hi <= lo {
            return curves[0].clone();
        }
        (0..GRID)
            .filter_map(|i| {
                let x = lo + (hi - lo) * i as f64 / (GRID - 1) as f64;
                let ys: Option<Vec<f64>> = curves.iter().map(|s| at(s, x)).collect();
                ys.map(|ys| (x, ys.iter().sum::<f64>() / ys.len() as f64))
            })
            .collect()
    }
}

/// Draw the figure, return the table (Markdown).
pub fn run(args: &CurvesArgs) -> Result<String> {
    if args.reports.is_empty() {
        bail!("no reports given (eval.json files or folders of them, e.g. docs/results/acceptance/teacher_*.json)");
    }
    if args.curves.is_empty() {
        bail!("no --curve given; the curves are {}", CURVES.map(|c| c.0).join(", "));
    }
    for c in &args.curves {
        if !CURVES.iter().any(|k| k.0 == c) {
            bail!("no curve {c:?}; the curves are {}", CURVES.map(|c| c.0).join(", "));
        }
    }
    let mut read = Vec::new();
    for (path, report) in read_reports(&args.reports)? {
        let by = settings(&report, &args.by).with_context(|| format!("in {}", path.display()))?;
        read.push((by, args.curves.iter().map(|c| curve(&report, c).with_context(|| format!("in {}", path.display()))).collect::<Result<Vec<_>>>()?));
    }
    let mut cases: Vec<Case> = Vec::new();
    for (by, curves) in named_cases(read) {
        match cases.iter_mut().find(|c| c.by == by) {
            Some(c) => c.seeds.push(curves),
            None => cases.push(Case { by, seeds: vec![curves] }),
        }
    }
    draw(args, &cases)?;
    Ok(table(args, &cases))
}

fn table(args: &CurvesArgs, cases: &[Case]) -> String {
    let mut s = format!("| {} | seeds |", args.by);
    for c in &args.curves {
        s += &format!(" {c}, last value (mean ± sd) |");
    }
    s += &format!("\n| --- | --- |{}\n", " --- |".repeat(args.curves.len()));
    for case in cases {
        s += &format!("| {} | {} |", case.by, case.seeds.len());
        for c in 0..args.curves.len() {
            let last: Vec<f64> = case.seeds.iter().filter_map(|seed| seed[c].last().map(|p| p.1)).collect();
            let (n, mean, sd) = stats(&last);
            s += &if n == 0 { " none |".to_string() } else { format!(" {mean:.3} ± {sd:.3} |") };
        }
        s += "\n";
    }
    s
}

fn draw(args: &CurvesArgs, cases: &[Case]) -> Result<()> {
    register_font()?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let panels = args.curves.len();
    let root = BitMapBackend::new(&args.out, (900, 420 * panels as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    for (c, area) in root.split_evenly((panels, 1)).iter().enumerate() {
        let (name, x_desc, y_desc) = CURVES.iter().find(|k| k.0 == args.curves[c]).copied().expect("checked above");
        let all: Vec<(f64, f64)> = cases.iter().flat_map(|k| k.seeds.iter().flat_map(|s| s[c].iter().copied())).collect();
        let fold = |f: fn(&(f64, f64)) -> f64| all.iter().map(f).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let ((xlo, xhi), (ylo, yhi)) = if all.is_empty() { ((0.0, 1.0), (0.0, 1.0)) } else { (fold(|p| p.0), fold(|p| p.1)) };
        let ypad = ((yhi - ylo) * 0.08).max(1e-3);
        let title = format!("{name} by {}", args.by);
        let (xs, mut ys) = (xlo.min(0.0)..xhi.max(xlo + 1.0), (ylo - ypad)..(yhi + ypad));
        let corner = place_legend(&all, &xs, &mut ys, cases.len(), 330.0);
        let mut chart = chart(area, &title, xs, ys, (x_desc, y_desc), true)?;
        for (i, case) in cases.iter().enumerate() {
            let colour = Palette99::pick(i).to_rgba();
            let (solid, light) = (RGBColor(colour.0, colour.1, colour.2), RGBAColor(colour.0, colour.1, colour.2, 0.3));
            for seed in &case.seeds {
                chart.draw_series(LineSeries::new(seed[c].clone(), light.stroke_width(1))).map_err(err)?;
            }
            let mean = case.mean(c);
            if mean.is_empty() {
                continue; // no seed of this case has the curve (e.g. accuracy without preferences)
            }
            chart
                .draw_series(LineSeries::new(mean, solid.stroke_width(3)))
                .map_err(err)?
                .label(format!("{} ({} seed{})", case.by, case.seeds.len(), if case.seeds.len() == 1 { "" } else { "s" }))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], solid.stroke_width(3)));
        }
        legend(&mut chart, corner)?;
    }
    root.present().map_err(|e| anyhow!("writing {}: {e}", args.out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curves_are_read_smoothed_and_averaged_over_seeds() {
        let report = |acc: [f64; 2]| {
            serde_json::json!({
                "returns": {"exploration": [[100, -10.0], [200, -20.0], [300, -30.0]]},
                "events": [
                    {"event": "queries_asked", "round": 1, "count": 2, "at_step": 5},
                    {"event": "reward_fitted", "labels_used": 128, "true_accuracy": acc[0], "report": {"accuracy": 0.9}},
                    {"event": "reward_fitted", "labels_used": 256, "true_accuracy": acc[1], "report": {"accuracy": 0.8}},
                    {"event": "reward_fitted", "labels_used": 384, "report": {"accuracy": 0.7}},
                ],
            })
        };
        let r = report([0.6, 0.8]);
        // Running means: -10, -15, -20.
        assert_eq!(curve(&r, "exploration").unwrap(), vec![(100.0, -10.0), (200.0, -15.0), (300.0, -20.0)]);
        // A round without true_accuracy (an older report) is left out of that curve only.
        assert_eq!(curve(&r, "reward_accuracy").unwrap(), vec![(128.0, 0.6), (256.0, 0.8)]);
        assert_eq!(curve(&r, "label_accuracy").unwrap().len(), 3);
        assert!(format!("{:#}", curve(&r, "accuracy").unwrap_err()).contains("the curves are exploration"));
        assert_eq!(at(&[(0.0, 0.0), (10.0, 1.0)], 2.5), Some(0.25));
        assert_eq!(at(&[(1.0, 0.0), (10.0, 1.0)], 0.5), None);

        // Two seeds: the mean at 128 and 256 labels, and halfway.
        let case = Case { by: "x".into(), seeds: vec![vec![curve(&report([0.6, 0.8]), "reward_accuracy").unwrap()], vec![curve(&report([0.4, 1.0]), "reward_accuracy").unwrap()]] };
        let mean = case.mean(0);
        assert_eq!(mean.len(), GRID);
        assert_eq!(mean[0], (128.0, 0.5));
        assert!((mean[GRID - 1].1 - 0.9).abs() < 1e-12, "{mean:?}");
        let mid = mean[GRID / 2];
        assert!((mid.1 - (0.5 + 0.4 * (mid.0 - 128.0) / 128.0)).abs() < 1e-12, "{mid:?}");
    }
}
