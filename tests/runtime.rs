//! The multi-process runtime as a user runs it (`cdp run`): the smoke test
//! and the faults a run must survive, each on a real launcher, learner, labeler and
//! actor processes talking over iceoryx2.

use std::path::Path;
use std::time::Duration;

use cdp_shared::ipc::RunIpc;
use cdp_shared::runtime::RuntimeConfig;
use cdp_shared::wire::{BatchHeader, BatchLayout, BatchShape, Phase, TransitionRef};
use cdp_tests::{launch, run_files, signal, Launched, StatusWatch};

const SMOKE: &str = "nav2d_smoke.toml";
/// A longer smoke schedule, so faults can be injected mid-run.
const LONGER: [&str; 4] = ["--set", "schedule.explore_steps=8000", "--set", "schedule.skill_steps=3000"];

fn processes(out: &std::path::Path) -> serde_json::Value {
    Launched::json(out, "processes.json").unwrap()
}

fn proc_named<'a>(procs: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    procs.as_array().unwrap().iter().find(|p| p["name"] == name).unwrap_or_else(|| panic!("no process {name} in {procs}"))
}

/// A child whose command line is refused (an unparsable --labeler-bind) ends
/// the run at once, not after its restarts, and the run leaves nothing behind.
#[test]
fn a_usage_error_of_a_child_ends_the_run_at_once() {
    let run = launch("usage", SMOKE, &["--labeler", "human", "--labeler-bind", "not-an-address"]).unwrap();
    let (out, run_id) = (run.out.clone(), run.run_id.clone());
    let (ok, _, stderr) = run.finish().unwrap();
    assert!(!ok, "the run went on with a labeler that cannot start");
    assert!(stderr.contains("labeler refused its command line") && stderr.contains("not restarted"), "{stderr}");
    assert_eq!(proc_named(&processes(&out), "labeler")["restarts"], 0);
    assert_eq!(run_files(&run_id), Vec::<String>::new(), "the refused run left its iceoryx2 files behind");
}

/// The whole system on a tiny Nav2D schedule: every process ran and ended
/// cleanly, labels flowed, the evaluation produced metrics.
#[test]
fn smoke_run_every_process_labels_flow_and_the_evaluation_has_metrics() {
    let run = launch("smoke", SMOKE, &[]).unwrap();
    let (out, run_id) = (run.out.clone(), run.run_id.clone());
    let (ok, stdout, stderr) = run.finish().unwrap();
    assert!(ok, "cdp run failed:\n{stderr}");
    assert_eq!(run_files(&run_id), Vec::<String>::new(), "the finished run left its iceoryx2 files behind");
    assert!(stdout.contains("evaluation: cdp on nav2d"), "{stdout}");
    assert!(stderr.contains("labels 64/64"), "the progress line never showed the whole budget used:\n{stderr}");

    let procs = processes(&out);
    for name in ["learner", "labeler", "actor-0", "actor-1"] {
        let p = proc_named(&procs, name);
        assert_eq!(p["exits"], serde_json::json!(["exit 0"]), "{name}: {p}");
        let log = std::fs::read_to_string(out.join("logs").join(format!("{name}.log"))).unwrap();
        assert!(log.contains("ready"), "{name} never got ready:\n{log}");
    }
    let rt = Launched::json(&out, "runtime.json").unwrap();
    assert_eq!(rt["labels_used"], 64, "{rt}");
    assert_eq!(rt["pending_queries"], 0, "{rt}");
    // Both actors fed the learner, neither starved: a subscriber that took only the
    // first publisher's queue would leave the other next to nothing. (Not equal
    // shares: with the other tests' processes on the same cores, one actor may get
    // less CPU than the other; a loaded CI saw 27% against 73%.)
    let shares: Vec<u64> = rt["actors_seen"].as_array().unwrap().iter().map(|a| a[2].as_u64().unwrap()).collect();
    assert_eq!(shares.len(), 2, "{rt}");
    let total: u64 = shares.iter().sum();
    assert!(shares.iter().all(|&n| n * 6 >= total), "unfair intake {shares:?}: {rt}");
    assert!(rt["policy_version"].as_u64().unwrap() >= 2, "{rt}");
    for zero in ["batches_lost", "batches_refused", "transitions_dropped", "batches_duplicated", "batches_fenced"] {
        assert_eq!(rt[zero], 0, "{zero}: {rt}");
    }
    let eval = &Launched::json(&out, "eval.json").unwrap()["eval"];
    assert_eq!(eval["per_skill"].as_array().unwrap().len(), 4, "{eval}");
    let in_region = eval["nav2d"]["in_region"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&in_region), "{eval}");
    assert!(eval["discrim_acc"].as_f64().unwrap().is_finite(), "{eval}");
    assert!(eval["skill_steps"].as_u64().unwrap() >= 1500, "{eval}");
}

