//! `cdp plot run.mcap --out DIR`: the paper's figures from a run log, as PNG.
//!
//! ```text
//! skills.png            Nav2D: the skills' evaluation trajectories in the room over the
//!                       true preferred region | HalfCheetah: each skill's x-velocity over time
//! preferred_region.png  the last estimate of S_hat (buffer states, r_hat above beta) (eq. 6)
//! discriminator.png     the skill the discriminator assigns each buffer state, and each
//!                       skill's centroid (eq. 2)
//! exploration.png       the oracle return of every exploration episode, and its running mean
//! reward_accuracy.png   the reward model's accuracy against labels used: on its labels
//!                       (eqs. 4-5) and against the true reward
//! ```
//!
//! Everything comes from the log: the evaluation and exploration episodes
//! from `/transitions` (states, skills, true rewards), the region and the
//! assignments from `/events/region`, the rounds from `/events/reward`, the
//! environment from the recorded configuration.
//!
//! Or from an evaluation report (`eval.json`, e.g. of `cdp-learner train`,
//! which writes no log): skills.png from each skill's first evaluation
//! episode (`per_skill[].path`), exploration.png from `returns.exploration`,
//! reward_accuracy.png from the `reward_fitted` events; a report holds no
//! region snapshot, so the two region figures are left out.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};
use cdp_shared::env::{EnvConfig, EnvSpec};
use cdp_shared::region::RegionRule;
use cdp_shared::runtime::ProcessSettings;
use cdp_shared::schema::report::{Event, RunSummary};
use cdp_shared::schema::RunConfig;
use cdp_shared::wire::{BatchHeader, LogRecord, Phase, RegionSnapshot, RewardRound};
use plotters::coord::Shift;
use plotters::prelude::*;

use cdp_runlog::read::scan;
use cdp_runlog::{Topic, RUN_METADATA};

const SIZE: (u32, u32) = (900, 800);

/// A chart with two f64 axes on a bitmap.
pub(crate) type Chart<'a, 'b> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>;

/// One evaluation episode: its skill and, per step, what the figures draw
/// of its state (`EnvConfig::drawn`: Nav2D x, y; HalfCheetah x-velocity).
struct Episode {
    z: u32,
    states: Vec<Vec<f32>>,
}

/// What the figures need, gathered in one pass over the log.
struct Data {
    env: EnvConfig,
    spec: EnvSpec,
    skills: usize,
    eval: BTreeMap<(u32, u32, u64), Episode>,
    /// (exploration env steps so far, return) of each finished exploration episode.
    explore: Vec<(u64, f64)>,
    open: HashMap<(u32, u32, u64), f64>,
    explore_steps: u64,
    rounds: Vec<RewardRound>,
    region: Option<RegionSnapshot>,
    assignment: Option<RegionSnapshot>,
    /// beta and its rule when no snapshot says (a report's configuration).
    preference: Option<(f64, RegionRule)>,
}

/// Make every figure the log allows into `out`; returns their paths.
pub fn plot(log: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    register_font()?;
    let data = if log.extension().is_some_and(|e| e == "json") { from_report(log)? } else { gather(log)? };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut made = Vec::new();
    let mut draw = |name: &str, f: &dyn Fn(&DrawingArea<BitMapBackend, Shift>) -> Result<bool>| -> Result<()> {
        let path = out.join(name);
        let drawn = {
            let root = BitMapBackend::new(&path, SIZE).into_drawing_area();
            root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
            let drawn = f(&root).with_context(|| format!("drawing {}", path.display()))?;
            if drawn {
                root.present().map_err(|e| anyhow!("writing {}: {e}", path.display()))?;
            }
            drawn
        };
        // The backend writes its (blank) bitmap when dropped: a figure without data leaves no file.
        if drawn {
            made.push(path);
        } else if path.exists() {
            std::fs::remove_file(&path).with_context(|| format!("removing the empty {}", path.display()))?;
        }
        Ok(())
    };
    draw("skills.png", &|a| skills(a, &data))?;
    draw("preferred_region.png", &|a| region(a, &data))?;
    draw("discriminator.png", &|a| assignment(a, &data))?;
    draw("exploration.png", &|a| exploration(a, &data))?;
    draw("reward_accuracy.png", &|a| accuracy(a, &data))?;
    Ok(made)
}

