//! Intake of the transition batches other processes send: refuse and count,
//! never die, on anything a batch may carry.
//!
//! ```text
//! header   protocol, obs/act/state dims, skill count K    -> refused (reason)
//! payload  length the header implies                      -> refused "length"
//! rows     every t < episode_len, every z < K             -> refused "t" / "z"
//! owner    an older incarnation of an actor id than the
//!          newest seen (one superseded by a restart or a
//!          takeover, still sending)                       -> counted fenced, ignored
//! sequence gap in (actor, incarnation) seq numbers        -> counted lost, batch kept
//!          a number seen before                           -> counted duplicated, ignored
//!          a missing number arriving late                 -> no longer lost, batch kept
//! phase    collected in another phase than the learner's  -> counted stale, ignored
//! lag      learner's policy version - the batch's         -> mean and max in status
//! ```
//!
//! A refused batch changes nothing but the counters: `batches_refused` and
//! `batches_refused_by` (reason -> batches) in the status and runtime.json.
//! One whose header passed (only its payload is wrong) and that is the next
//! of its actor's sequence moves the sequence on, so it is not also counted
//! lost. Each cause is logged once per actor, naming it; repeats are counted.
//!
//! So one actor id feeds the learner from one process at a time: once a
//! batch of incarnation i of an id arrived, nothing of an incarnation below
//! i is taken, however late it comes (a host cut off by a partition whose
//! actors were started elsewhere meanwhile).

use std::collections::{BTreeMap, HashMap, HashSet};

use cdp_shared::wire::{ActorIntake, BatchHeader, BatchShape, LearnerStatus, Phase};

use crate::replay::Transition;

/// What became of one batch.
pub(super) enum Taken<'a> {
    /// Refused: nothing of it is used.
    Refused,
    /// Of an earlier phase, an older incarnation or a number seen before: ignored.
    Stale,
    /// Its transitions, checked.
    Batch(Vec<Transition<'a>>),
}

/// Counters of the batches received, and the checks every batch passes.
pub(super) struct Intake {
    shape: BatchShape,
    episode_len: u32,
    /// A restarted learner counts each sequence from the first batch it sees.
    restart: bool,
    /// Policy versions above this one were chosen by this learner incarnation's weights.
    version_floor: u64,
    /// The sequence numbers seen per (actor, incarnation).
    seqs: HashMap<(u32, u32), Sequence>,
    /// The newest incarnation seen per actor id.
    owner: HashMap<u32, u32>,
    /// What was taken, lost and duplicated per (actor, incarnation), and its lag.
    pub(super) per_actor: BTreeMap<(u32, u32), PerActor>,
    refused_by: BTreeMap<&'static str, u64>,
    /// (actor, reason) already logged.
    logged: HashSet<(u32, &'static str)>,
    /// Policy lag since the last status: sum and count.
    pub(super) lag_sum: f64,
    pub(super) lag_n: u64,
    /// The same over the whole run (runtime.json).
    run_lag: (f64, u64),
    pub(super) status: LearnerStatus,
}

impl Intake {
    /// The mean policy lag over every batch of the run (0 before the first).
    pub(super) fn run_lag_mean(&self) -> f64 {
        if self.run_lag.1 > 0 { self.run_lag.0 / self.run_lag.1 as f64 } else { 0.0 }
    }

    pub(super) fn new(shape: BatchShape, episode_len: usize, restart: bool, version_floor: u64) -> Self {
        Self {
            shape,
            episode_len: episode_len as u32,
            restart,
            version_floor,
            seqs: HashMap::new(),
            owner: HashMap::new(),
            per_actor: BTreeMap::new(),
            refused_by: BTreeMap::new(),
            logged: HashSet::new(),
            lag_sum: 0.0,
            lag_n: 0,
            run_lag: (0.0, 0),
            status: LearnerStatus::default(),
        }
    }

