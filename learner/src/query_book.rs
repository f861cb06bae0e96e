//! The book of preference queries: which are out with a teacher, their ids,
//! the label budget and their expiry. No learning and no network here: the
//! learner asks through it, the teacher's answers and the journal's entries
//! come back through it.
//!
//! ```text
//! room(per_round)      how many a round may ask: min(per round, budget - used - pending)
//! ask(build)           new queries, ids from next_id on, pending and not yet sent
//! take_unsent          each pending query handed out once ...
//! resend_all           ... and again after a labeler restarted (and after a restore)
//! resend_overdue       ... and again while unanswered, every `after` (a query or its answer
//!                      lost on a link between hosts: the labeler answers a query once, and
//!                      sends its answer again when the query comes again)
//! answer(id)           the query leaves the book; the label counts against the budget (skips too);
//!                      a second answer to it is a duplicate, told apart from a wrong id
//! expire(now)          those asked expire_after env steps ago or more leave unanswered
//! ```
//!
//! Serialised into the learner's checkpoint with its queries; the budget and
//! the expiry come from the configuration (`preference.budget`,
//! `preference.expire_after`) each time the book is made or restored.

use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use cdp_shared::wire::Query;
use serde::{Deserialize, Serialize};

/// A query out with a teacher.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Pending {
    query: Query,
    /// When this process last handed it out. Not saved: a restored book
    /// hands every pending query out again, since an answer on its way to
    /// the process that saved it (after the checkpoint, before the journal
    /// took it) was lost with that process, and the labeler answers a query
    /// it has answered already by sending that answer again.
    #[serde(skip)]
    sent_at: Option<Instant>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QueryBook {
    /// Answers taken (skipped ones too: they cost a label).
    labels_used: usize,
    pending: Vec<Pending>,
    /// The id of the next query asked.
    next_query_id: u64,
    #[serde(skip)]
    budget: usize,
    /// Env steps a query may wait for its answer; 0: for ever.
    #[serde(skip)]
    expire_after: u64,
}

impl QueryBook {
    pub fn new(budget: usize, expire_after: u64) -> Self {
        Self { labels_used: 0, pending: Vec::new(), next_query_id: 0, budget, expire_after }
    }

    /// After a restore: the budget and expiry of this run's configuration.
    pub fn set_terms(&mut self, budget: usize, expire_after: u64) {
        (self.budget, self.expire_after) = (budget, expire_after);
    }

    pub fn labels_used(&self) -> usize {
        self.labels_used
    }

    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    pub fn next_id(&self) -> u64 {
        self.next_query_id
    }

    /// How many queries a round may ask: at most `per_round`, and no more
    /// than the budget leaves after the answers taken and those still out.
    pub fn room(&self, per_round: usize) -> usize {
        per_round.min(self.budget.saturating_sub(self.labels_used + self.pending.len()))
    }

    /// Add `n` new queries, `make(id)` building each from its id.
    pub fn ask(&mut self, n: usize, mut make: impl FnMut(u64) -> Query) {
        for _ in 0..n {
            let query = make(self.next_query_id);
            self.next_query_id += 1;
            self.pending.push(Pending { query, sent_at: None });
        }
    }

    /// The pending queries not handed out yet (each once).
    pub fn take_unsent(&mut self) -> Vec<Query> {
        self.take_unsent_at(Instant::now())
    }

    /// [`Self::take_unsent`], handed out at `now`.
    fn take_unsent_at(&mut self, now: Instant) -> Vec<Query> {
        self.pending
            .iter_mut()
            .filter(|p| p.sent_at.is_none())
            .map(|p| {
                p.sent_at = Some(now);
                p.query.clone()
            })
            .collect()
    }

    /// Hand every pending query out again (a labeler restarted and lost them).
    pub fn resend_all(&mut self) {
        self.pending.iter_mut().for_each(|p| p.sent_at = None);
    }

    /// Hand out again each pending query handed out `after` or longer
    /// before `now` and still unanswered; how many.
    pub fn resend_overdue(&mut self, now: Instant, after: Duration) -> usize {
        let mut n = 0;
        for p in self.pending.iter_mut().filter(|p| p.sent_at.is_some_and(|t| now.saturating_duration_since(t) >= after)) {
            p.sent_at = None;
            n += 1;
        }
        n
    }

    /// Take the answer to query `id`: the query leaves the book and a label
    /// is used. A query asked before and no longer pending (answered, or
    /// expired) is a [`Duplicate`] error; an id never asked, another error.
    pub fn answer(&mut self, id: u64) -> Result<Query> {
        let Some(pos) = self.pending.iter().position(|p| p.query.id == id) else {
            if id < self.next_query_id {
                return Err(Duplicate(id).into());
            }
            bail!("no query {id} was asked (the newest is {})", self.next_query_id as i128 - 1);
        };
        self.labels_used += 1;
        Ok(self.pending.remove(pos).query)
    }

    /// Drop the queries asked `expire_after` env steps before `now` or
    /// earlier; returns their ids (none when `expire_after` is 0).
    pub fn expire(&mut self, now: u64) -> Vec<u64> {
        if self.expire_after == 0 {
            return Vec::new();
        }
        let after = self.expire_after;
        let (expired, kept): (Vec<Pending>, Vec<Pending>) = std::mem::take(&mut self.pending).into_iter().partition(|p| now >= p.query.asked_at + after);
        self.pending = kept;
        expired.into_iter().map(|p| p.query.id).collect()
    }

