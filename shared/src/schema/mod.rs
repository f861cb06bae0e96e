//! The run configuration: one TOML file, every field documented, defaults as
//! the paper's reference settings, unknown fields rejected, impossible values refused by
//! [`RunConfig::validate`] with the field named (`checks.rs`).
//!
//! Ready configs: `configs/nav2d.toml`, `configs/half_cheetah.toml` (and the
//! CI-sized `configs/nav2d_ci.toml`).

mod checks;
mod networks;
pub mod report;

pub use networks::{DensityConfig, LatentForm, QReward, QuerySelection, RewardModelConfig, SacConfig, UnitScale, VqVaeConfig};

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::config::overlay;
use crate::env::EnvConfig;
use crate::region::{RegionReference, RegionRule};
use crate::runtime::{ProcessSettings, RuntimeConfig};
use crate::teacher::TeacherConfig;

/// The `device` setting of the learner, as written in configs and flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    /// GPU 0 if CUDA is available, else CPU.
    Auto,
    Cpu,
    Cuda(usize),
}

impl FromStr for DeviceChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| format!("unknown device '{s}'; valid: auto, cpu, cuda, cuda:N")),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => write!(f, "auto"),
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// The precision of libtorch's float32 matmuls on the CPU (`crate::cpu`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatmulPrecision {
    /// bf16 where the CPU multiplies bfloat16 in hardware (AMX-BF16,
    /// AVX512-BF16), fp32 elsewhere and on CUDA.
    #[default]
    Auto,
    /// Full float32 products.
    Fp32,
    /// Inputs of every matmul rounded to bfloat16 (8-bit mantissa), products
    /// summed in float32; weights, gradients and all else stay float32.
    /// Needs the hardware above.
    Bf16,
}

/// Which method of the paper's section 5 to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Preference-guided exploration and discovery in the preferred region:
    /// r = r_hat(s') - log rho(s'|z) + log q(s_hat'|z) (eq. 12), q trained on S_hat.
    Cdp,
    /// EDL: SMM exploration without preferences, r = -log rho(s'|z) + log q(s'|z),
    /// q (the VQ-VAE) trained on every visited state; then skill learning.
    Edl,
    /// SMM (the paper's section 5.2 baseline, "SMM as described in EDL"): the
    /// uniform target density p*, so r = -log rho(s'|z) + log q(s'|z) with q
    /// trained on every visited state: the same exploration as `edl`, the
    /// name the exploration comparison reports it under.
    Smm,
    /// SMM+prior (section 4.1): r_hat as the target density, no region filter:
    /// r = r_hat(s') - log rho(s'|z) + log q(s'|z), q trained on every visited state.
    SmmPrior,
    /// Plain SAC on the env's own reward (Nav2D's true reward, HalfCheetah's
    /// `run` / `run_back`): no preferences, no skills (`skills = 1`), no
    /// exploration phase; `schedule.skill_steps` steps with the `[skill_sac]`
    /// settings, then the evaluation. The baseline a user wants beside CDP.
    Sac,
}

impl Method {
    /// Whether the method learns r_hat from preferences during exploration.
    pub fn uses_preferences(self) -> bool {
        matches!(self, Self::Cdp | Self::SmmPrior)
    }

    /// Whether exploration rewards skills for being distinguishable (term c of
    /// eq. 12, SMM's log q(z|s) - log p(z)): every exploring method.
    pub fn uses_diversity(self) -> bool {
        self.explores()
    }

    /// Whether discovery is restricted to the preferred region S_hat.
    pub fn uses_region(self) -> bool {
        self == Self::Cdp
    }

    /// Whether the run explores and discovers skills first (every method but plain SAC).
    pub fn explores(self) -> bool {
        self != Self::Sac
    }
}

/// What the discriminator sees of a state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DiscriminatorInput {
    /// The raw observation.
    State,
    /// The env's hand-written prior f(s) (HalfCheetah: x velocity).
    Prior,
    /// f_psi(s), the reward model's last hidden layer (paper eq. 13).
    PreferredLatent,
}

