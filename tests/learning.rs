//! The learning core end to end, in-process, on the CI-sized Nav2D config:
//! CDP concentrates skills in the preferred region and EDL does not; the same
//! seed gives the same run; a resumed run equals the uninterrupted one.

use std::path::PathBuf;

use cdp_shared::schema::{Method, RunConfig};
use cdp_learner::inproc::{run, RunOptions};
use cdp_shared::schema::report::RunSummary;
use cdp_tests::tests_file;

fn ci_config() -> RunConfig {
    RunConfig::load(&tests_file("../configs/nav2d_ci.toml")).expect("configs/nav2d_ci.toml")
}

fn train(config: RunConfig, options: &RunOptions) -> Option<RunSummary> {
    run(config, options, |_, _| {}).expect("in-process run")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cdp-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// CDP against EDL on one task: CDP's skills end in the true preferred region
/// (read by the config's rule) and EDL's spread over the room. CDP's reward
/// model orders segments as the true reward does, and its report draws the
/// figures (`cdp plot eval.json`).
fn cdp_beats_edl(config: RunConfig, task: &str) {
    let dir = scratch(&format!("cdp-beats-edl-{}", task.len()));
    let summary = train(config.clone(), &RunOptions { out_dir: Some(dir.clone()), ..Default::default() }).unwrap();
    check_report_of(&summary, &dir, task);
    let mut edl_config = config;
    edl_config.method = Method::Edl;
    let edl_summary = train(edl_config, &RunOptions::default()).unwrap();
    check_rescore(&edl_summary, &summary, task);
    let cdp = summary.eval;
    let edl = edl_summary.eval;
    let (c, e) = (cdp.nav2d.as_ref().unwrap(), edl.nav2d.as_ref().unwrap());
    println!("{task}: cdp: in_region {:.3}, F1 {:?}, distinct {}; edl: in_region {:.3}; true region {:.3}", c.in_region, c.region_f1, c.distinct_skills, e.in_region, c.true_region_fraction);
    assert!(c.in_region >= 0.5, "{task}: CDP skills should end in the preferred region: {:.3}", c.in_region);
    assert!(c.in_region >= e.in_region + 0.3, "{task}: CDP {:.3} should clear EDL {:.3} by 0.3", c.in_region, e.in_region);
    assert!(c.region_f1.unwrap() >= 0.5, "{task}: S_hat should overlap the true region: {:?}", c.region_f1);
    assert!(c.distinct_skills >= 5, "{task}: skills should not collapse: {}", c.distinct_skills);
    assert!(cdp.explore_oracle_return > edl.explore_oracle_return, "{task}: guided exploration earns more oracle return");
    // The null baselines on the same region: the start lies outside it, so a
    // policy that never moves scores 0, and random actions rarely end there.
    assert_eq!(c.start_in_region, Some(false), "{task}: the test's region must leave the start out");
    let (still, random) = (c.null_still_in_region.unwrap(), c.null_random_in_region.unwrap());
    assert!(still == 0.0 && random < 0.2, "{task}: standing still {still}, random {random}");
    assert!(c.in_region >= random + 0.4, "{task}: CDP {:.3} should clear random actions {random:.3}", c.in_region);
    let (cov, ideal, still_cov) = (c.coverage.unwrap(), c.coverage_ideal.unwrap(), c.null_still_coverage.unwrap());
    assert!(cov > still_cov + 0.1 && cov <= 1.0 && ideal >= cov - 0.2, "{task}: coverage {cov:.3} (ideal {ideal:.3}, standing still {still_cov:.3})");
    assert!(c.mean_distance_moved.unwrap() > 0.3 && c.distinct_in_region.unwrap() >= 3, "{task}: {c:?}");
}

/// `cdp-learner rescore`: EDL's report scored against its own task gives its
/// own figures back; against another goal, the figures of that goal's region,
/// the skills unchanged. A CDP report, or a change beyond the task, is refused.
fn check_rescore(edl: &RunSummary, cdp: &RunSummary, task: &str) {
    use cdp_learner::eval::rescore;
    let same = rescore(edl, "edl", &[]).unwrap();
    assert_eq!(same.eval.nav2d, edl.eval.nav2d, "{task}: a rescore on the same task changes nothing");
    let moved = rescore(edl, "edl", &["env.goal=[-0.7, -0.7]".into(), "preference.region=\"min_max\"".into(), "preference.beta=0.6".into()]).unwrap();
    let (a, b) = (edl.eval.nav2d.as_ref().unwrap(), moved.eval.nav2d.as_ref().unwrap());
    assert_ne!(a.true_region_fraction, b.true_region_fraction, "{task}");
    assert_eq!((a.skill_spread, a.distinct_skills), (b.skill_spread, b.distinct_skills), "{task}: the skills stay as they were");
    assert!(moved.config.as_deref().unwrap().contains("-0.7") && moved.rescored_from.as_deref().unwrap().contains("env.goal"), "{task}");
    let by_hand = edl.eval.per_skill.iter().flat_map(|s| s.finals.clone().unwrap()).filter(|p| {
        let t = cdp_shared::env::Nav2dConfig { goal: [-0.7, -0.7], ..Default::default() }.task();
        t.region(0.6, cdp_shared::region::RegionRule::MinMax).contains(p[0], p[1])
    }).count() as f64 / (edl.eval.skills * edl.eval.episodes_per_skill) as f64;
    assert!((b.in_region - by_hand).abs() < 1e-12, "{task}: {} vs {by_hand}", b.in_region);
    let err = format!("{:#}", rescore(cdp, "cdp", &["preference.beta=0.5".into()]).unwrap_err());
    assert!(err.contains("preferences"), "{err}");
    let err = format!("{:#}", rescore(edl, "edl", &["seed=3".into()]).unwrap_err());
    assert!(err.contains("only the task") && err.contains("seed"), "{err}");
}

/// The reward model against the truth after its last fit, each skill's drawn
/// path, and the figures `cdp plot` makes of the report alone.
fn check_report_of(summary: &RunSummary, dir: &std::path::Path, task: &str) {
    let last = summary.events.iter().rev().find_map(|e| match e {
        cdp_shared::schema::report::Event::RewardFitted { true_accuracy, labels_used, .. } => Some((*true_accuracy, *labels_used)),
        _ => None,
    });
    let (accuracy, labels) = last.expect("a reward fit");
    println!("{task}: r_hat against the true reward after {labels} labels: {accuracy:?}");
    assert!(accuracy.unwrap() >= 0.8, "{task}: r_hat should order segments as the true reward does: {accuracy:?}");
    for s in &summary.eval.per_skill {
        let path = s.path.as_ref().unwrap();
        assert!(path.len() == 100 && path.iter().all(|p| p.len() == 2), "skill {}: {} steps", s.skill, path.len());
        // The path is the skill's first episode: it ends at its first final
        // state. The episodes start perturbed around the origin, each its own.
        let (end, finals, starts) = (path.last().unwrap(), s.finals.as_ref().unwrap(), s.starts.as_ref().unwrap());
        assert!((0..2).all(|j| (f64::from(end[j]) - finals[0][j]).abs() < 1e-3), "skill {}: its path ends at {end:?}, its first episode at {:?}", s.skill, finals[0]);
        assert_eq!((finals.len(), starts.len()), (summary.eval.episodes_per_skill, summary.eval.episodes_per_skill));
        assert!(starts.iter().all(|p| p[0].abs() <= 0.05 && p[1].abs() <= 0.05) && starts.windows(2).all(|w| w[0] != w[1]), "skill {}: starts {starts:?}", s.skill);
        let (moved, sd) = s.distance_moved.unwrap();
        assert!(moved >= 0.0 && sd >= 0.0, "skill {}: {moved} {sd}", s.skill);
    }
    let plots = dir.join("plots");
    let (ok, listed, stderr) = cdp_tests::run_bin("cdp", &["plot", dir.join("eval.json").to_str().unwrap(), "--out", plots.to_str().unwrap()]).unwrap();
    assert!(ok, "{stderr}");
    for f in ["skills.png", "exploration.png", "reward_accuracy.png"] {
        assert!(listed.contains(f), "{f} not drawn from the report: {listed}");
        let png = std::fs::read(plots.join(f)).unwrap();
        assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000, "{f}: {} bytes", png.len());
    }
    assert!(!listed.contains("preferred_region.png") && !plots.join("preferred_region.png").exists(), "a report holds no region snapshot: {listed}");
}

