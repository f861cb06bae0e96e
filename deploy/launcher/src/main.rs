//! `cdp`: the launcher. It starts the other processes and reports on them.
//!
//! - `cdp run --config FILE`: a whole multi-process run (learner, labeler,
//!   actors), with live progress (`launch.rs`).
//! - `cdp rollouts`: one actor process per environment stepping it with
//!   random actions, and a table of their speed.
//! - `cdp record`: the recorder process (every stream into run.mcap; the `cdp-runlog` crate, `deploy/runlog`).
//! - `cdp inspect run.mcap`: what a run log holds.
//! - `cdp plot run.mcap --out DIR`: the paper's figures from a run log.
//! - `cdp replay run.mcap`: a new learner trained offline from a run log.
//! - `cdp join --config FILE --run-id ID`: this host's actors or labeler in a
//!   run whose learner runs on another host (`join.rs`); `cdp bridge` carries
//!   the streams between hosts over Zenoh (the `cdp-bridge` crate, `deploy/bridge`).

mod hosts;
mod join;
mod launch;
mod procs;
mod replay;

use cdp_bridge as bridge;
use cdp_bridge::certs;
use cdp_figures::{curves, plot, sweep};
use cdp_runlog as runlog;

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use cdp_shared::env::{RolloutStats, ENV_NAMES};
use clap::builder::PossibleValuesParser;
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "cdp", version, about = "Controlled Diversity with Preference: the launcher.", args_override_self = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run CDP with every process: the learner, the labeler and N actors.
    ///
    /// Checks the configuration, writes it whole to OUT/config.toml, starts
    /// the recorder (OUT/run.mcap), `cdp-learner serve`, `cdp-labeler run`
    /// and `cdp-actor run` for each actor (their logs in OUT/logs/), prints a
    /// progress line every few seconds, restarts any of them that dies
    /// (runtime.max_restarts each: the learner from its checkpoint and query
    /// journal, the recorder into the log's next segment OUT/run.N.mcap; a
    /// child's usage error ends the run at once), and stops everything at
    /// the end or on Ctrl-C. The learner writes OUT/eval.json
    /// and OUT/runtime.json; OUT/processes.json records every process.
    /// Exits non-zero naming the part that failed.
    Run {
        /// The run configuration (TOML; see configs/, every field documented in configs/nav2d.toml).
        #[arg(long)]
        config: PathBuf,
        /// Actor processes (overrides runtime.actors).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..=64))]
        actors: Option<u64>,
        /// Output folder.
        #[arg(long, default_value = "runs/latest")]
        out: PathBuf,
        /// The run's id (its iceoryx2 services are private to it); default run-<time>-<pid>.
        #[arg(long)]
        run_id: Option<String>,
        /// Override a config field, TOML value (repeatable): --set seed=3.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Seconds between progress lines.
        #[arg(long, default_value_t = 5.0)]
        progress_every: f64,
        /// Who answers the preference queries: the config's [teacher], or a
        /// person on the web page (its address is printed).
        #[arg(long, value_enum, default_value = "teacher")]
        labeler: LabelerKind,
        /// With --labeler human: where the page is served; any address but
        /// loopback needs the access token it prints.
        #[arg(long, default_value = "127.0.0.1:8765")]
        labeler_bind: String,
    },
    /// Record every stream of a run into one MCAP file (the launcher starts this).
    ///
    /// Subscribes to transitions, policy, control, queries, labels and
    /// status of run RUN_ID and writes each message as it arrives (zstd
    /// chunks, flushed every runtime.record_flush_every seconds, so a killed
    /// recorder loses at most that much). Ends when the learner says stop,
    /// or on SIGTERM / Ctrl-C, writing the file's summary. Started alone, it
    /// then removes the run's iceoryx2 files if it was the run's last process.
    Record {
        /// The run configuration (recorded whole as the log's metadata).
        #[arg(long)]
        config: PathBuf,
        /// The run to record.
        #[arg(long)]
        run_id: String,
        /// The log to write (replaced if it exists).
        #[arg(long, default_value = "run.mcap")]
        out: PathBuf,
        /// Continue the log in its segment N (`run.N.mcap` beside OUT): what
        /// `cdp run` asks of a recorder it restarts. Every reader takes the
        /// segments as one log. 0 (default) starts a new log at OUT.
        #[arg(long, default_value_t = 0)]
        segment: u32,
    },
    /// What a run log holds: channels with counts and rates, time range, configuration, final figures.
    ///
    /// Reads logs whose recorder was killed too (up to their last complete
    /// chunk; a warning says so).
    Inspect {
        /// The run log (OUT/run.mcap of a `cdp run`).
        log: PathBuf,
        /// Print the whole configuration.
        #[arg(long)]
        config: bool,
        /// Print the report as JSON instead.
        #[arg(long)]
        json: bool,
    },
    /// The paper's figures from a run log or an evaluation report, as PNG files in OUT.
    ///
    /// skills.png (Nav2D: evaluation trajectories over the true preferred
    /// region; HalfCheetah: each skill's x-velocity over time),
    /// preferred_region.png (the estimated S_hat), discriminator.png (the
    /// skill assigned to each buffer state, with centroids), exploration.png
    /// (oracle return of every exploration episode), reward_accuracy.png
    /// (reward-model accuracy against labels used: on its labels and against
    /// the true reward). `cdp run` writes them to OUT/plots. From a report
    /// (an eval.json, e.g. of `cdp-learner train`) the two region figures are
    /// left out (a report holds no region snapshot) and skills.png shows each
    /// skill's first evaluation episode.
    Plot {
        /// The run log (run.mcap), or an evaluation report (a .json file).
        log: PathBuf,
        /// Folder for the figures.
        #[arg(long, default_value = "plots")]
        out: PathBuf,
    },
    /// Figures and a table from many reports: a sweep over a setting, seeds as error bars.
    ///
    /// Each report (an eval.json, e.g. docs/results/acceptance/*.json) is one
    /// point: its x is a setting of the configuration it ran with (--x, e.g.
    /// preference.beta, method, teacher.kind), each y a figure of the report
    /// (--y, a dotted path into its JSON: eval.nav2d.in_region,
    /// eval.nav2d.mean_distance_from_start, eval.half_cheetah.velocity_var,
    /// eval.explore_oracle_return, wall_seconds). Reports of the same x are
    /// that case's seeds: the PNG shows each seed as a dot and the mean with
    /// one standard deviation either side, one panel per --y; the table
    /// (Markdown, on stdout) gives n, mean and standard deviation per x. A `*`
    /// in a path stands for every element of an array
    /// (eval.per_skill.*.mean_x_velocity: every skill's velocity, each a dot;
    /// the mean and deviation over all of them).
    Sweep {
        /// The reports: eval.json files, or folders of them (a folder's *.json
        /// and its subfolders' eval.json: docs/results/acceptance, runs/acceptance).
        #[arg(required = true)]
        reports: Vec<PathBuf>,
        /// The setting on the x axis (dotted, as in --set); several, comma-separated
        /// (teacher.kind,teacher.mistake_prob), make one category per combination.
        #[arg(long)]
        x: String,
        /// A figure on a y axis (dotted path in the report, `*` for every element
        /// of an array); repeat for more panels.
        #[arg(long, required = true)]
        y: Vec<String>,
        /// The PNG to write.
        #[arg(long, default_value = "sweep.png")]
        out: PathBuf,
    },
    /// Learning curves from many reports, one line per case, seeds averaged.
    ///
    /// Each report (an eval.json) adds one seed to the case of its --by
    /// setting (e.g. teacher.kind, preference.selection). Curves:
    /// exploration and skill_learning (true return of the episodes against
    /// env steps, a running mean of 20), reward_accuracy (r_hat against the
    /// true reward: the fraction of random buffer segment pairs it orders as
    /// the true return does) and label_accuracy (r_hat on its own labels),
    /// both against labels used. Seeds are drawn thin, their mean thick; the
    /// table (Markdown, on stdout) gives each case's last value, mean and
    /// standard deviation over seeds.
    Curves {
        /// The reports: eval.json files, or folders of them (a folder's *.json
        /// and its subfolders' eval.json: docs/results/acceptance, runs/acceptance).
        #[arg(required = true)]
        reports: Vec<PathBuf>,
        /// The setting that tells cases apart (dotted, as in --set); several,
        /// comma-separated, make one case per combination.
        #[arg(long)]
        by: String,
        /// A curve: exploration, skill_learning, reward_accuracy or label_accuracy; repeat for more panels.
        #[arg(long = "curve", required = true)]
        curves: Vec<String>,
        /// The PNG to write.
        #[arg(long, default_value = "curves.png")]
        out: PathBuf,
    },
    /// Train a new learner offline from a run log: its transitions and its labels.
    ///
    /// Starts `cdp-learner serve` with the recorded configuration (or
    /// --config, with --set; a learner whose [env] or skills differ from the
    /// recorded ones is refused, the differences named), publishes the
    /// recorded transitions to it phase by phase, answers its preference
    /// queries with the recorded labels (nobody is asked again), and for the
    /// evaluation starts fresh actors that roll the new policy out. OUT gets
    /// config.toml, eval.json, runtime.json and the logs.
    Replay {
        /// The run log (OUT/run.mcap of a `cdp run`).
        log: PathBuf,
        /// The learner's configuration; default the recorded one.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override a config field, TOML value (repeatable): --set explore_sac.lr=1e-3.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Output folder of the new learner.
        #[arg(long, default_value = "runs/replay")]
        out: PathBuf,
        /// max: as fast as the learner takes them; recorded: at the recorded pace.
        #[arg(long, value_enum, default_value = "max")]
        speed: replay::Speed,
    },
    /// Take part in a run whose learner runs on another host: this host's actors and/or labeler.
    ///
    /// Every host uses the same configuration file, with a [network] table
    /// naming the learner's host (network.hub) and which parts run elsewhere
    /// (network.remote_actors, network.remote_labeler), and the same --run-id
    /// as `cdp run` there. Starts the bridge to the hub (it refuses a hub of
    /// another configuration, run or cdp version, naming the difference),
    /// then the actors and the labeler, restarts what fails, and ends when
    /// the learner says stop. Logs in OUT/logs/.
    Join {
        /// The run configuration: the same file (and --set) as on the learner's host.
        #[arg(long)]
        config: PathBuf,
        /// The run's id, as given to `cdp run --run-id` on the learner's host.
        #[arg(long)]
        run_id: String,
        /// Output folder (config.toml and the logs of this host's processes).
        #[arg(long, default_value = "runs/join")]
        out: PathBuf,
        /// Override a config field, TOML value (repeatable), as on the learner's host.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Actor ids to run here, e.g. 2,3 (each must be in network.remote_actors);
        /// default all of network.remote_actors, unless only --labeler is given.
        #[arg(long, value_delimiter = ',')]
        actors: Option<Vec<usize>>,
        /// Run the labeler here (network.remote_labeler must be true); the
        /// default when no --actors are named and network.remote_labeler is true.
        #[arg(long)]
        labeler: bool,
        /// With --labeler: who answers, the config's [teacher] or a person on the web page.
        #[arg(long, value_enum, default_value = "teacher")]
        labeler_kind: LabelerKind,
        /// With --labeler-kind human: where the page is served.
        #[arg(long, default_value = "127.0.0.1:8765")]
        labeler_bind: String,
    },
    /// Carry a run's streams between hosts over Zenoh (`cdp run` and `cdp join` start this).
    ///
    /// On the learner's host (--side hub) it listens at network.listen (or
    /// network.hub); elsewhere (--side spoke) it connects to network.hub.
    /// Transitions, labels, status and events go to the hub; policy, control
    /// and queries come from it. Lossless under backpressure = "block";
    /// authenticated by network.user and the password, and/or mutual TLS
    /// (network.tls_dir); stops shortly after
    /// the learner's stop, or on SIGTERM / Ctrl-C (started alone, it then
    /// removes the run's iceoryx2 files if it was the run's last process here).
    Bridge {
        /// The run configuration (OUT/config.toml of `cdp run` / `cdp join`).
        #[arg(long)]
        config: PathBuf,
        /// The run to bridge.
        #[arg(long)]
        run_id: String,
        /// hub (the learner's host) or spoke (any other).
        #[arg(long, value_enum)]
        side: bridge::Side,
        /// This host's name in the other hosts' logs.
        #[arg(long, default_value_t = bridge::host_name())]
        host: String,
        /// Speak another protocol version (for tests of the refusal of
        /// peers of other versions).
        #[arg(long, hide = true, default_value_t = cdp_shared::wire::PROTOCOL_VERSION)]
        protocol: u32,
        /// A spoke: the actor ids this host runs (comma-separated), each
        /// claimed from the hub before it starts; the hub refuses an id
        /// another host holds, so no actor runs twice.
        #[arg(long, value_delimiter = ',')]
        actors: Vec<u32>,
        /// A spoke: write the incarnation the hub granted each actor id here (JSON).
        #[arg(long)]
        grants: Option<PathBuf>,
        /// The hub, started again after its bridge failed (`cdp run` passes
        /// it): the earlier book of actor owners is lost, so every remote
        /// actor id whose owner is not heard within network.host_timeout +
        /// 15 s is taken over by the hub. A spoke's bridge claims its ids
        /// again on every start and takes nothing of it.
        #[arg(long)]
        restarted: bool,
        /// A spoke: this host runs the run's labeler (its status says so,
        /// for the labels of each host in runtime.json).
        #[arg(long)]
        labeler: bool,
    },
    /// Make the certificates of a run over mutual TLS (network.tls_dir).
    ///
    /// Makes a certificate authority in DIR (ca.pem, and ca.key, which signs:
    /// keep it private), or reuses the one there, and one folder per host:
    /// DIR/hub for the learner's host, whose certificate names --hub (the
    /// address in network.hub), and DIR/NAME for each of --hosts. Each
    /// folder holds ca.pem, host.pem and host.key: copy it to its machine and
    /// set network.tls_dir to it there, with network.hub = "tls/HOST:PORT".
    /// Run again with new names to add hosts; a host is never made twice.
    Certs {
        /// Where the authority and the host folders go.
        #[arg(long)]
        dir: PathBuf,
        /// The hub's address as the other hosts dial it (an IP address or a
        /// DNS name: the host part of network.hub).
        #[arg(long)]
        hub: Option<String>,
        /// The other hosts' folder names (comma-separated): letters, digits, '-' and '.'.
        #[arg(long, value_delimiter = ',')]
        hosts: Vec<String>,
    },
    /// Random-action rollouts of every environment, one actor process each, in parallel.
    ///
    /// Starts `cdp-actor random` for each env named by --env (default: all),
    /// waits for them and prints a table of steps/s.
    Rollouts {
        /// Environments to run (repeat the flag for several); default all.
        #[arg(long = "env", value_parser = PossibleValuesParser::new(ENV_NAMES))]
        envs: Vec<String>,
        /// Environments per actor process.
        #[arg(long = "envs-per-actor", default_value_t = 16)]
        envs_per_actor: u64,
        /// Env steps per actor process.
        #[arg(long, default_value_t = 200_000)]
        steps: u64,
        /// Seed of the actions and reset noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LabelerKind {
    /// The simulated teacher of the config's [teacher] table.
    Teacher,
    /// A person, on the web page.
    Human,
}

