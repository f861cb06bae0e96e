use super::*;
use cdp_shared::env::{EnvConfig, Nav2dConfig, VecEnv};
use crate::replay::Transition;

/// Store episodes `ids` of a deterministic Nav2D walk (skill = id mod 4)
/// in the learner's current phase.
fn walk(l: &mut Learner, ids: std::ops::Range<u64>) {
    for e in ids {
        let mut s = [0.0f32, 0.0];
        for t in 0..100 {
            let a = [((e % 4) as f32 - 1.5) / 2.0, ((t % 7) as f32 - 3.0) / 3.0];
            let n = [(s[0] + 0.05 * a[0]).clamp(-1.0, 1.0), (s[1] + 0.05 * a[1]).clamp(-1.0, 1.0)];
            let tr = Transition { episode: e, t: t as u32, z: (e % 4) as u32, obs: &s, action: &a, next_obs: &n, state: &n, reward: -n[0] };
            l.observe(&[tr]).unwrap();
            s = n;
        }
    }
}

/// A small learner with 4 Nav2D episodes of walk stored and both r_hat and q
/// fitted; its exploration buffer holds `explore_steps + 100` steps.
fn fitted_learner_holding(method: cdp_shared::schema::Method, explore_steps: u64) -> Learner {
    fitted_learner_with(method, explore_steps, |_| {})
}

/// [`fitted_learner_holding`] with `tweak` applied to its configuration.
fn fitted_learner_with(method: cdp_shared::schema::Method, explore_steps: u64, tweak: impl FnOnce(&mut RunConfig)) -> Learner {
    let mut c = RunConfig::defaults(EnvConfig::Nav2d(Nav2dConfig::default()));
    c.method = method;
    c.schedule.explore_steps = explore_steps;
    c.schedule.random_steps = c.schedule.random_steps.min(explore_steps);
    c.schedule.reward_from = c.schedule.reward_from.min(explore_steps);
    c.reward_model.hidden = vec![16];
    c.reward_model.max_epochs = 5;
    c.discriminator.iterations = 20;
    c.preference.segment_len = 10;
    // The walk covers a corner of the room: normalise over its own states, so that S_hat is not empty.
    c.preference.reference = cdp_shared::region::RegionReference::Buffer;
    c.reward = cdp_shared::schema::RewardCoefficients { c_pref: 2.0, c_dens: 0.0, c_div: 3.0, normalise: false };
    tweak(&mut c);
    let env = cdp_shared::env::Nav2d::new(Nav2dConfig::default(), 1).unwrap();
    let mut l = Learner::new(c, env.spec().clone(), Device::Cpu).unwrap();
    walk(&mut l, 0..4);
    let seg = |x: f32| vec![x; 20];
    l.prefs.push(&seg(0.8), &seg(-0.8), 1.0);
    l.prefs.push(&seg(-0.5), &seg(0.4), 0.0);
    l.st.answered_unfitted = 2;
    l.fit_reward().unwrap();
    l.discover().unwrap();
    l
}