#[test]
fn cdp_concentrates_skills_in_the_preferred_region_and_edl_does_not() {
    cdp_beats_edl(ci_config(), "the CI config");
}

/// The same claim where no config ships: the gaussian reward around a goal
/// at the left, and another beta (the top 20% of the room: the start lies outside it).
#[test]
fn cdp_beats_edl_at_another_goal_reward_shape_and_beta() {
    let c = ci_config()
        .with_overrides(&["env.reward=\"gaussian\"".into(), "env.goal=[-0.6, 0.4]".into(), "preference.beta=0.8".into()])
        .unwrap();
    cdp_beats_edl(c, "gaussian at (-0.6, 0.4), beta 0.8");
}

/// A shorter schedule for the exactness tests.
fn short_config() -> RunConfig {
    let mut c = ci_config();
    c.schedule.explore_steps = 2400;
    c.schedule.skill_steps = 1600;
    c.schedule.checkpoint_every = 800;
    c.validate().unwrap();
    c
}

#[test]
fn the_same_seed_gives_the_same_run() {
    let a = train(short_config(), &RunOptions::default()).unwrap();
    let b = train(short_config(), &RunOptions::default()).unwrap();
    assert_eq!(serde_json::to_value(&a.eval).unwrap(), serde_json::to_value(&b.eval).unwrap());
    assert_eq!(a.progress, b.progress);
    let mut other = short_config();
    other.seed += 1;
    let c = train(other, &RunOptions::default()).unwrap();
    assert_ne!(serde_json::to_value(&a.eval).unwrap(), serde_json::to_value(&c.eval).unwrap());
}

