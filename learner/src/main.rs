//! `cdp-learner`: the learner process.
//!
//! - `cdp-learner train --config FILE`: the whole method in this one process
//!   (env batch, learner and simulated teacher in-process), then evaluation.
//! - `cdp-learner serve --config FILE --run-id ID`: the learner of a
//!   multi-process run, fed by `cdp-actor run` and `cdp-labeler run` processes.
//! - `cdp-learner device`: checks libtorch and the compute device.

use std::path::PathBuf;

use anyhow::{Context, Result};
use cdp_shared::schema::RunConfig;
use cdp_learner::device::{self, DeviceChoice};
use cdp_learner::algorithm::Phase;
use cdp_learner::{eval, inproc};
use cdp_shared::region::RegionRule;
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "cdp-learner", version, about = "The cdp learner process: SAC, reward model, VQ-VAE discriminator.")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train in this process (env batch, learner and simulated teacher) and evaluate.
    ///
    /// Prints progress to the log and the evaluation table to stdout; with
    /// --out, writes eval.json (metrics, progress, the learner's events) there.
    Train {
        /// The run configuration (TOML; see configs/ for documented examples).
        #[arg(long)]
        config: PathBuf,
        /// Folder for eval.json.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override a config field, TOML value: --set seed=3 --set discovery.input=prior
        /// --set schedule.explore_steps=20000 (repeatable; checked like the file).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Seconds between progress lines.
        #[arg(long, default_value_t = 10.0)]
        progress_every: f64,
        /// Resume from a checkpoint folder (OUT/checkpoint of an earlier run with the same config).
        #[arg(long)]
        resume: Option<PathBuf>,
    },
    /// Be the learner of a multi-process run (started by `cdp run`).
    ///
    /// Trains on the transitions of the run's actor processes, asks the
    /// run's labeler, drives the phases and the evaluation, writes eval.json
    /// and runtime.json to --out, then tells every process to stop. To spread
    /// a run over terminals, start the learner, the labeler and
    /// runtime.actors actors with the same --config and --run-id.
    Serve {
        /// The run configuration (TOML; see configs/).
        #[arg(long)]
        config: PathBuf,
        /// The run's id: letters, digits, '-', '_' (its iceoryx2 services are private to it).
        #[arg(long)]
        run_id: String,
        /// Folder for eval.json, runtime.json, the query journal (queries.jsonl)
        /// and the checkpoint (every schedule.checkpoint_every env steps).
        #[arg(long, default_value = "runs/serve")]
        out: PathBuf,
        /// Override a config field (as for train).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Continue the run in --out after its learner died: restore OUT/checkpoint
        /// if there is one, then take back every query and answer of OUT/queries.jsonl.
        #[arg(long)]
        restart: bool,
        /// Times this run's learner was started before (`cdp run` counts them).
        #[arg(long, default_value_t = 0)]
        incarnation: u32,
    },
    /// Check a configuration (with overrides) and write it whole: every field
    /// explicit, the file every process of a `cdp run` reads.
    Resolve {
        #[arg(long)]
        config: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Where to write it (TOML); stdout if not given.
        #[arg(long)]
        write: Option<PathBuf>,
    },
    /// Compare finished runs: one line per eval.json, and the mean exploration return per env and method.
    Report {
        /// eval.json files written by `train --out`.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Score a finished Nav2D run's skills against another task's true region,
    /// from its report alone.
    ///
    /// For runs that learned no preference (edl, smm): their skills do not
    /// depend on the task, so one run is the baseline of every goal, reward
    /// shape, beta and region rule of a study. Only those fields may change
    /// (env.goal, env.reward, env.sigma, preference.beta, preference.region).
    /// Writes a report like eval.json whose configuration carries the
    /// changes and whose Nav2D figures (in_region, coverage, null baselines)
    /// are scored against the new region; the old task's returns are dropped.
    Rescore {
        /// An eval.json of a Nav2D run without preferences.
        report: PathBuf,
        /// A task field to change, TOML value: --set env.goal=[-0.5,0.8] --set preference.beta=0.9.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Where to write the rescored report (JSON); its table goes to stdout.
        #[arg(long)]
        out: PathBuf,
    },
    /// Describe a Nav2D configuration's true preferred region: its share of
    /// the room, whether the start lies in it (then a policy that never moves
    /// is inside), how far from the start it begins and ends, and the beta
    /// that gives the same region under the other rule.
    Region {
        #[arg(long)]
        config: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Print only the beta that gives this region under RULE (quantile or
        /// min_max), for scripts.
        #[arg(long, value_name = "RULE")]
        beta_under: Option<String>,
    },
    /// Report the libtorch build, CUDA availability, and check a matmul on the device.
    Device {
        /// auto (GPU if available), cpu, cuda or cuda:N.
        #[arg(long, default_value = "auto")]
        device: DeviceChoice,
    },
}

fn main() -> std::process::ExitCode {
    cdp_shared::logging::run_main(run)
}

fn run() -> Result<()> {
    if !cdp_learner::cpu::tune_for_tensors() {
        tracing::warn!("the CPU settings for libtorch (flush subnormals, malloc tuning) could not all be applied; training will be slower");
    }
    match Cli::parse().command {
        Command::Train { config, out, sets, progress_every, resume } => train(&config, out, &sets, progress_every, resume)?,
        Command::Serve { config, run_id, out, sets, restart, incarnation } => {
            cdp_shared::runtime::install_stop_signals();
            let cfg = RunConfig::load_with(&config, &sets)?;
            let options = cdp_learner::serve::ServeOptions { run_id: run_id.clone(), out_dir: out, restart, incarnation };
            let summary = cdp_learner::serve::serve(cfg, &options)
                .with_context(|| format!("learner of run {run_id}"))?;
            print!("{}", eval::table(&summary.eval));
            println!("wall clock {:.1} s", summary.wall_seconds);
        }
        Command::Resolve { config, sets, write } => {
            let (_, text) = RunConfig::resolve(&config, &sets)?;
            match write {
                Some(path) => std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?,
                None => print!("{text}"),
            }
        }
        Command::Report { files } => report(&files)?,
        Command::Rescore { report, sets, out } => {
            let source = report.display().to_string();
            let text = std::fs::read_to_string(&report).with_context(|| format!("reading {source}"))?;
            let summary: cdp_shared::schema::report::RunSummary = serde_json::from_str(&text).with_context(|| format!("{source} is not an eval.json of cdp-learner train"))?;
            let rescored = eval::rescore(&summary, &source, &sets)?;
            let json = serde_json::to_string_pretty(&rescored)?;
            std::fs::write(&out, json).with_context(|| format!("writing {}", out.display()))?;
            print!("{}", eval::table(&rescored.eval));
        }
        Command::Region { config, sets, beta_under } => region(&config, &sets, beta_under)?,
        Command::Device { device } => {
            let report = device::report(device)?;
            tracing::info!(?report, "libtorch device");
            println!("{}", serde_json::to_string_pretty(&report)?);
            anyhow::ensure!(report.matmul_check, "the matmul on {} disagreed with the CPU", report.chosen);
        }
    }
    Ok(())
}

/// `cdp-learner train`: the whole run in this process, its table printed.
fn train(config: &std::path::Path, out: Option<PathBuf>, sets: &[String], progress_every: f64, resume: Option<PathBuf>) -> Result<()> {
    let cfg = RunConfig::load_with(config, sets)?;
    let total = cfg.total_steps();
    let options = inproc::RunOptions { out_dir: out, progress_every, resume, stop_after_checkpoint_at: None };
    let summary = inproc::run(cfg, &options, |p, phase| {
        let done = p.explore_steps + p.skill_steps;
        tracing::info!(
            "{phase:?}: env steps {done}/{total} ({:.0}%), updates {}, labels {}, {} {:.2}, alpha {:.3}, q {:.2}",
            100.0 * done as f64 / total.max(1) as f64,
            p.updates,
            p.labels_used,
            if phase == Phase::Exploration { "explore oracle return" } else { "last 10 episodes' return" },
            if phase == Phase::Exploration { p.explore_oracle_return } else { p.skill_return },
            p.last_sac.alpha,
            p.last_sac.q_mean
        );
    })?
    .expect("runs without a stop step always finish");
    print!("{}", eval::table(&summary.eval));
    println!("wall clock {:.1} s", summary.wall_seconds);
    Ok(())
}

/// `cdp-learner report`: the comparison table of the reports given.
fn report(files: &[PathBuf]) -> Result<()> {
    let mut runs = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        let summary: cdp_shared::schema::report::RunSummary = serde_json::from_str(&text).with_context(|| format!("{} is not an eval.json of cdp-learner train", f.display()))?;
        // A run folder's eval.json is named by its folder, a copied report (NAME.json) by its file.
        let named_by = if f.file_name().is_some_and(|n| n == "eval.json") { f.parent().and_then(|p| p.file_name()) } else { f.file_stem() };
        let name = named_by.map_or_else(|| f.display().to_string(), |n| n.to_string_lossy().into_owned());
        runs.push((name, summary));
    }
    print!("{}", eval::comparison(&runs));
    Ok(())
}