    /// Check one batch `h` + `payload` received while the learner is in
    /// `phase` at policy `version`.
    pub(super) fn take<'a>(&mut self, h: &BatchHeader, payload: &'a [f32], phase: Phase, version: u64) -> Taken<'a> {
        let key = (h.actor, h.incarnation);
        let trs = match self.check(h, payload) {
            Ok(trs) => trs,
            Err((reason, why)) => {
                if h.check(self.shape).is_ok() {
                    // Its number is used up: not lost, and not new if it comes again.
                    self.note_seq(key, h.seq);
                }
                self.status.batches_refused += 1;
                *self.refused_by.entry(reason).or_insert(0) += 1;
                self.status.batches_refused_by = self.refused_by.iter().map(|(r, n)| (r.to_string(), *n)).collect();
                self.log_once(h, reason, || format!("refused a transition batch ({reason}): {why}"));
                return Taken::Refused;
            }
        };
        let newest = *self.owner.entry(h.actor).and_modify(|i| *i = (*i).max(h.incarnation)).or_insert(h.incarnation);
        if h.incarnation < newest {
            self.status.batches_fenced += 1;
            self.log_once(h, "fenced", || {
                format!("ignored a batch of incarnation {} of actor {}: incarnation {newest} of it runs now (the older one is still sending)", h.incarnation, h.actor)
            });
            return Taken::Stale;
        }
        if !self.note_seq(key, h.seq) {
            self.status.batches_duplicated += 1;
            self.per_actor.entry(key).or_default().duplicated += 1;
            self.log_once(h, "duplicated", || {
                format!("ignored batch {} of actor {} incarnation {}: its number came before (a duplicate, or two processes sending as one actor)", h.seq, h.actor, h.incarnation)
            });
            return Taken::Stale;
        }
        self.per_actor.entry(key).or_default().taken += 1;
        if Phase::from_code(h.phase).ok() != Some(phase) {
            self.status.batches_stale += 1;
            return Taken::Stale;
        }
        if h.policy_version > self.version_floor {
            let lag = version.saturating_sub(h.policy_version);
            self.lag_sum += lag as f64;
            self.lag_n += 1;
            self.run_lag = (self.run_lag.0 + lag as f64, self.run_lag.1 + 1);
            let per = self.per_actor.entry(key).or_default();
            per.lag = (per.lag.0 + lag as f64, per.lag.1 + 1);
            self.status.policy_lag_max = self.status.policy_lag_max.max(lag);
        }
        Taken::Batch(trs)
    }

    /// The numbers seen of `key`, made at its first batch `seq`: every
    /// incarnation counts from 0, so a batch lost before its first one counts
    /// too (for a restarted learner, from the first batch it sees).
    fn sequence(&mut self, key: (u32, u32), seq: u64) -> &mut Sequence {
        let restart = self.restart;
        self.seqs.entry(key).or_insert_with(|| Sequence::new(if restart { seq } else { 0 }))
    }

    /// Note batch number `seq` of `key` and count the numbers it skips as
    /// lost (one that was counted lost and comes late, no longer); false for
    /// a number seen before.
    fn note_seq(&mut self, key: (u32, u32), seq: u64) -> bool {
        let arrival = self.sequence(key, seq).mark(seq);
        let per = self.per_actor.entry(key).or_default();
        match arrival {
            Arrival::Next { skipped } => {
                self.status.batches_lost += skipped;
                per.lost += skipped;
            }
            Arrival::Late => {
                self.status.batches_lost -= 1;
                per.lost -= 1;
            }
            Arrival::Again => return false,
        }
        true
    }

    /// What was taken of each (actor, incarnation), for the status.
    pub(super) fn actor_intake(&self) -> Vec<ActorIntake> {
        self.per_actor
            .iter()
            .map(|(&(actor, incarnation), p)| ActorIntake {
                actor,
                incarnation,
                taken: p.taken,
                lost: p.lost,
                duplicated: p.duplicated,
                policy_lag_mean: if p.lag.1 > 0 { p.lag.0 / p.lag.1 as f64 } else { 0.0 },
            })
            .collect()
    }

    /// Log `what` once per actor and cause; repeats are only counted.
    fn log_once(&mut self, h: &BatchHeader, cause: &'static str, what: impl FnOnce() -> String) {
        if self.logged.insert((h.actor, cause)) {
            tracing::error!(actor = h.actor, incarnation = h.incarnation, "{} (this actor's further batches of this kind are counted, not logged)", what());
        }
    }

    /// The batch's transitions, or (reason, what is wrong).
    fn check<'a>(&self, h: &BatchHeader, payload: &'a [f32]) -> Result<Vec<Transition<'a>>, (&'static str, String)> {
        h.check(self.shape).map_err(|e| (e.reason(), e.to_string()))?;
        let l = h.layout();
        if payload.len() != l.words() {
            return Err(("length", format!("payload of {} words, its header's {} transitions need {}", payload.len(), l.count, l.words())));
        }
        let mut trs = Vec::with_capacity(l.count);
        for i in 0..l.count {
            let tr = l.read(payload, i).map_err(|e| (e.reason(), e.to_string()))?;
            if tr.t >= self.episode_len {
                return Err(("t", format!("transition {i} (seq {}) at step t = {}, past the episode's {} steps", h.seq, tr.t, self.episode_len)));
            }
            if tr.z >= self.shape.skills {
                return Err(("z", format!("transition {i} (seq {}) of skill z = {}, the run has K = {}", h.seq, tr.z, self.shape.skills)));
            }
            trs.push(tr);
        }
        Ok(trs)
    }
}

