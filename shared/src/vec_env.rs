//! Many environment instances stepped together, as a rollout worker runs them: one flat action
//! buffer in, flat observation / reward / done buffers out, and finished episodes restarted at
//! once with the instance's next training seed (Gymnasium's autoreset "next step" semantics are
//! avoided: the successor observation of a finished episode is returned in `next_obs`, and the
//! new episode's first observation is already in [`VecEnv::obs`]).

use crate::config::EnvConfig;
use crate::env::{Env, Status};
use crate::episode::{generate, Episode};
use crate::error::EnvError;
use crate::kinematics::SECTIONS;
use crate::scenario::Scenario;
use crate::seeds::training_episode_seed;

/// Per-step outputs of a [`VecEnv`], one entry (or `obs_dim` entries) per instance.
#[derive(Debug, Clone, Default)]
pub struct VecStep {
    /// The successor observation of each instance's transition (for a finished episode, its last
    /// observation, not the next episode's first).
    pub next_obs: Vec<f32>,
    /// Reward of each instance.
    pub rewards: Vec<f32>,
    /// Status of each instance after the step.
    pub statuses: Vec<Status>,
}

/// The mutable state of a [`VecEnv`], for checkpoints.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VecEnvState {
    /// Each instance.
    pub envs: Vec<crate::env::EnvState>,
    /// Episodes started per instance.
    pub episodes: Vec<u64>,
}

/// A batch of environments with automatic reset.
#[derive(Debug, Clone)]
pub struct VecEnv {
    envs: Vec<Env>,
    run_seed: u64,
    /// Environment stream ids (distinct per worker and instance) for the training seeds.
    streams: Vec<u64>,
    /// Episodes started per instance.
    episodes: Vec<u64>,
    obs: Vec<f32>,
    obs_dim: usize,
}

impl VecEnv {
    /// `count` instances whose training seeds come from `(run_seed, first_stream + i)`.
    pub fn new(cfg: &EnvConfig, scenario: &Scenario, count: usize, run_seed: u64, first_stream: u64) -> Result<Self, EnvError> {
        Self::mixed(cfg, std::slice::from_ref(scenario), count, run_seed, first_stream)
    }

    /// [`Self::new`] across several scenarios: instance `i` runs `scenarios[i % len]` (so
    /// `count` a multiple of the length gives each the same share, and a scenario listed twice
    /// gets twice the share). All must give one observation size (`env.obstacle_slots`).
    pub fn mixed(cfg: &EnvConfig, scenarios: &[Scenario], count: usize, run_seed: u64, first_stream: u64) -> Result<Self, EnvError> {
        if scenarios.is_empty() {
            return Err(EnvError::InvalidConfig("no scenario to run".into()));
        }
        let mut envs: Vec<Env> = Vec::with_capacity(count);
        let streams: Vec<u64> = (0..count as u64).map(|i| first_stream + i).collect();
        for (i, &s) in streams.iter().enumerate() {
            let env = Env::new(cfg.clone(), scenarios[i % scenarios.len()].clone(), training_episode_seed(run_seed, s, 0))?;
            if let Some(first) = envs.first().filter(|f| f.obs_dim() != env.obs_dim()) {
                return Err(EnvError::InvalidConfig(format!(
                    "scenarios `{}` ({} obstacles) and `{}` ({}) give observations of different sizes; set env.obstacle_slots to the larger count",
                    first.scenario().name,
                    first.scenario().obstacle_count(),
                    env.scenario().name,
                    env.scenario().obstacle_count()
                )));
            }
            envs.push(env);
        }
        let obs_dim = envs.first().map_or(0, Env::obs_dim);
        let mut v = Self { envs, run_seed, streams, episodes: vec![1; count], obs: vec![0.0; count * obs_dim], obs_dim };
        for (i, e) in v.envs.iter().enumerate() {
            e.observe(&mut v.obs[i * obs_dim..(i + 1) * obs_dim]);
        }
        Ok(v)
    }

