//! HalfCheetah through MuJoCo, step for step as Gymnasium's HalfCheetah-v5.
//!
//! Model: Gymnasium's `half_cheetah.xml` (taken from the gymnasium wheel by
//! `deploy/setup.sh`), timestep 0.01, `frame_skip` 5, so dt = 0.05 s.
//! 6 actuators, ctrl in [-1, 1] (see the clipping rule in [`super`]).
//!
//! ```text
//! obs    = qpos[1:] ++ qvel                                    (8 + 9 = 17)
//! reset  : qpos = qpos0 + U(-noise, noise),  qvel = noise * N(0, 1),  then mj_forward
//! step   : ctrl = a; mj_step x frame_skip
//! v_x    = (x' - x) / dt                                        (root x, qpos[0])
//! run      r = forward_weight * v_x - ctrl_weight * ||a||^2     (Gymnasium's reward)
//! run_back r = -forward_weight * v_x - ctrl_weight * ||a||^2    (paper section 5.3)
//! ```
//!
//! The reported state is qpos ++ qvel (18 numbers, root x first); the prior
//! feature f(s) of the "manual prior" baseline is the root x velocity qvel[0],
//! observation index 8.

use std::path::PathBuf;
use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::config::{ensure, ConfigError};
use super::{check_len, check_step_batch, clip_actions, EnvError, EnvSpec, StepBatch, VecEnv};

/// What the oracle rewards the cheetah for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HalfCheetahTask {
    /// Run forwards: Gymnasium's HalfCheetah-v5 reward.
    Run,
    /// Run backwards: `-(x' - x)/dt - 0.1 ||a||^2` (the paper's section 5.3 task).
    #[default]
    RunBack,
}

impl HalfCheetahTask {
    /// +1 for `run`, -1 for `run_back`: the sign of the x-velocity the task rewards.
    pub fn direction(self) -> f64 {
        match self {
            Self::Run => 1.0,
            Self::RunBack => -1.0,
        }
    }
}

/// Settings of HalfCheetah (`[env]` with `name = "half_cheetah"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HalfCheetahConfig {
    /// The oracle's task: `run_back` (default, the paper's) or `run`.
    pub task: HalfCheetahTask,
    /// Steps per episode; the last is a truncation. Default 100 (skills); 1000 for standard RL.
    pub episode_len: usize,
    /// MuJoCo steps per env step. Default 5 (Gymnasium v5).
    pub frame_skip: usize,
    /// Scale of the reset noise on qpos (uniform) and qvel (Gaussian). Default 0.1; 0 for a fixed start.
    pub reset_noise_scale: f64,
    /// Weight of the x-velocity term of the reward. Default 1.0.
    pub forward_reward_weight: f64,
    /// Weight of the control cost `||a||^2`. Default 0.1.
    pub ctrl_cost_weight: f64,
    /// The MJCF model file. Default: `half_cheetah.xml` in the assets folder
    /// (`$CDP_ASSETS_DIR`, else the folder deploy/setup.sh filled at build time).
    pub xml: Option<PathBuf>,
}

impl Default for HalfCheetahConfig {
    fn default() -> Self {
        Self {
            task: HalfCheetahTask::RunBack,
            episode_len: 100,
            frame_skip: 5,
            reset_noise_scale: 0.1,
            forward_reward_weight: 1.0,
            ctrl_cost_weight: 0.1,
            xml: None,
        }
    }
}

impl HalfCheetahConfig {
    /// Reject settings that cannot run, naming the value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(self.episode_len >= 1, "env.episode_len", self.episode_len, "must be at least 1")?;
        ensure(self.frame_skip >= 1, "env.frame_skip", self.frame_skip, "must be at least 1")?;
        for (name, v) in [
            ("env.reset_noise_scale", self.reset_noise_scale),
            ("env.forward_reward_weight", self.forward_reward_weight),
            ("env.ctrl_cost_weight", self.ctrl_cost_weight),
        ] {
            ensure(v.is_finite() && v >= 0.0, name, v, "must be a non-negative number")?;
        }
        Ok(())
    }

    /// The model file this config loads.
    pub fn xml_path(&self) -> Result<PathBuf, EnvError> {
        match &self.xml {
            Some(p) => Ok(p.clone()),
            None => crate::assets::file("half_cheetah.xml")
                .map_err(|message| EnvError::Model { env: "half_cheetah".into(), path: "half_cheetah.xml".into(), message }),
        }
    }
}

/// Number of actuated joints.
const ACT_DIM: usize = 6;
/// qpos length (root x, root z, root angle, six joint angles).
const NQ: usize = 9;
/// qvel length.
const NV: usize = 9;
/// Observation: qpos without root x, then qvel.
const OBS_DIM: usize = NQ - 1 + NV;
/// Index of the root x velocity (qvel[0]) in the reported state (qpos ++ qvel).
pub const STATE_VX: usize = NQ;

