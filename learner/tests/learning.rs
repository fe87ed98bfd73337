//! A short training run shows a clear learning signal: with a fixed seed and a small budget,
//! evaluation success rises well above the untrained actor's on a fixed task.
//!
//! The task is kept small so the test is quick and stable: no obstacles (`free`), a 2 cm goal
//! tolerance, 150-step episodes, the `kinematic` observation and the paper's A1 networks.

use crl_learner::config::LearnerKind;
use crl_learner::ddpg::DdpgConfig;
use crl_learner::{TrainConfig, TrainObserver, Trainer};
use crl_shared::network::Architecture;
use crl_shared::{ObservationPreset, ScenarioRegistry};

struct Quiet;
impl TrainObserver for Quiet {}

/// The DDPG learning test's task and budget, for `learner` with run seed `seed`.
fn free_task(learner: LearnerKind, seed: u64) -> TrainConfig {
    let mut cfg = TrainConfig {
        scenario: "free".into(),
        seed,
        learner,
        ddpg: DdpgConfig {
            actor_architecture: Architecture::A1,
            critic_architecture: Architecture::A1,
            batch_size: 64,
            tau: 0.005,
            ..DdpgConfig::default()
        },
        ..TrainConfig::default()
    };
    cfg.env.observation = ObservationPreset::Kinematic;
    cfg.env.goal_tolerance = 0.02;
    cfg.env.max_steps = 150;
    cfg.worker.num_envs = 4;
    cfg.schedule.min_replay = 500;
    cfg.schedule.total_env_steps = 15_000;
    cfg.schedule.eval_every_env_steps = 0;
    cfg.schedule.final_eval_episodes = 50;
    cfg
}

/// Trains `cfg` on `free`; returns the untrained and trained evaluations' success.
fn before_and_after(cfg: TrainConfig) -> (crl_shared::evaluation::Rate, crl_shared::evaluation::Rate) {
    let scenario = ScenarioRegistry::default().get("free").unwrap().clone();
    let mut trainer = Trainer::new(cfg, scenario).unwrap();
    let before = trainer.evaluate(50).unwrap();
    let after = trainer.run(&mut Quiet).unwrap();
    eprintln!("untrained success {:.2}, trained {:.2}", before.success.rate, after.success.rate);
    (before.success, after.success)
}

#[test]
fn a_small_budget_lifts_success_clearly_above_the_untrained_policy() {
    let (before, after) = before_and_after(free_task(LearnerKind::Ddpg, 7));
    // Measured at this budget: 0.30, 0.32, 0.30 for seeds 7, 8, 9 (the untrained actor 0.00). The
    // margin leaves room for float-level changes of the acting path (summation order moves the
    // trajectories); the separated intervals are the learning signal.
    assert!(after.rate >= before.rate + 0.2, "untrained {:.2}, trained {:.2}", before.rate, after.rate);
    assert!(after.low > before.high, "the intervals must separate");
}

/// SAC on the same task and budget.
#[test]
fn sac_also_lifts_success_clearly_above_the_untrained_policy() {
    let (before, after) = before_and_after(free_task(LearnerKind::Sac, 7));
    // Measured: 0.26, 0.26, 0.32 for seeds 7, 8, 9 (the untrained actor 0.00), about 60 s each in
    // release. The margin is smaller than DDPG's for the same reason as there.
    assert!(after.rate >= before.rate + 0.15, "untrained {:.2}, trained {:.2}", before.rate, after.rate);
    assert!(after.low > before.high, "the intervals must separate");
}

/// One policy across scenarios with different obstacle counts (`env.obstacle_slots`), taught by
/// the oracle as the shipped configs/dagger-mixed.toml does, on a small budget: the mix's
/// evaluation (each scenario on the same seeds) rises clearly above the untrained actor's.
#[test]
fn one_policy_learns_across_scenarios_with_fixed_obstacle_slots() {
    let mut cfg = TrainConfig::from_toml_str(include_str!("../../configs/dagger-mixed.toml")).unwrap();
    cfg.seed = 3;
    cfg.scenario = "free+easy".into();
    cfg.env.max_steps = 200;
    cfg.worker.num_envs = 4;
    cfg.worker.demo_steps = 3000;
    cfg.schedule.total_env_steps = 12_000;
    cfg.schedule.eval_every_env_steps = 0;
    cfg.schedule.final_eval_episodes = 30;
    let mix = ScenarioRegistry::default().get_mix(&cfg.scenario).unwrap();
    let mut trainer = Trainer::mixed(cfg, mix).unwrap();
    let before = trainer.evaluate(30).unwrap();
    let after = trainer.run(&mut Quiet).unwrap();
    eprintln!("untrained success {:.2}, trained {:.2}", before.success.rate, after.success.rate);
    // Measured: 0.47, 0.53, 0.47 for seeds 3, 4, 5 (the untrained actor 0.00), in 9 s.
    assert_eq!((after.scenario.as_str(), after.episodes), ("free+easy", 60));
    assert!(after.success.rate >= before.success.rate + 0.2, "untrained {:.2}, trained {:.2}", before.success.rate, after.success.rate);
    assert!(after.success.low > before.success.high, "the intervals must separate");
}