fn fitted_learner(method: cdp_shared::schema::Method) -> Learner {
    fitted_learner_holding(method, 50_000)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The cached r_hat and log q of every sampled row, and the eq. 12 reward
/// built from them, are bit for bit a fresh evaluation of the models of the
/// moment: through reward rounds, discovery rounds, and rows rewritten when
/// the buffer wraps. Skill learning's eq. 3 likewise.
#[test]
fn cached_terms_equal_a_fresh_evaluation_bit_for_bit() {
    let mut l = fitted_learner_holding(cdp_shared::schema::Method::Cdp, 500); // 6 episode slots
    for round in 0..3u64 {
        let (rhat_before, logq_before) = (l.rhat_rows.computed(), l.logq_rows.computed());
        for _ in 0..5 {
            let batch = l.replay.sample(&mut l.st.rng, 100, Device::Cpu).unwrap();
            let r: Vec<f32> = Vec::try_from(l.exploration_reward(&batch).unwrap()).unwrap();
            let (rhat, logq) = (l.fresh_rhat(&batch.rows).unwrap(), l.fresh_logq(&batch.rows, false).unwrap());
            assert_eq!(bits(&l.rhat_at(&batch.rows).unwrap()), bits(&rhat), "round {round}: a cached r_hat differs");
            let want = Tensor::zeros([100], (Kind::Float, Device::Cpu)) + Tensor::from_slice(&rhat) * 2.0 + Tensor::from_slice(&logq) * 3.0;
            assert_eq!(bits(&r), bits(&Vec::<f32>::try_from(want).unwrap()), "round {round}: eq. 12 from the caches differs");
        }
        // The round filled both caches for every row stored then; sampling computes
        // only rows written since (none in round 0, 200 after).
        let written = if round == 0 { 0 } else { 200 };
        assert!(l.rhat_rows.computed() - rhat_before <= written, "round {round}: r_hat computed again for rows already current");
        assert!(l.logq_rows.computed() - logq_before <= written, "round {round}: log q computed again for rows already current");
        // Both models change; then two new episodes overwrite the two oldest slots' rows.
        l.prefs.push(&[0.1; 20], &[0.9; 20], 1.0);
        l.st.answered_unfitted = 1;
        l.fit_reward().unwrap();
        l.discover().unwrap();
        walk(&mut l, 4 + 2 * round..6 + 2 * round);
    }
    // Skill learning: eq. 3 from the skill buffer's cache.
    l.set_phase(Phase::SkillLearning);
    walk(&mut l, 0..3);
    for _ in 0..3 {
        let batch = l.skill_replay.sample(&mut l.st.rng, 50, Device::Cpu).unwrap();
        let r: Vec<f32> = Vec::try_from(l.skill_reward(&batch).unwrap()).unwrap();
        assert_eq!(bits(&r), bits(&l.fresh_logq(&batch.rows, true).unwrap()), "eq. 3 from the cache differs");
    }
}

/// Every sampled row's reward is eq. 12 of that row's own s' and z, from the
/// models as they are when the batch is drawn, and follows them when they change.
#[test]
fn rewards_are_computed_per_row_from_the_current_models() {
    let mut l = fitted_learner(cdp_shared::schema::Method::Cdp);
    for round in 0..2 {
        let batch = l.replay.sample(&mut l.st.rng, 64, Device::Cpu).unwrap();
        let r: Vec<f32> = Vec::try_from(l.exploration_reward(&batch).unwrap()).unwrap();
        let zs: Vec<i64> = Vec::try_from(&batch.z).unwrap();
        for i in 0..64 {
            let s = batch.next_obs.narrow(0, i as i64, 1);
            let z = Tensor::from_slice(&[zs[i]]);
            let alone = 2.0 * l.reward_model.reward(&s).double_value(&[0]) + 3.0 * l.disc.log_q(&s, &z).double_value(&[0]);
            assert!((f64::from(r[i]) - alone).abs() < 1e-4 * alone.abs().max(1.0), "round {round}, row {i}: {} vs {alone}", r[i]);
        }
        // Change both models; the next batch must follow them.
        l.prefs.push(&[0.1; 20], &[0.9; 20], 1.0);
        l.st.answered_unfitted = 1;
        l.fit_reward().unwrap();
        l.discover().unwrap();
    }
}

/// With `reward.normalise`, each term is divided by its running std before its coefficient.
#[test]
fn normalised_terms_are_divided_by_their_running_std() {
    let mut l = fitted_learner(cdp_shared::schema::Method::Cdp);
    l.config.reward.normalise = true;
    for _ in 0..3 {
        let batch = l.replay.sample(&mut l.st.rng, 64, Device::Cpu).unwrap();
        let r: Vec<f32> = Vec::try_from(l.exploration_reward(&batch).unwrap()).unwrap();
        let (std_a, std_c) = (l.st.term_scales[1].std(), l.st.term_scales[2].std());
        assert!(std_a > 0.0 && std_c > 0.0 && l.st.term_scales[0] == RunningScale::default(), "c_dens = 0: no density scale");
        let a: Vec<f32> = Vec::try_from(l.reward_model.reward(&batch.next_obs)).unwrap();
        let c: Vec<f32> = Vec::try_from(l.disc.log_q(&batch.next_obs, &batch.z)).unwrap();
        for i in 0..64 {
            let want = 2.0 * f64::from(a[i]) / std_a + 3.0 * f64::from(c[i]) / std_c;
            assert!((f64::from(r[i]) - want).abs() < 1e-4 * want.abs().max(1.0), "row {i}: {} vs {want}", r[i]);
        }
    }
}

#[test]
fn methods_compose_the_terms_of_eq_12() {
    use cdp_shared::schema::Method;
    for (method, pref, div) in [(Method::Cdp, true, true), (Method::Edl, false, true), (Method::SmmPrior, true, true), (Method::Smm, false, true)] {
        let mut l = fitted_learner(method);
        // Every exploring method trains q: cdp on S_hat, the others on every visited state.
        let on = match l.events.last() {
            Some(Event::Discovered { on, .. }) => on.clone(),
            other => panic!("{method:?}: the last event is {other:?}, not a discovery"),
        };
        assert_eq!(on, if method == Method::Cdp { "preferred region" } else { "all states" }, "{method:?}");
        let batch = l.replay.sample(&mut l.st.rng, 32, Device::Cpu).unwrap();
        let r = l.exploration_reward(&batch).unwrap();
        let mut expect = Tensor::zeros([32], (Kind::Float, Device::Cpu));
        if pref {
            expect += l.reward_model.reward(&batch.next_obs) * 2.0;
        }
        if div {
            expect += l.disc.log_q(&batch.next_obs, &batch.z) * 3.0;
        }
        assert!(r.allclose(&expect, 1e-5, 1e-5, false), "{method:?}");
    }
    // Skill learning: r = log q(s'|z) alone, on the skill buffer.
    let mut l = fitted_learner(Method::Cdp);
    l.set_phase(Phase::SkillLearning);
    walk(&mut l, 0..2);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = l.skill_replay.sample(&mut rng, 16, Device::Cpu).unwrap();
    assert!(l.skill_reward(&batch).unwrap().allclose(&l.disc.log_q(&batch.next_obs, &batch.z), 1e-6, 1e-6, false));
}

/// A skill's reported target is where its eq. 3 reward peaks: in the
/// discriminator's input units, log q(target_z | z) = 0 (its maximum), and the
/// discriminator assigns each target to its own skill.
#[test]
fn skill_targets_are_where_each_skills_reward_peaks() {
    // EDL's q sees all four walks; trained long enough to tell them apart.
    let mut l = fitted_learner(cdp_shared::schema::Method::Edl);
    l.config.discriminator.iterations = 400;
    l.discover().unwrap();
    let targets = l.skill_targets().expect("the discriminator was trained");
    let k = l.config().skills as i64;
    assert_eq!(targets.size(), [k, 2]);
    let z = Tensor::arange(k, (Kind::Int64, Device::Cpu));
    let at_own = l.disc.log_q(&targets, &z);
    assert!(at_own.abs().max().double_value(&[]) < 1e-4, "log q at the targets: {at_own}");
    let assigned: Vec<i64> = Vec::try_from(l.classify(&targets)).unwrap();
    let distinct = (0..k).filter(|&i| (0..k).all(|j| j == i || !targets.get(i).allclose(&targets.get(j), 1e-4, 1e-4, false))).count() as i64;
    let own = assigned.iter().enumerate().filter(|&(i, &a)| a == i as i64).count() as i64;
    assert!(own >= distinct, "targets assigned {assigned:?}; {distinct} distinct targets");
    assert!(distinct >= 2, "the walk's four skills collapsed to one target: {targets}");
}

/// An exploration that ends with S_hat smaller than the skills goes on, a
/// discovery round at a time, and ends once S_hat holds enough (here: the
/// buffer's top quarter, about 100 of 400 states, then 350 of 1400, for 300
/// skills); past `max_explore_extension` the run fails, naming the region.
#[test]
fn exploration_goes_on_while_the_region_holds_fewer_states_than_skills() {
    let many_skills = |c: &mut RunConfig| {
        c.skills = 300;
        c.schedule.discovery_every = 600;
        c.schedule.max_explore_extension = 0.5;
    };
    let mut l = fitted_learner_with(cdp_shared::schema::Method::Cdp, 2000, many_skills);
    assert!(!l.st.disc_fitted);
    l.st.explore_steps = 2000;
    l.finish_exploration().unwrap();
    assert_eq!(l.phase(), Phase::Exploration);
    // The top quarter of the buffer: the states ranked above 300 of the 400.
    assert!(matches!(l.events.last(), Some(Event::ExplorationExtended { to_step: 2600, region_states: 95..=100, .. })), "{:?}", l.events.last());
    walk(&mut l, 4..14);
    l.st.explore_steps = 2600;
    l.finish_exploration().unwrap();
    assert!(l.st.disc_fitted);
    assert_eq!(l.phase(), Phase::SkillLearning);

    // Without new states: 600 + 400 more steps (half of 2000), then an error that says why.
    let mut l = fitted_learner_with(cdp_shared::schema::Method::Cdp, 2000, many_skills);
    for to_step in [2600, 3000] {
        l.st.explore_steps = to_step - if to_step == 2600 { 600 } else { 400 };
        l.finish_exploration().unwrap();
        assert!(matches!(l.events.last(), Some(Event::ExplorationExtended { to_step: t, .. }) if *t == to_step), "{:?}", l.events.last());
    }
    l.st.explore_steps = 3000;
    let e = l.finish_exploration().unwrap_err().to_string();
    assert!(e.contains(" of 400 explored states") && e.contains("300 skills") && e.contains("1000 of them beyond explore_steps"), "{e}");

    // max_explore_extension = 0: the error at once.
    let mut l = fitted_learner_with(cdp_shared::schema::Method::Cdp, 2000, |c| {
        many_skills(c);
        c.schedule.max_explore_extension = 0.0;
    });
    l.st.explore_steps = 2000;
    assert!(l.finish_exploration().unwrap_err().to_string().contains("0 of them beyond"));
}

#[test]
fn answers_count_against_the_budget_and_unknown_ids_are_refused() {
    let mut l = fitted_learner(cdp_shared::schema::Method::Cdp);
    l.ask_queries().unwrap();
    let qs = l.take_queries();
    assert_eq!(qs.len(), 128);
    assert!(l.take_queries().is_empty(), "each query is handed out once");
    let before = l.prefs.len();
    l.answer(qs[0].id, Answer::Skip).unwrap();
    l.answer(qs[1].id, Answer::Equal).unwrap();
    assert_eq!((l.st.queries.labels_used(), l.prefs.len()), (2, before + 1));
    assert_eq!(l.prefs.y0.last(), Some(&0.5));
    let err = l.answer(qs[0].id, Answer::Left).unwrap_err().to_string();
    assert!(err.contains("answered (or expired) already"), "{err}");
    // Segments stay inside one episode and carry their true rewards.
    let q = &qs[2];
    assert_eq!((q.left.obs.len(), q.left.true_rewards.len()), (20, 10));
    assert_eq!(q.left.true_rewards[0], -q.left.obs[0]);
}

#[test]
fn unanswered_queries_expire_and_free_their_budget() {
    let mut l = fitted_learner(cdp_shared::schema::Method::Cdp);
    l.config.preference.expire_after = 100;
    l.st.queries.set_terms(l.config.preference.budget, 100);
    l.ask_queries().unwrap();
    let asked_at = l.st.explore_steps;
    let qs = l.take_queries();
    l.answer(qs[0].id, Answer::Left).unwrap();
    l.st.explore_steps = asked_at + 99;
    l.expire_queries();
    assert_eq!(l.pending_queries(), 127, "expired a step early");
    l.st.explore_steps = asked_at + 100;
    l.expire_queries();
    assert_eq!((l.pending_queries(), l.st.queries.labels_used()), (0, 1));
    let Some(Event::QueriesExpired { ids, at_step }) = l.events.last() else { panic!("no expiry event: {:?}", l.events.last()) };
    assert_eq!((ids.len(), ids[0], *at_step), (127, qs[1].id, asked_at + 100));
    assert!(l.answer(qs[1].id, Answer::Right).is_err(), "an expired query took an answer");
}

/// A learner that died after a checkpoint comes back with every label
/// and every waiting query from the journal, and asks no id twice.
#[test]
fn the_journal_brings_back_answers_and_waiting_queries() {
    use crate::journal::Entry;
    let mut l = fitted_learner(cdp_shared::schema::Method::Cdp);
    let dir = std::env::temp_dir().join(format!("cdp-journal-learner-{}", std::process::id()));
    l.st.next_reward_round = 40; // the round at step 40 is the one after the checkpoint
    l.save(&dir, serde_json::Value::Null).unwrap();
    let (labels, prefs, rounds) = (l.st.queries.labels_used(), l.prefs.len(), l.st.reward_rounds);
    // After the checkpoint: a round asked at step 40, three answers (one a skip), one expiry.
    l.st.explore_steps = 40;
    l.ask_queries().unwrap();
    let qs = l.take_queries();
    let mut journal: Vec<Entry> = qs.iter().cloned().map(Entry::Asked).collect();
    journal.extend([
        Entry::Answered { query: qs[0].id, answer: Answer::Left },
        Entry::Answered { query: qs[1].id, answer: Answer::Skip },
        Entry::Answered { query: qs[2].id, answer: Answer::Right },
        Entry::Expired { query: qs[3].id },
        Entry::Answered { query: qs[0].id, answer: Answer::Right }, // a duplicate: not taken twice
    ]);
    let mut back = fitted_learner(cdp_shared::schema::Method::Cdp);
    back.restore(&dir).unwrap();
    assert_eq!(back.replay_journal(&journal).unwrap(), 3);
    assert_eq!((back.st.queries.labels_used(), back.prefs.len()), (labels + 3, prefs + 2));
    assert_eq!(back.prefs.y0[prefs..], [1.0, 0.0]);
    assert_eq!(back.pending_queries(), qs.len() - 4);
    assert_eq!(back.st.queries.next_id(), qs.last().unwrap().id + 1);
    assert_eq!(back.st.reward_rounds, rounds + 1);
    assert_eq!(back.st.next_reward_round, 40 + back.config.schedule.reward_every, "the round of step 40 would run again");
    let again = back.take_queries();
    assert_eq!(again.iter().map(|q| q.id).collect::<Vec<_>>(), qs[4..].iter().map(|q| q.id).collect::<Vec<_>>());
    assert_eq!(again[0].left.obs, qs[4].left.obs, "a waiting query came back changed");
    // The same journal again (a second crash before any news): nothing changes.
    let mut twice = fitted_learner(cdp_shared::schema::Method::Cdp);
    twice.restore(&dir).unwrap();
    twice.replay_journal(&journal).unwrap();
    twice.replay_journal(&journal).unwrap();
    assert_eq!((twice.st.queries.labels_used(), twice.pending_queries()), (labels + 3, qs.len() - 4));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A resumed run's wall clock goes on from its checkpoint's, not from zero.
#[test]
fn the_wall_clock_is_kept_across_a_checkpoint() {
    let mut l = fitted_learner(cdp_shared::schema::Method::Cdp);
    l.wall_before = 3600.0; // as if the run had trained an hour before this process
    let dir = std::env::temp_dir().join(format!("cdp-wall-clock-{}", std::process::id()));
    l.save(&dir, serde_json::Value::Null).unwrap();
    let saved = l.wall_seconds();
    let mut back = fitted_learner(cdp_shared::schema::Method::Cdp);
    assert!(back.wall_seconds() < 3600.0);
    back.restore(&dir).unwrap();
    let resumed = back.wall_seconds();
    assert!((3600.0..=saved).contains(&resumed), "resumed at {resumed} s, the checkpoint was taken at {saved} s or before");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Plain SAC has no exploration phase, learns on the env's own reward of
/// each sampled row, and keeps every episode's return for its learning curve.
#[test]
fn plain_sac_trains_on_the_envs_reward_from_the_start() {
    use cdp_shared::schema::Method;
    let mut c = RunConfig::defaults(EnvConfig::Nav2d(Nav2dConfig::default()));
    c.method = Method::Sac;
    let err = format!("{:#}", c.validate().unwrap_err());
    assert!(err.contains("set skills = 1"), "{err}");
    c.skills = 1;
    let env = cdp_shared::env::Nav2d::new(Nav2dConfig::default(), 1).unwrap();
    let mut l = Learner::new(c, env.spec().clone(), Device::Cpu).unwrap();
    assert_eq!(l.phase(), Phase::SkillLearning);
    for e in 0..3u64 {
        let mut s = [0.0f32, 0.0];
        for t in 0..100 {
            let a = [0.5, (t % 5) as f32 / 5.0 - 0.4];
            let n = [(s[0] + 0.05 * a[0]).clamp(-1.0, 1.0), (s[1] + 0.05 * a[1]).clamp(-1.0, 1.0)];
            let tr = Transition { episode: e, t: t as u32, z: 0, obs: &s, action: &a, next_obs: &n, state: &n, reward: -n[0] - n[1] };
            l.observe(&[tr]).unwrap();
            s = n;
        }
    }
    let batch = l.skill_replay.sample(&mut l.st.rng, 64, Device::Cpu).unwrap();
    let want = -(batch.next_obs.select(1, 0) + batch.next_obs.select(1, 1));
    assert!(l.env_reward(&batch).allclose(&want, 1e-6, 1e-6, false));
    assert_eq!(l.skill_returns().len(), 3);
    assert_eq!(l.progress().skill_steps, 300);
    l.train().unwrap();
    assert!(l.progress().updates > 0, "SAC did not update in its only phase");
    assert!(l.replay.is_empty(), "plain SAC stored exploration transitions");
}