/// `cdp-learner region`: a Nav2D configuration's true region, with the null
/// baselines' in_region on it, or (`--beta-under RULE`) the beta that gives
/// the same region under the other rule.
fn region(config: &std::path::Path, sets: &[String], beta_under: Option<String>) -> Result<()> {
    let cfg = RunConfig::load_with(config, sets)?;
    let cdp_shared::env::EnvConfig::Nav2d(nav) = &cfg.env else { anyhow::bail!("{} is not a Nav2D configuration: only Nav2D has a true region over a room", config.display()) };
    let (beta, rule) = (cfg.preference.beta, cfg.preference.region);
    let region = nav.task().region(beta, rule);
    let name = |r: RegionRule| serde_json::to_value(r).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
    let other = match rule {
        RegionRule::Quantile => RegionRule::MinMax,
        RegionRule::MinMax => RegionRule::Quantile,
    };
    match beta_under {
        Some(name) => {
            let r: RegionRule = serde_json::from_value(serde_json::Value::String(name.clone())).map_err(|_| anyhow::anyhow!("--beta-under {name}: the rules are quantile and min_max"))?;
            println!("{:.4}", region.beta_under(r));
        }
        None => {
            let (near, far) = eval::nav2d::reach(&region).unwrap_or((f64::NAN, f64::NAN));
            let seed = eval::eval_seed(&cfg);
            let share = |ps: &[[f64; 2]]| ps.iter().filter(|p| region.contains(p[0], p[1])).count() as f64 / ps.len() as f64;
            let random = eval::nav2d::random_policy_finals(nav, seed)?;
            let still = eval::nav2d::evaluation_starts(nav, seed)?;
            println!(
                "true region at beta {beta} ({}): {:.3} of the room; the start (0, 0) is {}; its cells lie {near:.2} to {far:.2} from the start; \
                 in_region of a policy that never moves {:.3}, of uniform-random actions {:.3} ({} episodes from the evaluation's starts); the same region under {}: beta {:.4}",
                name(rule),
                region.area_fraction(cdp_shared::env::nav2d::REGION_GRID),
                if region.contains(0.0, 0.0) { "INSIDE it (standing still scores in_region 1)" } else { "outside it" },
                share(&still),
                share(&random),
                random.len(),
                name(other),
                region.beta_under(other)
            );
        }
    }
    Ok(())
}
