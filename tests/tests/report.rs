//! `crl report` end to end on a tiny budget: every table and figure it promises is written, the
//! runs it read are kept beside the document without actors or checkpoints, a second report from
//! those kept runs (`--from-runs`) trains nothing and gives the same tables, one from them with
//! `--policies` scores the committed actors as `crl eval` does, and a directory without the runs
//! is refused with the missing ones named.

use std::path::Path;

use crl_tests::crl;

/// The sections `docs/results.md` promises (issue 8), in order.
const SECTIONS: [&str; 12] = [
    "## Table 5: the paper beside ours",
    "## The oracle: what is solvable, and in how few steps",
    "## Table 2 re-run: architectures",
    "## Table 3 re-run: learning rates",
    "## The choices the paper leaves open",
    "## Beyond the paper: whole-body collision",
    "## Beyond the paper: prioritised replay",
    "## Beyond the paper: moving obstacles",
    "## Beyond the paper, at full budgets",
    "## Time to success",
    "## Figures 4-7",
    "## Deviations from the paper",
];

fn ok(out: &std::process::Output) -> String {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The report without its header lines (command, date, budget differ between the two reports).
fn tables(md: &str) -> String {
    md.split("## Table 5").nth(1).expect("a Table 5 section").to_string()
}

fn check_report(md_path: &Path) -> String {
    let md = std::fs::read_to_string(md_path).unwrap();
    let mut at = 0;
    for s in SECTIONS {
        let i = md[at..].find(s).unwrap_or_else(|| panic!("section {s:?} missing or out of order in:\n{md}"));
        at += i;
    }
    for scenario in ["easy", "medium", "hard"] {
        for method in [
            "paper (RTX 4090)",
            "DDPG, paper settings (ours)",
            "TD3, paper settings (ours, beyond the paper)",
            "our best (DAgger)",
            "classical baseline",
            "oracle ceiling",
        ] {
            assert!(md.contains(&format!("| {scenario} | {method}")), "no {method} row for {scenario}");
        }
        assert!(md.contains(&format!("### {scenario}")), "no figures for {scenario}");
        for row in [
            "our best, whole-body collision, `body` observation",
            "oracle ceiling, whole-body collision",
            "DDPG, paper settings, prioritised replay",
            "our best, moving obstacles, velocities observed",
        ] {
            assert!(md.contains(&format!("| {scenario} | {row}")), "no {row} row for {scenario}");
        }
    }
    for row in [
        "A1: [256, 128] ReLU",
        "A3: [512, 512]",
        "A4: [128, 128, 128]",
        "learning rate 0.005",
        "learning rate 0.0001",
        "d_safe 0.1",
        "collision penalty 1000",
        "our best with the `rich` observation",
        "our best with the `paper` observation",
    ] {
        assert!(md.lines().any(|l| l.starts_with(&format!("| {row}"))), "no ablation row {row:?}");
    }
    assert!(!md.contains("not run"), "every row has its runs:\n{md}");
    // Every image the report links exists and is a PNG: Figures 4-7 per scenario plus the
    // time-to-success curves.
    let dir = md_path.parent().unwrap();
    let images: Vec<&str> =
        md.lines().filter_map(|l| l.strip_prefix("![").and_then(|l| l.split("](").nth(1)).and_then(|l| l.strip_suffix(')'))).collect();
    assert_eq!(images.len(), 3 * 4 + 1, "{images:?}");
    for img in images {
        let bytes = std::fs::read(dir.join(img)).unwrap_or_else(|e| panic!("{img}: {e}"));
        assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 1000, "{img} is not a drawn PNG");
    }
    md
}