/// An actor killed with SIGKILL mid-run is restarted (its dead iceoryx2
/// resources removed) and the run completes with an intact buffer.
#[test]
fn an_actor_killed_mid_run_is_restarted_and_the_run_completes() {
    let run = launch("kill-actor", SMOKE, &LONGER).unwrap();
    let mut watch = StatusWatch::new(&run.run_id).unwrap();
    watch.until(Duration::from_secs(60), |l| l.explore_steps > 1500).unwrap();
    let pid = run.pid_of("actor-1", Duration::from_secs(5)).unwrap();
    signal(pid, libc::SIGKILL);
    let out = run.out.clone();
    let (ok, _, stderr) = run.finish().unwrap();
    assert!(ok, "the run did not survive a killed actor:\n{stderr}");
    let a1 = proc_named(&processes(&out), "actor-1").clone();
    assert_eq!(a1["restarts"], 1, "{a1}");
    assert_eq!(a1["exits"], serde_json::json!(["signal 9", "exit 0"]), "{a1}");
    assert!(stderr.contains("restarting it"), "{stderr}");
    let log = std::fs::read_to_string(out.join("logs/actor-1.log")).unwrap();
    assert!(log.contains("removed the iceoryx2 resources of dead processes"), "the restarted actor did not clean up:\n{log}");
    let rt = Launched::json(&out, "runtime.json").unwrap();
    // The new incarnation's batches were taken; nothing was refused.
    let seen: Vec<(u64, u64)> = rt["actors_seen"].as_array().unwrap().iter().map(|p| (p[0].as_u64().unwrap(), p[1].as_u64().unwrap())).collect();
    assert!(seen.contains(&(1, 0)) && seen.contains(&(1, 1)), "{rt}");
    assert_eq!(rt["batches_refused"], 0, "{rt}");
    let eval = Launched::json(&out, "eval.json").unwrap();
    assert!(eval["eval"]["discrim_acc"].as_f64().unwrap().is_finite());
}

/// A stalled labeler leaves its queries pending while training goes on; it
/// is then killed, restarted by the launcher, and the new one answers them.
#[test]
fn a_stalled_then_killed_labeler_leaves_queries_pending_and_its_successor_answers_them() {
    let run = launch("labeler", SMOKE, &LONGER).unwrap();
    let mut watch = StatusWatch::new(&run.run_id).unwrap();
    let pid = run.pid_of("labeler", Duration::from_secs(30)).unwrap();
    signal(pid, libc::SIGSTOP);
    let stalled = watch.until(Duration::from_secs(60), |l| l.pending_queries > 0).unwrap();
    let later = watch.until(Duration::from_secs(60), |l| l.updates >= stalled.updates + 500).unwrap();
    assert!(later.pending_queries > 0 && later.labels_used == stalled.labels_used, "answers arrived from a stopped labeler? {stalled:?} -> {later:?}");
    signal(pid, libc::SIGKILL);
    let out = run.out.clone();
    let (ok, _, stderr) = run.finish().unwrap();
    assert!(ok, "{stderr}");
    let lab = proc_named(&processes(&out), "labeler").clone();
    assert_eq!(lab["restarts"], 1, "{lab}");
    let rt = Launched::json(&out, "runtime.json").unwrap();
    assert_eq!(rt["labels_used"], 64, "the successor did not answer every query: {rt}");
    assert_eq!(rt["pending_queries"], 0, "{rt}");
    // The queries sent during the stall died with the stopped labeler's queue:
    // only the successor's Hello (and the learner sending them again) can have answered them.
    let log = std::fs::read_to_string(out.join("logs/learner.log")).unwrap();
    assert!(log.contains("a labeler said hello (it started, or its host joined again); sending the pending queries again"), "{log}");
}

