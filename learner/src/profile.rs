//! Where a learner's time goes: seconds and counts per part of its step, per
//! phase. Always on (an `Instant` pair per part, tens of nanoseconds); the
//! step benchmark prints it, and a served run writes it to `runtime.json`.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use cdp_shared::wire::Phase;

/// A part of the learner's work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    /// Taking transitions in: checks, storing them in the buffer.
    Intake,
    /// Drawing a minibatch and building its tensors.
    Sample,
    /// One Adam step of the density model rho(s|z) on the batch.
    DensityStep,
    /// -log rho(s'|z) for the batch (eq. 12, b).
    DensityTerm,
    /// r_hat(s') for the batch (eq. 12, a): cached rows looked up, new ones computed.
    PreferenceTerm,
    /// log q(s'|z) for the batch (eq. 12, c, or eq. 3 in skill learning).
    DiversityTerm,
    /// The SAC update (critics, actor, alpha, targets).
    Sac,
    /// Fitting r_hat on the labels (Bradley-Terry, eqs. 4-5).
    RewardFit,
    /// r_hat on every stored state and S_hat from it (eq. 6).
    Region,
    /// Training the discriminator q_phi (eq. 2).
    Discovery,
    /// Choosing and building preference queries.
    Queries,
    /// Copying the actor's weights out for the actors.
    Publish,
}

impl Part {
    pub const ALL: [Part; 12] = [
        Part::Intake,
        Part::Sample,
        Part::DensityStep,
        Part::DensityTerm,
        Part::PreferenceTerm,
        Part::DiversityTerm,
        Part::Sac,
        Part::RewardFit,
        Part::Region,
        Part::Discovery,
        Part::Queries,
        Part::Publish,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Part::Intake => "intake",
            Part::Sample => "sampling",
            Part::DensityStep => "density update",
            Part::DensityTerm => "-log rho term (eq. 12 b)",
            Part::PreferenceTerm => "r_hat term (eq. 12 a)",
            Part::DiversityTerm => "log q term (eq. 12 c / eq. 3)",
            Part::Sac => "SAC update",
            Part::RewardFit => "reward fit (round)",
            Part::Region => "region estimate (round)",
            Part::Discovery => "discovery (round)",
            Part::Queries => "queries (round)",
            Part::Publish => "policy publish",
        }
    }

    fn index(self) -> usize {
        Part::ALL.iter().position(|&p| p == self).expect("every part is in ALL")
    }
}

/// Seconds and calls of one part in one phase.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub seconds: f64,
    pub calls: u64,
}

/// Seconds per part, for the exploration and the skill-learning phase.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Profile {
    phases: [[Timing; Part::ALL.len()]; 2],
}

fn phase_index(phase: Phase) -> usize {
    match phase {
        Phase::Exploration => 0,
        Phase::SkillLearning | Phase::Evaluation => 1,
    }
}

impl Profile {
    /// Add `seconds` to `part` in `phase`.
    pub fn add(&mut self, phase: Phase, part: Part, seconds: f64) {
        let t = &mut self.phases[phase_index(phase)][part.index()];
        t.seconds += seconds;
        t.calls += 1;
    }

    /// Run `f`, adding its time to `part` in `phase`.
    pub fn time<T>(&mut self, phase: Phase, part: Part, f: impl FnOnce() -> T) -> T {
        let start = Instant::now();
        let out = f();
        self.add(phase, part, start.elapsed().as_secs_f64());
        out
    }

    pub fn get(&self, phase: Phase, part: Part) -> Timing {
        self.phases[phase_index(phase)][part.index()]
    }

    /// Seconds of every part in `phase`.
    pub fn total(&self, phase: Phase) -> f64 {
        self.phases[phase_index(phase)].iter().map(|t| t.seconds).sum()
    }

    /// Every part with time in it, by phase name, for reports (`runtime.json`).
    pub fn to_json(&self) -> serde_json::Value {
        let mut out = serde_json::Map::new();
        for (phase, name) in [(Phase::Exploration, "exploration"), (Phase::SkillLearning, "skill_learning")] {
            let parts: serde_json::Map<String, serde_json::Value> = Part::ALL
                .iter()
                .filter(|&&p| self.get(phase, p).calls > 0)
                .map(|&p| (p.name().to_string(), serde_json::json!({ "seconds": self.get(phase, p).seconds, "calls": self.get(phase, p).calls })))
                .collect();
            out.insert(name.into(), parts.into());
        }
        out.into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_add_up_per_phase() {
        let mut p = Profile::default();
        p.add(Phase::Exploration, Part::Sac, 0.25);
        p.add(Phase::Exploration, Part::Sac, 0.5);
        p.add(Phase::SkillLearning, Part::Sample, 1.0);
        p.add(Phase::Evaluation, Part::Sample, 1.0); // evaluation counts as the skill phase
        assert_eq!(p.get(Phase::Exploration, Part::Sac), Timing { seconds: 0.75, calls: 2 });
        assert_eq!(p.get(Phase::SkillLearning, Part::Sample), Timing { seconds: 2.0, calls: 2 });
        assert_eq!((p.total(Phase::Exploration), p.total(Phase::SkillLearning)), (0.75, 2.0));
        let j = p.to_json();
        assert_eq!(j["exploration"]["SAC update"]["calls"], 2);
        assert!(j["exploration"].get("sampling").is_none(), "a part never timed is left out");
    }
}