/// One simulated cheetah with its own reset-noise generator.
struct Cheetah {
    data: MjData<Arc<MjModel>>,
    rng: StdRng,
    t: usize,
}

/// A batch of HalfCheetahs sharing one compiled model.
pub struct HalfCheetah {
    config: HalfCheetahConfig,
    spec: EnvSpec,
    envs: Vec<Cheetah>,
    clipped: Vec<f32>,
}

/// An error about the model file at `path`.
fn model_error(path: &str, message: String) -> EnvError {
    EnvError::Model { env: "half_cheetah".into(), path: path.into(), message }
}

/// The model `config` names, loaded and checked to have HalfCheetah's
/// shapes; with its path, for later errors.
fn load_model(config: &HalfCheetahConfig) -> Result<(Arc<MjModel>, String), EnvError> {
    let path = config.xml_path()?;
    let shown = path.display().to_string();
    if !path.is_file() {
        return Err(model_error(&shown, "no such file (run deploy/setup.sh, or set xml in the config)".into()));
    }
    let model = Arc::new(MjModel::from_xml(&path).map_err(|e| model_error(&shown, e.to_string()))?);
    let m = model.ffi();
    if (m.nq as usize, m.nv as usize, m.nu as usize) != (NQ, NV, ACT_DIM) {
        return Err(model_error(
            &shown,
            format!("expected nq = {NQ}, nv = {NV}, nu = {ACT_DIM}; the model has nq = {}, nv = {}, nu = {}", m.nq, m.nv, m.nu),
        ));
    }
    Ok((model, shown))
}

impl HalfCheetah {
    pub fn new(config: HalfCheetahConfig, num_envs: usize, seed: u64) -> Result<Self, EnvError> {
        config.validate()?;
        let (model, path) = load_model(&config)?;
        let model_err = |message: String| model_error(&path, message);
        let m = model.ffi();
        let dt = m.opt.timestep * config.frame_skip as f64;
        let spec = EnvSpec {
            name: "half_cheetah".into(),
            obs_dim: OBS_DIM,
            act_dim: ACT_DIM,
            state_dim: NQ + NV,
            episode_len: config.episode_len,
            dt,
            prior_index: Some(NQ - 1),
            obs_box: None,
        };
        let envs = (0..num_envs)
            .map(|i| {
                let data = MjData::try_new(model.clone()).map_err(|e| model_err(e.to_string()))?;
                Ok(Cheetah { data, rng: StdRng::seed_from_u64(seed.wrapping_add(i as u64)), t: 0 })
            })
            .collect::<Result<_, EnvError>>()?;
        Ok(Self { config, spec, envs, clipped: Vec::new() })
    }

    fn reset_one(&mut self, i: usize) {
        let noise = self.config.reset_noise_scale;
        let env = &mut self.envs[i];
        env.data.reset();
        if noise > 0.0 {
            for q in env.data.qpos_mut().iter_mut() {
                *q += env.rng.random_range(-noise..noise);
            }
            for v in env.data.qvel_mut().iter_mut() {
                *v += noise * env.rng.sample::<f64, _>(StandardNormal);
            }
        }
        env.data.forward();
        env.t = 0;
    }

    fn write_obs(data: &MjData<Arc<MjModel>>, obs: &mut [f32]) {
        let (qpos, qvel) = (data.qpos(), data.qvel());
        for (o, v) in obs.iter_mut().zip(qpos[1..].iter().chain(qvel.iter())) {
            *o = *v as f32;
        }
    }
}

impl VecEnv for HalfCheetah {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    fn reset_all(&mut self, obs: &mut [f32]) -> Result<(), EnvError> {
        check_len(&self.spec, "obs", obs.len(), self.envs.len() * OBS_DIM)?;
        for i in 0..self.envs.len() {
            self.reset_one(i);
            Self::write_obs(&self.envs[i].data, &mut obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
        }
        Ok(())
    }

    fn reseed(&mut self, seed: u64) {
        for (i, env) in self.envs.iter_mut().enumerate() {
            env.rng = StdRng::seed_from_u64(seed.wrapping_add(i as u64));
        }
    }