/// The font every figure's text is drawn in (deploy/setup.sh puts it in the assets).
pub(crate) fn register_font() -> Result<()> {
    static FONT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let path = cdp_shared::assets::file("plot-font.ttf")?;
        let bytes = std::fs::read(&path).map_err(|e| format!("reading {}: {e}", path.display()))?;
        plotters::style::register_font("sans-serif", FontStyle::Normal, Box::leak(bytes.into_boxed_slice()))
            .map_err(|_| format!("{} is not a font plotters can read", path.display()))
    })
    .clone()
    .map_err(|e| anyhow!("the figures' font: {e}"))
}

fn gather(log: &Path) -> Result<Data> {
    let mut config = None;
    let mut batches: Vec<Vec<u8>> = Vec::new();
    let mut rounds = Vec::new();
    let (mut region, mut assignment) = (None::<RegionSnapshot>, None::<RegionSnapshot>);
    let end = scan(log, |m| {
        match Topic::from_name(m.topic) {
            Some(Topic::Transitions) => batches.push(m.data.to_vec()),
            Some(Topic::RewardRound) => rounds.push(serde_json::from_slice(m.data).context("a /events/reward message")?),
            Some(Topic::Region) => {
                let snap: RegionSnapshot = serde_json::from_slice(m.data).context("a /events/region message")?;
                if !snap.skill.is_empty() {
                    assignment = Some(snap.clone());
                }
                if !snap.reward.is_empty() {
                    region = Some(snap);
                }
            }
            _ => {}
        }
        Ok(true)
    })?;
    if let Some(meta) = end.metadata.get(RUN_METADATA) {
        config = meta.get("config").cloned();
    }
    if let Some(w) = end.warning(log) {
        tracing::warn!("{w}");
    }
    let config = config.with_context(|| format!("{} has no run configuration (metadata {RUN_METADATA}): was it written by cdp record?", log.display()))?;
    let settings = ProcessSettings::from_toml(&config, &format!("the configuration recorded in {}", log.display()))?;
    let spec = settings.env.spec().context("the recorded env's shapes")?;
    let mut data = Data {
        env: settings.env,
        spec,
        skills: settings.skills,
        eval: BTreeMap::new(),
        explore: Vec::new(),
        open: HashMap::new(),
        explore_steps: 0,
        rounds,
        region,
        assignment,
        preference: None,
    };
    for b in &batches {
        data.take_batch(b)?;
    }
    Ok(data)
}

impl Data {
    fn take_batch(&mut self, bytes: &[u8]) -> Result<()> {
        let (h, payload) = BatchHeader::split_record(bytes).map_err(|e| anyhow!("a /transitions message: {e}"))?;
        let layout = h.layout();
        let phase = Phase::from_code(h.phase).map_err(|e| anyhow!("a /transitions message: {e}"))?;
        for i in 0..layout.count {
            let tr = layout.read(&payload, i).map_err(|e| anyhow!("batch {} of actor {}: {e}", h.seq, h.actor))?;
            let key = (h.actor, h.incarnation, tr.episode);
            match phase {
                Phase::Evaluation => self.eval.entry(key).or_insert(Episode { z: tr.z, states: Vec::new() }).states.push(self.env.drawn(tr.state)),
                Phase::Exploration => {
                    self.explore_steps += 1;
                    *self.open.entry(key).or_default() += f64::from(tr.reward);
                    if tr.t as usize + 1 == self.spec.episode_len {
                        let ret = self.open.remove(&key).unwrap_or_default();
                        self.explore.push((self.explore_steps, ret));
                    }
                }
                Phase::SkillLearning => {}
            }
        }
        Ok(())
    }
}

