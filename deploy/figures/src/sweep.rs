//! `cdp sweep REPORTS... --x KEY --y PATH [--y PATH ...] --out FILE.png`:
//! figures and a table from a folder of reports (`eval.json`), for sweeps
//! and seeds.
//!
//! Each report is one point: its x is a setting of the configuration it ran
//! with (the report's `config`, e.g. `preference.beta` or `method`), each y
//! a figure of the report (a dotted path into its JSON, e.g.
//! `eval.nav2d.in_region` or `eval.half_cheetah.velocity_var`). Reports of
//! the same x are the seeds of one case: the figure shows every seed as a
//! dot and their mean with one standard deviation either side, one panel
//! per y; the table prints n, mean and standard deviation per x. A `*` in
//! a y's path stands for every element of an array
//! (`eval.per_skill.*.mean_x_velocity`: each skill's velocity): each element
//! is a dot, and the mean and deviation are over every element of every seed.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;
use serde_json::Value;

use crate::plot::{chart_named, err, legend, place_legend, register_font};

pub struct SweepArgs {
    pub reports: Vec<PathBuf>,
    pub x: String,
    pub y: Vec<String>,
    pub out: PathBuf,
}

/// One report's x and its figures (one value per y, or one per element where the y's path holds `*`).
struct Point {
    x: String,
    ys: Vec<Vec<f64>>,
}

/// The x of every case in order ([`by_settings`]), and its points.
struct Cases {
    numeric: bool,
    order: Vec<String>,
    points: Vec<Point>,
}

/// Draw the figure, print the table; returns the table.
pub fn run(args: &SweepArgs) -> Result<String> {
    if args.reports.is_empty() {
        bail!("no reports given (eval.json files or folders of them, e.g. docs/results/acceptance/beta_nav_*.json)");
    }
    if args.y.is_empty() {
        bail!("no --y given: a figure of the reports, e.g. --y eval.nav2d.in_region");
    }
    let cases = gather(args)?;
    let table = table(args, &cases);
    draw(args, &cases)?;
    Ok(table)
}

/// The reports named by `paths`, each with its path, each once (however
/// many arguments name it). A file is a report (an error if it is not
/// JSON); a folder stands for its `*.json` and its subfolders' `eval.json`
/// (a folder of reports such as docs/results/acceptance/, or of run folders
/// such as runs/acceptance/), in name order, where JSON that is no run report
/// (no `eval` object, e.g. a runtime.json) is passed over and a folder with
/// none (a run still going) is named on stderr. No report at all is an error.
pub(crate) fn read_reports(paths: &[PathBuf]) -> Result<Vec<(PathBuf, Value)>> {
    let read = |path: &std::path::Path| -> Result<Value> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))
    };
    let mut out = Vec::new();
    // Each file once, however often it is named: canonical path -> whether it is a run report.
    let mut seen: std::collections::HashMap<PathBuf, bool> = std::collections::HashMap::new();
    let key = |path: &std::path::Path| std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    for path in paths {
        if !path.is_dir() {
            if let std::collections::hash_map::Entry::Vacant(slot) = seen.entry(key(path)) {
                slot.insert(true);
                out.push((path.clone(), read(path)?));
            }
            continue;
        }
        let mut found = Vec::new();
        for entry in std::fs::read_dir(path).with_context(|| format!("listing {}", path.display()))? {
            let entry = entry.with_context(|| format!("listing {}", path.display()))?.path();
            if entry.is_dir() {
                found.extend(Some(entry.join("eval.json")).filter(|e| e.is_file()));
            } else if entry.extension().is_some_and(|e| e == "json") {
                found.push(entry);
            }
        }
        found.sort();
        // Reports of this folder, those read before (named twice) included.
        let mut reports = 0;
        for file in found {
            let is_report = match seen.get(&key(&file)) {
                Some(&known) => known,
                None => {
                    let report = read(&file)?;
                    let is_report = report.get("eval").is_some_and(Value::is_object);
                    if is_report {
                        out.push((file.clone(), report));
                    } else {
                        eprintln!("passed over {}: no `eval` object, not a run report", file.display());
                    }
                    seen.insert(key(&file), is_report);
                    is_report
                }
            };
            reports += usize::from(is_report);
        }
        if reports == 0 {
            eprintln!("no run reports in {} (its *.json, its subfolders' eval.json)", path.display());
        }
    }
    if out.is_empty() {
        bail!("no run reports in {}", paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "));
    }
    Ok(out)
}

