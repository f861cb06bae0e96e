//! The evaluation as text: one run's table, and the comparison of many
//! runs that `cdp-learner report` prints.

use super::{CheetahMetrics, EvalReport, Nav2dMetrics, RunSummary, DISTINCT, DISTINCT_SPEED, STANDING};

/// The report as a human-readable table.
pub fn table(r: &EvalReport) -> String {
    let mut s = format!(
        "evaluation: {} on {}, {} skills x {} episodes, after {} skill-learning steps{}\n",
        r.method,
        r.env,
        r.skills,
        r.episodes_per_skill,
        r.skill_steps,
        if r.skill_steps == 0 { " (untrained skill policy: exploration-only run)" } else { "" }
    );
    s += &format!("{:>5} {:>22} {:>22} {:>12} {:>10} {:>10}\n", "skill", "final centroid", "discriminator centre", "discrim acc", "in region", "mean v_x");
    let first_two = |v: &[f64]| v.iter().take(2).map(|v| format!("{v:+.3}")).collect::<Vec<_>>().join(", ");
    for k in &r.per_skill {
        let target = k.target.as_deref().map_or("-".to_string(), first_two);
        s += &format!(
            "{:>5} {:>22} {:>22} {:>12.3} {:>10} {:>10}\n",
            k.skill,
            first_two(&k.final_centroid),
            target,
            k.discrim_acc,
            opt(k.in_region),
            opt(k.mean_x_velocity)
        );
    }
    s += &format!("discrim_acc {:.3} (final states), {:.3} (all steps); exploration oracle return {:.3}\n", r.discrim_acc, r.discrim_acc_all_steps, r.explore_oracle_return);
    if let Some(ret) = r.eval_return {
        s += &format!("evaluation return (the env's reward, mean over every episode) {ret:.3}\n");
    }
    if let Some(n) = &r.nav2d {
        s += &nav2d_lines(r, n);
    }
    if let Some(c) = &r.half_cheetah {
        s += &cheetah_line(r, c);
    }
    if let Some(q) = &r.skill_reward {
        s += &format!(
            "skill reward log q(s|z) over {} visited states, {} units: reconstruction {:.3} per unit; sd across skills {:.3}, across states {:.3}; {:.3} of its variation is the same for every skill\n",
            q.states, q.units, q.recon_per_unit, q.spread_across_skills, q.spread_across_states, q.z_independent_share
        );
    }
    s
}

/// Optional figures as the table writes them: 3 decimals, `-` when absent.
fn opt(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.3}"))
}

/// The Nav2D lines of the table: the region, the null baselines, coverage, spread, the region estimate.
fn nav2d_lines(r: &EvalReport, n: &Nav2dMetrics) -> String {
    let mut s = String::new();
    let inside = r.per_skill.iter().filter(|k| k.in_region == Some(1.0)).count();
    let start = match n.start_in_region {
        Some(true) => "the start lies INSIDE it, so standing still also scores 1",
        Some(false) => "the start lies outside it",
        None => "start not recorded",
    };
    s += &format!(
        "in_region {:.3}: {inside} of {} skills end in the true region on every episode; the region covers {:.3} of the room, {start}\n",
        n.in_region, r.skills, n.true_region_fraction
    );
    s += &format!(
        "null baselines' in_region: standing still {}, uniform-random actions {}\n",
        opt(n.null_still_in_region),
        opt(n.null_random_in_region)
    );
    s += &format!(
        "coverage of the region {} (K points spread greedily: {}; standing still {}, random {}); distinct skills inside it {}\n",
        opt(n.coverage),
        opt(n.coverage_ideal),
        opt(n.null_still_coverage),
        opt(n.null_random_coverage),
        n.distinct_in_region.map_or("-".to_string(), |v| v.to_string())
    );
    s += &format!(
        "skill_spread {:.3}; distinct skills (> {DISTINCT} apart) {}; mean distance from the start {}; mean distance moved {}\n",
        n.skill_spread,
        n.distinct_skills,
        opt(n.mean_distance_from_start),
        opt(n.mean_distance_moved)
    );
    s += &format!(
        "region precision {} recall {} F1 {}; r_hat's rank correlation with the true reward over the room {}\n",
        opt(n.region_precision),
        opt(n.region_recall),
        opt(n.region_f1),
        opt(n.reward_rank_correlation)
    );
    s
}