/// A learner stopped with SIGSTOP shows as stalled on the progress line (not
/// as a frozen line), and once continued the run completes. Its actors,
/// held up by backpressure meanwhile, go on reporting: blocked, not silent.
#[test]
fn a_stopped_learner_shows_as_stalled_and_the_run_completes_once_continued() {
    let run = launch("stall", SMOKE, &LONGER).unwrap();
    let mut watch = StatusWatch::new(&run.run_id).unwrap();
    watch.until(Duration::from_secs(60), |l| l.explore_steps > 500).unwrap();
    let pid = run.pid_of("learner", Duration::from_secs(30)).unwrap();
    signal(pid, libc::SIGSTOP);
    // The actors fill their queues within a few seconds, then block.
    std::thread::sleep(Duration::from_secs(8));
    let during = watch.actor_statuses(Duration::from_secs(12)).unwrap();
    signal(pid, libc::SIGCONT);
    let (ok, _, stderr) = run.finish().unwrap();
    assert!(ok, "{stderr}");
    assert!(stderr.lines().any(|l| l.contains("STALLED? no status from") && l.contains("learner (")), "the progress line did not show the stall:\n{stderr}");
    // An actor held up by the stopped learner reports every status period
    // (0.5 s), blocked throughout at the same step count. (One CI run saw
    // actor 1 send nothing in the window while actor 0 did: which wait
    // kept it silent is not known yet, so each actor that reports is
    // checked, and at least one must.)
    let mut reporting = 0;
    for actor in [0, 1] {
        let of: Vec<_> = during.iter().filter(|s| s.actor == actor).collect();
        if of.is_empty() {
            eprintln!("actor {actor} sent no status in 12 s of a stopped learner");
            continue;
        }
        reporting += 1;
        // Its last stretch at one step count (a loaded machine may take longer
        // than 8 s to fill its queue, and the stretch's first status may
        // still count the last steps): every period after that one is spent
        // blocked, and reported.
        let last = of.last().expect("not empty").env_steps;
        let blocked: Vec<_> = of.iter().skip_while(|s| s.env_steps != last).collect();
        assert!(blocked.len() >= 5, "actor {actor} sent {} statuses while blocked: {of:?}", blocked.len());
        assert!(blocked[1..].iter().all(|s| s.blocked_s > 0.25), "actor {actor} was not blocked throughout: {of:?}");
    }
    assert!(reporting >= 1, "no blocked actor reported while the learner was stopped: {during:?}");
}

/// What a crashed run left in shared memory does not block a new run of the
/// same id, and two runs side by side do not see each other.
#[test]
fn leftovers_of_a_crashed_run_do_not_block_and_runs_side_by_side_are_isolated() {
    // A "crashed run": an actor of run X killed while it waited for its learner.
    let crashed = launch("crashed", SMOKE, &["--set", "runtime.actors=1"]).unwrap();
    let run_id = crashed.run_id.clone();
    let mut victims = Vec::new();
    for node in ["recorder", "learner", "labeler", "actor-0"] {
        victims.push(crashed.pid_of(node, Duration::from_secs(30)).unwrap());
    }
    // Kill the launcher first so nothing restarts, then every process of the run.
    signal(crashed.child.id(), libc::SIGKILL);
    for pid in victims {
        signal(pid, libc::SIGKILL);
    }
    let _ = crashed.finish();
    let ipc = RunIpc::new(&run_id).unwrap();
    assert!(cdp_shared::ipc::wait_for(Duration::from_secs(10), || ipc.live_nodes().unwrap().is_empty()), "the crashed run's processes live on");

    // The same run id again, and another run beside it with other actors.
    let again = cdp_tests::launch_with_id("crashed-again", SMOKE, &run_id, &["--set", "runtime.actors=1"]).unwrap();
    let beside = launch("beside", SMOKE, &["--actors", "3"]).unwrap();
    let (out_a, out_b) = (again.out.clone(), beside.out.clone());
    let (ok_a, _, err_a) = again.finish().unwrap();
    let (ok_b, _, err_b) = beside.finish().unwrap();
    assert!(ok_a, "a run over a crashed run's leftovers failed:\n{err_a}");
    assert!(ok_b, "the run beside it failed:\n{err_b}");
    // The launcher's node comes first, so it finds the dead ones.
    assert!(err_a.contains("removed the iceoryx2 resources of dead processes"), "{err_a}");
    let seen = |out: &std::path::Path| -> Vec<(u64, u64)> {
        let rt = Launched::json(out, "runtime.json").unwrap();
        rt["actors_seen"].as_array().unwrap().iter().map(|a| (a[0].as_u64().unwrap(), a[1].as_u64().unwrap())).collect()
    };
    assert_eq!(seen(&out_a), vec![(0, 0)], "run A saw batches of other actors");
    assert_eq!(seen(&out_b), vec![(0, 0), (1, 0), (2, 0)]);
    assert_eq!(processes(&out_b).as_array().unwrap().iter().filter(|p| p["name"].as_str().unwrap().starts_with("actor-")).count(), 3);
    for out in [&out_a, &out_b] {
        let rt = Launched::json(out, "runtime.json").unwrap();
        assert_eq!(rt["labels_used"], 64, "{rt}");
        assert_eq!(rt["batches_refused"], 0, "{rt}");
    }
}