fn gather(args: &SweepArgs) -> Result<Cases> {
    let mut read = Vec::new();
    for (path, report) in read_reports(&args.reports)? {
        let x = settings(&report, &args.x).with_context(|| format!("in {}", path.display()))?;
        let ys = args.y.iter().map(|y| figures(&report, y).with_context(|| format!("in {}", path.display()))).collect::<Result<Vec<_>>>()?;
        read.push((x, ys));
    }
    let points: Vec<Point> = named_cases(read).into_iter().map(|(x, ys)| Point { x, ys }).collect();
    let numeric = points.iter().all(|p| p.x.parse::<f64>().is_ok());
    let mut order: Vec<String> = Vec::new();
    for p in &points {
        if !order.contains(&p.x) {
            order.push(p.x.clone());
        }
    }
    Ok(Cases { numeric, order, points })
}

/// Each report's data under its case's name ([`case_names`]), in case order ([`by_settings`]).
pub(crate) fn named_cases<T>(mut read: Vec<(Vec<String>, T)>) -> Vec<(String, T)> {
    read.sort_by(|a, b| by_settings(&a.0, &b.0));
    let names = case_names(&read.iter().map(|r| r.0.clone()).collect::<Vec<_>>());
    names.into_iter().zip(read.into_iter().map(|r| r.1)).collect()
}

/// The order of cases: setting by setting, numbers by value (200 before
/// 1400), other values alphabetically.
pub(crate) fn by_settings(a: &[String], b: &[String]) -> std::cmp::Ordering {
    let one = |x: &String, y: &String| match (x.parse::<f64>(), y.parse::<f64>()) {
        (Ok(x), Ok(y)) => x.total_cmp(&y),
        _ => x.cmp(y),
    };
    a.iter().zip(b).map(|(x, y)| one(x, y)).find(|o| o.is_ne()).unwrap_or(a.len().cmp(&b.len()))
}

/// The value of setting `key` (dotted: `preference.beta`) in the report's
/// configuration; several keys joined by commas
/// (`teacher.kind,teacher.mistake_prob`) give their values joined by a space.
#[cfg(test)]
fn setting(report: &Value, key: &str) -> Result<String> {
    Ok(settings(report, key)?.join(" "))
}

/// The values of the comma-separated settings `key`, one per setting.
pub(crate) fn settings(report: &Value, key: &str) -> Result<Vec<String>> {
    let text = report.get("config").and_then(Value::as_str).context("the report carries no `config` (written before reports did): its settings are unknown")?;
    let config: toml::Value = toml::from_str(text).context("its `config` is not TOML")?;
    let one = |key: &str| -> Result<String> {
        let mut v = &config;
        for part in key.split('.') {
            v = v.get(part).with_context(|| format!("its configuration has no setting {key:?}"))?;
        }
        Ok(match v {
            toml::Value::String(s) => s.clone(),
            other => other.to_string(),
        })
    };
    key.split(',').map(|k| one(k.trim())).collect()
}