    /// Number of instances.
    pub fn len(&self) -> usize {
        self.envs.len()
    }
    /// True with no instances.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    /// Observation length of one instance.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    /// Current observations, `(len, obs_dim)` row-major: what the policy acts on next.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }
    /// The instances (read-only: for metrics and plots).
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// The episode instance `i` runs after the one it is in: its seeds are a fixed sequence, so
    /// it is known now (the oracle solves its grid ahead).
    pub fn upcoming_episode(&self, i: usize) -> Result<Episode, EnvError> {
        let env = &self.envs[i];
        generate(env.scenario(), env.config(), training_episode_seed(self.run_seed, self.streams[i], self.episodes[i]))
    }

    /// The state to checkpoint.
    pub fn state(&self) -> VecEnvState {
        VecEnvState { envs: self.envs.iter().map(Env::state).collect(), episodes: self.episodes.clone() }
    }

    /// Resumes from a checkpointed state of the same size.
    pub fn restore(&mut self, s: VecEnvState) -> Result<(), EnvError> {
        if s.envs.len() != self.envs.len() || s.episodes.len() != self.envs.len() {
            return Err(EnvError::InvalidConfig(format!(
                "checkpoint has {} environment instances, this worker runs {}",
                s.envs.len(),
                self.envs.len()
            )));
        }
        for (i, (env, st)) in self.envs.iter_mut().zip(s.envs).enumerate() {
            env.restore(st)?;
            env.observe(&mut self.obs[i * self.obs_dim..(i + 1) * self.obs_dim]);
        }
        self.episodes = s.episodes;
        Ok(())
    }

