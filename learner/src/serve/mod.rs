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

use crate::cdp::Learner;
use crate::config::RunConfig;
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
pub fn serve(mut config: RunConfig, options: &ServeOptions) -> Result<RunSummary> {
    let (device, bf16) = crate::device::prepare(&config)?;
    let rt = config.runtime.clone();
    // The actors share this machine: the learner takes the cores they leave,
    // measured from their CPU use (learner/src/threads.rs).
    let cores = crate::cpu::cores();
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
    let shape = BatchShape::of(&spec, config.skills);
    let layout = wire::BatchLayout::for_run(&rt, &spec);
    let policy_words = learner.policy_weights(Phase::Exploration).1.len().max(learner.policy_weights(Phase::SkillLearning).1.len());
    let qos = rt.qos(layout.words(), policy_words);

    let ipc = RunIpc::new(&options.run_id)?;
    let node = ipc.node("learner")?;
    let ports = Ports::open(&ipc, &node, &qos, rt.queue_batches)?;
    let eval_seed = eval::eval_seed(&config);
    let mut phase = learner.phase();
    let send_control = |phase: Phase, stop: bool| ports.control.send(&Control { phase, stop, eval_seed });
    send_control(phase, false)?;
    tracing::info!(run = %options.run_id, actors = rt.actors, envs = config.schedule.num_envs, "learner ready");

    let total_steps = config.total_steps();
    let mut version = version_base(options.incarnation);
    let mut last_checkpoint = learner.progress().explore_steps + learner.progress().skill_steps;
    let mut published = (None::<Phase>, 0u64); // (phase, updates at publish)
    let mut intake = Intake::new(shape, spec.episode_len, options.restart, version_base(options.incarnation));
    intake.status.total_steps = total_steps;
    intake.status.eval_needed = config.skills * config.schedule.eval_episodes;
    intake.status.budget = config.preference.budget;
    intake.status.matmul = if bf16 { "bf16" } else { "fp32" }.into();
    let mut collector = EvalCollector::new(config.skills, config.schedule.eval_episodes, spec.episode_len);
    let mut last_status = Since { at: Instant::now(), steps: 0, updates: 0 };
    let publish = |phase: Phase, learner: &mut Learner, version: &mut u64| ports.publish(phase, learner, version);

    let mut idle = cdp_shared::runtime::IdleBackoff::new(Duration::from_millis(2));
    loop {
        if stop_requested() {
            send_control(phase, true)?;
            ports.report.warnings()?;
            bail!("stopped by a signal in {phase} at env step {}", learner.progress().explore_steps + learner.progress().skill_steps);
        }
        // A process that joined since (a restarted actor, a late labeler) gets
        // the newest control and policy from the services' history now.
        ports.control.update_connections()?;
        ports.policy.update_connections()?;

        // Transitions: drain every queue. iceoryx2 hands out samples of the
        // first publisher with data first, so taking only some would starve the
        // other actors; the queues are bounded (runtime.queue_batches each).
        let mut received = 0u64;
        while let Some(sample) = ports.batches.receive()? {
            received += 1;
            let h = *sample.header();
            let Taken::Batch(trs) = intake.take(&h, sample.payload(), phase, version) else { continue };
            if phase == Phase::Evaluation {
                trs.iter().for_each(|tr| collector.add(tr));
            } else {
                intake.status.transitions_dropped += learner.observe_lossy(&trs)? as u64;
            }
        }
        intake.status.batches_received += received;
        intake.status.queue_depth_max = intake.status.queue_depth_max.max(received);

        // Answers.
        while let Some(m) = ports.labels.next()? {
            match m {
                Ok(LabelerMsg::Hello { labeler }) => {
                    tracing::info!(%labeler, pending = learner.pending_queries(), "a labeler said hello (it started, or its host joined again); sending the pending queries again");
                    learner.resend_pending();
                }
                Ok(LabelerMsg::Answer { query, answer }) => match learner.answer(query, answer) {
                    Ok(()) => journal.write(&Entry::Answered { query, answer })?,
                    Err(e) if e.is::<crate::query_book::Duplicate>() => intake.status.answers_duplicated += 1,
                    Err(e) => tracing::warn!("ignored an answer: {e:#}"),
                },
                Err(e) => tracing::error!("refused a labeler message: {e}"),
            }
        }

        // The actors' CPU use, and the thread choice from it.
        while let Some(s) = ports.statuses.next()? {
            if let Ok(Status::Actor(a)) = s {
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
        // Unanswered for QUERY_RESEND: sent again (the labeler answers each
        // query once, and sends its answer again if the query comes again).
        intake.status.queries_resent += learner.resend_overdue(QUERY_RESEND) as u64;
        for q in learner.take_queries() {
            if q.id >= journaled {
                journal.write(&Entry::Asked(q.clone()))?;
                journaled = q.id + 1;
            }
            ports.queries.send(&q).with_context(|| format!("sending query {}", q.id))?;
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
        let done = phase == Phase::Evaluation && collector.complete();
        if last_status.at.elapsed().as_secs_f64() >= rt.status_every || done {
            let s = intake.status_now(phase, &p, last_status, version, &collector, &threads);
            ports.report.status(&Status::Learner(s.clone()))?;
            last_status = Since { at: Instant::now(), steps: step, updates: p.updates };
        }
        if done {
            let rollouts = collector.rollouts(spec.obs_dim, spec.state_dim);
            let report = eval::score(&learner, &rollouts)?;
            let summary = RunSummary::of(&learner, report, crate::eval::Machine::here(device, bf16));
            let text = summary.write(&options.out_dir)?;
            ports.report.event(&wire::Event::Evaluation(wire::EvaluationReport { json: text }))?;
            intake.status.done = true;
            let path = options.out_dir.join("runtime.json");
            // The final status, its policy lag over the whole run (a status has
            // the last period's), and where the learner's time went (learner/src/profile.rs).
            let mut runtime = serde_json::to_value(&intake.status)?;
            runtime["policy_lag_mean"] = serde_json::json!(intake.run_lag_mean());
            runtime["actor_intake"] = serde_json::to_value(intake.actor_intake())?;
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
