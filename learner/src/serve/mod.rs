//! The learner process of a multi-process run: the learning core fed by
//! actor processes and a labeler process over iceoryx2.
//!
//! ```text
//! publish control(exploration)
//! loop:  transitions  -> check each batch (intake.rs: refuse and count), store it
//!        labels       -> answers to the learner (Hello: a labeler restarted, send pending again)
//!        train        -> the updates the received transitions paid for, rounds when due
//!        queries      -> new ones to the labeler (training never waits for answers), and
//!                        again those unanswered for QUERY_RESEND (lost on a link between
//!                        hosts, with the query or its answer; a second answer is counted, not taken)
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

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cdp_shared::ipc::RunIpc;
use cdp_shared::runtime::stop_requested;
use cdp_shared::wire::{self, BatchShape, Control, LabelerMsg, Phase, Status};

/// How long a query handed out waits for its answer before it is sent again.
/// The labeler ignores a query it has seen, or sends again the answer it gave.
const QUERY_RESEND: Duration = Duration::from_secs(10);

mod collect;
mod intake;
mod ports;
mod status;

use collect::EvalCollector;
use intake::{Intake, Taken};
use ports::Ports;
use status::Since;

use crate::algorithm::Learner;
use cdp_shared::schema::RunConfig;
use crate::eval;
use crate::eval::RunSummary;
use crate::journal::{Entry, Journal};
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

/// Serve `config` until the evaluation is written; returns the summary.
pub fn serve(config: RunConfig, options: &ServeOptions) -> Result<RunSummary> {
    let mut served = Served::start(config, options)?;
    let mut idle = cdp_shared::runtime::IdleBackoff::new(Duration::from_millis(2));
    loop {
        if stop_requested() {
            served.send_control(true)?;
            served.ports.report.warnings()?;
            let p = served.learner.progress();
            bail!("stopped by a signal in {} at env step {}", served.phase, p.explore_steps + p.skill_steps);
        }
        // A process that joined since (a restarted actor, a late labeler) gets
        // the newest control and policy from the services' history now.
        served.ports.control.update_connections()?;
        served.ports.policy.update_connections()?;
        let received = served.take_transitions()?;
        served.take_answers()?;
        served.follow_actors_cpu()?;
        served.train()?;
        served.follow_phase()?;
        if served.checkpoint_and_status()? {
            return served.finish();
        }
        idle.turn(received > 0);
    }
}

/// The served learner between two turns of its loop: the learning core, its
/// ports, the journal, the intake's counts and the evaluation's episodes.
struct Served<'a> {
    config: RunConfig,
    options: &'a ServeOptions,
    learner: Learner,
    ports: Ports,
    spec: cdp_shared::env::EnvSpec,
    machine: crate::eval::Machine,
    journal: Journal,
    /// Queries below this id are in the journal already.
    journaled: u64,
    intake: Intake,
    collector: EvalCollector,
    threads: ThreadPlan,
    phase: Phase,
    eval_seed: u64,
    /// The newest policy version published.
    version: u64,
    /// The phase and update count of the last publish.
    published: (Option<Phase>, u64),
    last_checkpoint: u64,
    last_status: Since,
}

impl<'a> Served<'a> {
    /// Build the learner (restarted: from its checkpoint and journal), open
    /// the ports, and say the phase.
    fn start(mut config: RunConfig, options: &'a ServeOptions) -> Result<Self> {
        let (device, bf16) = crate::device::prepare(&config)?;
        let rt = config.runtime.clone();
        // The actors share this machine: the learner takes the cores they leave,
        // measured from their CPU use (learner/src/threads.rs).
        let cores = crate::cpu::cores();
        let threads = ThreadPlan::new(config.threads, cores);
        tracing::info!(threads = threads.threads(), cores, actors = rt.actors, configured = config.threads, "libtorch threads");
        config.schedule.num_envs = rt.actors * rt.envs_per_actor;
        let spec = config.env.spec().context("reading the env's shapes")?;
        let mut learner = Learner::new(config.clone(), spec.clone(), device)?;
        std::fs::create_dir_all(&options.out_dir).with_context(|| format!("creating {}", options.out_dir.display()))?;
        let (journal, journaled) = open_journal(&mut learner, options)?;
        let layout = wire::BatchLayout::for_run(&rt, &spec);
        let policy_words = learner.policy_weights(Phase::Exploration).1.len().max(learner.policy_weights(Phase::SkillLearning).1.len());
        let qos = rt.qos(layout.words(), policy_words);
        let ipc = RunIpc::new(&options.run_id)?;
        let node = ipc.node("learner")?;
        let ports = Ports::open(&ipc, &node, &qos, rt.queue_batches)?;

        let version = version_base(options.incarnation);
        let mut intake = Intake::new(BatchShape::of(&spec, config.skills), spec.episode_len, options.restart, version);
        intake.status.total_steps = config.total_steps();
        intake.status.eval_needed = config.skills * config.schedule.eval_episodes;
        intake.status.budget = config.preference.budget;
        intake.status.matmul = if bf16 { "bf16" } else { "fp32" }.into();
        let p = learner.progress();
        let served = Self {
            collector: EvalCollector::new(config.skills, config.schedule.eval_episodes, spec.episode_len),
            eval_seed: eval::eval_seed(&config),
            phase: learner.phase(),
            last_checkpoint: p.explore_steps + p.skill_steps,
            machine: crate::eval::machine_here(device, bf16),
            published: (None, 0),
            last_status: Since { at: Instant::now(), steps: 0, updates: 0 },
            config,
            options,
            learner,
            ports,
            spec,
            journal,
            journaled,
            intake,
            threads,
            version,
        };
        served.send_control(false)?;
        tracing::info!(run = %options.run_id, actors = rt.actors, envs = served.config.schedule.num_envs, "learner ready");
        Ok(served)
    }