/// `[schedule]`: how long each phase runs and when the rounds happen (env steps).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    /// Environments stepped together (in-process loop) or per actor.
    pub num_envs: usize,
    /// Env steps of the exploration phase.
    pub explore_steps: u64,
    /// Exploration may go on by up to this fraction of `explore_steps`, a
    /// `discovery_every` at a time, while the preferred region still holds
    /// fewer states than skills at its end (the explorer has not reached it
    /// yet); 0 ends the run with an error at once instead.
    pub max_explore_extension: f64,
    /// The first env steps act uniformly at random.
    pub random_steps: u64,
    /// Env steps of the skill-learning phase.
    pub skill_steps: u64,
    /// Reward-learning round every this many env steps ...
    pub reward_every: u64,
    /// ... from this env step on.
    pub reward_from: u64,
    /// Discovery round every this many env steps ...
    pub discovery_every: u64,
    /// ... from this env step on.
    pub discovery_from: u64,
    /// Gradient updates per env step (SAC; the density model steps with each).
    pub updates_per_step: f64,
    /// SAC minibatch size.
    pub batch_size: usize,
    /// Transitions the replay buffer holds (rounded down to whole episodes).
    pub replay_capacity: usize,
    /// Deterministic evaluation episodes per skill.
    pub eval_episodes: usize,
    /// Write a checkpoint about every this many env steps (at the next point
    /// where every env starts a new episode); 0 never.
    pub checkpoint_every: u64,
}

/// `[preference]`: queries and the preferred region.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreferenceConfig {
    /// beta of eq. 6: S_hat = states whose normalised r_hat exceeds it.
    pub beta: f64,
    /// How beta reads r_hat (`region.rs`): quantile (S_hat = the states ranked
    /// in the top 1 - beta of the reference states, on any reward shape) or
    /// min_max (the paper's eq. 6).
    pub region: RegionRule,
    /// The reference states of the normalisation: auto (uniform where the
    /// env has an observation box, Nav2D; the buffer otherwise), buffer (the
    /// paper's) or uniform.
    pub reference: RegionReference,
    /// Steps per query segment.
    pub segment_len: usize,
    /// Queries asked per reward round.
    pub queries_per_round: usize,
    /// Labels in total (skipped queries count).
    pub budget: usize,
    /// uniform, disagreement or entropy.
    pub selection: QuerySelection,
    /// Candidate pairs per query for disagreement / entropy selection.
    pub pool_factor: usize,
    /// Exploration env steps a query waits for its answer before the learner
    /// drops it (0: forever). Expired queries do not count against the budget;
    /// the next round asks new ones. For a person who may step away.
    pub expire_after: u64,
}

/// `[reward]`: the coefficients of eq. 12.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardCoefficients {
    /// c_pref on r_hat(s') (term a).
    pub c_pref: f64,
    /// c_dens on -log rho(s'|z) (term b).
    pub c_dens: f64,
    /// c_div on log q(s_hat'|z) (term c).
    pub c_div: f64,
    /// Divide each term by a running estimate of its standard deviation
    /// before weighting it (`reward_scale.rs`), so the c's weigh terms of unit spread.
    pub normalise: bool,
}

/// `[discovery]`: what the discriminator is trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiscoveryConfig {
    /// state, prior or preferred_latent.
    pub input: DiscriminatorInput,
    /// The largest number of states one discovery round draws from.
    pub max_states: usize,
    /// Draw the round's states evenly over where they lie in the
    /// discriminator's input rather than as often as exploration visited each
    /// place (`balance.rs`), so that the K codes cover the whole region.
    pub balance: bool,
    /// With `input = "preferred_latent"`: hidden_mean (the last hidden layer
    /// averaged over the ensemble, eq. 13) or contributions (each member's
    /// hidden units times its output weights, the members side by side).
    #[serde(default)]
    pub latent: LatentForm,
}

