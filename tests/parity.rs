//! Our HalfCheetah against Gymnasium's HalfCheetah-v5, step for step.

use cdp_shared::env::{HalfCheetah, HalfCheetahConfig, HalfCheetahTask, StepBatch, VecEnv};
use cdp_tests::run_python_json;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

const STEPS: usize = 200;
const TOL: f64 = 1e-6;

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().expect("array").iter().map(|x| x.as_f64().expect("number")).collect()
}

/// Largest difference between our f32 value and the f64 reference, measured
/// after rounding the reference to f32 (what our buffers hold): identical
/// physics gives 0; a real divergence grows far past 1e-6 within a few steps.
fn max_diff(ours: &[f32], reference: &[f64]) -> f64 {
    assert_eq!(ours.len(), reference.len());
    ours.iter().zip(reference).map(|(&a, &b)| (f64::from(a) - f64::from(b as f32)).abs()).fold(0.0, f64::max)
}

#[test]
fn half_cheetah_matches_gymnasium_v5() {
    let mut rng = StdRng::seed_from_u64(2023);
    let actions: Vec<[f32; 6]> = (0..STEPS).map(|_| std::array::from_fn(|_| rng.random_range(-1.0f32..1.0))).collect();
    let reference = run_python_json("python/half_cheetah_v5_reference.py", &json!({ "actions": actions }))
        .expect("the Gymnasium reference rollout");

    let config = HalfCheetahConfig { task: HalfCheetahTask::Run, reset_noise_scale: 0.0, episode_len: 1000, ..Default::default() };
    let mut env = HalfCheetah::new(config, 1, 0).expect("HalfCheetah");
    let spec = env.spec().clone();
    assert_eq!((spec.obs_dim, spec.act_dim, spec.dt), (17, 6, 0.05));
    let mut obs = vec![0.0; 17];
    env.reset_all(&mut obs).unwrap();
    assert!(max_diff(&obs, &floats(&reference["obs0"])) <= TOL);

    let mut out = StepBatch::new(&spec, 1);
    let (mut worst_obs, mut worst_reward, mut worst_forward) = (0.0f64, 0.0f64, 0.0f64);
    for (t, a) in actions.iter().enumerate() {
        env.step(a, &mut out).unwrap();
        worst_obs = worst_obs.max(max_diff(&out.next_obs, &floats(&reference["obs"][t])));
        let r_ref = reference["reward"][t].as_f64().unwrap();
        worst_reward = worst_reward.max(max_diff(&out.reward, &[r_ref]));
        // Forward reward = reward + control cost (weight 0.1), as Gymnasium's info["reward_forward"].
        let ctrl: f64 = a.iter().map(|&u| f64::from(u) * f64::from(u)).sum();
        let forward = f64::from(out.reward[0]) + 0.1 * ctrl;
        let f_ref = reference["reward_forward"][t].as_f64().unwrap();
        worst_forward = worst_forward.max((forward - f_ref).abs() / f_ref.abs().max(1.0));
        assert!((f64::from(out.state[0]) - reference["x_position"][t].as_f64().unwrap()).abs() <= TOL);
    }
    eprintln!("parity over {STEPS} steps: max |obs diff| {worst_obs:.3e}, max |reward diff| {worst_reward:.3e}, max rel forward diff {worst_forward:.3e}");
    assert!(worst_obs <= TOL, "observations differ by {worst_obs}");
    assert!(worst_reward <= TOL, "rewards differ by {worst_reward}");
    assert!(worst_forward <= TOL, "forward rewards differ by {worst_forward}");
}
