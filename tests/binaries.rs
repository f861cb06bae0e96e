//! The binaries as a user meets them: help, bad input, the main job.

use cdp_tests::run_bin;

#[test]
fn every_binary_explains_itself() {
    for (bin, word) in [("cdp", "rollouts"), ("cdp", "every process"), ("cdp-actor", "random"), ("cdp-learner", "serve"), ("cdp-labeler", "teacher")] {
        let (ok, out, err) = run_bin(bin, &["--help"]).unwrap();
        assert!(ok, "{bin} --help failed: {err}");
        assert!(out.contains(word), "{bin} --help does not mention {word}: {out}");
    }
}

#[test]
fn each_process_of_a_run_explains_how_to_start_it_alone() {
    for (bin, sub, words) in [
        ("cdp", "run", &["--actors", "Ctrl-C", "processes.json"][..]),
        ("cdp-learner", "serve", &["--run-id", "terminals"][..]),
        ("cdp-actor", "run", &["--actor", "--run-id"][..]),
        ("cdp-labeler", "run", &["--run-id", "pending"][..]),
        ("cdp", "record", &["--run-id", "SIGTERM", "record_flush_every"][..]),
        ("cdp", "inspect", &["killed", "--json", "--config"][..]),
        ("cdp", "replay", &["recorded labels", "--speed", "refused"][..]),
        ("cdp", "plot", &["skills.png", "reward_accuracy.png"][..]),
    ] {
        let (ok, out, err) = run_bin(bin, &[sub, "--help"]).unwrap();
        assert!(ok, "{bin} {sub} --help failed: {err}");
        for w in words {
            assert!(out.contains(w), "{bin} {sub} --help does not mention {w}: {out}");
        }
    }
}

#[test]
fn a_bad_run_configuration_is_refused_before_anything_starts() {
    let out = std::env::temp_dir().join(format!("cdp-test-badcfg-{}", std::process::id()));
    let config = cdp_tests::config_file("nav2d_smoke.toml");
    let (ok, _, err) = run_bin("cdp", &["run", "--config", config.to_str().unwrap(), "--out", out.to_str().unwrap(), "--set", "runtime.actors=0"]).unwrap();
    assert!(!ok);
    assert!(err.contains("runtime.actors = 0: must lie in [1, 64]"), "{err}");
    assert!(!out.join("logs/learner.log").exists(), "a process was started for a refused configuration");
    let (ok, _, err) = run_bin("cdp", &["run", "--config", config.to_str().unwrap(), "--out", out.to_str().unwrap(), "--set", "runtime.queue=3"]).unwrap();
    assert!(!ok && err.contains("no field 'runtime.queue'") && err.contains("queue_batches"), "{err}");
}

#[test]
fn unknown_env_name_is_refused_with_the_valid_ones() {
    let (ok, _, err) = run_bin("cdp-actor", &["random", "--env", "ant"]).unwrap();
    assert!(!ok);
    assert!(err.contains("'ant'") && err.contains("nav2d") && err.contains("half_cheetah"), "{err}");
}

#[test]
fn rollouts_run_one_actor_process_per_env_and_report_speed() {
    let (ok, out, err) = run_bin("cdp", &["rollouts", "--steps", "3200", "--envs-per-actor", "8"]).unwrap();
    assert!(ok, "cdp rollouts failed: {err}");
    for env in ["nav2d", "half_cheetah"] {
        let row = out.lines().find(|l| l.starts_with(env)).unwrap_or_else(|| panic!("no {env} row in:\n{out}"));
        let cols: Vec<&str> = row.split_whitespace().collect();
        assert_eq!(cols[1..4], ["8", "3200", "32"], "envs, steps, episodes of {env}: {row}");
        let steps_per_s: f64 = cols[5].parse().unwrap();
        assert!(steps_per_s > 0.0, "{row}");
    }
    // Two different processes logged their own progress.
    assert!(err.matches("actor started").count() == 2, "{err}");
}

#[test]
fn the_learner_finds_libtorch_and_refuses_a_missing_gpu() {
    let (ok, out, err) = run_bin("cdp-learner", &["device", "--device", "cpu"]).unwrap();
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(report["matmul_check"], true, "{out}");
    if report["cuda_available"] == false {
        let (ok, _, err) = run_bin("cdp-learner", &["device", "--device", "cuda"]).unwrap();
        assert!(!ok && err.contains("cuda:0"), "{err}");
    }
}