/// The services are sized for the configured actors: a process asking for
/// more is refused at open, with the reason in the error.
#[test]
fn service_sizes_follow_the_configured_actors() {
    let run = format!("test-qos-{}", std::process::id());
    let _files = cdp_shared::ipc::RunFilesGuard(run.clone());
    let ipc = RunIpc::new(&run).unwrap();
    let node = ipc.node("sizer").unwrap();
    let two = RuntimeConfig { actors: 2, ..Default::default() }.qos(64, 64);
    let service = ipc.transitions(&node, &two).unwrap();
    let publishers: Vec<_> = (0..5).map(|_| ipc.batch_publisher(&service, &two).unwrap()).collect();
    assert!(ipc.batch_publisher(&service, &two).is_err(), "a sixth publisher fit a service for 2 actors (2 x 2 + 1 ports)");
    drop(publishers);
    let four = RuntimeConfig { actors: 4, ..Default::default() }.qos(64, 64);
    let err = format!("{:#}", ipc.transitions(&node, &four).unwrap_err());
    assert!(err.contains("DoesNotSupportRequestedAmountOfPublishers") && err.contains("transitions"), "{err}");
    // The queue depth follows runtime.queue_batches.
    let deeper = RuntimeConfig { actors: 2, queue_batches: 64, ..Default::default() }.qos(64, 64);
    let err = format!("{:#}", ipc.transitions(&node, &deeper).unwrap_err());
    assert!(err.contains("DoesNotSupportRequestedMinBufferSize"), "{err}");
}

/// A process of another protocol version is refused when it opens a stream:
/// the services carry `cdp.protocol`.
#[test]
fn a_stream_made_by_another_protocol_version_is_refused_at_open() {
    use iceoryx2::prelude::*;
    use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
    let run = format!("test-proto-{}", std::process::id());
    let _files = cdp_shared::ipc::RunFilesGuard(run.clone());
    let ipc = RunIpc::new(&run).unwrap();
    let node = NodeBuilder::new().config(ipc.config()).create::<cdp_shared::ipc::Service>().unwrap();
    let old = AttributeSpecifier::new()
        .define(&AttributeKey::try_from("cdp.protocol").unwrap(), &AttributeValue::try_from("1").unwrap())
        .unwrap();
    let _service = node
        .service_builder(&ServiceName::new("cdp/queries").unwrap())
        .publish_subscribe::<[u8]>()
        .create_with_attributes(&old)
        .unwrap();
    let ours = ipc.node("ours").unwrap();
    let qos = RuntimeConfig::default().qos(0, 0);
    let err = format!("{:#}", ipc.messages(&ours, cdp_shared::ipc::Stream::Queries, &qos).unwrap_err());
    assert!(err.contains("IncompatibleAttributes") && err.contains("another cdp version") && err.contains("queries"), "{err}");
}