    /// Steps every instance with its three action components from `actions` (`(len, 3)`
    /// row-major) and fills `out`. Finished episodes restart with the next seed. The action
    /// buffer is checked whole before any instance moves.
    pub fn step(&mut self, actions: &[f32], out: &mut VecStep) -> Result<(), EnvError> {
        let n = self.envs.len();
        if actions.len() != n * SECTIONS {
            return Err(EnvError::ActionSize { expected: n * SECTIONS, got: actions.len() });
        }
        if let Some((index, &value)) = actions.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(EnvError::NonFiniteAction { index, value });
        }
        let d = self.obs_dim;
        out.next_obs.resize(n * d, 0.0);
        out.rewards.resize(n, 0.0);
        out.statuses.resize(n, Status::Running);
        for (i, env) in self.envs.iter_mut().enumerate() {
            let step = env.step(&actions[i * SECTIONS..(i + 1) * SECTIONS])?;
            out.rewards[i] = step.reward as f32;
            out.statuses[i] = step.status;
            let row = i * d..(i + 1) * d;
            env.observe(&mut out.next_obs[row.clone()]);
            if step.status.done() {
                env.reset(training_episode_seed(self.run_seed, self.streams[i], self.episodes[i]))?;
                self.episodes[i] += 1;
                env.observe(&mut self.obs[row]);
            } else {
                self.obs[row.clone()].copy_from_slice(&out.next_obs[row]);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioRegistry;

    #[test]
    fn a_mix_runs_its_scenarios_round_robin_in_one_observation_size() {
        let mix = ScenarioRegistry::default().get_mix("easy+medium+hard").unwrap();
        let err = VecEnv::mixed(&EnvConfig::default(), &mix, 3, 1, 0).unwrap_err().to_string();
        assert!(err.contains("`easy` (1 obstacles) and `medium` (2)") && err.contains("env.obstacle_slots"), "{err}");
        let too_few = EnvConfig { obstacle_slots: 2, ..EnvConfig::default() };
        let err = VecEnv::mixed(&too_few, &mix, 3, 1, 0).unwrap_err().to_string();
        assert!(err.contains("scenario `hard` has 3 obstacles but env.obstacle_slots is 2"), "{err}");
        let cfg = EnvConfig { obstacle_slots: 3, max_steps: 5, ..EnvConfig::default() };
        let mut v = VecEnv::mixed(&cfg, &mix, 7, 1, 40).unwrap();
        let names: Vec<String> = v.envs().iter().map(|e| e.scenario().name.clone()).collect();
        assert_eq!(names, ["easy", "medium", "hard", "easy", "medium", "hard", "easy"]);
        // Each instance is the plain instance of its scenario: same seeds, same episodes.
        for (i, e) in v.envs().iter().enumerate() {
            let single = Env::new(cfg.clone(), mix[i % 3].clone(), training_episode_seed(1, 40 + i as u64, 0)).unwrap();
            assert_eq!(e.episode(), single.episode());
        }
        // The episodes that follow stay in each instance's scenario.
        let mut out = VecStep::default();
        for _ in 0..6 {
            v.step(&[0.5; 21], &mut out).unwrap();
        }
        assert!(v.envs().iter().enumerate().all(|(i, e)| e.episode().obstacles.len() == i % 3 + 1 && e.scenario().name == names[i]));
        assert_eq!(v.obs_dim(), crate::observation::ObservationLayout::new(&cfg, 1).dim());
    }

    #[test]
    fn vectorised_steps_match_single_instances_and_restart_finished_episodes() {
        let cfg = EnvConfig { max_steps: 7, ..EnvConfig::default() };
        let s = ScenarioRegistry::default().get("medium").unwrap().clone();
        let mut v = VecEnv::new(&cfg, &s, 4, 9, 100).unwrap();
        let mut singles: Vec<Env> =
            (0..4).map(|i| Env::new(cfg.clone(), s.clone(), training_episode_seed(9, 100 + i, 0)).unwrap()).collect();
        let mut out = VecStep::default();
        let actions: Vec<f32> = (0..12).map(|i| (i as f32 / 6.0) - 1.0).collect();
        let upcoming: Vec<Episode> = (0..4).map(|i| v.upcoming_episode(i).unwrap()).collect();
        for t in 0..7 {
            assert_eq!(v.obs()[..v.obs_dim()], singles[0].observation()[..]);
            v.step(&actions, &mut out).unwrap();
            for (i, e) in singles.iter_mut().enumerate() {
                let r = e.step(&actions[3 * i..3 * i + 3]).unwrap();
                assert_eq!(out.rewards[i], r.reward as f32, "step {t}, instance {i}");
                assert_eq!(out.statuses[i], r.status);
                assert_eq!(out.next_obs[i * v.obs_dim()..(i + 1) * v.obs_dim()], e.observation()[..]);
            }
        }
        // Every instance hit the cap of 7 (or ended sooner) and started episode 1.
        assert!(out.statuses.iter().all(|s| s.done()));
        for (i, e) in v.envs().iter().enumerate() {
            assert_eq!(e.steps(), 0);
            assert_eq!(e.episode().seed, training_episode_seed(9, 100 + i as u64, 1));
            // What was announced as the next episode is the one that started.
            assert_eq!(e.episode(), &upcoming[i]);
            assert_ne!(v.upcoming_episode(i).unwrap(), upcoming[i]);
        }
    }

    #[test]
    fn a_wrong_size_or_nan_action_buffer_moves_no_instance() {
        let s = ScenarioRegistry::default().get("easy").unwrap().clone();
        let mut v = VecEnv::new(&EnvConfig::default(), &s, 2, 0, 0).unwrap();
        let before = v.obs().to_vec();
        let mut out = VecStep::default();
        assert!(matches!(v.step(&[0.0; 5], &mut out), Err(EnvError::ActionSize { expected: 6, got: 5 })));
        assert!(matches!(v.step(&[0.0, 0.0, 0.0, 0.0, f32::NAN, 0.0], &mut out), Err(EnvError::NonFiniteAction { index: 4, .. })));
        assert_eq!(v.obs(), &before[..]);
        assert!(v.envs().iter().all(|e| e.steps() == 0));
    }
}
