//! One actor process: steps its envs with the newest policy it has and
//! publishes the transitions, written in place into loaned shared memory.
//!
//! ```text
//! loop:  control  -> phase changed?  reset every env, new episodes (new z each)
//!        policy   -> newest weights of this phase? rebuild the network
//!        act      -> uniform random until the phase has weights; sampled from
//!                    the policy in exploration / skill learning; tanh(mu) in evaluation
//!        step     -> write each env's transition into the loaned batch slice;
//!                    send when it holds batch_steps steps of every env
//! until the learner says stop (or SIGINT / SIGTERM).
//! ```
//!
//! The actor knows envs and a policy: no learning. Its episode ids are
//! `actor << 48 | incarnation << 40 | counter`, so a restarted actor never
//! continues an episode of its predecessor.

use std::cell::RefCell;
use std::rc::Rc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use cdp_shared::env::{Episodes, Starts};
use cdp_shared::ipc::{BatchOut, Inbox, PolicyIn, RunIpc};
use cdp_shared::policy::Policy;
use cdp_shared::runtime::{stop_requested, ProcessSettings, Reporter};
use cdp_shared::wire::{self, ActorStatus, BatchHeader, BatchLayout, BatchShape, Control, Phase, Status, TransitionRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

/// Who this actor is.
#[derive(Debug, Clone, Copy)]
pub struct Identity {
    pub actor: u32,
    pub incarnation: u32,
}

/// The ports of one actor.
struct Ports {
    batches: BatchOut,
    policy: PolicyIn,
    control: Inbox<Control>,
    /// Shared with the hook that reports while a send is blocked.
    report: Rc<Reporter>,
}

/// How many episodes this actor started, in all and in the evaluation.
#[derive(Default)]
struct Counters {
    episodes: u64,
    /// Evaluation episodes (their skills go round-robin).
    evaluation: u64,
}

/// What a new episode of this actor gets: a random skill (exploration and
/// skill learning) or the skills in turn (evaluation), and an id no other
/// actor or incarnation of the run gives.
struct ActorStarts<'a> {
    id: Identity,
    skills: usize,
    phase: Phase,
    rng: &'a mut ChaCha8Rng,
    counters: &'a mut Counters,
}

impl Starts for ActorStarts<'_> {
    fn skill(&mut self, _env: usize) -> usize {
        let k = self.skills as u64;
        match self.phase {
            Phase::Evaluation => {
                self.counters.evaluation += 1;
                ((self.counters.evaluation - 1 + u64::from(self.id.actor)) % k) as usize
            }
            _ => self.rng.random_range(0..self.skills),
        }
    }

    fn episode_id(&mut self) -> u64 {
        let id = u64::from(self.id.actor) << 48 | u64::from(self.id.incarnation) << 40 | self.counters.episodes;
        self.counters.episodes += 1;
        id
    }
}

pub struct Actor {
    id: Identity,
    settings: ProcessSettings,
    shape: BatchShape,
    layout: BatchLayout,
    rng: ChaCha8Rng,
    envs: Episodes,
    counters: Counters,
    phase: Option<Phase>,
    policy: Option<(Policy, u64)>,
    /// The newest weights received (of any phase), until a phase uses them.
    latest: Option<(wire::PolicyHeader, Vec<f32>)>,
    /// A batch no subscriber received, to send again before the next one.
    unsent: Option<(BatchHeader, Vec<f32>)>,
    /// A batch has reached the learner: the connection stands, no more copies kept.
    connected: bool,
    seq: u64,
    stats: ActorStatus,
    /// The counters as of the last batch sent, for the status a blocked send reports.
    stats_view: Rc<RefCell<ActorStatus>>,
    blocked: f64,
}