    fn send_control(&self, stop: bool) -> Result<()> {
        self.ports.control.send(&Control { phase: self.phase, stop, eval_seed: self.eval_seed })
    }

    fn publish(&mut self) -> Result<()> {
        self.ports.publish(self.phase, &mut self.learner, &mut self.version)?;
        self.published = (Some(self.phase), self.learner.progress().updates);
        Ok(())
    }

    /// Drain every queue of transitions: iceoryx2 hands out samples of the
    /// first publisher with data first, so taking only some would starve the
    /// other actors; the queues are bounded (runtime.queue_batches each).
    /// Returns the batches received.
    fn take_transitions(&mut self) -> Result<u64> {
        let mut received = 0u64;
        while let Some(sample) = self.ports.batches.receive()? {
            received += 1;
            let h = *sample.header();
            let Taken::Batch(trs) = self.intake.take(&h, sample.payload(), self.phase, self.version) else { continue };
            if self.phase == Phase::Evaluation {
                trs.iter().for_each(|tr| self.collector.add(tr));
            } else {
                self.intake.status.transitions_dropped += self.learner.observe_lossy(&trs)? as u64;
            }
        }
        self.intake.status.batches_received += received;
        self.intake.status.queue_depth_max = self.intake.status.queue_depth_max.max(received);
        Ok(received)
    }

    /// The labeler's answers (each taken once, by query id, and journaled) and hellos.
    fn take_answers(&mut self) -> Result<()> {
        while let Some(m) = self.ports.labels.next()? {
            match m {
                Ok(LabelerMsg::Hello { labeler }) => {
                    tracing::info!(%labeler, pending = self.learner.pending_queries(), "a labeler said hello (it started, or its host joined again); sending the pending queries again");
                    self.learner.resend_pending();
                }
                Ok(LabelerMsg::Answer { query, answer }) => match self.learner.answer(query, answer) {
                    Ok(()) => self.journal.write(&Entry::Answered { query, answer })?,
                    Err(e) if e.is::<crate::query_book::Duplicate>() => self.intake.status.answers_duplicated += 1,
                    Err(e) => tracing::warn!("ignored an answer: {e:#}"),
                },
                Err(e) => tracing::error!("refused a labeler message: {e}"),
            }
        }
        Ok(())
    }

    /// The actors' CPU use, and the thread choice from it.
    fn follow_actors_cpu(&mut self) -> Result<()> {
        while let Some(s) = self.ports.statuses.next()? {
            if let Ok(Status::Actor(a)) = s {
                self.threads.actor_used(a.actor, a.incarnation, a.cpu_cores);
            }
        }
        self.threads.update();
        Ok(())
    }

    /// The updates the received transitions paid for and the rounds that are
    /// due, their events out; then the queries: new ones, and again those
    /// unanswered for QUERY_RESEND (the labeler answers each query once, and
    /// sends its answer again if the query comes again).
    fn train(&mut self) -> Result<()> {
        for event in self.learner.train()? {
            tracing::info!(?event, "learner");
            if let crate::algorithm::Event::QueriesExpired { ids, .. } = &event {
                ids.iter().try_for_each(|&query| self.journal.write(&Entry::Expired { query }))?;
            }
            for record in self.learner.record_of(&event)? {
                self.ports.report.event(&record)?;
            }
        }
        self.intake.status.queries_resent += self.learner.resend_overdue(QUERY_RESEND) as u64;
        for q in self.learner.take_queries() {
            if q.id >= self.journaled {
                self.journal.write(&Entry::Asked(q.clone()))?;
                self.journaled = q.id + 1;
            }
            self.ports.queries.send(&q).with_context(|| format!("sending query {}", q.id))?;
        }
        Ok(())
    }