/// The figures' data from an evaluation report.
fn from_report(path: &Path) -> Result<Data> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let report: RunSummary = serde_json::from_str(&text).with_context(|| format!("{} is not an evaluation report (eval.json of cdp-learner)", path.display()))?;
    let config = report.config.as_deref().with_context(|| format!("{} has no `config` (the resolved configuration): a report of an older version", path.display()))?;
    let run = RunConfig::from_toml(config, &format!("the configuration in {}", path.display()))?;
    let settings = run.process_settings();
    let spec = settings.env.spec().context("the report's env's shapes")?;
    let mut eval = BTreeMap::new();
    for (i, s) in report.eval.per_skill.iter().enumerate() {
        let Some(states) = &s.path else { continue };
        eval.insert((0, 0, i as u64), Episode { z: s.skill as u32, states: states.clone() });
    }
    let explore = report.returns.exploration.clone();
    let mut rounds = Vec::new();
    let mut asked_at = 0;
    for e in &report.events {
        match e {
            Event::QueriesAsked { at_step, .. } => asked_at = *at_step,
            e => rounds.extend(e.reward_round(asked_at)),
        }
    }
    Ok(Data {
        explore_steps: explore.last().map_or(0, |p| p.0),
        env: settings.env,
        spec,
        skills: settings.skills,
        eval,
        explore,
        open: HashMap::new(),
        rounds,
        region: None,
        assignment: None,
        preference: Some((run.preference.beta, run.preference.region)),
    })
}

fn colour(z: u32) -> RGBColor {
    let c = Palette99::pick(z as usize).to_rgba();
    RGBColor(c.0, c.1, c.2)
}

pub(crate) fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("{e}")
}

/// The room's chart, with the true preferred region shaded (Nav2D).
fn room<'a, 'b>(area: &'a DrawingArea<BitMapBackend<'b>, Shift>, title: &str, data: &Data, beta: f64, rule: RegionRule) -> Result<Chart<'a, 'b>> {
    let r = cdp_shared::env::nav2d::ROOM;
    let mut chart = chart(area, title, -r..r, -r..r, ("x", "y"), false)?;
    if let EnvConfig::Nav2d(c) = &data.env {
        let region = c.task().region(beta, rule);
        let n = 60;
        let step = 2.0 * r / n as f64;
        let cells = (0..n * n).filter_map(|k| {
            let (x, y) = (-r + (k % n) as f64 * step, -r + (k / n) as f64 * step);
            region.contains(x + step / 2.0, y + step / 2.0).then(|| Rectangle::new([(x, y), (x + step, y + step)], RGBColor(222, 240, 222).filled()))
        });
        chart.draw_series(cells).map_err(err)?.label(format!("true preferred region (beta {beta}, {})", rule_name(rule))).legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], RGBColor(200, 230, 200).filled()));
    }
    Ok(chart)
}

/// A titled chart over `x` by `y` with labelled axes.
pub(crate) fn chart<'a, 'b>(area: &'a DrawingArea<BitMapBackend<'b>, Shift>, title: &str, x: std::ops::Range<f64>, y: std::ops::Range<f64>, desc: (&str, &str), grid: bool) -> Result<Chart<'a, 'b>> {
    chart_named(area, title, x, y, desc, grid, None)
}