impl Actor {
    pub fn new(id: Identity, settings: ProcessSettings) -> Result<Self> {
        let n = settings.runtime.envs_per_actor;
        // Distinct reset noise per actor and incarnation.
        let seed = settings.seed ^ (u64::from(id.actor) << 32 | u64::from(id.incarnation)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let envs = Episodes::new(settings.env.build(n, seed).with_context(|| format!("building {n} {} envs", settings.env.name()))?);
        let spec = envs.env.spec();
        let shape = BatchShape::of(spec, settings.skills);
        let layout = BatchLayout::for_run(&settings.runtime, &spec);
        let stats = ActorStatus { actor: id.actor, incarnation: id.incarnation, pid: std::process::id(), ..Default::default() };
        Ok(Self { id, shape, layout, rng: ChaCha8Rng::seed_from_u64(seed), envs, counters: Counters::default(), phase: None, policy: None, latest: None, unsent: None, connected: false, seq: 0, stats_view: Rc::new(RefCell::new(stats.clone())), stats, blocked: 0.0, settings })
    }

    /// A new phase: every env starts over (reseeded for evaluation, whose starts the env may perturb).
    fn enter(&mut self, control: &Control) -> Result<()> {
        let evaluation = control.phase == Phase::Evaluation;
        self.envs.env.set_evaluation(evaluation);
        if evaluation {
            self.envs.env.reseed(control.eval_seed ^ u64::from(self.id.actor).wrapping_mul(0x2545_F491_4F6C_DD1D));
        }
        let mut starts = ActorStarts { id: self.id, skills: self.settings.skills, phase: control.phase, rng: &mut self.rng, counters: &mut self.counters };
        self.envs.reset_all(&mut starts).context("resetting the envs")?;
        self.phase = Some(control.phase);
        self.policy = None; // the weights of another phase never act here
        tracing::info!(actor = self.id.actor, phase = %control.phase, "phase");
        Ok(())
    }

    /// Actions for every env: random, sampled or deterministic.
    fn actions(&mut self, phase: Phase) -> Vec<f32> {
        let spec = self.envs.env.spec();
        let (n, d, a, k) = (self.envs.len(), spec.obs_dim, spec.act_dim, self.settings.skills);
        let Some((policy, _)) = &self.policy else {
            return (0..n * a).map(|_| self.rng.random_range(-1.0f32..=1.0)).collect();
        };
        let mut x = vec![0.0f32; n * (d + k)];
        for i in 0..n {
            x[i * (d + k)..i * (d + k) + d].copy_from_slice(&self.envs.obs[i * d..(i + 1) * d]);
            x[i * (d + k) + d + self.envs.slots.z[i]] = 1.0;
        }
        let x = Tensor::from_slice(&x).reshape([n as i64, (d + k) as i64]);
        let noise = (phase != Phase::Evaluation).then(|| {
            let v: Vec<f32> = (0..n * a).map(|_| self.rng.sample(rand_distr::StandardNormal)).collect();
            Tensor::from_slice(&v).reshape([n as i64, a as i64])
        });
        Vec::try_from(policy.act(&x, noise.as_ref()).flatten(0, -1)).expect("f32 actions")
    }

    /// Keep the newest weights received; act with them once they are newer
    /// than the current ones and for `phase`.
    fn take_policy(&mut self, sub: &PolicyIn, phase: Phase) -> Result<()> {
        while let Some(sample) = sub.receive()? {
            self.latest = Some((*sample.header(), sample.payload().to_vec()));
        }
        let Some((h, weights)) = &self.latest else { return Ok(()) };
        if Phase::from_code(h.phase)? != phase || self.policy.as_ref().is_some_and(|(_, v)| *v >= h.version) {
            return Ok(());
        }
        let spec = self.envs.env.spec();
        let shape = match h.check(spec.obs_dim + self.settings.skills, spec.act_dim, weights) {
            Ok(shape) => shape,
            Err(e) => {
                tracing::error!(actor = self.id.actor, version = h.version, "refused policy weights: {e}");
                self.latest = None;
                return Ok(());
            }
        };
        self.policy = Some((Policy::from_flat(shape, weights, Device::Cpu)?, h.version));
        self.stats.policy_version = h.version;
        Ok(())
    }

    /// Fill one batch of `batch_steps` steps of every env and send it.
    fn one_batch(&mut self, ports: &Ports, phase: Phase) -> Result<()> {
        let (n, steps) = (self.envs.len(), self.settings.runtime.batch_steps);
        let spec = self.envs.env.spec().clone();
        let mut sample = ports.batches.loan(self.layout.words())?;
        let version = self.policy.as_ref().map_or(0, |(_, v)| *v);
        for step in 0..steps {
            let actions = self.actions(phase);
            self.envs.step(&actions).context("stepping the envs")?;
            let e = &self.envs;
            for i in 0..n {
                let tr = TransitionRef::of_step(&spec, i, e.tag(i), &e.obs, &actions, &e.out);
                self.layout.write_row(sample.payload_mut(), step * n + i, &tr)?;
            }
            let mut starts = ActorStarts { id: self.id, skills: self.settings.skills, phase, rng: &mut self.rng, counters: &mut self.counters };
            self.stats.episodes += self.envs.advance(&mut starts) as u64;
        }
        let mut header = BatchHeader::new(self.id.actor, self.seq, version, self.layout.count as u32, self.shape, phase);
        header.incarnation = self.id.incarnation;
        self.stats_view.borrow_mut().clone_from(&self.stats);
        let t0 = Instant::now();
        // Only until the connection stands is a copy kept, off the hot path after.
        let kept = (!self.connected).then(|| (header, sample.payload().to_vec()));
        let reached = sample.send(header)?;
        self.blocked += t0.elapsed().as_secs_f64();
        if reached == 0 {
            // No learner connected yet (its connection to a new publisher can
            // form a moment after the first send): keep the batch for a resend.
            self.unsent = kept;
        } else {
            self.connected = true;
        }
        self.seq += 1;
        self.stats.batches_sent += 1;
        self.stats.env_steps += (n * steps) as u64;
        Ok(())
    }

    /// Send the batch that reached no subscriber again; true once it is out.
    fn resend(&mut self, ports: &Ports) -> Result<bool> {
        let Some((header, payload)) = &self.unsent else { return Ok(true) };
        if ports.batches.send(*header, payload).context("sending a transition batch again")? == 0 {
            return Ok(false);
        }
        self.unsent = None;
        self.connected = true;
        Ok(true)
    }

    /// Run until the learner says stop or a stop signal arrives.
    pub fn run(mut self, ipc: &RunIpc) -> Result<()> {
        let node = ipc.node(&format!("actor-{}", self.id.actor))?;
        let spec = self.envs.env.spec().clone();
        let qos = self.settings.runtime.qos(self.layout.words(), 0);
        let ports = Ports {
            batches: ipc.batch_publisher(&ipc.transitions(&node, &qos)?, &qos)?,
            policy: ipc.policy_subscriber(&node, &qos)?,
            control: ipc.subscribe(&node, &qos)?,
            report: Rc::new(Reporter::new(ipc, &node, &qos, &format!("actor-{}", self.id.actor))?),
        };
        // A send that backpressure holds up (the learner busy, or paused, or a
        // remote hub's link down) still says every status period that this
        // actor lives and waits: it reads as blocked, not as silent.
        {
            let (report, view) = (ports.report.clone(), self.stats_view.clone());
            let every = Duration::from_secs_f64(self.settings.runtime.status_every);
            let mut last = Instant::now();
            cdp_shared::ipc::while_blocked(move |blocked| {
                if last.elapsed() >= every {
                    let mut s = view.borrow().clone();
                    s.env_steps_per_s = 0.0;
                    s.cpu_cores = 0.0;
                    s.blocked_s = blocked.min(last.elapsed()).as_secs_f64();
                    if let Err(e) = report.status(&Status::Actor(s)) {
                        tracing::warn!("sending a status while blocked: {e:#}");
                    }
                    last = Instant::now();
                }
            });
        }
        tracing::info!(actor = self.id.actor, incarnation = self.id.incarnation, envs = self.envs.len(), env = %spec.name, "actor ready; waiting for the learner");
        let mut last_status = (Instant::now(), 0u64, cdp_shared::runtime::process_cpu_seconds());
        loop {
            if stop_requested() {
                tracing::info!(actor = self.id.actor, "stop signal: leaving");
                return ports.report.warnings();
            }
            if let Some(c) = ports.control.latest()? {
                if c.stop {
                    tracing::info!(actor = self.id.actor, steps = self.stats.env_steps, "the learner says stop");
                    return ports.report.warnings();
                }
                if self.phase != Some(c.phase) {
                    self.enter(&c)?;
                }
            }
            let Some(phase) = self.phase else {
                std::thread::sleep(std::time::Duration::from_millis(5));
                continue;
            };
            self.take_policy(&ports.policy, phase)?;
            // Evaluation only makes sense with the skill policy.
            if phase == Phase::Evaluation && self.policy.is_none() {
                std::thread::sleep(std::time::Duration::from_millis(5));
                continue;
            }
            if !self.resend(&ports)? {
                std::thread::sleep(std::time::Duration::from_millis(1));
                continue;
            }
            self.one_batch(&ports, phase)?;
            let now = Instant::now();
            let dt = now.duration_since(last_status.0).as_secs_f64();
            if dt >= self.settings.runtime.status_every {
                let cpu = cdp_shared::runtime::process_cpu_seconds();
                self.stats.env_steps_per_s = (self.stats.env_steps - last_status.1) as f64 / dt;
                self.stats.blocked_s = std::mem::take(&mut self.blocked);
                self.stats.cpu_cores = (cpu - last_status.2) / dt;
                ports.report.status(&Status::Actor(self.stats.clone()))?;
                last_status = (now, self.stats.env_steps, cpu);
            }
        }
    }
}