    /// A query of the journal asked after this book's state: pending again
    /// (to be handed out once more), and the next id after it.
    pub fn take_back(&mut self, query: Query) {
        self.next_query_id = self.next_query_id.max(query.id + 1);
        self.pending.push(Pending { query, sent_at: None });
    }

    pub fn is_pending(&self, id: u64) -> bool {
        self.pending.iter().any(|p| p.query.id == id)
    }

    /// Drop query `id` without an answer (the journal says it expired).
    pub fn drop_query(&mut self, id: u64) {
        self.pending.retain(|p| p.query.id != id);
    }
}

/// An answer to a query that was answered (or expired) already: a labeler
/// sending its answer again after the query came again. Not counted twice.
#[derive(Debug)]
pub struct Duplicate(pub u64);

impl std::fmt::Display for Duplicate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "query {} was answered (or expired) already", self.0)
    }
}

impl std::error::Error for Duplicate {}

#[cfg(test)]
mod tests {
    use super::*;
    use cdp_shared::wire::Segment;

    fn query(id: u64, asked_at: u64) -> Query {
        let seg = Segment { obs: vec![0.0], states: vec![0.0], true_rewards: vec![0.0] };
        Query { id, asked_at, left: seg.clone(), right: seg }
    }

    #[test]
    fn the_budget_counts_answers_and_queries_still_out() {
        let mut b = QueryBook::new(5, 0);
        assert_eq!(b.room(3), 3);
        b.ask(3, |id| query(id, 10));
        assert_eq!((b.room(3), b.pending(), b.next_id()), (2, 3, 3));
        b.answer(1).unwrap();
        assert_eq!((b.labels_used(), b.room(3)), (1, 2), "1 answered, 2 out, of 5");
        assert!(b.answer(1).is_err_and(|e| e.is::<Duplicate>()), "an answered query took a second answer");
        assert!(b.answer(99).is_err_and(|e| !e.is::<Duplicate>()), "a query never asked took an answer, or read as a duplicate");
        b.ask(2, |id| query(id, 20));
        assert_eq!(b.room(3), 0, "the budget is spent: 1 answered, 4 out");
        assert_eq!(b.next_id(), 5);
    }

    #[test]
    fn queries_go_out_once_and_again_after_a_resend() {
        let mut b = QueryBook::new(10, 0);
        b.ask(2, |id| query(id, 0));
        assert_eq!(b.take_unsent().len(), 2);
        assert!(b.take_unsent().is_empty());
        b.ask(1, |id| query(id, 0));
        assert_eq!(b.take_unsent().iter().map(|q| q.id).collect::<Vec<_>>(), [2]);
        b.resend_all();
        assert_eq!(b.take_unsent().len(), 3);
    }

    #[test]
    fn unanswered_queries_go_out_again_when_overdue() {
        let mut b = QueryBook::new(10, 0);
        b.ask(2, |id| query(id, 0));
        let (t0, s) = (Instant::now(), Duration::from_secs);
        assert_eq!(b.take_unsent_at(t0).len(), 2);
        let every = s(10);
        assert_eq!(b.resend_overdue(t0 + s(9), every), 0, "re-sent too soon");
        b.answer(0).unwrap();
        assert_eq!(b.resend_overdue(t0 + s(11), every), 1, "only the unanswered one goes again");
        assert_eq!(b.take_unsent_at(t0 + s(11)).iter().map(|q| q.id).collect::<Vec<_>>(), [1]);
        assert_eq!(b.resend_overdue(t0 + s(20), every), 0, "the re-send restarts its clock");
        assert_eq!(b.resend_overdue(t0 + s(21), every), 1);
    }

    #[test]
    fn queries_expire_after_their_steps_and_free_the_budget() {
        let mut b = QueryBook::new(4, 100);
        b.ask(2, |id| query(id, 50));
        b.ask(2, |id| query(id, 120));
        assert_eq!(b.room(4), 0);
        assert!(b.expire(149).is_empty(), "expired a step early");
        assert_eq!(b.expire(150), [0, 1]);
        assert_eq!((b.pending(), b.room(4), b.labels_used()), (2, 2, 0));
        assert!(b.answer(0).is_err(), "an expired query took an answer");
        assert!(QueryBook::new(4, 0).expire(u64::MAX).is_empty());
    }

    #[test]
    fn a_book_restored_takes_back_the_journal_and_keeps_its_terms_from_the_config() {
        let mut b = QueryBook::new(10, 0);
        b.ask(2, |id| query(id, 0));
        assert_eq!(b.take_unsent().len(), 2);
        b.answer(0).unwrap();
        let mut back: QueryBook = serde_json::from_str(&serde_json::to_string(&b).unwrap()).unwrap();
        // Query 1 went out before the save; its answer may have died with the saver.
        assert_eq!(back.take_unsent().iter().map(|q| q.id).collect::<Vec<_>>(), [1], "a restored book hands its pending queries out again");
        assert_eq!(back.room(10), 0, "terms are not part of the state");
        back.set_terms(10, 0);
        assert_eq!((back.labels_used(), back.pending(), back.room(10)), (1, 1, 8));
        back.take_back(query(5, 3));
        assert_eq!(back.next_id(), 6);
        assert!(back.is_pending(5));
        back.drop_query(5);
        assert!(!back.is_pending(5));
    }
}