/// A whole run. Every table may be left out to take its defaults; the
/// method-specific defaults (schedule) come from the env's name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// cdp, edl, smm or smm_prior.
    pub method: Method,
    /// K, the number of skills (VQ-VAE codes).
    pub skills: usize,
    /// Seed of every generator (networks, sampling, envs, teacher).
    pub seed: u64,
    /// auto, cpu, cuda or cuda:N.
    pub device: String,
    /// libtorch intra-op threads; 0: every core in process, and in a served
    /// run the cores the actors leave, from their measured CPU use (`threads`).
    /// The one setting a run may resume from its checkpoint with changed.
    pub threads: i32,
    /// Precision of float32 matmuls on the CPU: auto, fp32 or bf16.
    #[serde(default)]
    pub matmul: MatmulPrecision,
    pub env: EnvConfig,
    pub schedule: Schedule,
    pub preference: PreferenceConfig,
    pub reward: RewardCoefficients,
    pub discovery: DiscoveryConfig,
    pub reward_model: RewardModelConfig,
    pub discriminator: VqVaeConfig,
    pub density: DensityConfig,
    /// SAC of the exploration phase.
    pub explore_sac: SacConfig,
    /// SAC of the skill-learning phase.
    pub skill_sac: SacConfig,
    /// The simulated teacher of the in-process loop and the oracle labeler.
    pub teacher: TeacherConfig,
    /// Processes and queues of a multi-process run (`cdp run`); unused in process.
    pub runtime: RuntimeConfig,
    /// `[network]`: the run across hosts (`cdp run` on the learner's host, `cdp join` on the others).
    pub network: crate::network::NetworkConfig,
}

/// The learner's own keys with every field optional: what a file may say
/// besides the tables every process reads ([`ProcessSettings`]).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RunFile {
    method: Option<Method>,
    device: Option<String>,
    threads: Option<i32>,
    matmul: Option<MatmulPrecision>,
    schedule: Option<toml::Table>,
    preference: Option<toml::Table>,
    reward: Option<toml::Table>,
    discovery: Option<toml::Table>,
    reward_model: Option<RewardModelConfig>,
    discriminator: Option<VqVaeConfig>,
    density: Option<DensityConfig>,
    explore_sac: Option<toml::Table>,
    skill_sac: Option<toml::Table>,
}

impl Schedule {
    /// The reference schedule for an env.
    pub fn for_env(env: &EnvConfig) -> Self {
        match env {
            EnvConfig::Nav2d(_) => Self {
                num_envs: 1,
                explore_steps: 50_000,
                max_explore_extension: 0.5,
                random_steps: 2_000,
                skill_steps: 100_000,
                reward_every: 5_000,
                reward_from: 5_000,
                discovery_every: 5_000,
                discovery_from: 5_000,
                updates_per_step: 1.0,
                batch_size: 256,
                replay_capacity: 1_000_000,
                eval_episodes: 10,
                checkpoint_every: 0,
            },
            EnvConfig::HalfCheetah(_) => Self {
                explore_steps: 500_000,
                random_steps: 10_000,
                skill_steps: 500_000,
                reward_from: 50_000,
                discovery_every: 50_000,
                discovery_from: 50_000,
                ..Self::for_env(&EnvConfig::Nav2d(Default::default()))
            },
        }
    }
}

impl Default for PreferenceConfig {
    fn default() -> Self {
        Self {
            beta: 0.75,
            region: RegionRule::Quantile,
            reference: RegionReference::Auto,
            segment_len: 50,
            queries_per_round: 128,
            budget: 1400,
            selection: QuerySelection::Uniform,
            pool_factor: 10,
            expire_after: 0,
        }
    }
}

impl RunConfig {
    /// The reference defaults for `env`.
    pub fn defaults(env: EnvConfig) -> Self {
        Self {
            method: Method::Cdp,
            skills: ProcessSettings::DEFAULT_SKILLS,
            seed: 0,
            device: "auto".into(),
            threads: 0,
            matmul: MatmulPrecision::Auto,
            schedule: Schedule::for_env(&env),
            env,
            preference: PreferenceConfig::default(),
            reward: RewardCoefficients { c_pref: 1.0, c_dens: 1.0, c_div: 1.0, normalise: false },
            discovery: DiscoveryConfig { input: DiscriminatorInput::State, max_states: 100_000, balance: false, latent: Default::default() },
            reward_model: RewardModelConfig::default(),
            discriminator: VqVaeConfig::default(),
            density: DensityConfig::default(),
            explore_sac: SacConfig::exploration(),
            skill_sac: SacConfig::skills(),
            teacher: TeacherConfig::default(),
            runtime: RuntimeConfig::default(),
            network: Default::default(),
        }
    }