    fn step(&mut self, actions: &[f32], out: &mut StepBatch) -> Result<(), EnvError> {
        let n = self.envs.len();
        check_step_batch(&self.spec, n, out)?;
        let actions = clip_actions(&self.spec, n, actions, &mut self.clipped)?;
        let (dt, dir) = (self.spec.dt, self.config.task.direction());
        let mut ended = Vec::new();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let a = &actions[i * ACT_DIM..(i + 1) * ACT_DIM];
            let x_before = env.data.qpos()[0];
            for (c, &ai) in env.data.ctrl_mut().iter_mut().zip(a) {
                *c = f64::from(ai);
            }
            for _ in 0..self.config.frame_skip {
                env.data.step();
            }
            let (qpos, qvel) = (env.data.qpos(), env.data.qvel());
            if qpos.iter().chain(qvel.iter()).any(|v| !v.is_finite()) {
                return Err(EnvError::Diverged { env: self.spec.name.clone(), index: i });
            }
            let x_velocity = (qpos[0] - x_before) / dt;
            let ctrl_cost: f64 = a.iter().map(|&u| f64::from(u) * f64::from(u)).sum();
            out.reward[i] =
                (dir * self.config.forward_reward_weight * x_velocity - self.config.ctrl_cost_weight * ctrl_cost) as f32;
            let obs = &mut out.next_obs[i * OBS_DIM..(i + 1) * OBS_DIM];
            Self::write_obs(&env.data, obs);
            for (s, v) in out.state[i * (NQ + NV)..(i + 1) * (NQ + NV)].iter_mut().zip(qpos.iter().chain(qvel.iter())) {
                *s = *v as f32;
            }
            env.t += 1;
            out.truncated[i] = env.t >= self.config.episode_len;
            if out.truncated[i] {
                ended.push(i);
            }
        }
        out.obs.copy_from_slice(&out.next_obs);
        for i in ended {
            self.reset_one(i);
            Self::write_obs(&self.envs[i].data, &mut out.obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
        }
        Ok(())
    }
}

/// A capsule of the cheetah's side view: its radius and colour (from the model).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Limb {
    pub radius: f32,
    /// `#rrggbb`.
    pub color: String,
}

/// The cheetah seen from its side (the world's x-z plane): each capsule geom
/// of the model placed by MuJoCo's forward kinematics for a given qpos. No
/// rendering context is needed: the page draws the segments it gets.
pub struct SideView {
    data: MjData<Arc<MjModel>>,
    /// (geom index, half length) of each capsule.
    capsules: Vec<(usize, f64)>,
    limbs: Vec<Limb>,
}

impl SideView {
    /// The view of `config`'s model.
    pub fn new(config: &HalfCheetahConfig) -> Result<Self, EnvError> {
        let (model, path) = load_model(config)?;
        let model_err = |message: String| model_error(&path, message);
        let mut capsules = Vec::new();
        let mut limbs = Vec::new();
        for (g, ty) in model.geom_type().iter().enumerate() {
            if *ty == mujoco_rs::prelude::MjtGeomBase::mjGEOM_CAPSULE {
                let [radius, half, _] = model.geom_size()[g];
                let [r, gr, b, _] = model.geom_rgba()[g];
                let hex = |c: f32| (c.clamp(0.0, 1.0) * 255.0).round() as u8;
                capsules.push((g, half));
                limbs.push(Limb { radius: radius as f32, color: format!("#{:02x}{:02x}{:02x}", hex(r), hex(gr), hex(b)) });
            }
        }
        if capsules.is_empty() {
            return Err(model_err("no capsule geoms to draw".into()));
        }
        let data = MjData::try_new(model).map_err(|e| model_err(e.to_string()))?;
        Ok(Self { data, capsules, limbs })
    }

    /// The capsules drawn, in the order of each frame's segments.
    pub fn limbs(&self) -> &[Limb] {
        &self.limbs
    }