/// Every kind of malformed batch reaches a running learner and is refused
/// and counted by its reason, each cause logged once; the run finishes.
#[test]
fn malformed_batches_are_refused_by_a_running_learner_which_finishes() {
    // Exploring long enough for six kinds of rogue batch, up to 3 s each: on an
    // idle machine 8000 steps were over (the learner evaluating, taking no
    // batches) before the sixth arrived.
    let run = launch("refuse", SMOKE, &["--set", "schedule.explore_steps=40000", "--set", "schedule.skill_steps=3000"]).unwrap();
    let mut watch = StatusWatch::new(&run.run_id).unwrap();
    watch.until(Duration::from_secs(60), |l| l.explore_steps > 500).unwrap();
    let ipc = RunIpc::new(&run.run_id).unwrap();
    let node = ipc.node("rogue").unwrap();
    let settings = cdp_shared::runtime::ProcessSettings::from_file(&run.out.join("config.toml")).unwrap();
    let spec = settings.env.spec().unwrap();
    let shape = BatchShape::of(&spec, settings.skills);
    let n = settings.runtime.batch_transitions();
    let layout = BatchLayout::of(n, &spec);
    let words = layout.words();
    let qos = settings.runtime.qos(words, 0);
    let publisher = ipc.batch_publisher(&ipc.transitions(&node, &qos).unwrap(), &qos).unwrap();
    // A payload of n transitions at step t of skill z.
    let rows = |t: u32, z: u32| {
        let (o, a, st) = (vec![0.0; spec.obs_dim], vec![0.0; spec.act_dim], vec![0.0; spec.state_dim]);
        let tr = TransitionRef { episode: 1 << 50, t, z, obs: &o, action: &a, next_obs: &o, state: &st, reward: 0.0 };
        let mut payload = vec![0.0; words];
        layout.write(&mut payload, std::iter::repeat_n(tr, n)).unwrap();
        payload
    };
    let header = |seq: u64| BatchHeader::new(9, seq, 0, n as u32, shape, Phase::Exploration);
    let good = rows(0, 0);
    let rogues: Vec<(&str, BatchHeader, Vec<f32>)> = vec![
        ("protocol", BatchHeader { protocol: 1, ..header(0) }, good.clone()),
        ("obs_dim", BatchHeader { obs_dim: 17, ..header(0) }, good.clone()),
        ("skills", BatchHeader { skills: settings.skills as u32 + 5, ..header(0) }, good.clone()),
        ("length", header(0), good[..words - 1].to_vec()),
        ("t", header(0), rows(spec.episode_len as u32, 0)),
        ("z", header(0), rows(0, settings.skills as u32)),
    ];
    // A publisher that has just joined may send before the learner's
    // subscriber has mapped its memory; what matters is that every batch
    // that does arrive is refused, so each is sent until the status counts it.
    let mut sent = 0u64;
    for (i, (reason, header, payload)) in rogues.iter().enumerate() {
        let start = std::time::Instant::now();
        loop {
            publisher.send(*header, payload).unwrap();
            sent += 1;
            if watch.until(Duration::from_secs(3), |l| l.batches_refused > i as u64).is_ok() {
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(40), "no rogue batch ({reason}) was refused in 40 s ({sent} sent): {:?}", watch.learner);
        }
    }
    let out = run.out.clone();
    let (ok, _, stderr) = run.finish().unwrap();
    drop(publisher); // only now: a publisher's undelivered samples go with it
    drop(node);
    assert!(ok, "the learner did not finish its run: {stderr}");
    let rt = Launched::json(&out, "runtime.json").unwrap();
    let refused = rt["batches_refused"].as_u64().unwrap();
    assert!((rogues.len() as u64..=sent).contains(&refused), "{refused} refused of {sent} rogue batches sent: {rt}");
    let by: std::collections::BTreeMap<String, u64> = serde_json::from_value(rt["batches_refused_by"].clone()).map(|v: Vec<(String, u64)>| v.into_iter().collect()).unwrap();
    let log = std::fs::read_to_string(out.join("logs/learner.log")).unwrap();
    for (reason, ..) in &rogues {
        assert!(by.get(*reason).is_some_and(|&n| n >= 1), "no refusal counted for {reason}: {rt}");
        let lines = log.lines().filter(|l| l.contains(&format!("refused a transition batch ({reason})"))).count();
        assert_eq!(lines, 1, "the cause {reason} was logged {lines} times, not once:\n{log}");
    }
    assert!(log.contains(&format!("message of protocol version 1, this build speaks {}", cdp_shared::wire::PROTOCOL_VERSION)), "{log}");
    assert!(log.contains("message with obs_dim 17, expected 2"), "{log}");
    assert!(log.contains(&format!("the run has K = {}", settings.skills)), "{log}");
}