/// A name for each case from its settings' values (`settings`), joined by a
/// space: a later setting's value is left out where it does not tell cases
/// apart, i.e. where every case with the same earlier values has the same
/// value of it (`teacher.kind,teacher.mistake_prob` names `equal`, but
/// `mistake 0.1` and `mistake 0.2`). Distinct cases keep distinct names.
pub(crate) fn case_names(cases: &[Vec<String>]) -> Vec<String> {
    cases
        .iter()
        .map(|case| {
            let kept = case.iter().enumerate().filter(|&(i, value)| {
                i == 0 || cases.iter().any(|other| other.len() == case.len() && other[..i] == case[..i] && &other[i] != value)
            });
            kept.map(|(_, v)| v.as_str()).collect::<Vec<_>>().join(" ")
        })
        .collect()
}

/// The numbers at dotted `path` in the report: one, or one per element of
/// each array that a `*` stands for (`null`, a NaN written by serde_json,
/// reads as NaN).
fn figures(report: &Value, path: &str) -> Result<Vec<f64>> {
    let mut found = vec![report];
    for part in path.split('.') {
        let missing = || format!("no figure {path:?} (no {part:?} there; the figures are under eval, progress, wall_seconds)");
        let mut next = Vec::new();
        for v in found {
            match (v, part) {
                (Value::Array(items), "*") => next.extend(items),
                (Value::Array(items), _) => next.push(part.parse::<usize>().ok().and_then(|i| items.get(i)).with_context(missing)?),
                (_, "*") => bail!("{path:?}: `*` stands for the elements of an array, and {v} is none"),
                _ => next.push(v.get(part).with_context(missing)?),
            }
        }
        found = next;
    }
    found
        .into_iter()
        .map(|v| match v {
            Value::Null => Ok(f64::NAN),
            Value::Bool(b) => Ok(f64::from(u8::from(*b))),
            other => other.as_f64().with_context(|| format!("{path:?} is not a number but {other}")),
        })
        .collect()
}

/// The one number at `path` (no `*`).
#[cfg(test)]
fn figure(report: &Value, path: &str) -> Result<f64> {
    Ok(figures(report, path)?[0])
}

