//! Preference queries: asking them, their expiry, the answers, and what a
//! restarted learner takes back from its journal.

use super::*;

impl Learner {
    pub(super) fn ask_queries(&mut self) -> Result<()> {
        let start = std::time::Instant::now();
        let asked = self.build_queries();
        self.profile.add(self.st.phase, Part::Queries, start.elapsed().as_secs_f64());
        asked
    }

    fn build_queries(&mut self) -> Result<()> {
        let p = self.config.preference.clone();
        let n = self.st.queries.room(p.queries_per_round);
        let h = p.segment_len;
        let pool = match p.selection {
            cdp_shared::schema::QuerySelection::Uniform => n,
            _ => n * p.pool_factor,
        };
        let mut pairs = Vec::with_capacity(pool);
        for _ in 0..pool {
            match (self.replay.sample_segment(&mut self.st.rng, h), self.replay.sample_segment(&mut self.st.rng, h)) {
                (Some(a), Some(b)) => pairs.push((a, b)),
                _ => {
                    tracing::warn!(segment_len = h, "no stored episode is long enough for a query yet");
                    return Ok(());
                }
            }
        }
        let chosen = if pool > n {
            let stack = |pick: fn(&(SegmentRef, SegmentRef)) -> SegmentRef| {
                let v: Vec<f32> = pairs.iter().flat_map(|pr| self.replay.segment_obs(pick(pr)).to_vec()).collect();
                Tensor::from_slice(&v).reshape([pool as i64, h as i64, self.spec.obs_dim as i64]).to_device(self.device)
            };
            let (s0, s1) = (stack(|p| p.0), stack(|p| p.1));
            self.reward_model.select(p.selection, &s0, &s1, n)
        } else {
            (0..n).collect()
        };
        let segment = |r: &Replay, s: SegmentRef| Segment {
            obs: r.segment_obs(s).to_vec(),
            states: r.segment_states(s).to_vec(),
            true_rewards: r.segment_true_rewards(s).to_vec(),
        };
        let asked_at = self.st.explore_steps;
        let mut chosen = chosen.into_iter();
        let count = chosen.len();
        self.st.queries.ask(count, |id| {
            let (a, b) = pairs[chosen.next().expect("one chosen pair per query")];
            Query { id, asked_at, left: segment(&self.replay, a), right: segment(&self.replay, b) }
        });
        self.st.reward_rounds += 1;
        self.events.push(Event::QueriesAsked { round: self.st.reward_rounds, count: n, at_step: self.st.explore_steps });
        Ok(())
    }

    /// Drop the queries unanswered for `preference.expire_after` env steps.
    pub(super) fn expire_queries(&mut self) {
        let now = self.st.explore_steps;
        let ids = self.st.queries.expire(now);
        if !ids.is_empty() {
            tracing::info!(count = ids.len(), at_step = now, "queries expired unanswered");
            self.events.push(Event::QueriesExpired { ids, at_step: now });
        }
    }

    /// Take back what a served run's journal holds beyond this learner's state
    /// (a fresh learner, or one restored from an older checkpoint): queries
    /// asked since become pending again (to be handed out once more), then
    /// answers and expiries apply as they did. Returns the labels taken.
    pub fn replay_journal(&mut self, entries: &[crate::journal::Entry]) -> Result<usize> {
        use crate::journal::Entry;
        let mut labels = 0;
        let mut round_at = None; // the step of the last round replayed (one round asks at one step)
        for entry in entries {
            match entry {
                Entry::Asked(q) if q.id >= self.st.queries.next_id() => {
                    // The round that asked it ran (a round runs when explore_steps reaches it).
                    let s = &self.config.schedule;
                    while self.st.next_reward_round <= q.asked_at && self.st.next_reward_round <= s.explore_steps {
                        self.st.next_reward_round += s.reward_every;
                    }
                    if round_at != Some(q.asked_at) {
                        round_at = Some(q.asked_at);
                        self.st.reward_rounds += 1;
                    }
                    self.st.queries.take_back(q.clone());
                }
                Entry::Asked(_) => {} // in this state already
                Entry::Answered { query, answer } => {
                    if self.st.queries.is_pending(*query) {
                        self.answer(*query, *answer)?;
                        labels += 1;
                    }
                }
                Entry::Expired { query } => self.st.queries.drop_query(*query),
            }
        }
        Ok(labels)
    }

    /// The queries not yet handed out (each once); they stay pending until answered.
    pub fn take_queries(&mut self) -> Vec<Query> {
        self.st.queries.take_unsent()
    }

    /// Hand every pending query out again (a labeler restarted and lost them).
    pub fn resend_pending(&mut self) {
        self.st.queries.resend_all();
    }

    /// Hand out again the pending queries handed out `after` ago or longer; how many.
    pub fn resend_overdue(&mut self, after: std::time::Duration) -> usize {
        self.st.queries.resend_overdue(std::time::Instant::now(), after)
    }

    /// Queries waiting for an answer.
    pub fn pending_queries(&self) -> usize {
        self.st.queries.pending()
    }

    /// Record a teacher's answer. Unknown or already answered ids are an
    /// error (`query_book::Duplicate` for the second).
    pub fn answer(&mut self, id: u64, answer: Answer) -> Result<()> {
        let q = self.st.queries.answer(id)?; // skipped answers count against the budget too
        if let Some(y0) = answer.target() {
            self.prefs.push(&q.left.obs, &q.right.obs, y0);
            self.st.answered_unfitted += 1;
        }
        Ok(())
    }
}