#[test]
fn report_on_a_tiny_budget_writes_every_table_and_figure() {
    let dir = std::env::temp_dir().join(format!("crl-report-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (runs, first, second) = (dir.join("runs"), dir.join("a/results.md"), dir.join("b/results.md"));
    std::fs::create_dir_all(first.parent().unwrap()).unwrap();
    std::fs::create_dir_all(second.parent().unwrap()).unwrap();
    let common = ["--seeds", "1", "--episodes", "3", "--oracle-grid", "0.2"];
    let s = |p: &Path| p.to_str().unwrap().to_string();

    let mut args: Vec<String> = ["report", "--budget-minutes", "2"].map(String::from).to_vec();
    args.extend(common.map(String::from));
    args.extend(["--runs-dir".into(), s(&runs), "--out".into(), s(&first)]);
    let log = ok(&crl(&args.iter().map(String::as_str).collect::<Vec<_>>()));
    assert!(log.contains("32 runs (0 already finished"), "the plan is said up front: {log}");
    assert!(log.contains("Estimated"), "{log}");
    let a = check_report(&first);
    assert!(a.contains("--budget-minutes 2: each run up to"), "the budget is stated");

    let kept = first.parent().unwrap().join("results/runs");
    let kept_runs: Vec<_> = std::fs::read_dir(&kept).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()).collect();
    assert_eq!(kept_runs.len(), 32, "{kept_runs:?}");
    for run in &kept_runs {
        assert!(run.join("report_eval.json").is_file() && run.join("config.toml").is_file(), "{}", run.display());
        assert!(
            !run.join("actor.safetensors").exists() && !run.join("checkpoint.safetensors").exists(),
            "{}: kept runs are small",
            run.display()
        );
    }

    let mut args: Vec<String> = vec!["report".into()];
    args.extend(common.map(String::from));
    args.extend(["--from-runs".into(), s(&kept), "--out".into(), s(&second)]);
    let log = ok(&crl(&args.iter().map(String::as_str).collect::<Vec<_>>()));
    assert!(!log.contains("started") && !log.contains("oracle on"), "--from-runs trains and searches nothing: {log}");
    let b = check_report(&second);
    assert!(b.contains("- runs trained by: `crl report --budget-minutes 2"), "the rebuilt report names the training command");
    assert_eq!(tables(&a), tables(&b), "the same runs give the same tables");

    // With `--policies`, the committed actors on the same episodes: a row per file and the
    // students' look-ahead, each as `crl eval` scores it.
    let third = dir.join("c/results.md");
    std::fs::create_dir_all(third.parent().unwrap()).unwrap();
    let policies = format!("{}/../policies", env!("CARGO_MANIFEST_DIR"));
    let mut args: Vec<String> = vec!["report".into()];
    args.extend(common.map(String::from));
    args.extend(["--from-runs", &s(&kept), "--out", &s(&third), "--policies", &policies, "--policies-lookahead", "1"].map(String::from));
    ok(&crl(&args.iter().map(String::as_str).collect::<Vec<_>>()));
    let c = std::fs::read_to_string(&third).unwrap();
    let section = c.split("## Beyond the paper: the committed policies").nth(1).and_then(|t| t.split("\n## ").next()).expect("the section");
    let row = |scenario: &str, what: &str| -> Vec<String> {
        let line = section
            .lines()
            .find(|l| l.starts_with(&format!("| {scenario} | {what}")))
            .unwrap_or_else(|| panic!("no {what} row for {scenario}:\n{section}"));
        line.split('|').map(|c| c.trim().to_string()).collect()
    };
    let eval = |extra: &[&str]| {
        let mut args = vec!["eval", "--episodes", "3", "--seed", "1000000", "--json", "--scenario", "hard"];
        args.extend(extra);
        let v: serde_json::Value = serde_json::from_slice(&crl(&args).stdout).expect("crl eval JSON");
        format!("{:.0}", 100.0 * v["summary"]["success"]["rate"].as_f64().unwrap())
    };
    for scenario in ["easy", "medium", "hard"] {
        for what in [format!("`{scenario}.safetensors`"), "`all.safetensors`".into(), format!("`{scenario}-body.safetensors`")] {
            row(scenario, &what);
        }
    }
    row("medium-moving", "`medium-moving.safetensors`");
    row("hard", "`hard.safetensors`, tip collision");
    row("hard", "`hard-body.safetensors`, `-seed1`, `-seed2` (whole-body collision), alone");
    let body = |name: &str| format!("{policies}/{name}.safetensors");
    let students = [body("hard-body"), body("hard-body-seed1"), body("hard-body-seed2")];
    let per_seed: Vec<String> = students.iter().map(|p| eval(&["--policy", p])).collect();
    assert_eq!(row("hard", "`hard-body.safetensors`")[4], per_seed.join(", "), "{section}");
    let mut each = vec!["--lookahead", "1", "--lookahead-each", "--policy"];
    each.extend(students.iter().map(String::as_str));
    assert_eq!(row("hard", "the three students, a look-ahead of each (1 rollouts)")[4], eval(&each), "{section}");

    // A row's collision rule is the one its file was trained with, not its name's: a whole-body
    // student saved as `hard.safetensors` is scored and named as one.
    let swapped = dir.join("swapped");
    std::fs::create_dir_all(&swapped).unwrap();
    for entry in std::fs::read_dir(&policies).unwrap() {
        let from = entry.unwrap().path();
        if from.extension().is_some_and(|e| e == "safetensors") {
            std::fs::copy(&from, swapped.join(from.file_name().unwrap())).unwrap();
        }
    }
    std::fs::copy(body("hard-body"), swapped.join("hard.safetensors")).unwrap();
    let fourth = dir.join("d/results.md");
    std::fs::create_dir_all(fourth.parent().unwrap()).unwrap();
    let mut args: Vec<String> = vec!["report".into()];
    args.extend(common.map(String::from));
    args.extend(
        ["--from-runs", &s(&kept), "--out", &s(&fourth), "--policies", &s(&swapped), "--policies-lookahead", "1"].map(String::from),
    );
    ok(&crl(&args.iter().map(String::as_str).collect::<Vec<_>>()));
    let d = std::fs::read_to_string(&fourth).unwrap();
    let line = d.lines().find(|l| l.starts_with("| hard | `hard.safetensors`")).expect("the hard row");
    assert!(line.starts_with("| hard | `hard.safetensors`, whole-body collision |"), "{line}");
    assert_eq!(line.split('|').map(str::trim).nth(4), Some(eval(&["--policy", &body("hard-body")]).as_str()), "per seed: {line}");

    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    // A look-ahead that cannot run is refused by its own flag's name, before anything is read.
    let out = crl(&["report", "--from-runs", empty.to_str().unwrap(), "--policies", &policies, "--policies-lookahead", "0"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--policies-lookahead: look-ahead rollouts must be 1 to") && !err.contains("no finished run"), "{err}");
    let out = crl(&["report", "--seeds", "1", "--from-runs", empty.to_str().unwrap(), "--out", second.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no finished run for 32 of the report's 32 runs") && err.contains("easy-paper-s0-*"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The committed `docs/results.md` links only files that are committed beside it (the kept runs'
/// figures once sat under a git-ignored path, and a clean checkout showed broken images).
#[test]
fn the_committed_results_link_only_files_in_the_checkout() {
    let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs");
    let md = std::fs::read_to_string(docs.join("results.md")).unwrap();
    let links: Vec<&str> = md.split("](").skip(1).filter_map(|l| l.split(')').next()).filter(|l| !l.contains("://")).collect();
    assert!(links.len() >= 13, "{links:?}");
    for link in links {
        let path = docs.join(link.split('#').next().unwrap());
        assert!(path.exists(), "docs/results.md links {link}, which is not in the checkout");
    }
    let kept = docs.join("results/runs");
    let ignored = std::process::Command::new("git").arg("check-ignore").arg("-q").arg(kept.join("x/config.toml")).status();
    if let Ok(status) = ignored {
        // 0: ignored; 1: not ignored; 128: not a git checkout (a source tarball), nothing to check.
        assert_ne!(status.code(), Some(0), "{} is git-ignored, so the kept runs would not be committed", kept.display());
    }
}