/// The same, with the x axis labelled by `names` at 0, 1, 2, ... (categories) when given.
pub(crate) fn chart_named<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    title: &str,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
    desc: (&str, &str),
    grid: bool,
    names: Option<&[String]>,
) -> Result<Chart<'a, 'b>> {
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .margin_right(35)
        .x_label_area_size(45)
        .y_label_area_size(65)
        .build_cartesian_2d(x, y)
        .map_err(err)?;
    let mut mesh = chart.configure_mesh();
    // Category names shrink (to 9 pt at least) where the longest would run into its neighbour.
    let name_size = names.map_or(15.0, |n| {
        let longest = n.iter().map(|s| s.chars().count()).max().unwrap_or(1).max(1) as f64;
        let spacing = f64::from(area.dim_in_pixel().0.saturating_sub(130)) / n.len().max(1) as f64;
        (spacing / (0.58 * longest)).clamp(9.0, 15.0)
    });
    mesh.x_desc(desc.0).y_desc(desc.1).label_style(("sans-serif", 15)).x_label_style(("sans-serif", name_size)).axis_desc_style(("sans-serif", 16));
    let name_of = |v: &f64| names.and_then(|n| (v.fract().abs() < 1e-9 && *v >= 0.0).then(|| n.get(*v as usize)).flatten()).cloned().unwrap_or_default();
    if let Some(n) = names {
        mesh.x_labels(n.len() + 1).x_label_formatter(&name_of);
    }
    if !grid {
        mesh.disable_mesh();
    }
    mesh.draw().map_err(err)?;
    Ok(chart)
}

/// Where a legend of `entries` lines hides no data: the first corner (upper
/// right, upper left, lower right, lower left) whose box (about `entries`
/// lines tall on a plot area `plot_px` pixels high, 45% of its width wide)
/// holds none of `points` over the axes `x` by `y`. Where every corner holds
/// some, `y` is raised until the upper right one is clear.
pub(crate) fn place_legend(points: &[(f64, f64)], x: &std::ops::Range<f64>, y: &mut std::ops::Range<f64>, entries: usize, plot_px: f64) -> SeriesLabelPosition {
    // About 20 px a line, plus the box's border and offset and a marker's radius.
    let f = ((entries as f64 * 20.0 + 32.0) / plot_px).min(0.8);
    let (w, h) = (x.end - x.start, y.end - y.start);
    let inside = |right: bool, upper: bool, p: &(f64, f64)| {
        let in_x = if right { p.0 >= x.end - 0.45 * w } else { p.0 <= x.start + 0.45 * w };
        let in_y = if upper { p.1 >= y.end - f * h } else { p.1 <= y.start + f * h };
        in_x && in_y
    };
    let corners = [(true, true, SeriesLabelPosition::UpperRight), (false, true, SeriesLabelPosition::UpperLeft), (true, false, SeriesLabelPosition::LowerRight), (false, false, SeriesLabelPosition::LowerLeft)];
    if let Some((_, _, corner)) = corners.into_iter().find(|(right, upper, _)| !points.iter().any(|p| inside(*right, *upper, p))) {
        return corner;
    }
    // The box's bottom, at end - f * (end - start), clears the highest point, with a margin.
    let top = points.iter().map(|p| p.1).fold(y.start, f64::max);
    y.end = y.start + (top - y.start) / (1.0 - f) + 0.03 * h;
    SeriesLabelPosition::UpperRight
}

/// The series' legend box at `pos`.
pub(crate) fn legend<'b: 'a, 'a>(chart: &mut Chart<'a, 'b>, pos: SeriesLabelPosition) -> Result<()> {
    chart.configure_series_labels().label_font(("sans-serif", 15)).background_style(WHITE.mix(0.85)).border_style(BLACK).position(pos).draw().map_err(err)
}

fn rule_name(rule: RegionRule) -> &'static str {
    match rule {
        RegionRule::Quantile => "quantile",
        RegionRule::MinMax => "min-max",
    }
}

/// beta and the rule that reads it, from the last region snapshot.
fn beta_of(data: &Data) -> (f64, RegionRule) {
    data.region.as_ref().or(data.assignment.as_ref()).map(|s| (s.beta, s.region)).or(data.preference).unwrap_or((0.75, RegionRule::default()))
}

