//! `crl train`, `crl eval`, `crl trace`, `crl train --resume` and `crl figures`, run as a user
//! runs them, on a tiny budget.

use std::path::{Path, PathBuf};

use crl_tests::crl;
use serde_json::Value;

const TINY: &str = r#"
scenario = "easy"
seed = 3
[ddpg]
actor_architecture = "A1"
critic_architecture = "A1"
batch_size = 32
n_step = 3
[env]
max_steps = 60
[worker]
num_envs = 2
demo_steps = 60
[worker.oracle]
grid_step = 0.5
[schedule]
total_env_steps = 300
min_replay = 100
eval_every_env_steps = 150
eval_episodes = 4
final_eval_episodes = 5
checkpoint_every = 50
bc_updates = 20
"#;

fn ok(out: &std::process::Output) -> String {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Checks that `crl act` gives one action of 3 for `obs` and, where python3 has safetensors and
/// numpy (CI installs both; elsewhere the check says it was skipped), that
/// `examples/load_actor.py` gives the same; returns the loader's output (spec and metadata).
fn act_in_crl_and_python(actor: &Path, obs: &str) -> Option<Value> {
    let numbers = |v: &Value| -> Vec<f64> { v.as_array().unwrap().iter().map(|a| a.as_f64().unwrap()).collect() };
    let rust: Value = serde_json::from_str(&ok(&crl(&["act", "--policy", actor.to_str().unwrap(), "--obs", obs]))).unwrap();
    let action = numbers(&rust["action"]);
    assert_eq!(action.len(), 3, "{rust}");
    let have_python = std::process::Command::new("python3")
        .args(["-c", "import safetensors, numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !have_python {
        eprintln!("SKIPPED: the Python loading check (python3 with safetensors and numpy not found)");
        return None;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/load_actor.py");
    let out = std::process::Command::new("python3").arg(script).arg(actor).arg("--obs").arg(obs).output().unwrap();
    let py: Value = serde_json::from_str(&ok(&out)).unwrap();
    let theirs = numbers(&py["action"]);
    assert!(theirs.len() == 3 && theirs.iter().zip(&action).all(|(a, b)| (a - b).abs() < 1e-5), "python {theirs:?} vs crl {action:?}");
    Some(py)
}

fn only_run(dir: &Path) -> PathBuf {
    let runs: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    runs[0].clone()
}

#[test]
fn train_writes_a_run_directory_that_eval_resume_and_figures_use() {
    let root = std::env::temp_dir().join(format!("crl-train-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let cfg = root.join("tiny.toml");
    std::fs::write(&cfg, TINY).unwrap();
    let runs = root.join("runs");
    let out = ok(&crl(&["train", "--config", cfg.to_str().unwrap(), "--runs-dir", runs.to_str().unwrap(), "--name", "tiny"]));
    assert!(out.contains("success [95% CI]"), "{out}");
    let run = only_run(&runs);
    assert!(run.file_name().unwrap().to_str().unwrap().starts_with("easy-tiny-s3-"));
    for f in ["config.toml", "episodes.csv", "updates.csv", "evals.csv", "final_eval.json", "actor.safetensors", "checkpoint.safetensors"] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    assert!(std::fs::read_dir(&run).unwrap().any(|e| e.unwrap().file_name().to_str().unwrap().starts_with("events.out.tfevents.")));
    let evals = std::fs::read_to_string(run.join("evals.csv")).unwrap();
    assert_eq!(evals.lines().count(), 1 + 2 + 1, "header, two periodic evaluations, the final one:\n{evals}");

    let actor = run.join("actor.safetensors");
    let v: Value = serde_json::from_str(&ok(&crl(&["eval", "--policy", actor.to_str().unwrap(), "--episodes", "3", "--json"]))).unwrap();
    assert_eq!(v["summary"]["episodes"], 3);
    assert_eq!(v["summary"]["scenario"], "easy");

    // The exported actor loads in Python with only safetensors and numpy, and acts as `crl act`
    // does (CI installs both; elsewhere the check says it was skipped).
    let in_dim = 4 + 1; // the default `paper` observation with easy's one obstacle
    let obs: Vec<String> = (0..in_dim).map(|i| format!("{:.3}", (i as f32 * 0.7).sin())).collect();
    let obs = obs.join(",");
    if let Some(py) = act_in_crl_and_python(&actor, &obs) {
        assert_eq!(py["spec"]["in_dim"], in_dim);
    }

    // The trace of one held-out episode is that episode as `crl eval` runs it: a row per step,
    // each with the teacher's label in the action range, and a last row for the state it ended
    // in. Tip and obstacles are the simulator's own, so they agree with `crl fk` and `crl episode`.
    let one: Value =
        serde_json::from_str(&ok(&crl(&["eval", "--policy", actor.to_str().unwrap(), "--episodes", "1", "--seed", "1000000", "--json"])))
            .unwrap();
    let traced = crl(&["trace", "--run", run.to_str().unwrap(), "--seed", "1000000"]);
    let csv = ok(&traced);
    let episode: Value = serde_json::from_str(&ok(&crl(&["episode", "--scenario", "easy", "--seed", "1000000"]))).unwrap();
    let obstacles = episode["obstacles"].as_array().unwrap();
    let mut lines = csv.lines();
    let obstacle_columns: String = (1..=obstacles.len()).map(|i| format!(",obstacle{i}_x,obstacle{i}_y")).collect();
    assert_eq!(
        lines.next(),
        Some(format!("step,error,clearance,q1,q2,q3,action1,action2,action3,label1,label2,label3,tip_x,tip_y{obstacle_columns}").as_str())
    );
    let rows: Vec<Vec<Option<f64>>> = lines.map(|l| l.split(',').map(|v| v.parse().ok()).collect()).collect();
    let steps = one["episodes"][0]["steps"].as_u64().unwrap() as usize;
    assert_eq!(rows.len(), steps + 1, "a row per step and one for the end: {csv}");
    assert!(rows.iter().all(|r| r.len() == 14 + 2 * obstacles.len()), "{csv}");
    let (last, stepped) = rows.split_last().unwrap();
    assert!(stepped.iter().all(|r| r.iter().all(Option::is_some) && r[9..12].iter().all(|l| l.unwrap().abs() <= 1.0)), "{csv}");
    assert!(last[6..12].iter().all(Option::is_none) && last[..6].iter().chain(&last[12..]).all(Option::is_some), "{csv}");
    assert_eq!(last[0], Some(steps as f64));
    for (k, q) in rows[0][3..6].iter().enumerate() {
        assert!((q.unwrap() - episode["q0"][k].as_f64().unwrap()).abs() < 1e-4, "the trace starts at the episode's q0: {csv}");
    }
    for (i, o) in obstacles.iter().enumerate() {
        for k in 0..2 {
            assert!((rows[0][14 + 2 * i + k].unwrap() - o[k].as_f64().unwrap()).abs() < 1e-6, "the episode's obstacles: {csv}");
        }
    }
    let q: Vec<String> = last[3..6].iter().map(|v| v.unwrap().to_string()).collect();
    let fk: Value = serde_json::from_str(&ok(&crl(&["fk", "--q", &q.join(",")]))).unwrap();
    for (k, axis) in ["x", "y"].iter().enumerate() {
        // The curvatures are printed to 4 decimals, which moves the tip by well under 0.1 mm.
        assert!((last[12 + k].unwrap() - fk[axis].as_f64().unwrap()).abs() < 1e-4, "the last tip is the last q's: {csv} vs {fk}");
    }
    let goal = &episode["goal"];
    let error = (last[12].unwrap() - goal[0].as_f64().unwrap()).hypot(last[13].unwrap() - goal[1].as_f64().unwrap());
    assert!((error - last[1].unwrap()).abs() < 1e-5, "the last tip is the last error away from the goal: {csv}");
    let status = one["episodes"][0]["status"].as_str().unwrap();
    assert!(String::from_utf8_lossy(&traced.stderr).to_lowercase().contains(status), "{traced:?} vs {status}");
    let no_run = crl(&["trace", "--run", root.to_str().unwrap(), "--seed", "1000000"]);
    assert!(!no_run.status.success() && String::from_utf8_lossy(&no_run.stderr).contains("actor.safetensors"), "{no_run:?}");

    // Resume to a larger budget: counters continue from the checkpoint.
    let before: Value = serde_json::from_str(&std::fs::read_to_string(run.join("final_eval.json")).unwrap()).unwrap();
    ok(&crl(&["train", "--resume", run.to_str().unwrap(), "--steps", "400"]));
    let after: Value = serde_json::from_str(&std::fs::read_to_string(run.join("final_eval.json")).unwrap()).unwrap();
    assert_eq!(before["progress"]["env_steps"], 300);
    assert_eq!(after["progress"]["env_steps"], 400);
    assert!(after["progress"]["updates"].as_u64().unwrap() > before["progress"]["updates"].as_u64().unwrap());
    assert_eq!(only_run(&runs), run, "resume continues in the same directory");

    // Figures need a TrueType font; where none is installed, the error says so.
    let figs = crl(&["figures", "--run", run.to_str().unwrap()]);
    if figs.status.success() {
        for f in ["fig4_trajectories.png", "fig5_returns.png", "fig6_errors.png", "fig7_episode.png"] {
            let bytes = std::fs::read(run.join("figures").join(f)).unwrap();
            assert_eq!(&bytes[..4], b"\x89PNG", "{f}");
        }
    } else {
        assert!(String::from_utf8_lossy(&figs.stderr).contains("fonts-dejavu-core"));
    }
    // The time-to-success figure of finished runs; a folder that is no run is refused by name.
    let png = run.join("curves.png");
    let curves = crl(&["curves", "--out", png.to_str().unwrap(), run.to_str().unwrap()]);
    if figs.status.success() {
        ok(&curves);
        assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
    }
    let missing = run.join("no-such-run");
    let refused = crl(&["curves", "--out", png.to_str().unwrap(), missing.to_str().unwrap()]);
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("no-such-run"), "{refused:?}");

    // A damaged newest checkpoint: resuming falls back to the one kept before it, says so, and
    // sets the bad file aside.
    let cut_short = |path: &Path| {
        let bytes = std::fs::read(path).unwrap();
        std::fs::write(path, &bytes[..bytes.len() / 3]).unwrap();
    };
    cut_short(&run.join("checkpoint.safetensors"));
    let back = crl(&["train", "--resume", run.to_str().unwrap(), "--steps", "450"]);
    let said = String::from_utf8_lossy(&back.stderr);
    assert!(back.status.success(), "{said}");
    assert!(said.contains("is unusable") && said.contains("fell back to the older checkpoint"), "{said}");
    assert!(run.join("checkpoint.safetensors.corrupt").exists());
    // Every checkpoint damaged: refused with each file's reason and exit code 2.
    let kept: Vec<PathBuf> = std::fs::read_dir(&run)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("checkpoint") && p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    assert!(kept.len() >= 2, "the newest and older generations are kept: {kept:?}");
    kept.iter().for_each(|p| cut_short(p));
    let bad = crl(&["train", "--resume", run.to_str().unwrap()]);
    assert_eq!(bad.status.code(), Some(2));
    let said = String::from_utf8_lossy(&bad.stderr);
    assert!(said.contains("no usable checkpoint"), "{said}");
    assert_eq!(kept.iter().filter(|p| p.exists()).count(), kept.len(), "with none usable, nothing is moved");
    let bad = crl(&["eval", "--policy", cfg.to_str().unwrap()]);
    assert_eq!(bad.status.code(), Some(2));
    std::fs::remove_dir_all(&root).ok();
}

/// A DAgger run with a two-head multiple-choice actor (`ddpg.action_heads`), on a tiny budget.
const TINY_MULTIPLE_CHOICE: &str = r#"
scenario = "easy"
seed = 4
learner = "dagger"
[ddpg]
actor_architecture = "A1"
batch_size = 32
action_heads = 2
[env]
max_steps = 60
[worker]
num_envs = 2
demonstrator = "oracle"
label_actions = true
[worker.oracle]
grid_step = 0.5
[schedule]
total_env_steps = 240
min_replay = 64
eval_every_env_steps = 240
eval_episodes = 2
final_eval_episodes = 3
"#;

/// The exported multiple-choice actor's last layer holds two candidates and two scores, and
/// every way of acting with it (`crl act`, the Python loader, `crl eval`, `crl trace`) gives one
/// action of 3, the same one.
#[test]
fn a_multiple_choice_actor_acts_with_one_candidate_everywhere() {
    let root = std::env::temp_dir().join(format!("crl-train-mc-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let cfg = root.join("mc.toml");
    std::fs::write(&cfg, TINY_MULTIPLE_CHOICE).unwrap();
    let runs = root.join("runs");
    ok(&crl(&["train", "--config", cfg.to_str().unwrap(), "--runs-dir", runs.to_str().unwrap(), "--name", "mc"]));
    let run = only_run(&runs);
    let actor = run.join("actor.safetensors");
    let obs: Vec<String> = (0..5).map(|i| format!("{:.3}", (i as f32 * 0.9).cos())).collect();
    let obs = obs.join(",");
    if let Some(py) = act_in_crl_and_python(&actor, &obs) {
        assert_eq!(py["spec"]["out_dim"], 8, "two candidates of 3 and two scores");
    }
    let v: Value = serde_json::from_str(&ok(&crl(&["eval", "--policy", actor.to_str().unwrap(), "--episodes", "2", "--json"]))).unwrap();
    assert_eq!(v["summary"]["episodes"], 2);
    // The trace acts through the same controller as `crl eval` (a wider action would not fit its
    // row), and runs to the episode's end.
    let csv = ok(&crl(&["trace", "--run", run.to_str().unwrap(), "--seed", "1000000"]));
    assert!(csv.lines().last().unwrap().contains(",,,,,,"), "the final state's row ends the trace: {csv}");
    std::fs::remove_dir_all(&root).ok();
}