/// The counters of one (actor, incarnation).
#[derive(Default)]
pub(super) struct PerActor {
    pub(super) taken: u64,
    lost: u64,
    duplicated: u64,
    /// Policy lag over the run: sum and count.
    lag: (f64, u64),
}

/// The sequence numbers of one (actor, incarnation) seen so far: the next
/// one expected and the gaps before it (numbers not yet seen, counted lost).
struct Sequence {
    next: u64,
    /// Gaps as start -> end (exclusive), at most [`GAPS_KEPT`] of them: a
    /// number of an older gap than those, arriving, counts as seen before.
    gaps: BTreeMap<u64, u64>,
}

/// Gaps a sequence remembers (a batch that arrives later than this many
/// losses after it is taken as a duplicate, and stays counted lost).
const GAPS_KEPT: usize = 1024;

/// How a batch's number relates to those seen before.
#[derive(Debug, PartialEq, Eq)]
enum Arrival {
    /// At or past the next expected, `skipped` numbers past it.
    Next { skipped: u64 },
    /// A number of a gap: counted lost before, here now.
    Late,
    /// A number seen before.
    Again,
}

impl Sequence {
    fn new(first: u64) -> Self {
        Self { next: first, gaps: BTreeMap::new() }
    }

    fn mark(&mut self, seq: u64) -> Arrival {
        if seq >= self.next {
            let skipped = seq - self.next;
            if skipped > 0 {
                self.gaps.insert(self.next, seq);
                if self.gaps.len() > GAPS_KEPT {
                    self.gaps.pop_first();
                }
            }
            self.next = seq + 1;
            return Arrival::Next { skipped };
        }
        let Some((&start, &end)) = self.gaps.range(..=seq).next_back() else { return Arrival::Again };
        if seq >= end {
            return Arrival::Again;
        }
        self.gaps.remove(&start);
        if start < seq {
            self.gaps.insert(start, seq);
        }
        if seq + 1 < end {
            self.gaps.insert(seq + 1, end);
        }
        Arrival::Late
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::wire::{BatchLayout, TransitionRef};

    const SHAPE: BatchShape = BatchShape { obs_dim: 2, act_dim: 1, state_dim: 2, skills: 4 };

    fn batch(seq: u64, t: u32, z: u32) -> (BatchHeader, Vec<f32>) {
        let h = BatchHeader::new(1, seq, 0, 2, SHAPE, Phase::Exploration);
        let l: BatchLayout = h.layout();
        let mut payload = vec![0.0; l.words()];
        let tr = TransitionRef { episode: 3, t, z, obs: &[0.0, 0.0], action: &[0.0], next_obs: &[0.0, 0.0], state: &[0.0, 0.0], reward: 0.0 };
        l.write(&mut payload, [tr, TransitionRef { t: 0, z: 0, ..tr }].into_iter()).unwrap();
        (h, payload)
    }

    fn refused(i: &mut Intake, h: &BatchHeader, payload: &[f32]) -> bool {
        matches!(i.take(h, payload, Phase::Exploration, 0), Taken::Refused)
    }

    #[test]
    fn every_malformed_batch_is_refused_and_counted_by_reason() {
        let mut i = Intake::new(SHAPE, 100, false, 0);
        let (h, p) = batch(0, 99, 3);
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 0), Taken::Batch(trs) if trs.len() == 2));
        let (h, p) = batch(1, 100, 0);
        assert!(refused(&mut i, &h, &p), "t = episode_len");
        let (h, p) = batch(2, 0, 4);
        assert!(refused(&mut i, &h, &p), "z = K");
        let (h, p) = batch(3, 0, 0);
        assert!(refused(&mut i, &h, &p[1..]), "a short payload");
        let mut long = p.clone();
        long.push(0.0);
        assert!(refused(&mut i, &h, &long), "a long payload");
        assert!(refused(&mut i, &BatchHeader { skills: 10, ..h }, &p), "another K");
        assert!(refused(&mut i, &BatchHeader { protocol: 1, ..h }, &p), "another protocol");
        assert!(refused(&mut i, &BatchHeader { count: 1 << 30, ..h }, &p), "a count the payload does not hold");
        assert_eq!(i.status.batches_refused, 7);
        let by: BTreeMap<String, u64> = i.status.batches_refused_by.iter().cloned().collect();
        assert_eq!(by, [("length", 3), ("protocol", 1), ("skills", 1), ("t", 1), ("z", 1)].into_iter().map(|(r, n)| (r.to_string(), n)).collect());
        // Seqs 1-3 were refused, not lost: the next good one, seq 4, follows on.
        let (h, p) = batch(4, 5, 1);
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 0), Taken::Batch(_)));
        assert_eq!(i.status.batches_lost, 0);
        assert_eq!(i.per_actor[&(1, 0)].taken, 2);
        // A gap is still a loss.
        let (h, p) = batch(9, 5, 1);
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 0), Taken::Batch(_)));
        assert_eq!(i.status.batches_lost, 4);
        // A refused number that comes again is not new.
        let (h, p) = batch(2, 0, 0);
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 0), Taken::Stale));
        assert_eq!((i.status.batches_duplicated, i.status.batches_lost), (1, 4));
    }

    /// Numbers arriving out of order, twice, and after a gap: each batch is
    /// taken once, and only what never came counts lost.
    #[test]
    fn duplicates_are_dropped_and_late_batches_uncount_their_loss() {
        let mut i = Intake::new(SHAPE, 100, false, 0);
        let take = |i: &mut Intake, seq| matches!(i.take(&batch(seq, 1, 1).0, &batch(seq, 1, 1).1, Phase::Exploration, 0), Taken::Batch(_));
        assert!(take(&mut i, 0));
        assert!(take(&mut i, 4), "after a gap of 3");
        assert_eq!(i.status.batches_lost, 3);
        assert!(take(&mut i, 2), "late");
        assert_eq!(i.status.batches_lost, 2);
        assert!(!take(&mut i, 2), "2 again");
        assert!(!take(&mut i, 4), "4 again");
        assert!(!take(&mut i, 0), "0 again");
        assert_eq!(i.status.batches_duplicated, 3);
        let per = &i.actor_intake()[0];
        assert_eq!((per.actor, per.taken, per.lost, per.duplicated), (1, 3, 2, 3), "the actor's own counts follow the run's");
        assert!(take(&mut i, 1) && take(&mut i, 3) && take(&mut i, 5));
        assert_eq!((i.status.batches_lost, i.per_actor[&(1, 0)].taken), (0, 6));
        // The next expected number never moves back: 6 is still new.
        assert!(take(&mut i, 6));
        assert_eq!(i.status.batches_lost, 0);
    }

    /// Once an actor's incarnation 1 sent, its incarnation 0 is fenced off:
    /// an old process still sending after its id was started elsewhere.
    #[test]
    fn an_older_incarnation_is_fenced_off() {
        let mut i = Intake::new(SHAPE, 100, false, 0);
        let of = |inc: u32, seq| {
            let (h, p) = batch(seq, 1, 1);
            (BatchHeader { incarnation: inc, ..h }, p)
        };
        let (h, p) = of(0, 0);
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 0), Taken::Batch(_)));
        let (h, p) = of(1, 0);
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 0), Taken::Batch(_)));
        for seq in 1..4 {
            let (h, p) = of(0, seq);
            assert!(matches!(i.take(&h, &p, Phase::Exploration, 0), Taken::Stale));
        }
        let (h, p) = of(1, 1);
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 0), Taken::Batch(_)));
        assert_eq!((i.status.batches_fenced, i.status.batches_lost, i.status.batches_duplicated), (3, 0, 0));
        // Another actor id is not touched.
        let (h, p) = of(0, 0);
        assert!(matches!(i.take(&BatchHeader { actor: 2, ..h }, &p, Phase::Exploration, 0), Taken::Batch(_)));
    }

    #[test]
    fn batches_of_another_phase_are_stale_and_lag_is_measured() {
        let mut i = Intake::new(SHAPE, 100, false, 0);
        let (h, p) = batch(0, 1, 1);
        assert!(matches!(i.take(&h, &p, Phase::SkillLearning, 0), Taken::Stale));
        assert_eq!(i.status.batches_stale, 1);
        let (h, p) = batch(1, 1, 1);
        let h = BatchHeader { policy_version: 5, ..h };
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 8), Taken::Batch(_)));
        assert_eq!((i.lag_n, i.status.policy_lag_max), (1, 3));
        // A status takes the period's lag; the run's goes on (lags 3 and 1: mean 2).
        (i.lag_sum, i.lag_n) = (0.0, 0);
        let (h, p) = batch(2, 1, 1);
        let h = BatchHeader { policy_version: 7, ..h };
        assert!(matches!(i.take(&h, &p, Phase::Exploration, 8), Taken::Batch(_)));
        assert_eq!((i.lag_sum, i.lag_n, i.run_lag_mean()), (1.0, 1, 2.0));
    }
}
