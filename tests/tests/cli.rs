//! The `crl` simulator commands, run as a user runs them.

use crl_tests::crl;
use serde_json::Value;

fn json(out: &std::process::Output) -> Value {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

#[test]
fn fk_prints_the_spec_reference_tip() {
    let v = json(&crl(&["fk", "--q", "10,0,0"]));
    assert!((v["x"].as_f64().unwrap() - 0.214264).abs() < 1e-6);
    assert!((v["y"].as_f64().unwrap() - 0.192208).abs() < 1e-6);
    assert!((v["heading"].as_f64().unwrap() - 1.0).abs() < 1e-12);
    let v = json(&crl(&["fk", "--q", "-4,0,16"]));
    assert!(v["x"].as_f64().is_some());
}

#[test]
fn episode_prints_start_goal_obstacles_and_radii() {
    let v = json(&crl(&["episode", "--scenario", "medium", "--seed", "5"]));
    assert_eq!(v["obstacles"].as_array().unwrap().len(), 2);
    assert_eq!(v["q0"].as_array().unwrap().len(), 3);
    assert_eq!(v["d_col"].as_f64().unwrap(), 0.025);
    assert_eq!(v, json(&crl(&["episode", "--scenario", "medium", "--seed", "5"])), "same seed, same episode");
}

#[test]
fn simulate_baseline_reports_the_metrics_as_json() {
    let v = json(&crl(&["simulate", "--scenario", "easy-fixed", "--policy", "baseline", "--episodes", "12", "--seed", "3", "--json"]));
    let s = &v["summary"];
    assert_eq!(s["episodes"], 12);
    let rates: f64 = ["success", "collision", "timeout"].iter().map(|k| s[k]["rate"].as_f64().unwrap()).sum();
    assert!((rates - 1.0).abs() < 1e-12);
    assert!(s["success"]["low"].as_f64().unwrap() <= s["success"]["rate"].as_f64().unwrap());
    assert_eq!(v["episodes"].as_array().unwrap().len(), 12);
}

#[test]
fn bad_input_gets_a_clear_error_and_exit_code_2() {
    let out = crl(&["episode", "--scenario", "nope", "--seed", "1"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown scenario `nope`") && err.contains("easy"), "{err}");

    let out = crl(&["fk", "--q", "1,2"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("three"));

    let out = crl(&["fk", "--q", "1,nan,2"]);
    assert_eq!(out.status.code(), Some(2));

    let dir = std::env::temp_dir().join(format!("crl-cli-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("scenarios.toml");
    std::fs::write(&bad, "[[scenario]]\nname = \"x\"\n[scenario.placement]\nkind = \"near-goal\"\ncount = 0\n").unwrap();
    let out = crl(&["episode", "--scenario", "x", "--seed", "1", "--scenarios", bad.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("scenario[0].placement.count") && err.contains("scenarios.toml"), "{err}");

    let cfg = dir.join("env.toml");
    std::fs::write(&cfg, "[robot]\nkdot_max = 0\n").unwrap();
    let out = crl(&["simulate", "--episodes", "1", "--env-config", cfg.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("robot.kdot_max"));
    std::fs::remove_dir_all(&dir).ok();
}

/// `crl eval --policy A B` evaluates the mean of their actions: a policy with itself acts as it
/// does alone, record for record. Members trained with other environment configurations (the
/// tip-only and the whole-body easy policies) are refused with both files named.
#[test]
fn an_ensemble_of_policies_is_evaluated_and_mismatched_members_are_refused() {
    let policy = |name: &str| format!("{}/../policies/{name}.safetensors", env!("CARGO_MANIFEST_DIR"));
    let eval = |members: &[&str]| {
        let files: Vec<String> = members.iter().map(|m| policy(m)).collect();
        let mut args = vec!["eval", "--episodes", "5", "--json", "--policy"];
        args.extend(files.iter().map(String::as_str));
        crl(&args)
    };
    let alone = json(&eval(&["easy-body"]));
    assert_eq!(alone["episodes"].as_array().map(Vec::len), Some(5));
    assert_eq!(json(&eval(&["easy-body", "easy-body"]))["episodes"], alone["episodes"]);
    let refused = eval(&["easy-body", "easy"]);
    assert_eq!(refused.status.code(), Some(2));
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(said.contains("easy.safetensors was trained with another environment configuration than"), "{said}");
}

/// `crl eval --policy A B --lookahead N --lookahead-each`: each policy's look-ahead runs the
/// episode as it would alone, and the episode is the better of the two: it reaches the goal
/// wherever either does, and the search is the two searches' sum. On hard episode 10 (seed
/// 1000010) the seed-1 student's look-ahead reaches the goal and the seed-0 one's does not.
#[test]
fn a_lookahead_of_each_policy_ends_as_the_better_of_the_two() {
    let policy = |name: &str| format!("{}/../policies/{name}.safetensors", env!("CARGO_MANIFEST_DIR"));
    let eval = |policies: &[String], extra: &[&str]| {
        let mut args =
            vec!["eval", "--scenario", "hard", "--episodes", "4", "--seed", "1000008", "--json", "--lookahead", "32", "--policy"];
        args.extend(policies.iter().map(String::as_str));
        args.extend(extra);
        json(&crl(&args))
    };
    let (a, b) = (policy("hard-body"), policy("hard-body-seed1"));
    let (alone_a, alone_b) = (eval(std::slice::from_ref(&a), &[]), eval(std::slice::from_ref(&b), &[]));
    let each = eval(&[a, b], &["--lookahead-each"]);
    assert_eq!(each["lookahead"]["members"], 2);
    let steps = |v: &Value| v["lookahead"]["counts"]["simulated_steps"].as_u64().unwrap();
    assert_eq!(steps(&each), steps(&alone_a) + steps(&alone_b));
    let episodes = |v: &Value| v["episodes"].as_array().unwrap().clone();
    let won = |e: &Value| e["status"] == "success";
    let mut rescued = 0;
    for ((x, y), e) in episodes(&alone_a).iter().zip(&episodes(&alone_b)).zip(&episodes(&each)) {
        assert_eq!(won(e), won(x) || won(y), "{x} / {y} -> {e}");
        rescued += usize::from(won(y) && !won(x));
    }
    assert!(rescued > 0, "the second policy reaches a goal the first misses: {} / {}", alone_a["summary"], alone_b["summary"]);
}

/// `crl eval --lookahead N`: on hard episodes 4-7 (seeds 1000004-1000007) the committed body
/// policy alone reaches the goal once, and planning with 32 rollouts of it reaches it in all
/// four; with two counts (`--lookahead 1 32`) each plans, and the episode is the better one's. A
/// look-ahead that cannot run, or one asked for with the shield, is refused.
#[test]
fn the_lookahead_reaches_goals_its_policy_alone_misses() {
    let policy = format!("{}/../policies/hard-body.safetensors", env!("CARGO_MANIFEST_DIR"));
    let eval = |extra: &[&str]| {
        let mut args = vec!["eval", "--scenario", "hard", "--episodes", "4", "--seed", "1000004", "--json", "--policy", &policy];
        args.extend(extra);
        crl(&args)
    };
    let successes = |v: &Value| v["summary"]["success"]["count"].as_u64().unwrap();
    let alone = json(&eval(&[]));
    assert_eq!(successes(&alone), 1, "{}", alone["summary"]);
    let planned = json(&eval(&["--lookahead", "32"]));
    assert_eq!(successes(&planned), 4, "{}", planned["summary"]);
    assert_eq!(planned["lookahead"]["config"]["rollouts"], 32);
    assert!(planned["lookahead"]["counts"]["rescued"].as_u64().unwrap() >= 3, "{}", planned["lookahead"]);
    // Two counts: a look-ahead with each, the episode the better of the two; with one rollout
    // (the policy's own) the look-ahead misses what 32 reach.
    let single = json(&eval(&["--lookahead", "1"]));
    let both = json(&eval(&["--lookahead", "1", "32"]));
    assert_eq!((&both["lookahead"]["members"], &both["lookahead"]["rollout_counts"]), (&2.into(), &serde_json::json!([1, 32])));
    let steps = |v: &Value| v["lookahead"]["counts"]["simulated_steps"].as_u64().unwrap();
    assert_eq!(steps(&both), steps(&single) + steps(&planned));
    let won = |v: &Value, i: usize| v["episodes"][i]["status"] == "success";
    assert!((0..4).all(|i| won(&both, i) == (won(&single, i) || won(&planned, i))), "{}", both["summary"]);
    assert!(successes(&single) < successes(&both), "{} / {}", single["summary"], both["summary"]);
    for (extra, said) in [
        (&["--lookahead", "0"][..], "--lookahead: look-ahead rollouts must be 1 to 4096, got 0"),
        (&["--lookahead", "8", "--detour-legs", "0"][..], "--lookahead: look-ahead detour legs must be 1 to 16, got 0"),
        (&["--lookahead", "8", "--detour-gain", "0.5"][..], "--lookahead: the look-ahead detour gain must be 1 to 16, got 0.5"),
        (&["--lookahead", "8", "--shield", "0.001"][..], "cannot be used with"),
    ] {
        let refused = eval(extra);
        assert_eq!(refused.status.code(), Some(2), "{extra:?}");
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(stderr.contains(said), "{extra:?}: {stderr}");
    }
}

/// `crl eval --solvable`: success over the episodes the solvability oracle solves, by the same
/// verdicts as `crl report`'s kept ones (`docs/results/runs`), with the solvable episodes missed.
/// A policy of a mix is judged one scenario at a time, and moving obstacles not at all.
#[test]
fn eval_reports_success_over_the_solvable_episodes() {
    let root = format!("{}/..", env!("CARGO_MANIFEST_DIR"));
    let policy = format!("{root}/policies/hard-body.safetensors");
    let args = ["eval", "--scenario", "hard", "--episodes", "8", "--seed", "1000000", "--json", "--solvable", "--policy", &policy];
    let v = json(&crl(&args));
    let kept = std::fs::read(format!("{root}/docs/results/runs/oracle-hard-body-grid0.1-seed1000000-n100.json")).unwrap();
    let kept: Value = serde_json::from_slice(&kept).unwrap();
    let solvable: Vec<bool> = (0..8).map(|i| kept["fewest_steps"][i].as_u64().is_some_and(|n| n <= 500)).collect();
    let won: Vec<bool> = (0..8).map(|i| v["episodes"][i]["status"] == "success").collect();
    let missed: Vec<u64> = (0..8).filter(|&i| solvable[i] && !won[i]).map(|i| 1_000_000 + i as u64).collect();
    let success = &v["solvable"]["success"];
    assert_eq!(success["total"], solvable.iter().filter(|&&s| s).count(), "{}", v["solvable"]);
    assert_eq!(success["count"], (0..8).filter(|&i| solvable[i] && won[i]).count(), "{}", v["solvable"]);
    assert_eq!(v["solvable"]["missed"], serde_json::json!(missed));
    assert!(!missed.is_empty() && solvable.contains(&false), "a case of each kind: {}", v["solvable"]);

    let mix = format!("{root}/policies/all.safetensors");
    let refused = crl(&["eval", "--episodes", "2", "--solvable", "--policy", &mix]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--solvable judges one scenario"), "{refused:?}");
    let moving = format!("{root}/policies/medium-moving.safetensors");
    let refused = crl(&["eval", "--episodes", "2", "--solvable", "--policy", &moving]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("--solvable judges still obstacles, and medium-moving moves them"),
        "{refused:?}"
    );
}

#[test]
fn a_scenario_file_adds_a_usable_scenario() {
    let dir = std::env::temp_dir().join(format!("crl-cli-scen-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("s.toml");
    std::fs::write(&f, "[[scenario]]\nname = \"cluster-4\"\n[scenario.placement]\nkind = \"near-goal\"\ncount = 4\n").unwrap();
    let v = json(&crl(&["episode", "--scenario", "cluster-4", "--seed", "2", "--scenarios", f.to_str().unwrap()]));
    assert_eq!(v["obstacles"].as_array().unwrap().len(), 4);
    std::fs::remove_dir_all(&dir).ok();
}

/// `crl simulate --json | head`: a reader that stops early ends the output; the command exits
/// cleanly instead of panicking on the closed pipe. (The JSON, about 89 KB, is more than a pipe
/// holds, so the write meets the closed pipe.)
#[test]
fn a_reader_that_stops_early_ends_the_output_without_a_panic() {
    use std::io::Read;
    use std::process::{Command, Stdio};
    let args = ["simulate", "--scenario", "easy", "--policy", "baseline", "--episodes", "300", "--seed", "3", "--json"];
    let mut child =
        Command::new(crl_tests::binary("crl")).args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("crl starts");
    let mut head = [0u8; 16];
    let mut stdout = child.stdout.take().unwrap();
    stdout.read_exact(&mut head).unwrap();
    drop(stdout);
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && !stderr.contains("panicked"), "{:?}: {stderr}", out.status);
}