fn skills(area: &DrawingArea<BitMapBackend, Shift>, data: &Data) -> Result<bool> {
    if data.eval.is_empty() {
        return Ok(false);
    }
    match &data.env {
        EnvConfig::Nav2d(_) => {
            let (beta, rule) = beta_of(data);
            let mut chart = room(area, &format!("{} skills: evaluation trajectories", data.skills), data, beta, rule)?;
            let mut labelled = std::collections::HashSet::new();
            for ep in data.eval.values() {
                let pts: Vec<(f64, f64)> = ep.states.iter().map(|s| (f64::from(s[0]), f64::from(s[1]))).collect();
                let c = colour(ep.z);
                // Segment by segment: plotters joins a thick polyline with mitres,
                // which spike far out where a skill that has arrived steps back and forth.
                let series = chart.draw_series(pts.windows(2).map(|w| PathElement::new(w.to_vec(), c.stroke_width(2)))).map_err(err)?;
                if labelled.insert(ep.z) {
                    series.label(format!("skill {}", ep.z)).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], c.stroke_width(3)));
                }
                if let Some(&last) = pts.last() {
                    chart.draw_series(std::iter::once(Circle::new(last, 5, c.filled()))).map_err(err)?;
                }
            }
            legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
        }
        EnvConfig::HalfCheetah(_) => {
            // Mean x-velocity of each skill's evaluation episodes at every step.
            let mut per: BTreeMap<u32, Vec<(f64, usize)>> = BTreeMap::new();
            for ep in data.eval.values() {
                let v = per.entry(ep.z).or_default();
                for (t, s) in ep.states.iter().enumerate() {
                    if v.len() <= t {
                        v.push((0.0, 0));
                    }
                    v[t].0 += f64::from(s[0]);
                    v[t].1 += 1;
                }
            }
            let lines: Vec<(u32, Vec<(f64, f64)>)> = per.into_iter().map(|(z, v)| (z, v.iter().enumerate().map(|(t, (sum, n))| (t as f64, sum / *n as f64)).collect())).collect();
            let (lo, hi) = lines.iter().flat_map(|(_, l)| l.iter().map(|p| p.1)).fold((0.0f64, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
            let len = lines.iter().map(|(_, l)| l.len()).max().unwrap_or(1) as f64;
            let title = format!("{} skills: x-velocity during evaluation", data.skills);
            let mut chart = chart(area, &title, 0.0..len, (lo - 0.2)..(hi + 0.2), ("step", "mean x-velocity (m/s)"), true)?;
            chart.draw_series(LineSeries::new([(0.0, 0.0), (len, 0.0)], BLACK.stroke_width(1))).map_err(err)?;
            for (z, l) in lines {
                let c = colour(z);
                chart.draw_series(LineSeries::new(l, c.stroke_width(2))).map_err(err)?.label(format!("skill {z}")).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], c.stroke_width(3)));
            }
            legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        }
    }
    Ok(true)
}

/// The 2-D view of a snapshot's observations: Nav2D (x, y); HalfCheetah
/// (x-velocity, r_hat).
fn points(snap: &RegionSnapshot, data: &Data) -> Result<Vec<(f64, f64)>> {
    let d = snap.obs_dim as usize;
    if d == 0 || snap.obs.len() % d != 0 {
        bail!("a region snapshot of {} numbers is not whole observations of {d}", snap.obs.len());
    }
    Ok(match &data.env {
        EnvConfig::Nav2d(_) => snap.obs.chunks(d).map(|o| (f64::from(o[0]), f64::from(o[1]))).collect(),
        EnvConfig::HalfCheetah(_) => {
            let vx = data.spec.prior_index.unwrap_or(0);
            snap.obs.chunks(d).zip(snap.reward.iter().chain(std::iter::repeat(&0.0))).map(|(o, r)| (f64::from(o[vx]), f64::from(*r))).collect()
        }
    })
}