fn main() -> std::process::ExitCode {
    cdp_shared::logging::run_main(run)
}

fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Run { config, actors, out, run_id, sets, progress_every, labeler, labeler_bind } => {
            let human = (labeler == LabelerKind::Human).then_some(labeler_bind);
            launch::run(launch::RunArgs { config, actors: actors.map(|a| a as usize), out, run_id, sets, progress_every, human })
        }
        Command::Join { config, run_id, out, sets, actors, labeler, labeler_kind, labeler_bind } => {
            let human = (labeler_kind == LabelerKind::Human).then_some(labeler_bind);
            join::run(join::JoinArgs { config, run_id, out, sets, actors, labeler, human })
        }
        Command::Bridge { config, run_id, side, host, protocol, actors, grants, restarted, labeler } => {
            if side == bridge::Side::Hub && (!actors.is_empty() || grants.is_some()) {
                anyhow::bail!("--actors and --grants are a spoke's: the hub grants actor ids, it does not claim them");
            }
            bridge::serve(bridge::BridgeArgs { config, run_id, side, host, protocol, actors, grants, restarted, labeler })
        }
        Command::Certs { dir, hub, hosts } => {
            for made in certs::make(&certs::CertsArgs { dir, hub, hosts })? {
                println!("{}", made.display());
            }
            Ok(())
        }
        Command::Rollouts { envs, envs_per_actor, steps, seed } => rollouts(envs, envs_per_actor, steps, seed),
        Command::Plot { log, out } => {
            for p in plot::plot(&log, &out)? {
                println!("{}", p.display());
            }
            Ok(())
        }
        Command::Sweep { reports, x, y, out } => {
            print!("{}", sweep::run(&sweep::SweepArgs { reports, x, y, out: out.clone() })?);
            eprintln!("figure: {}", out.display());
            Ok(())
        }
        Command::Curves { reports, by, curves, out } => {
            print!("{}", curves::run(&curves::CurvesArgs { reports, by, curves, out: out.clone() })?);
            eprintln!("figure: {}", out.display());
            Ok(())
        }
        Command::Replay { log, config, sets, out, speed } => replay::run(replay::ReplayArgs { log, config, sets, out, speed }),
        Command::Record { config, run_id, out, segment } => runlog::record::run(runlog::record::RecordArgs { config, run_id, out, segment }),
        Command::Inspect { log, config, json } => {
            let report = runlog::inspect::report(&log)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                runlog::inspect::print(&report, config);
            }
            if let Some(w) = &report.warning {
                tracing::warn!("{w}");
            }
            Ok(())
        }
    }
}