    /// One frame per state of `states` (`len * 18`, qpos ++ qvel): for each
    /// limb its axis from end to end, `[x0, z0, x1, z1]` in metres.
    pub fn frames(&mut self, states: &[f32]) -> Result<Vec<Vec<[f32; 4]>>, EnvError> {
        let dim = NQ + NV;
        if states.len() % dim != 0 {
            return Err(EnvError::BufferShape { env: "half_cheetah".into(), what: "states (18 per frame)", got: states.len(), expected: states.len().div_ceil(dim) * dim });
        }
        let mut frames = Vec::with_capacity(states.len() / dim);
        for state in states.chunks_exact(dim) {
            for (q, s) in self.data.qpos_mut().iter_mut().zip(&state[..NQ]) {
                *q = f64::from(*s);
            }
            self.data.kinematics();
            let (pos, mat) = (self.data.geom_xpos(), self.data.geom_xmat());
            frames.push(
                self.capsules
                    .iter()
                    .map(|&(g, half)| {
                        // A capsule's axis is its local z: column 2 of the row-major rotation.
                        let (p, m) = (pos[g], mat[g]);
                        let (ax, az) = (m[2] * half, m[8] * half);
                        [(p[0] - ax) as f32, (p[2] - az) as f32, (p[0] + ax) as f32, (p[2] + az) as f32]
                    })
                    .collect(),
            );
        }
        Ok(frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::EnvConfig;

    fn cheetahs(n: usize) -> (HalfCheetah, StepBatch, Vec<f32>) {
        let env = HalfCheetah::new(HalfCheetahConfig { episode_len: 3, ..Default::default() }, n, 5).unwrap();
        let out = StepBatch::new(env.spec(), n);
        (env, out, vec![0.0; n * OBS_DIM])
    }

    #[test]
    fn out_of_range_actions_act_as_clipped_ones() {
        let (mut a, mut out_a, mut obs) = cheetahs(1);
        let (mut b, mut out_b, _) = cheetahs(1);
        a.reset_all(&mut obs).unwrap();
        b.reset_all(&mut obs).unwrap();
        a.step(&[5.0, -7.0, 1.0, 0.3, -0.2, 100.0], &mut out_a).unwrap();
        b.step(&[1.0, -1.0, 1.0, 0.3, -0.2, 1.0], &mut out_b).unwrap();
        assert_eq!(out_a.next_obs, out_b.next_obs);
        // The control cost sees the clipped action too.
        assert_eq!(out_a.reward, out_b.reward);
    }

    #[test]
    fn nan_action_is_an_error_naming_env_and_dimension() {
        let (mut env, mut out, mut obs) = cheetahs(2);
        env.reset_all(&mut obs).unwrap();
        let mut actions = [0.0f32; 12];
        actions[9] = f32::NAN;
        let err = env.step(&actions, &mut out).unwrap_err().to_string();
        assert!(err.contains("half_cheetah") && err.contains("env 1, dimension 3 is NaN"), "{err}");
    }

    #[test]
    fn reset_noise_is_seeded_per_env_and_episodes_truncate() {
        let (mut env, mut out, mut obs) = cheetahs(2);
        env.reset_all(&mut obs).unwrap();
        assert_ne!(obs[..OBS_DIM], obs[OBS_DIM..], "envs draw different noise");
        let (mut again, _, mut obs2) = cheetahs(2);
        again.reset_all(&mut obs2).unwrap();
        assert_eq!(obs, obs2, "same seed, same start");
        for t in 1..=3 {
            env.step(&[0.0; 12], &mut out).unwrap();
            assert_eq!(out.truncated, vec![t == 3; 2]);
        }
        assert_ne!(out.obs, out.next_obs, "the episode restarted after truncation");
        assert_eq!(out.state.len(), 2 * 18);
    }

    /// The side view places the torso where qpos puts it: its centre at
    /// (x, z), tilted by the root angle, a metre long (fromto -.5 .. .5).
    #[test]
    fn the_side_view_follows_the_root_from_forward_kinematics() {
        let mut view = SideView::new(&HalfCheetahConfig::default()).unwrap();
        assert_eq!(view.limbs().len(), 8, "{:?}", view.limbs());
        let mut state = [0.0f32; 18];
        (state[0], state[1], state[2]) = (2.0, 0.3, 0.25);
        let frames = view.frames(&[[0.0f32; 18], state].concat()).unwrap();
        assert_eq!(frames.len(), 2);
        let [x0, z0, x1, z1] = frames[1][0];
        assert!(((x0 + x1) / 2.0 - 2.0).abs() < 1e-4 && ((z0 + z1) / 2.0 - (0.7 + 0.3)).abs() < 1e-4, "{:?}", frames[1][0]);
        assert!((((x1 - x0).powi(2) + (z1 - z0).powi(2)).sqrt() - 1.0).abs() < 1e-4);
        // The root angle turns the torso about y: its front end (larger x) dips, by sin(0.25) over its metre.
        let (front_z, back_z) = if x0 > x1 { (z0, z1) } else { (z1, z0) };
        assert!((back_z - front_z - 0.25f32.sin()).abs() < 1e-4, "{:?}", frames[1][0]);
        // Every limb of the rest pose is above the floor.
        assert!(frames[0].iter().all(|l| l[1] > 0.0 && l[3] > 0.0), "{:?}", frames[0]);
        assert!(view.frames(&[0.0; 17]).is_err());
    }

    #[test]
    fn unknown_task_lists_the_valid_ones() {
        let err =
            serde_json::from_str::<EnvConfig>(r#"{"name":"half_cheetah","task":"fly"}"#).unwrap_err().to_string();
        assert!(err.contains("fly") && err.contains("run") && err.contains("run_back"), "{err}");
        let bad = HalfCheetahConfig { frame_skip: 0, ..Default::default() };
        assert!(HalfCheetah::new(bad, 1, 0).err().unwrap().to_string().contains("frame_skip"));
        let missing = HalfCheetahConfig { xml: Some("/nonexistent/cheetah.xml".into()), ..Default::default() };
        let err = HalfCheetah::new(missing, 1, 0).err().unwrap().to_string();
        assert!(err.contains("/nonexistent/cheetah.xml") && err.contains("no such file"), "{err}");
    }
}