/// Axes for a HalfCheetah snapshot: x-velocity against normalised r_hat.
fn velocity_chart<'a, 'b>(area: &'a DrawingArea<BitMapBackend<'b>, Shift>, title: &str, pts: &[(f64, f64)], y_desc: &str, y: std::ops::Range<f64>) -> Result<Chart<'a, 'b>> {
    let (lo, hi) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
    let (lo, hi) = if lo.is_finite() { (lo - 0.1, hi + 0.1) } else { (-1.0, 1.0) };
    chart(area, title, lo..hi, y, ("root x-velocity (m/s)", y_desc), true)
}

fn region(area: &DrawingArea<BitMapBackend, Shift>, data: &Data) -> Result<bool> {
    let Some(snap) = &data.region else { return Ok(false) };
    let pts = points(snap, data)?;
    let title = format!("estimated preferred region S_hat at step {} (norm r_hat > {}, {})", snap.at_step, snap.beta, rule_name(snap.region));
    let inside = |r: f32| f64::from(r) > snap.beta;
    let style = |r: f32| if inside(r) { RGBColor(200, 40, 40).filled() } else { RGBColor(170, 170, 170).filled() };
    let mut chart = match data.env {
        EnvConfig::Nav2d(_) => room(area, &title, data, snap.beta, snap.region)?,
        EnvConfig::HalfCheetah(_) => velocity_chart(area, &title, &pts, &format!("r_hat, normalised ({})", rule_name(snap.region)), -0.05..1.05)?,
    };
    let dots = pts.iter().zip(&snap.reward).map(|(&p, &r)| Circle::new(p, if inside(r) { 3 } else { 2 }, style(r)));
    chart.draw_series(dots).map_err(err)?;
    chart.draw_series(std::iter::once(Circle::new((f64::NAN, f64::NAN), 4, RGBColor(200, 40, 40).filled()))).map_err(err)?.label("buffer state in S_hat").legend(|(x, y)| Circle::new((x + 5, y), 4, RGBColor(200, 40, 40).filled()));
    chart.draw_series(std::iter::once(Circle::new((f64::NAN, f64::NAN), 4, RGBColor(170, 170, 170).filled()))).map_err(err)?.label("buffer state outside").legend(|(x, y)| Circle::new((x + 5, y), 4, RGBColor(170, 170, 170).filled()));
    legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
    Ok(true)
}

fn assignment(area: &DrawingArea<BitMapBackend, Shift>, data: &Data) -> Result<bool> {
    let Some(snap) = &data.assignment else { return Ok(false) };
    let pts: Vec<(f64, f64)> = match data.env {
        // One row per skill: where its states lie in x-velocity.
        EnvConfig::HalfCheetah(_) => points(snap, data)?.into_iter().zip(&snap.skill).map(|(p, &z)| (p.0, f64::from(z))).collect(),
        EnvConfig::Nav2d(_) => points(snap, data)?,
    };
    let title = format!("skills the discriminator assigns to buffer states (step {})", snap.at_step);
    let mut chart = match data.env {
        EnvConfig::Nav2d(_) => room(area, &title, data, snap.beta, snap.region)?,
        EnvConfig::HalfCheetah(_) => velocity_chart(area, &title, &pts, "skill", -0.5..(data.skills as f64 - 0.5))?,
    };
    chart.draw_series(pts.iter().zip(&snap.skill).map(|(&p, &z)| Circle::new(p, 2, colour(z).mix(0.6).filled()))).map_err(err)?;
    let mut sums: BTreeMap<u32, (f64, f64, usize)> = BTreeMap::new();
    for (&(x, y), &z) in pts.iter().zip(&snap.skill) {
        let e = sums.entry(z).or_default();
        (e.0, e.1, e.2) = (e.0 + x, e.1 + y, e.2 + 1);
    }
    for (z, (x, y, n)) in sums {
        let c = (x / n as f64, y / n as f64);
        let col = colour(z);
        chart
            .draw_series([EmptyElement::at(c) + Circle::new((0, 0), 9, col.filled()) + Circle::new((0, 0), 9, BLACK.stroke_width(2)) + Text::new(format!("{z}"), (12, -8), ("sans-serif", 18))])
            .map_err(err)?
            .label(format!("skill {z}: {n} states"))
            .legend(move |(x, y)| Circle::new((x + 5, y), 5, col.filled()));
    }
    legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
    Ok(true)
}