    /// Parse a TOML text (`source` names it in errors) and validate it.
    pub fn from_toml(text: &str, source: &str) -> Result<Self> {
        let mut table: toml::Table = toml::from_str(text).with_context(|| format!("parsing the run configuration {source}"))?;
        let common = ProcessSettings::from_table(&table, source)?;
        table.retain(|k, _| !ProcessSettings::KEYS.iter().any(|key| *key == k));
        let file: RunFile = table.try_into().with_context(|| format!("in the run configuration {source}"))?;
        let d = Self::defaults(common.env);
        let config = Self {
            method: file.method.unwrap_or(d.method),
            skills: common.skills,
            seed: common.seed,
            device: file.device.unwrap_or(d.device),
            threads: file.threads.unwrap_or(d.threads),
            matmul: file.matmul.unwrap_or(d.matmul),
            schedule: overlay(d.schedule, file.schedule, "schedule")?,
            preference: overlay(d.preference, file.preference, "preference")?,
            reward: overlay(d.reward, file.reward, "reward")?,
            discovery: overlay(d.discovery, file.discovery, "discovery")?,
            reward_model: file.reward_model.unwrap_or(d.reward_model),
            discriminator: file.discriminator.unwrap_or(d.discriminator),
            density: file.density.unwrap_or(d.density),
            explore_sac: overlay(d.explore_sac, file.explore_sac, "explore_sac")?,
            skill_sac: overlay(d.skill_sac, file.skill_sac, "skill_sac")?,
            teacher: common.teacher,
            runtime: common.runtime,
            network: common.network,
            env: d.env,
        };
        config.validate().with_context(|| format!("in the run configuration {source}"))?;
        Ok(config)
    }

    /// Read and validate a config file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the run configuration {}", path.display()))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// A config file with `key=value` overrides (`with_overrides`). The file
    /// alone may be refused for what an override changes (remote actor ids
    /// beyond its `runtime.actors`, with `--set runtime.actors=3`): then the
    /// overrides go into its text first, and what they make is validated.
    pub fn load_with(path: &Path, sets: &[String]) -> Result<Self> {
        let refused = match Self::load(path) {
            Ok(config) => return config.with_overrides(sets),
            Err(e) if sets.is_empty() => return Err(e),
            Err(e) => e,
        };
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the run configuration {}", path.display()))?;
        let mut root: toml::Table = toml::from_str(&text).with_context(|| format!("parsing the run configuration {}", path.display()))?;
        for set in sets {
            let (key, value) = parse_set(set)?;
            let mut parts: Vec<&str> = key.split('.').collect();
            let last = parts.pop().expect("split yields one part");
            let mut table = &mut root;
            for part in parts {
                let entry = table.entry(part.to_string()).or_insert_with(|| toml::Value::Table(Default::default()));
                let toml::Value::Table(t) = entry else { return Err(refused.context(format!("override '{set}': '{part}' is not a table"))) };
                table = t;
            }
            table.insert(last.to_string(), value);
        }
        let source = format!("{} with {}", path.display(), sets.join(" "));
        // Validated again through with_overrides, which names a key that does not exist.
        Self::from_toml(&toml::to_string(&root)?, &source)?.with_overrides(sets)
    }

    /// This configuration with `key=value` overrides (`seed=3`,
    /// `schedule.explore_steps=20000`, `discovery.input="prior"`), validated.
    /// Values are TOML; a bare word is taken as a string.
    pub fn with_overrides(&self, sets: &[String]) -> Result<Self> {
        let mut root = toml::Table::try_from(self).context("serialising the configuration")?;
        for set in sets {
            let (key, value) = parse_set(set)?;
            let mut parts: Vec<&str> = key.split('.').collect();
            let last = parts.pop().expect("split yields one part");
            let mut table = &mut root;
            for (depth, part) in parts.iter().enumerate() {
                table = match table.get_mut(*part) {
                    Some(toml::Value::Table(t)) => t,
                    _ => bail!("override '{set}': no table '{}'", parts[..=depth].join(".")),
                };
            }
            // A key the serialised table lacks is an optional field left unset
            // (`teacher.typical_return`) or no field at all: the schema tells.
            let valid = (!table.contains_key(last)).then(|| table.keys().cloned().collect::<Vec<_>>().join(", "));
            table.insert(last.to_string(), value);
            if let Some(valid) = valid {
                if let Err(e) = Self::from_toml(&toml::to_string(&root)?, "the overridden configuration") {
                    let e = format!("{e:#}");
                    if e.contains(&format!("no field '{last}'")) || e.contains(&format!("unknown field `{last}`")) {
                        bail!("override '{set}': no field '{key}'; valid here: {valid}");
                    }
                }
            }
        }
        Self::from_toml(&toml::to_string(&root)?, "the overridden configuration")
    }