#[test]
fn a_resumed_run_continues_exactly() {
    let whole_dir = scratch("whole");
    let whole = train(short_config(), &RunOptions { out_dir: Some(whole_dir.clone()), ..Default::default() }).unwrap();
    // eval.json carries the resolved configuration it ran with.
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(whole_dir.join("eval.json")).unwrap()).unwrap();
    let recorded = RunConfig::from_toml(report["config"].as_str().expect("eval.json has config"), "eval.json").unwrap();
    assert_eq!(recorded, short_config());
    // And the machine it ran on (matmul = "auto": bfloat16 inputs exactly where they take effect).
    let machine = &report["machine"];
    assert!(machine["cpu"].as_str().is_some_and(|c| !c.is_empty()) && machine["cores"].as_u64() >= Some(1) && machine["device"] == "Cpu", "{machine}");
    assert_eq!(machine["bf16_matmul"], cdp_learner::cpu::has_bf16_matmul(), "{machine}");
    let dir = scratch("resume");
    let stopped = train(short_config(), &RunOptions { out_dir: Some(dir.clone()), stop_after_checkpoint_at: Some(2000), ..Default::default() });
    assert!(stopped.is_none(), "the first leg stops at its checkpoint");
    let meta = std::fs::read_to_string(dir.join("checkpoint/meta.json")).unwrap();
    assert!(meta.contains("\"explore_steps\": 2400"), "checkpoint at the 2400-step boundary");
    let resumed = train(short_config(), &RunOptions { resume: Some(dir.join("checkpoint")), ..Default::default() }).unwrap();
    assert_eq!(serde_json::to_value(&whole.eval).unwrap(), serde_json::to_value(&resumed.eval).unwrap());
    assert_eq!(whole.progress, resumed.progress);
    assert_eq!(serde_json::to_value(&whole.events).unwrap(), serde_json::to_value(&resumed.events).unwrap(), "events survive the checkpoint");
    // It may go on on another number of threads: the same schedule, counts and
    // labels (its floats may round otherwise).
    let mut threads = short_config();
    threads.threads = if short_config().threads == 2 { 1 } else { 2 };
    let moved = train(threads.clone(), &RunOptions { resume: Some(dir.join("checkpoint")), ..Default::default() }).unwrap();
    assert_eq!((moved.progress.explore_steps, moved.progress.skill_steps, moved.progress.updates, moved.progress.labels_used), (whole.progress.explore_steps, whole.progress.skill_steps, whole.progress.updates, whole.progress.labels_used));
    // A checkpoint of another configuration is refused, naming the difference
    // (and not the thread count, which may differ).
    let mut other = threads.clone();
    other.preference.beta = 0.5;
    let err = run(other, &RunOptions { resume: Some(dir.join("checkpoint")), ..Default::default() }, |_, _| {}).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("preference.beta: 0.75 -> 0.5") && !msg.contains("  threads:"), "{msg}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&whole_dir);
}

/// A teacher that skips every query (negative Nav2D returns are all below its
/// threshold) leaves CDP without a reward model: the run stops and says why
/// instead of quietly running another method.
#[test]
fn cdp_without_usable_labels_fails_loudly() {
    let mut c = short_config();
    c.teacher.kind = cdp_shared::teacher::TeacherKind::Skip;
    c.schedule.checkpoint_every = 0;
    let err = run(c, &RunOptions::default(), |_, _| {}).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("without a reward model") && msg.contains("skip"), "{msg}");
}
