//! The writing of a run's report (eval.json): its types are the schema's
//! (`cdp_shared::schema::report`).

use cdp_shared::schema::report::{EvalReport, Machine, RunSummary, TrainingReturns};

use crate::algorithm::Learner;

/// This machine, training on `device` with bfloat16 matmuls on or off.
pub fn machine_here(device: tch::Device, bf16_matmul: bool) -> Machine {
    Machine { cpu: crate::cpu::model_name(), cores: crate::cpu::cores(), device: format!("{device:?}"), bf16_matmul }
}

/// The report of `learner`'s finished run, evaluated as `eval` on `machine`.
pub fn summary(learner: &Learner, eval: EvalReport, machine: Machine) -> RunSummary {
    RunSummary {
        eval,
        progress: learner.progress(),
        events: learner.history().to_vec(),
        wall_seconds: learner.wall_seconds(),
        returns: TrainingReturns { exploration: learner.explore_returns().to_vec(), skill_learning: learner.skill_returns().to_vec() },
        config: Some(learner.config().to_toml()),
        machine: Some(machine),
        rescored_from: None,
    }
}

/// The seed of the evaluation's episodes: the run's seed, moved away from
/// the seeds its training envs use.
pub fn eval_seed(config: &cdp_shared::schema::RunConfig) -> u64 {
    config.seed.wrapping_add(1_000_003)
}