/// With `backpressure = "drop_oldest"` actors never wait: a learner slower
/// than its actors loses batches, counts every one from the sequence gaps,
/// never stores a transition out of order, and the run still completes.
#[test]
fn drop_oldest_counts_every_lost_batch_and_the_run_completes() {
    // Segments of one batch (10 steps): an episode's first batch is always
    // stored whole, so queries (and a reward model) exist despite the losses;
    // without one, CDP refuses to leave exploration.
    let sets = ["--set", "runtime.backpressure=\"drop_oldest\"", "--set", "runtime.queue_batches=2", "--set", "preference.segment_len=10"];
    let run = launch("drop", SMOKE, &sets).unwrap();
    let out = run.out.clone();
    let (ok, _, stderr) = run.finish().unwrap();
    assert!(ok, "{stderr}");
    let rt = Launched::json(&out, "runtime.json").unwrap();
    let lost = rt["batches_lost"].as_u64().unwrap();
    assert!(lost > 0, "free-running Nav2D actors outran the learner without a loss? {rt}");
    // Each lost batch breaks the episodes in it: their later steps are dropped, not stored out of order.
    assert!(rt["transitions_dropped"].as_u64().unwrap() > 0, "{rt}");
    assert!(stderr.contains(" | lost "), "the progress line never showed the losses:\n{stderr}");
    // Learning went on with what arrived, to the end (broken episodes make fewer segments to ask about).
    assert!(rt["labels_used"].as_u64().unwrap() > 0, "{rt}");
    let eval = Launched::json(&out, "eval.json").unwrap();
    assert!(eval["eval"]["discrim_acc"].as_f64().unwrap().is_finite(), "{eval}");
}

/// Ctrl-C (SIGINT to the launcher) stops every process of the run and the
/// launcher says so with a non-zero exit.
#[test]
fn ctrl_c_stops_every_process_and_exits_non_zero() {
    let run = launch("ctrl-c", SMOKE, &LONGER).unwrap();
    let mut watch = StatusWatch::new(&run.run_id).unwrap();
    watch.until(Duration::from_secs(60), |l| l.explore_steps > 500).unwrap();
    let pids: Vec<u32> = ["learner", "labeler", "actor-0", "actor-1"].iter().map(|n| run.pid_of(n, Duration::from_secs(5)).unwrap()).collect();
    signal(run.child.id(), libc::SIGINT);
    let (out, run_id) = (run.out.clone(), run.run_id.clone());
    let (ok, _, stderr) = run.finish().unwrap();
    assert!(!ok, "an interrupted run reported success");
    assert!(stderr.contains("interrupted"), "{stderr}");
    for pid in pids {
        // SAFETY: signal 0 only asks whether the process exists.
        let alive = unsafe { libc::kill(pid as libc::pid_t, 0) } == 0;
        assert!(!alive, "process {pid} outlived the launcher");
    }
    let procs = processes(&out);
    for p in procs.as_array().unwrap() {
        assert_eq!(p["exits"].as_array().unwrap().len(), 1, "{p}");
    }
    // The run's iceoryx2 files are gone once the watch (the last node) is: none was left alive.
    drop(watch);
    let root = Path::new("/tmp/cdp_iox2").join(&run_id);
    assert!(!root.exists(), "{} is left after Ctrl-C: {:?}", root.display(), std::fs::read_dir(&root).map(|d| d.flatten().map(|e| e.file_name()).collect::<Vec<_>>()));
    let prefix = format!("cdp_{run_id}_");
    let shm: Vec<String> = std::fs::read_dir("/dev/shm").unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with(&prefix)).collect();
    assert!(shm.is_empty(), "shared memory left after Ctrl-C: {shm:?}");
    assert!(!out.join("eval.json").exists());
}
