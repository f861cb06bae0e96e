//! `cdp-learner rescore`: a finished Nav2D run's skills scored against
//! another task's true region, from its report alone.
//!
//! A method that learns no preference (`edl`, `smm`) trains the same skills
//! whatever the goal, reward shape or beta, so one run of it is the baseline
//! of every case of a study: its episodes' starts and final states (kept in
//! every Nav2D report) are scored against each case's region. Only the task
//! fields may change (`env.goal`, `env.reward`, `env.sigma`,
//! `preference.beta`, `preference.region`); the figures that depend on the
//! old task's reward (returns, region precision against S_hat) are dropped.

use anyhow::{bail, ensure, Context, Result};
use cdp_shared::env::EnvConfig;

use super::nav2d::{random_policy_finals, score, Nav2dEpisodes};
use super::{eval_seed, RunSummary};
use cdp_shared::schema::{diff, RunConfig};

/// The fields a rescore may change: the task, not what the skills learned.
pub const TASK_FIELDS: [&str; 5] = ["env.goal", "env.reward", "env.sigma", "preference.beta", "preference.region"];

/// `summary` (read from `source`) scored under its configuration with `sets` applied.
pub fn rescore(summary: &RunSummary, source: &str, sets: &[String]) -> Result<RunSummary> {
    let text = summary.config.as_deref().with_context(|| format!("{source} records no configuration (a report of an older version): it cannot be rescored"))?;
    let old = RunConfig::from_toml(text, source)?;
    if old.method.uses_preferences() {
        bail!("{source} is a {:?} run, whose skills follow the preferences of its own task: only a run without preferences (edl, smm) may be scored against another task", old.method);
    }
    let EnvConfig::Nav2d(_) = &old.env else { bail!("{source} is not a Nav2D run: only Nav2D reports carry the episodes a rescore needs") };
    let new = old.with_overrides(sets)?;
    let changed = diff(&old, &new);
    for line in changed.lines() {
        let field = line.trim().split(':').next().unwrap_or(line).trim();
        ensure!(TASK_FIELDS.contains(&field), "rescore may change only the task ({}), not '{line}'", TASK_FIELDS.join(", "));
    }
    let EnvConfig::Nav2d(new_nav) = &new.env else { unreachable!("the env's name is not a task field") };
    let (k, e) = (summary.eval.skills, summary.eval.episodes_per_skill);
    ensure!(summary.eval.per_skill.len() == k, "{source}: {} skills recorded, not {k}", summary.eval.per_skill.len());
    let mut starts = Vec::with_capacity(k * e);
    let mut finals = Vec::with_capacity(k * e);
    for s in &summary.eval.per_skill {
        let (Some(a), Some(b)) = (&s.starts, &s.finals) else { bail!("{source}: skill {} has no recorded episodes (a report of an older version)", s.skill) };
        ensure!(a.len() == e && b.len() == e, "{source}: skill {} records {} starts and {} final states, not {e}", s.skill, a.len(), b.len());
        starts.extend_from_slice(a);
        finals.extend_from_slice(b);
    }
    let episodes = Nav2dEpisodes { skills: k, episodes_per_skill: e, starts, finals };
    let region = new_nav.task().region(new.preference.beta, new.preference.region);
    let random = random_policy_finals(new_nav, eval_seed(&new))?;
    let (metrics, skills) = score(&episodes, &region, &random);
    let mut out = summary.clone();
    out.eval.nav2d = Some(metrics);
    out.eval.eval_return = None;
    out.eval.explore_oracle_return = f64::NAN;
    for (s, figures) in out.eval.per_skill.iter_mut().zip(&skills) {
        figures.put_into(s);
        s.mean_return = None;
    }
    out.config = Some(new.to_toml());
    out.rescored_from = Some(format!("{source} ({})", if changed.is_empty() { "no field changed".to_string() } else { changed.lines().collect::<Vec<_>>().join("; ") }));
    Ok(out)
}