fn rollouts(mut envs: Vec<String>, envs_per_actor: u64, steps: u64, seed: u64) -> Result<()> {
    if envs.is_empty() {
        envs = ENV_NAMES.iter().map(|s| s.to_string()).collect();
    }
    let mut children = Vec::new();
    for env in &envs {
        let child = procs::command("cdp-actor")?
            .args(["random", "--json", "--env", env])
            .args(["--envs", &envs_per_actor.to_string(), "--steps", &steps.to_string(), "--seed", &seed.to_string()])
            .spawn()
            .with_context(|| format!("starting the {env} actor"))?;
        tracing::info!(env = %env, pid = child.id(), "actor started");
        children.push((env, child));
    }
    let mut rows = Vec::new();
    let mut failed = Vec::new();
    for (env, child) in children {
        let out = child.wait_with_output().with_context(|| format!("waiting for the {env} actor"))?;
        if !out.status.success() {
            failed.push(format!("{env} actor ({})", out.status));
            continue;
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let stats: RolloutStats = serde_json::from_str(text.trim())
            .with_context(|| format!("reading the {env} actor's report {:?}", text.trim()))?;
        rows.push(stats);
    }
    if !failed.is_empty() {
        bail!("failed: {}", failed.join(", "));
    }
    println!("{:<14} {:>6} {:>10} {:>9} {:>8} {:>12} {:>12}", "env", "envs", "steps", "episodes", "seconds", "steps/s", "mean return");
    for s in &rows {
        println!(
            "{:<14} {:>6} {:>10} {:>9} {:>8.2} {:>12.0} {:>12.3}",
            s.env, s.num_envs, s.steps, s.episodes, s.seconds, s.steps_per_second, s.mean_return
        );
    }
    Ok(())
}
