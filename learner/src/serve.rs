//! The learner process of a multi-process run: the learning core fed by
//! actor processes and a labeler process over iceoryx2.
//!
//! ```text
//! publish control(exploration)
//! loop:  transitions  -> check each batch (protocol, shapes, phase, sequence), store it
//!        labels       -> answers to the learner (Hello: a labeler restarted, send pending again)
//!        train        -> the updates the received transitions paid for, rounds when due
//!        queries      -> new ones to the labeler (training never waits for answers)
//!        policy       -> weights when the phase changes and every runtime.policy_every updates
//!        status       -> every runtime.status_every seconds (with the last SAC losses)
//!        events       -> each reward round and discovery (with a region snapshot), warnings
//! journal     -> every query handed out, answer and expiry, to OUT/queries.jsonl
//! checkpoint  -> OUT/checkpoint every schedule.checkpoint_every env steps
//! in evaluation: collect K x eval_episodes deterministic episodes from the
//! actors, score them (eval::score), write eval.json (and send it as an event), publish stop.
//! ```
//!
//! Restarted (`--restart`, by `cdp run` after a crash), it takes back its
//! checkpoint if it wrote one, then the journal on top: the answered labels
//! all count, the queries still waiting are handed out again (the labeler
//! re-sends the answers it gave that never arrived), and its policy versions
//! start above any of the last incarnation's.
//!
//! The learner knows shapes, not env internals: the spec comes from the
//! config, everything else from the batches.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_shared::ipc::{self, iox, BatchSubscriber, MsgPublisher, MsgSubscriber, PolicyPublisher, RunIpc, UpdateConnections};
use cdp_shared::runtime::{stop_requested, LearnerStatus, Reporter, Status};
use cdp_shared::wire::{self, BatchShape, Control, LabelerMsg, Phase};

use crate::cdp::Learner;
use crate::config::RunConfig;
use crate::eval::{self, EvalRollouts};
use crate::inproc::RunSummary;
use crate::journal::{Entry, Journal};
use crate::profile::Part;
use crate::replay::Transition;
use crate::threads::ThreadPlan;

/// How to serve, besides the configuration.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub run_id: String,
    /// Where eval.json, runtime.json, the journal and the checkpoint go.
    pub out_dir: PathBuf,
    /// Continue the run of `out_dir` after a crash (checkpoint and journal).
    pub restart: bool,
    /// How many times this run's learner was started before.
    pub incarnation: u32,
}

/// Policy versions of incarnation `i` start here, above every earlier one's
/// (the actors take only newer versions).
fn version_base(incarnation: u32) -> u64 {
    u64::from(incarnation) << 40
}

struct Ports {
    batches: BatchSubscriber,
    labels: MsgSubscriber,
    /// Every process's status: the actors' CPU use, for the thread choice.
    statuses: MsgSubscriber,
    policy: PolicyPublisher,
    control: MsgPublisher,
    queries: MsgPublisher,
    report: Reporter,
}

/// The evaluation episodes gathered so far.
struct EvalCollector {
    per_skill: usize,
    episode_len: usize,
    /// Open episodes: (skill, next_obs, states, rewards), by episode id.
    open: HashMap<u64, (usize, Vec<f32>, Vec<f32>, Vec<f32>)>,
    /// Finished episodes per skill (at most `per_skill` each): (next_obs, states, rewards).
    done: Vec<Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>>,
}

impl EvalCollector {
    fn new(skills: usize, per_skill: usize, episode_len: usize) -> Self {
        Self { per_skill, episode_len, open: HashMap::new(), done: vec![Vec::new(); skills] }
    }