    /// A new phase: its policy and control; within one, the policy every
    /// runtime.policy_every updates.
    fn follow_phase(&mut self) -> Result<()> {
        if self.learner.phase() != self.phase {
            self.phase = self.learner.phase();
            tracing::info!(phase = %self.phase, "phase");
            self.publish()?;
            self.send_control(false)?;
        } else if !self.learner.acting_randomly() && self.phase != Phase::Evaluation {
            let updates = self.learner.progress().updates;
            if self.published.0 != Some(self.phase) || updates >= self.published.1 + self.config.runtime.policy_every {
                self.publish()?;
            }
        }
        Ok(())
    }

    /// The checkpoint when due (saving changes nothing), the status every
    /// runtime.status_every seconds; true once the evaluation's episodes are all in.
    fn checkpoint_and_status(&mut self) -> Result<bool> {
        let p = self.learner.progress();
        let step = p.explore_steps + p.skill_steps;
        let every = self.config.schedule.checkpoint_every;
        if every > 0 && self.phase != Phase::Evaluation && step >= self.last_checkpoint + every {
            let dir = self.options.out_dir.join("checkpoint");
            self.learner.save(&dir, serde_json::Value::Null)?;
            self.last_checkpoint = step;
            tracing::info!(step, dir = %dir.display(), "checkpoint written");
        }
        let done = self.phase == Phase::Evaluation && self.collector.complete();
        if self.last_status.at.elapsed().as_secs_f64() >= self.config.runtime.status_every || done {
            let s = self.intake.status_now(self.phase, &p, self.last_status, self.version, &self.collector, &self.threads);
            self.ports.report.status(&Status::Learner(s.clone()))?;
            self.last_status = Since { at: Instant::now(), steps: step, updates: p.updates };
        }
        Ok(done)
    }

    /// Score the evaluation's episodes, write eval.json (and send it as an
    /// event) and runtime.json, and say stop.
    fn finish(mut self) -> Result<RunSummary> {
        let rollouts = self.collector.rollouts(self.spec.obs_dim, self.spec.state_dim);
        let report = eval::score(&self.learner, &rollouts)?;
        let summary = crate::eval::summary(&self.learner, report, self.machine.clone());
        let text = summary.write(&self.options.out_dir)?;
        self.ports.report.event(&wire::Event::Evaluation(wire::EvaluationReport { json: text }))?;
        self.intake.status.done = true;
        let path = self.options.out_dir.join("runtime.json");
        // The final status, its policy lag over the whole run (a status has
        // the last period's), and where the learner's time went (learner/src/profile.rs).
        let mut runtime = serde_json::to_value(&self.intake.status)?;
        runtime["policy_lag_mean"] = serde_json::json!(self.intake.run_lag_mean());
        runtime["actor_intake"] = serde_json::to_value(self.intake.actor_intake())?;
        runtime["profile"] = self.learner.profile().to_json();
        std::fs::write(&path, serde_json::to_vec_pretty(&runtime)?).with_context(|| format!("writing {}", path.display()))?;
        self.ports.report.status(&Status::Learner(self.intake.status.clone()))?;
        self.send_control(true)?;
        // Give subscribers a moment to take the last messages before the node goes.
        std::thread::sleep(Duration::from_millis(200));
        Ok(summary)
    }
}

/// The query journal: a fresh one, or (restarted) the checkpoint taken back
/// if there is one and the journal on top. Returns it and the first query id
/// it does not hold.
fn open_journal(learner: &mut Learner, options: &ServeOptions) -> Result<(Journal, u64)> {
    let checkpoint_dir = options.out_dir.join("checkpoint");
    let journal_path = options.out_dir.join("queries.jsonl");
    if !options.restart {
        return Ok((Journal::create(&journal_path)?, 0));
    }
    if checkpoint_dir.join("meta.json").exists() {
        learner.restore(&checkpoint_dir)?;
        tracing::info!(checkpoint = %checkpoint_dir.display(), step = learner.progress().explore_steps + learner.progress().skill_steps, "restarted from the checkpoint");
    }
    let (journal, entries) = Journal::reopen(&journal_path)?;
    let labels = learner.replay_journal(&entries).with_context(|| format!("taking back the journal {}", journal_path.display()))?;
    let journaled = entries.iter().filter_map(|e| if let Entry::Asked(q) = e { Some(q.id + 1) } else { None }).max().unwrap_or(0);
    tracing::info!(entries = entries.len(), labels, labels_used = learner.progress().labels_used, pending = learner.pending_queries(), "took back the query journal");
    Ok((journal, journaled))
}