fn exploration(area: &DrawingArea<BitMapBackend, Shift>, data: &Data) -> Result<bool> {
    if data.explore.is_empty() {
        return Ok(false);
    }
    let (lo, hi) = data.explore.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.1), hi.max(p.1)));
    let pad = ((hi - lo) * 0.05).max(1e-3);
    let steps = data.explore_steps.max(1) as f64;
    let mut chart = chart(area, "exploration: oracle return of each episode", 0.0..steps, (lo - pad)..(hi + pad), ("exploration env steps", "true return"), true)?;
    chart.draw_series(data.explore.iter().map(|&(s, r)| Circle::new((s as f64, r), 2, RGBColor(120, 120, 200).filled()))).map_err(err)?.label("episode").legend(|(x, y)| Circle::new((x + 5, y), 3, RGBColor(120, 120, 200).filled()));
    let w = 20.min(data.explore.len());
    let mean: Vec<(f64, f64)> = (w - 1..data.explore.len()).map(|i| (data.explore[i].0 as f64, data.explore[i + 1 - w..=i].iter().map(|p| p.1).sum::<f64>() / w as f64)).collect();
    chart.draw_series(LineSeries::new(mean, RED.stroke_width(3))).map_err(err)?.label(format!("mean of the last {w}")).legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED.stroke_width(3)));
    legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    Ok(true)
}

fn accuracy(area: &DrawingArea<BitMapBackend, Shift>, data: &Data) -> Result<bool> {
    if data.rounds.is_empty() {
        return Ok(false);
    }
    let most = data.rounds.iter().map(|r| r.labels_used).max().unwrap_or(1).max(1) as f64;
    let mut chart = chart(area, "reward model against labels used", 0.0..most * 1.05, 0.0..1.05, ("labels used", "accuracy"), true)?;
    let series = [
        ("on the labels so far (train)", BLUE, data.rounds.iter().map(|r| (r.labels_used as f64, r.accuracy)).collect::<Vec<_>>()),
        ("against the true reward (random segment pairs)", RED, data.rounds.iter().filter_map(|r| Some((r.labels_used as f64, r.true_accuracy?))).collect()),
    ];
    for (name, colour, pts) in series.into_iter().filter(|s| !s.2.is_empty()) {
        chart.draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2))).map_err(err)?;
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 5, colour.filled()))).map_err(err)?.label(name).legend(move |(x, y)| Circle::new((x + 5, y), 5, colour.filled()));
    }
    legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_legend_goes_where_it_hides_no_point_or_makes_room_above_them() {
        let x = 0.0..10.0;
        // Points near the top right and the top left: the lower right is clear.
        let mut y = 0.0..1.0;
        assert!(matches!(place_legend(&[(9.5, 0.95), (0.5, 0.9), (0.5, 0.05)], &x, &mut y, 2, 300.0), SeriesLabelPosition::LowerRight));
        assert_eq!(y, 0.0..1.0, "the axis changed though a corner was clear");
        // A point in every corner: the axis is raised until the upper right box is clear.
        let points = [(9.5, 0.95), (0.5, 0.95), (9.5, 0.05), (0.5, 0.05)];
        let mut y = 0.0..1.0;
        assert!(matches!(place_legend(&points, &x, &mut y, 6, 300.0), SeriesLabelPosition::UpperRight));
        let box_bottom = y.end - (6.0 * 20.0 + 32.0) / 300.0 * (y.end - y.start);
        assert!(box_bottom > 0.95, "the box reaches down to {box_bottom}, over the highest point");
    }
}
