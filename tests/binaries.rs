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
        ("cdp", "certs", &["--hub", "network.tls_dir", "ca.key"][..]),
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

/// `cdp sweep` over committed reports: one row per case with its seeds'
/// mean and standard deviation, as computed here from the same files, and a
/// figure; a figure the reports lack is named with the file.
/// Mean and standard deviation (n - 1), as the tables print them.
fn mean_sd(v: &[f64]) -> (f64, f64) {
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    (mean, (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (v.len() - 1) as f64).sqrt())
}

/// `cdp curves` on the committed exploration reports: each case's last
/// value is the mean, over its seeds, of the running mean of the last 20
/// exploration returns.
#[test]
fn curves_average_the_seeds_of_committed_reports() {
    let dir = cdp_tests::tests_file("../docs/results/acceptance");
    let file = |m: &str, s: usize| dir.join(format!("explore_{m}_s{s}.json"));
    let reports: Vec<String> = ["cdp", "smm"].iter().flat_map(|m| (0..3).map(|s| file(m, s).display().to_string()).collect::<Vec<_>>()).collect();
    let out = cdp_tests::scratch("curves").join("explore.png");
    let mut args = vec!["curves", "--by", "method", "--curve", "exploration", "--out", out.to_str().unwrap()];
    args.extend(reports.iter().map(String::as_str));
    let (ok, table, stderr) = run_bin("cdp", &args).unwrap();
    assert!(ok, "{stderr}");
    for m in ["cdp", "smm"] {
        let last: Vec<f64> = (0..3)
            .map(|s| {
                let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(file(m, s)).unwrap()).unwrap();
                let r: Vec<f64> = v["returns"]["exploration"].as_array().unwrap().iter().map(|p| p[1].as_f64().unwrap()).collect();
                r[r.len() - 20..].iter().sum::<f64>() / 20.0
            })
            .collect();
        let (mean, sd) = mean_sd(&last);
        assert!(table.contains(&format!("| {m} | 3 | {mean:.3} ± {sd:.3} |")), "{m}: {mean:.3} ± {sd:.3} not in\n{table}");
    }
    let png = std::fs::read(&out).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000, "{} bytes", png.len());
    let (ok, _, stderr) = run_bin("cdp", &["curves", "--by", "method", "--curve", "accuracy", &reports[0]]).unwrap();
    assert!(!ok && stderr.contains("no curve \"accuracy\"") && stderr.contains("reward_accuracy"), "{stderr}");
}

#[test]
fn sweep_tables_and_draws_the_seeds_of_committed_reports() {
    let dir = cdp_tests::tests_file("../docs/results/acceptance");
    let file = |m: &str, s: usize| dir.join(format!("explore_{m}_s{s}.json"));
    let reports: Vec<String> = ["cdp", "smm_prior", "smm"].iter().flat_map(|m| (0..3).map(|s| file(m, s).display().to_string()).collect::<Vec<_>>()).collect();
    let out = cdp_tests::scratch("sweep").join("explore.png");
    let mut args = vec!["sweep", "--x", "method", "--y", "eval.explore_oracle_return", "--out", out.to_str().unwrap()];
    args.extend(reports.iter().map(String::as_str));
    let (ok, table, stderr) = run_bin("cdp", &args).unwrap();
    assert!(ok, "{stderr}");
    for m in ["cdp", "smm_prior", "smm"] {
        let r: Vec<f64> = (0..3)
            .map(|s| {
                let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(file(m, s)).unwrap()).unwrap();
                v["eval"]["explore_oracle_return"].as_f64().unwrap()
            })
            .collect();
        let (mean, sd) = mean_sd(&r);
        assert!(table.contains(&format!("| {m} | 3 | {mean:.3} ± {sd:.3} |")), "{m}: {mean:.3} ± {sd:.3} not in\n{table}");
    }
    let png = std::fs::read(&out).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000, "{} bytes", png.len());
    let (ok, _, stderr) = run_bin("cdp", &["sweep", "--x", "method", "--y", "eval.nav2d.regionf1", &reports[0]]).unwrap();
    assert!(!ok && stderr.contains("no figure \"eval.nav2d.regionf1\"") && stderr.contains("explore_cdp_s0.json"), "{stderr}");
}