/// n, mean and standard deviation (n - 1) of the finite values.
pub(crate) fn stats(values: &[f64]) -> (usize, f64, f64) {
    let v: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let n = v.len();
    if n == 0 {
        return (0, f64::NAN, f64::NAN);
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    let sd = if n > 1 { (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
    (n, mean, sd)
}

fn values<'a>(cases: &'a Cases, x: &'a str, y: usize) -> impl Iterator<Item = f64> + 'a {
    cases.points.iter().filter(move |p| p.x == x).flat_map(move |p| p.ys[y].iter().copied())
}

fn table(args: &SweepArgs, cases: &Cases) -> String {
    let mut s = format!("| {} | n |", args.x);
    for y in &args.y {
        s += &format!(" {y} (mean ± sd) |");
    }
    s += &format!("\n| --- | --- |{}\n", " --- |".repeat(args.y.len()));
    for x in &cases.order {
        let n = cases.points.iter().filter(|p| &p.x == x).count();
        s += &format!("| {x} | {n} |");
        for y in 0..args.y.len() {
            let (_, mean, sd) = stats(&values(cases, x, y).collect::<Vec<_>>());
            s += &format!(" {mean:.3} ± {sd:.3} |");
        }
        s += "\n";
    }
    s
}

fn draw(args: &SweepArgs, cases: &Cases) -> Result<()> {
    register_font()?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let panels = args.y.len();
    let root = BitMapBackend::new(&args.out, (900, 360 * panels as u32 + 40)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    // Where each case sits on the x axis: its value, or its place among the categories.
    let pos: BTreeMap<&str, f64> = cases.order.iter().enumerate().map(|(i, x)| (x.as_str(), if cases.numeric { x.parse().unwrap_or(0.0) } else { i as f64 })).collect();
    let (lo, hi) = pos.values().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let pad = if hi > lo { (hi - lo) * 0.08 } else { 0.5 };
    for (y, area) in args.y.iter().enumerate().zip(root.split_evenly((panels, 1))) {
        let (yi, name) = y;
        // Every value of this panel, at its case's place on the x axis.
        let dots: Vec<(f64, f64)> = cases.points.iter().flat_map(|p| p.ys[yi].iter().map(|&v| (pos[p.x.as_str()], v))).filter(|d| d.1.is_finite()).collect();
        let all: Vec<f64> = dots.iter().map(|d| d.1).collect();
        let (ylo, yhi) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        let (ylo, yhi) = if all.is_empty() { (0.0, 1.0) } else { (ylo, yhi) };
        // A figure the same in every case still gets a readable axis around it.
        let ypad = ((yhi - ylo) * 0.1).max(0.02 * ylo.abs().max(yhi.abs())).max(1e-3);
        let title = format!("{name} by {}", args.x);
        let names = (!cases.numeric).then_some(cases.order.as_slice());
        let (xs, mut ys) = ((lo - pad)..(hi + pad), (ylo - ypad)..(yhi + ypad));
        let corner = place_legend(&dots, &xs, &mut ys, 2, 270.0);
        let (one, spread) = if name.split('.').any(|p| p == "*") { ("one element, one seed", "mean ± sd over elements and seeds") } else { ("one seed", "mean ± sd over seeds") };
        let mut c = chart_named(&area, &title, xs, ys, (&args.x, name), true, names)?;
        let means: Vec<(f64, f64, f64)> = cases.order.iter().filter_map(|x| {
            let (n, mean, sd) = stats(&values(cases, x, yi).collect::<Vec<_>>());
            (n > 0).then(|| (pos[x.as_str()], mean, sd))
        }).collect();
        c.draw_series(means.iter().map(|&(x, m, sd)| ErrorBar::new_vertical(x, m - sd, m, m + sd, BLUE.stroke_width(2), 14))).map_err(err)?.label(spread).legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE.stroke_width(2)));
        if cases.numeric {
            c.draw_series(LineSeries::new(means.iter().map(|&(x, m, _)| (x, m)), BLUE.stroke_width(1))).map_err(err)?;
        }
        let seeds = dots.iter().map(|&d| Circle::new(d, 4, RGBColor(150, 150, 150).filled()));
        c.draw_series(seeds).map_err(err)?.label(one).legend(|(x, y)| Circle::new((x + 5, y), 4, RGBColor(150, 150, 150).filled()));
        legend(&mut c, corner)?;
    }
    root.present().map_err(|e| anyhow!("writing {}: {e}", args.out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_and_settings_are_read_by_path_and_named_when_missing() {
        let r: Value = serde_json::json!({"config": "seed = 2\n[preference]\nbeta = 0.5\nselection = \"uniform\"\n", "eval": {"nav2d": {"in_region": 0.9}, "per_skill": [{"x": 3}], "skill_return": null}});
        assert_eq!(setting(&r, "preference.beta").unwrap(), "0.5");
        assert_eq!(setting(&r, "preference.selection").unwrap(), "uniform");
        assert_eq!(setting(&r, "preference.selection, preference.beta").unwrap(), "uniform 0.5");
        assert!(format!("{:#}", setting(&r, "preference.beta,teacher.kind").unwrap_err()).contains("no setting \"teacher.kind\""));
        assert!(format!("{:#}", setting(&r, "preference.bet").unwrap_err()).contains("no setting \"preference.bet\""));
        assert_eq!(figure(&r, "eval.nav2d.in_region").unwrap(), 0.9);
        assert_eq!(figure(&r, "eval.per_skill.0.x").unwrap(), 3.0);
        let skills: Value = serde_json::json!({"eval": {"per_skill": [{"v": -1.0}, {"v": 2.5}, {"v": null}], "n": 4}});
        let v = figures(&skills, "eval.per_skill.*.v").unwrap();
        assert_eq!((v.len(), v[0], v[1], v[2].is_nan()), (3, -1.0, 2.5, true));
        assert!(format!("{:#}", figures(&skills, "eval.n.*").unwrap_err()).contains("`*` stands for the elements of an array"));
        assert!(format!("{:#}", figures(&skills, "eval.per_skill.*.w").unwrap_err()).contains("no \"w\" there"));
        assert!(figure(&r, "eval.skill_return").unwrap().is_nan());
        assert!(format!("{:#}", figure(&r, "eval.nav2d.f1").unwrap_err()).contains("no \"f1\" there"));
        assert!(format!("{:#}", setting(&serde_json::json!({"config": null}), "seed").unwrap_err()).contains("no `config`"));
        assert_eq!(stats(&[1.0, 3.0, f64::NAN]), (2, 2.0, 2f64.sqrt()));
    }

    #[test]
    fn a_folder_stands_for_its_reports_and_its_run_folders_reports() {
        let dir = std::env::temp_dir().join(format!("cdp-sweep-folder-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let report = |beta: f64| serde_json::json!({"config": format!("[preference]\nbeta = {beta}\n"), "eval": {"nav2d": {"in_region": beta}}}).to_string();
        std::fs::create_dir_all(dir.join("run_b/checkpoint")).unwrap();
        std::fs::write(dir.join("a.json"), report(0.25)).unwrap();
        std::fs::write(dir.join("run_b/eval.json"), report(0.5)).unwrap();
        // Not reports: a runtime.json beside them (passed over), a checkpoint's meta.json and text (not read).
        std::fs::write(dir.join("runtime.json"), r#"{"steps": 3}"#).unwrap();
        std::fs::write(dir.join("run_b/checkpoint/meta.json"), "{}").unwrap();
        std::fs::write(dir.join("notes.txt"), "not json").unwrap();
        let read = read_reports(&[dir.clone()]).unwrap();
        let names: Vec<_> = read.iter().map(|(p, _)| p.strip_prefix(&dir).unwrap().display().to_string()).collect();
        assert_eq!(names, ["a.json", "run_b/eval.json"]);
        let args = SweepArgs { reports: vec![dir.clone()], x: "preference.beta".into(), y: vec!["eval.nav2d.in_region".into()], out: dir.join("sweep.png") };
        let cases = gather(&args).unwrap();
        assert_eq!(cases.order, ["0.25", "0.5"]);
        // A named file is read as a report whatever it holds; a folder without reports is an error.
        assert!(format!("{:#}", read_reports(&[dir.join("notes.txt")]).unwrap_err()).contains("is not JSON"));
        let empty = dir.join("run_b/checkpoint");
        std::fs::remove_file(empty.join("meta.json")).unwrap();
        assert!(format!("{:#}", read_reports(&[empty.clone()]).unwrap_err()).contains("no run reports in"));
        // A folder without reports beside one with them is passed over; a report named twice counts once.
        let twice = read_reports(&[empty, dir.clone(), dir.join("a.json"), dir.join("run_b/../a.json")]).unwrap();
        assert_eq!(twice.len(), 2);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_setting_is_named_only_where_it_tells_cases_apart() {
        let case = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let cases = [case(&["equal", "0.1"]), case(&["mistake", "0.1"]), case(&["mistake", "0.2"]), case(&["equal", "0.1"]), case(&["oracle", "0.3"])];
        assert_eq!(case_names(&cases), ["equal", "mistake 0.1", "mistake 0.2", "equal", "oracle"]);
        // The first setting is always named, even where it is the same everywhere.
        let cases = [case(&["uniform", "200"]), case(&["uniform", "500"])];
        assert_eq!(case_names(&cases), ["uniform 200", "uniform 500"]);
        assert_eq!(case_names(&[case(&["0.5"]), case(&["0.5"])]), ["0.5", "0.5"]);
        let mut cases = vec![case(&["uniform", "1400"]), case(&["entropy", "500"]), case(&["uniform", "200"]), case(&["entropy", "1400"])];
        cases.sort_by(|a, b| by_settings(a, b));
        assert_eq!(case_names(&cases), ["entropy 500", "entropy 1400", "uniform 200", "uniform 1400"]);
    }
}