/// The HalfCheetah line of the table: speeds and directions.
fn cheetah_line(r: &EvalReport, c: &CheetahMetrics) -> String {
    let mut s = String::new();
    let opt_n = |v: Option<usize>| v.map_or("-".to_string(), |v| v.to_string());
    s += &format!(
        "velocity_var {:.3}; of {} skills: {} backwards, {} forwards (|v_x| > {STANDING} m/s), {} in the task's direction; distinct speeds (> {DISTINCT_SPEED} m/s apart) {}; mean distance covered {} m\n",
        c.velocity_var,
        r.skills,
        c.skills_backwards,
        opt_n(c.skills_forwards),
        opt_n(c.skills_preferred_direction),
        opt_n(c.distinct_speeds),
        c.mean_distance_covered.map_or("-".to_string(), |d| format!("{d:.1}"))
    );
    s
}

/// One line per run, then the exploration return of each method on each env
/// averaged over its runs: what `cdp-learner report` prints.
pub fn comparison(runs: &[(String, RunSummary)]) -> String {
    let opt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    let mut s = format!(
        "{:<28} {:>9} {:>13} {:>8} {:>9} {:>8} {:>13} {:>9} {:>9} {:>9} {:>9} {:>10} {:>9}\n",
        "run", "method", "env", "seed?", "in_region", "start in", "still/random", "coverage", "discrim", "distinct", "F1", "direction", "explore R"
    );
    for (name, r) in runs {
        let e = &r.eval;
        let seed = name.rsplit_once("_s").and_then(|(_, s)| s.parse::<u64>().ok()).map_or("-".into(), |s| s.to_string());
        s += &format!(
            "{:<28} {:>9} {:>13} {:>8} {:>9} {:>8} {:>13} {:>9} {:>9.3} {:>9} {:>9} {:>10} {:>9.2}\n",
            name,
            e.method,
            e.env,
            seed,
            opt(e.nav2d.as_ref().map(|n| n.in_region)),
            e.nav2d.as_ref().and_then(|n| n.start_in_region).map_or("-", |i| if i { "YES" } else { "no" }),
            e.nav2d.as_ref().and_then(|n| Some(format!("{:.2}/{:.2}", n.null_still_in_region?, n.null_random_in_region?))).unwrap_or_else(|| "-".into()),
            e.nav2d.as_ref().and_then(|n| Some(format!("{:.2}/{:.2}", n.coverage?, n.coverage_ideal?))).unwrap_or_else(|| "-".into()),
            e.discrim_acc,
            e.nav2d.as_ref().map(|n| n.distinct_skills).or(e.half_cheetah.as_ref().and_then(|c| c.distinct_speeds)).map_or("-".into(), |d| d.to_string()),
            opt(e.nav2d.as_ref().and_then(|n| n.region_f1)),
            e.half_cheetah.as_ref().map_or("-".into(), |c| format!("{}/{}", c.skills_preferred_direction.unwrap_or(c.skills_backwards), e.skills)),
            e.explore_oracle_return,
        );
    }
    // Returns of different envs are on different scales: one mean per (env, method).
    let mut groups: Vec<(&str, &str)> = runs.iter().map(|(_, r)| (r.eval.env.as_str(), r.eval.method.as_str())).collect();
    groups.sort();
    groups.dedup();
    s += "mean exploration oracle return by env and method:";
    for (env, m) in groups {
        let v: Vec<f64> =
            runs.iter().filter(|(_, r)| r.eval.env == env && r.eval.method == m).map(|(_, r)| r.eval.explore_oracle_return).collect();
        s += &format!("  {env} {m} {:.2} (n={})", v.iter().sum::<f64>() / v.len() as f64, v.len());
    }
    s + "\n"
}