    fn add(&mut self, tr: &Transition) {
        let z = tr.z as usize;
        if z >= self.done.len() || (tr.t == 0) == self.open.contains_key(&tr.episode) {
            return; // a skill we do not know, or an episode we did not see start
        }
        let e = self.open.entry(tr.episode).or_insert_with(|| (z, Vec::new(), Vec::new(), Vec::new()));
        if e.1.len() != tr.t as usize * tr.next_obs.len() {
            self.open.remove(&tr.episode); // a gap: this episode cannot count
            return;
        }
        e.1.extend_from_slice(tr.next_obs);
        e.2.extend_from_slice(tr.state);
        e.3.push(tr.reward);
        if tr.t as usize + 1 == self.episode_len {
            let (z, obs, states, rewards) = self.open.remove(&tr.episode).expect("just inserted");
            if self.done[z].len() < self.per_skill {
                self.done[z].push((obs, states, rewards));
            }
        }
    }

    fn collected(&self) -> usize {
        self.done.iter().map(Vec::len).sum()
    }

    fn complete(&self) -> bool {
        self.done.iter().all(|d| d.len() == self.per_skill)
    }

    /// The episodes in [`EvalRollouts`]' `[t][i]` layout, skill-major.
    fn rollouts(&self, obs_dim: usize, state_dim: usize) -> EvalRollouts {
        let l = self.episode_len;
        let (mut next_obs, mut states, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..l {
            for eps in &self.done {
                for (o, s, r) in eps {
                    next_obs.extend_from_slice(&o[t * obs_dim..(t + 1) * obs_dim]);
                    states.extend_from_slice(&s[t * state_dim..(t + 1) * state_dim]);
                    rewards.push(r[t]);
                }
            }
        }
        EvalRollouts { episodes_per_skill: self.per_skill, episode_len: l, next_obs, states, rewards }
    }
}

/// Counters of the batches received.
#[derive(Default)]
struct Intake {
    /// Next expected sequence number per (actor, incarnation).
    next_seq: HashMap<(u32, u32), u64>,
    /// Batches taken per (actor, incarnation).
    taken: HashMap<(u32, u32), u64>,
    lag_sum: f64,
    lag_n: u64,
    status: LearnerStatus,
}


/// Serve `config` until the evaluation is written; returns the summary.
pub fn serve(mut config: RunConfig, options: &ServeOptions) -> Result<RunSummary> {
    let start = Instant::now();
    crate::cpu::tune_for_tensors();
    let device = config.device.parse::<crate::device::DeviceChoice>().map_err(anyhow::Error::msg)?.resolve()?;
    let bf16 = crate::cpu::apply_matmul(config.matmul, device)?;
    let rt = config.runtime.clone();
    // The actors share this machine: the learner takes the cores they leave,
    // measured from their CPU use (learner/src/threads.rs).
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut threads = ThreadPlan::new(config.threads, cores);
    tracing::info!(threads = threads.threads(), cores, actors = rt.actors, configured = config.threads, "libtorch threads");
    config.schedule.num_envs = rt.actors * rt.envs_per_actor;
    let spec = config.env.spec().context("reading the env's shapes")?;
    let mut learner = Learner::new(config.clone(), spec.clone(), device)?;
    std::fs::create_dir_all(&options.out_dir).with_context(|| format!("creating {}", options.out_dir.display()))?;
    let checkpoint_dir = options.out_dir.join("checkpoint");
    let journal_path = options.out_dir.join("queries.jsonl");
    let mut journaled = 0u64; // queries below this id are in the journal already
    let mut journal = if options.restart {
        if checkpoint_dir.join("meta.json").exists() {
            learner.restore(&checkpoint_dir)?;
            tracing::info!(checkpoint = %checkpoint_dir.display(), step = learner.progress().explore_steps + learner.progress().skill_steps, "restarted from the checkpoint");
        }
        let (journal, entries) = Journal::reopen(&journal_path)?;
        let labels = learner.replay_journal(&entries).with_context(|| format!("taking back the journal {}", journal_path.display()))?;
        journaled = entries.iter().filter_map(|e| if let Entry::Asked(q) = e { Some(q.id + 1) } else { None }).max().unwrap_or(0);
        tracing::info!(entries = entries.len(), labels, labels_used = learner.progress().labels_used, pending = learner.pending_queries(), "took back the query journal");
        journal
    } else {
        Journal::create(&journal_path)?
    };
    let shape = BatchShape { obs_dim: spec.obs_dim as u32, act_dim: spec.act_dim as u32, state_dim: spec.state_dim as u32 };
    let layout = wire::BatchLayout { count: rt.batch_transitions(), obs: spec.obs_dim, act: spec.act_dim, state: spec.state_dim };
    let policy_words = learner.policy_weights(Phase::Exploration).1.len().max(learner.policy_weights(Phase::SkillLearning).1.len());
    let qos = rt.qos(layout.words(), policy_words);

    let ipc = RunIpc::new(&options.run_id)?;
    let node = ipc.node("learner")?;
    let ports = Ports {
        batches: ipc.transitions(&node, &qos)?.subscriber_builder().buffer_size(rt.queue_batches).create().map_err(iox).context("subscribing to transitions")?,
        labels: ipc.messages(&node, "labels", &qos)?.subscriber_builder().create().map_err(iox).context("subscribing to labels")?,
        statuses: ipc.messages(&node, "status", &qos)?.subscriber_builder().create().map_err(iox).context("subscribing to status")?,
        policy: ipc.policy_publisher(&ipc.policy(&node, &qos)?, &qos)?,
        control: ipc.message_publisher(&ipc.messages(&node, "control", &qos)?)?,
        queries: ipc.message_publisher(&ipc.messages(&node, "queries", &qos)?)?,
        report: Reporter::new(&ipc, &node, &qos, "learner")?,
    };
    let eval_seed = config.seed.wrapping_add(1_000_003);
    let mut phase = learner.phase();
    let send_control = |phase: Phase, stop: bool| ipc::send_bytes(&ports.control, &wire::encode(&Control { phase, stop, eval_seed }));
    send_control(phase, false)?;
    tracing::info!(run = %options.run_id, actors = rt.actors, envs = config.schedule.num_envs, "learner ready");

    let total_steps = config.total_steps();
    let mut version = version_base(options.incarnation);
    let mut last_checkpoint = learner.progress().explore_steps + learner.progress().skill_steps;
    let mut published = (None::<Phase>, 0u64); // (phase, updates at publish)
    let mut intake = Intake::default();
    intake.status.total_steps = total_steps;
    intake.status.budget = config.preference.budget;
    intake.status.matmul = if bf16 { "bf16" } else { "fp32" }.into();
    let mut collector = EvalCollector::new(config.skills, config.schedule.eval_episodes, spec.episode_len);
    let mut last_status = (Instant::now(), 0u64, 0u64); // (time, env steps, updates)
    let publish = |phase: Phase, learner: &mut Learner, version: &mut u64| -> Result<()> {
        let start = Instant::now();
        let (shape, weights) = learner.policy_weights(phase);
        *version += 1;
        let header = shape.header(phase, *version, &weights)?;
        let mut sample = ports.policy.loan_slice_uninit(weights.len()).map_err(iox).context("loaning policy weights")?.write_from_slice(&weights);
        *sample.user_header_mut() = header;
        sample.send().map_err(iox).context("publishing policy weights")?;
        learner.add_time(Part::Publish, start.elapsed().as_secs_f64());
        Ok(())
    };

    let mut idle = cdp_shared::runtime::IdleBackoff::new(Duration::from_millis(2));
    loop {
        if stop_requested() {
            send_control(phase, true)?;
            ports.report.warnings()?;
            bail!("stopped by a signal in {phase} at env step {}", learner.progress().explore_steps + learner.progress().skill_steps);
        }
        // A process that joined since (a restarted actor, a late labeler) gets
        // the newest control and policy from the services' history now.
        ports.control.update_connections().map_err(iox).context("connecting control to new subscribers")?;
        ports.policy.update_connections().map_err(iox).context("connecting the policy to new subscribers")?;

        // Transitions: drain every queue. iceoryx2 hands out samples of the
        // first publisher with data first, so taking only some would starve the
        // other actors; the queues are bounded (runtime.queue_batches each).
        let mut received = 0u64;
        while let Some(sample) = ports.batches.receive().map_err(iox).context("receiving transitions")? {
            received += 1;
            let h = *sample.user_header();
            if let Err(e) = h.check(shape) {
                intake.status.batches_refused += 1;
                tracing::error!(actor = h.actor, "refused a transition batch: {e}");
                continue;
            }
            // Every actor incarnation counts from 0: a batch lost before its first one
            // counts too (for a restarted learner, from the first batch it sees).
            let expected = intake.next_seq.entry((h.actor, h.incarnation)).or_insert(if options.restart { h.seq } else { 0 });
            intake.status.batches_lost += h.seq.saturating_sub(*expected);
            *expected = h.seq + 1;
            *intake.taken.entry((h.actor, h.incarnation)).or_insert(0) += 1;
            if Phase::from_code(h.phase).ok() != Some(phase) {
                intake.status.batches_stale += 1;
                continue;
            }
            let l = h.layout();
            let mut trs = Vec::with_capacity(l.count);
            for i in 0..l.count {
                trs.push(l.read(sample.payload(), i).with_context(|| format!("batch {} of actor {}", h.seq, h.actor))?);
            }
            if h.policy_version > version_base(options.incarnation) {
                let lag = version.saturating_sub(h.policy_version);
                intake.lag_sum += lag as f64;
                intake.lag_n += 1;
                intake.status.policy_lag_max = intake.status.policy_lag_max.max(lag);
            }
            if phase == Phase::Evaluation {
                trs.iter().for_each(|tr| collector.add(tr));
            } else {
                intake.status.transitions_dropped += learner.observe_lossy(&trs)? as u64;
            }
        }
        intake.status.batches_received += received;
        intake.status.queue_depth_max = intake.status.queue_depth_max.max(received);

        // Answers.
        while let Some(sample) = ports.labels.receive().map_err(iox).context("receiving labels")? {
            match wire::decode::<LabelerMsg>(sample.payload()) {
                Ok(LabelerMsg::Hello { labeler }) => {
                    tracing::info!(%labeler, pending = learner.pending_queries(), "a labeler started; sending the pending queries again");
                    learner.resend_pending();
                }
                Ok(LabelerMsg::Answer { query, answer }) => match learner.answer(query, answer) {
                    Ok(()) => journal.write(&Entry::Answered { query, answer })?,
                    Err(e) => tracing::warn!("ignored an answer: {e:#}"),
                },
                Err(e) => tracing::error!("refused a labeler message: {e}"),
            }
        }

        // The actors' CPU use, and the thread choice from it.
        while let Some(sample) = ports.statuses.receive().map_err(iox).context("receiving status")? {
            if let Ok(Status::Actor(a)) = wire::decode::<Status>(sample.payload()) {
                threads.actor_used(a.actor, a.incarnation, a.cpu_cores);
            }
        }
        threads.update();

        // Learning.
        for event in learner.train()? {
            tracing::info!(?event, "learner");
            if let crate::cdp::Event::QueriesExpired { ids, .. } = &event {
                ids.iter().try_for_each(|&query| journal.write(&Entry::Expired { query }))?;
            }
            for record in learner.record_of(&event)? {
                ports.report.event(&record)?;
            }
        }
        for q in learner.take_queries() {
            if q.id >= journaled {
                journal.write(&Entry::Asked(q.clone()))?;
                journaled = q.id + 1;
            }
            ipc::send_bytes(&ports.queries, &wire::encode(&q)).with_context(|| format!("sending query {}", q.id))?;
        }
        if learner.phase() != phase {
            phase = learner.phase();
            tracing::info!(%phase, "phase");
            publish(phase, &mut learner, &mut version)?;
            published = (Some(phase), learner.progress().updates);
            send_control(phase, false)?;
        } else if !learner.acting_randomly() && phase != Phase::Evaluation {
            let updates = learner.progress().updates;
            if published.0 != Some(phase) || updates >= published.1 + rt.policy_every {
                publish(phase, &mut learner, &mut version)?;
                published = (Some(phase), updates);
            }
        }

        // Progress, for the checkpoint and the status (saving changes neither).
        let p = learner.progress();
        let step = p.explore_steps + p.skill_steps;
        let every = config.schedule.checkpoint_every;
        if every > 0 && phase != Phase::Evaluation && step >= last_checkpoint + every {
            learner.save(&checkpoint_dir, serde_json::Value::Null)?;
            last_checkpoint = step;
            tracing::info!(step, dir = %checkpoint_dir.display(), "checkpoint written");
        }

        // Status.
        let now = Instant::now();
        let dt = now.duration_since(last_status.0).as_secs_f64();
        let done = phase == Phase::Evaluation && collector.complete();
        if dt >= rt.status_every || done {
            let s = &mut intake.status;
            s.phase = Some(phase);
            s.explore_steps = p.explore_steps;
            s.skill_steps = p.skill_steps;
            s.updates = p.updates;
            s.updates_per_s = (p.updates - last_status.2) as f64 / dt.max(1e-9);
            s.env_steps_per_s = (step - last_status.1) as f64 / dt.max(1e-9);
            s.labels_used = p.labels_used;
            s.pending_queries = p.pending_queries;
            s.policy_version = version;
            s.policy_lag_mean = if intake.lag_n > 0 { intake.lag_sum / intake.lag_n as f64 } else { 0.0 };
            s.actors_seen = intake.taken.iter().map(|(&(a, i), &n)| (a, i, n)).collect();
            s.actors_seen.sort_unstable();
            s.eval_episodes = collector.collected();
            s.eval_needed = config.skills * config.schedule.eval_episodes;
            s.explore_oracle_return = p.explore_oracle_return;
            let sac = p.last_sac;
            (s.critic_loss, s.actor_loss, s.alpha, s.q_mean, s.entropy) = (sac.critic_loss, sac.actor_loss, sac.alpha, sac.q_mean, sac.entropy);
            (s.threads, s.actor_cores) = (threads.threads(), threads.actor_cores(now));
            s.done = false;
            ports.report.status(&Status::Learner(s.clone()))?;
            (intake.lag_sum, intake.lag_n) = (0.0, 0);
            last_status = (now, step, p.updates);
        }
        if done {
            let rollouts = collector.rollouts(spec.obs_dim, spec.state_dim);
            let report = eval::score(&learner, &rollouts)?;
            let summary = RunSummary::of(&learner, report, start);
            std::fs::create_dir_all(&options.out_dir).with_context(|| format!("creating {}", options.out_dir.display()))?;
            let path = options.out_dir.join("eval.json");
            let text = serde_json::to_string_pretty(&summary)?;
            std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
            ports.report.event(&wire::Event::Evaluation(wire::EvaluationReport { json: text }))?;
            intake.status.done = true;
            let path = options.out_dir.join("runtime.json");
            // The final status, and where the learner's time went (learner/src/profile.rs).
            let mut runtime = serde_json::to_value(&intake.status)?;
            runtime["profile"] = learner.profile().to_json();
            std::fs::write(&path, serde_json::to_vec_pretty(&runtime)?).with_context(|| format!("writing {}", path.display()))?;
            ports.report.status(&Status::Learner(intake.status.clone()))?;
            send_control(phase, true)?;
            // Give subscribers a moment to take the last messages before the node goes.
            std::thread::sleep(Duration::from_millis(200));
            return Ok(summary);
        }
        idle.turn(received > 0);
    }
}