    /// The whole configuration as TOML (what a run records).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a RunConfig always serialises")
    }

    /// The tables every process reads (`ProcessSettings`), as this configuration holds them.
    pub fn process_settings(&self) -> ProcessSettings {
        ProcessSettings {
            env: self.env.clone(),
            skills: self.skills,
            seed: self.seed,
            runtime: self.runtime.clone(),
            teacher: self.teacher.clone(),
            network: self.network.clone(),
        }
    }

    /// The file every process of a run reads: `path` with the `sets`
    /// overrides, checked (`load_with`) and written out whole, every field
    /// given, under a header that names where it came from. A refusal names
    /// the field, its value and the rule.
    pub fn resolve(path: &Path, sets: &[String]) -> Result<(Self, String)> {
        let config = Self::load_with(path, sets)?;
        let text = format!("# The whole configuration, resolved from {}.\n{}", path.display(), config.to_toml());
        Ok((config, text))
    }

    /// Env steps of the whole run: exploration (for methods that explore) and skill learning.
    pub fn total_steps(&self) -> u64 {
        if self.method.explores() { self.schedule.explore_steps + self.schedule.skill_steps } else { self.schedule.skill_steps }
    }
}

/// The fields in which two configurations differ, one `field: a -> b` per line.
pub fn diff(a: &RunConfig, b: &RunConfig) -> String {
    fn walk(path: &str, a: &toml::Value, b: &toml::Value, out: &mut Vec<String>) {
        match (a, b) {
            (toml::Value::Table(x), toml::Value::Table(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                for k in keys {
                    let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                    match (x.get(k), y.get(k)) {
                        (Some(u), Some(v)) => walk(&p, u, v, out),
                        (u, v) => out.push(format!("  {p}: {} -> {}", u.map_or("(none)".into(), |u| u.to_string()), v.map_or("(none)".into(), |v| v.to_string()))),
                    }
                }
            }
            _ if a != b => out.push(format!("  {path}: {a} -> {b}")),
            _ => {}
        }
    }
    let (x, y) = (toml::Value::try_from(a).expect("config"), toml::Value::try_from(b).expect("config"));
    let mut out = Vec::new();
    walk("", &x, &y, &mut out);
    out.join("\n")
}

/// One `key=value` override: the key's dotted path and its TOML value (a
/// bare word is taken as a string).
fn parse_set(set: &str) -> Result<(&str, toml::Value)> {
    let (key, value) = set.split_once('=').with_context(|| format!("override '{set}' is not key=value"))?;
    let value = toml::from_str::<toml::Table>(&format!("v = {value}")).map(|mut t| t.remove("v").expect("parsed")).unwrap_or_else(|_| toml::Value::String(value.to_string()));
    Ok((key.trim(), value))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file refused alone is taken with the overrides that mend it: its
    /// remote actor ids need the three actors an override asks for.
    #[test]
    fn overrides_apply_before_the_file_is_judged() {
        let path = std::env::temp_dir().join(format!("cdp-load-with-{}.toml", std::process::id()));
        std::fs::write(&path, "[runtime]\nactors = 2\n[network]\nhub = \"tcp/127.0.0.1:7447\"\nremote_actors = [1, 2]\n").unwrap();
        assert!(format!("{:#}", RunConfig::load(&path).unwrap_err()).contains("names actor 2"));
        let c = RunConfig::load_with(&path, &["runtime.actors=3".into()]).unwrap();
        assert_eq!((c.runtime.actors, c.network.remote_actors.clone()), (3, vec![1, 2]));
        // Overrides that do not mend it are refused, and an unknown key is named.
        assert!(format!("{:#}", RunConfig::load_with(&path, &["seed=4".into()]).unwrap_err()).contains("names actor 2"));
        assert!(format!("{:#}", RunConfig::load_with(&path, &["runtime.actors=3".into(), "runtime.actorz=1".into()]).unwrap_err()).contains("no field"));
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn overrides_set_fields_and_refuse_unknown_ones() {
        let c = RunConfig::from_toml("", "t").unwrap();
        let o = c.with_overrides(&["seed=5".into(), "schedule.explore_steps=2000".into(), "schedule.random_steps=100".into(), "method=edl".into()]).unwrap();
        assert_eq!((o.seed, o.schedule.explore_steps, o.method), (5, 2000, Method::Edl));
        let e = format!("{:#}", c.with_overrides(&["schedule.explor=1".into()]).unwrap_err());
        assert!(e.contains("no field 'schedule.explor'") && e.contains("explore_steps"), "{e}");
        let e = format!("{:#}", c.with_overrides(&["preference.beta=2".into()]).unwrap_err());
        assert!(e.contains("preference.beta = 2: must lie in [0, 1)"), "{e}");
        // An optional field left unset is absent from the serialised table, yet a field.
        assert_eq!(c.with_overrides(&["teacher.typical_return=5".into()]).unwrap().teacher.typical_return, Some(5.0));
        let e = format!("{:#}", c.with_overrides(&["teacher.typical=5".into()]).unwrap_err());
        assert!(e.contains("no field 'teacher.typical'"), "{e}");
    }

    /// Every process reads the shared tables with the learner's defaults and rules.
    #[test]
    fn every_process_reads_the_shared_tables_as_the_learner_does() {
        let dir = crate::assets::package_dir(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        let mut texts: Vec<(String, String)> = files.iter().map(|f| (f.display().to_string(), std::fs::read_to_string(f).unwrap())).collect();
        texts.push(("partial tables".into(), "skills = 4\n[runtime]\nactors = 3\n[network]\nhost_timeout = 9.0\n[teacher]\nkind = \"myopic\"\n".into()));
        texts.push(("empty".into(), String::new()));
        assert!(texts.len() >= 8, "{texts:?}");
        for (name, text) in &texts {
            let c = RunConfig::from_toml(text, name).unwrap_or_else(|e| panic!("{name}: {e:#}"));
            let p = ProcessSettings::from_toml(text, name).unwrap();
            assert_eq!((&p.env, p.skills, p.seed, &p.runtime, &p.teacher, &p.network), (&c.env, c.skills, c.seed, &c.runtime, &c.teacher, &c.network), "{name}");
        }
        // And refuse what the learner refuses in them, with the same words.
        for bad in ["skills = 0", "skills = -4", "[runtime]\nactors = 0", "[runtime]\nactorz = 2", "[network]\nlisten = \"tcp/127.0.0.1:1\"", "[teacher]\nbeta = -1.0"] {
            let (c, p) = (format!("{:#}", RunConfig::from_toml(bad, "t").unwrap_err()), format!("{:#}", ProcessSettings::from_toml(bad, "t").unwrap_err()));
            assert_eq!(c, p, "{bad}");
        }
    }

    #[test]
    fn sizes_this_machine_cannot_hold_are_refused_naming_the_field() {
        let c = |text: &str| RunConfig::from_toml(text, "t").unwrap_or_else(|e| panic!("{e:#}"));
        // The shipped sizes fit in 4 GB, HalfCheetah's full schedule too.
        c("").check_memory(4e9).unwrap();
        c("[env]\nname = \"half_cheetah\"\n").check_memory(4e9).unwrap();
        // Refused when read (against this machine's memory), naming the field.
        let refused = |text: &str, field: &str| {
            let e = format!("{:#}", RunConfig::from_toml(text, "t").unwrap_err());
            assert!(e.contains(field) && e.contains("of memory") && e.contains("this machine has"), "{text}: {e}");
        };
        refused("[schedule]\nexplore_steps = 1000000000000\nreplay_capacity = 1000000000000\n", "replay_capacity");
        refused("[schedule]\nskill_steps = 9223372036854775807\nreplay_capacity = 9223372036854775807\n", "replay_capacity");
        refused("[density]\nhidden = [9223372036854775807]\n", "density.hidden");
        refused("[skill_sac]\nhidden = [1000000, 1000000]\n", "skill_sac.hidden");
        refused("[reward_model]\nensemble = 1000000\n", "reward_model.hidden");
        // A capacity beyond the run's steps costs nothing: the buffers hold at most the phase's steps.
        c("[schedule]\nreplay_capacity = 1000000000000\n").check_memory(4e9).unwrap();
    }

    #[test]
    fn diff_names_the_changed_fields() {
        let a = RunConfig::from_toml("", "a").unwrap();
        let b = RunConfig::from_toml("seed = 3\n[preference]\nbeta = 0.5\n", "b").unwrap();
        let d = diff(&a, &b);
        assert!(d.contains("seed: 0 -> 3") && d.contains("preference.beta: 0.75 -> 0.5"), "{d}");
        assert_eq!(d.lines().count(), 2, "{d}");
    }

    #[test]
    fn empty_file_gives_spec_defaults() {
        let c = RunConfig::from_toml("", "test").unwrap();
        assert_eq!((c.method, c.skills, c.schedule.explore_steps, c.preference.budget), (Method::Cdp, 10, 50_000, 1400));
        assert_eq!(c.explore_sac.lr, 3e-3);
        assert_eq!(c.skill_sac.alpha_init, 1.0);
        let hc = RunConfig::from_toml("[env]\nname = \"half_cheetah\"\n", "test").unwrap();
        assert_eq!((hc.schedule.explore_steps, hc.schedule.discovery_every), (500_000, 50_000));
    }

    #[test]
    fn partial_tables_overlay_defaults_and_round_trip() {
        let c = RunConfig::from_toml("method = \"edl\"\n[schedule]\nexplore_steps = 1000\nrandom_steps = 100\n[explore_sac]\nlr = 0.01\n", "t").unwrap();
        assert_eq!((c.method, c.schedule.explore_steps, c.schedule.skill_steps, c.explore_sac.lr, c.explore_sac.tau), (Method::Edl, 1000, 100_000, 0.01, 0.01));
        assert_eq!(RunConfig::from_toml(&c.to_toml(), "again").unwrap(), c);
    }

    #[test]
    fn unknown_and_impossible_values_are_named() {
        let err = |text: &str| format!("{:#}", RunConfig::from_toml(text, "bad.toml").unwrap_err());
        let e = err("[schedule]\nexplor_steps = 5\n");
        assert!(e.contains("explor_steps") && e.contains("explore_steps"), "{e}");
        let e = err("methd = \"cdp\"\n");
        assert!(e.contains("methd"), "{e}");
        let e = err("method = \"diayn\"\n");
        assert!(e.contains("diayn") && e.contains("smm_prior"), "{e}");
        let e = err("[preference]\nbeta = 1.5\n");
        assert!(e.contains("preference.beta = 1.5: must lie in [0, 1)") && e.contains("bad.toml"), "{e}");
        let e = err("[preference]\nsegment_len = 500\n");
        assert!(e.contains("preference.segment_len = 500: must lie in [1, 100]"), "{e}");
        let e = err("[explore_sac]\ngamma = 1.0\n");
        assert!(e.contains("explore_sac.gamma = 1: must lie in [0, 1)"), "{e}");
        let e = err("[discovery]\ninput = \"prior\"\n");
        assert!(e.contains("half_cheetah"), "{e}");
        let e = err("[env]\nname = \"nav2d\"\ngoal = [2.0, 0.0]\n");
        assert!(e.contains("goal"), "{e}");
        let e = err("device = \"tpu\"\n");
        assert!(e.contains("tpu"), "{e}");
        let e = err("threads = -4\n");
        assert!(e.contains("threads = -4: must be 0"), "{e}");
        let e = err("[preference]\nbudget = 0\n");
        assert!(e.contains("preference.budget = 0: method Cdp learns r_hat"), "{e}");
        let e = err("[schedule]\nreward_from = 60000\n");
        assert!(e.contains("schedule.reward_from = 60000: comes after"), "{e}");
        // Methods without labels need neither.
        RunConfig::from_toml("method = \"edl\"\n[preference]\nbudget = 0\n", "ok.toml").unwrap();
    }
}
