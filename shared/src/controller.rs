//! What chooses actions: the [`Controller`] interface that evaluation runs, and the classical
//! baseline that needs no learning.

use serde::{Deserialize, Serialize};

use crate::env::Env;
use crate::kinematics::{damped_inverse, jacobian, rate_limited_action, SECTIONS};

/// Chooses actions for environments' current states.
pub trait Controller {
    /// Writes the action for each of `envs` into `actions` (`(envs.len(), 3)` row-major); `obs`
    /// holds their current observations (`(envs.len(), obs_dim)`). Learned policies read only
    /// `obs`, in one batched forward pass; classical ones may read the state.
    fn act_batch(&mut self, envs: &[&Env], obs: &[f32], actions: &mut [f32]);
}

/// Steps each of `envs` with `ctrl` until it ends, with one `act_batch` per step over the envs
/// still running: the lockstep loop that evaluation and the look-ahead's rollouts share.
/// `step(i, env, action)` takes env `i`'s step with the controller's action and says whether the
/// env ended; its error stops the loop.
pub fn run_until_done<E>(
    envs: &mut [Env],
    ctrl: &mut dyn Controller,
    mut step: impl FnMut(usize, &mut Env, &[f32]) -> Result<bool, E>,
) -> Result<(), E> {
    let dim = envs.first().map_or(0, Env::obs_dim);
    let mut running: Vec<usize> = (0..envs.len()).collect();
    let (mut obs, mut actions) = (Vec::new(), Vec::new());
    while !running.is_empty() {
        obs.resize(running.len() * dim, 0.0);
        actions.resize(running.len() * SECTIONS, 0.0);
        for (row, &i) in running.iter().enumerate() {
            envs[i].observe(&mut obs[row * dim..(row + 1) * dim]);
        }
        let batch: Vec<&Env> = running.iter().map(|&i| &envs[i]).collect();
        ctrl.act_batch(&batch, &obs, &mut actions);
        let mut still = Vec::with_capacity(running.len());
        for (row, &i) in running.iter().enumerate() {
            if !step(i, &mut envs[i], &actions[row * SECTIONS..(row + 1) * SECTIONS])? {
                still.push(i);
            }
        }
        running = still;
    }
    Ok(())
}

/// The mean action of several controllers on the same observations (an ensemble of policies
/// trained alike, `crl eval --policy A B`): where their errors differ, the mean errs less.
pub struct MeanAction<'a> {
    members: Vec<&'a mut dyn Controller>,
    scratch: Vec<f32>,
}

impl<'a> MeanAction<'a> {
    /// The mean of `members`; at least one.
    pub fn new(members: Vec<&'a mut dyn Controller>) -> Result<Self, String> {
        match members.is_empty() {
            true => Err("an ensemble needs at least one member".into()),
            false => Ok(Self { members, scratch: Vec::new() }),
        }
    }
}

impl Controller for MeanAction<'_> {
    fn act_batch(&mut self, envs: &[&Env], obs: &[f32], actions: &mut [f32]) {
        actions.fill(0.0);
        self.scratch.resize(actions.len(), 0.0);
        for m in self.members.iter_mut() {
            m.act_batch(envs, obs, &mut self.scratch);
            actions.iter_mut().zip(&self.scratch).for_each(|(a, s)| *a += s);
        }
        let n = self.members.len() as f32;
        actions.iter_mut().for_each(|a| *a /= n);
    }
}

/// Another controller's actions times a gain, clamped to the action range (`crl eval
/// --action-gain`): a probe of how much of a policy's failure is its pace.
pub struct ActionGain<'a> {
    inner: &'a mut dyn Controller,
    gain: f32,
}

impl<'a> ActionGain<'a> {
    /// `inner`'s actions times `gain` (finite, above 0).
    pub fn new(inner: &'a mut dyn Controller, gain: f64) -> Result<Self, String> {
        match gain.is_finite() && gain > 0.0 {
            true => Ok(Self { inner, gain: gain as f32 }),
            false => Err(format!("an action gain must be finite and above 0, got {gain}")),
        }
    }
}

impl Controller for ActionGain<'_> {
    fn act_batch(&mut self, envs: &[&Env], obs: &[f32], actions: &mut [f32]) {
        self.inner.act_batch(envs, obs, actions);
        actions.iter_mut().for_each(|a| *a = (*a * self.gain).clamp(-1.0, 1.0));
    }
}

/// Parameters of [`JacobianBaseline`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaselineConfig {
    /// Largest commanded tip displacement per step toward the goal, metres.
    pub step_length: f64,
    /// Damping `lambda` of the least-squares inverse, m^2 (Jacobian entries are ~0.01-0.03 m^2).
    pub damping: f64,
    /// Distance from an obstacle centre inside which it repels, metres.
    pub influence: f64,
    /// Repulsive displacement at the collision distance, as a multiple of `step_length`.
    pub repulsion: f64,
    /// Share of the repulsion turned sideways (toward the goal's side), so the tip slides round an
    /// obstacle instead of stalling in front of it.
    pub swirl: f64,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        Self { step_length: 0.002, damping: 0.003, influence: 0.06, repulsion: 3.0, swirl: 1.0 }
    }
}

/// Damped least-squares inverse Jacobian toward the goal plus a repulsive field around obstacles
/// (the inverse-Jacobian control motivated in the paper's section 2). No learning, no lookahead.
#[derive(Debug, Clone, Default)]
pub struct JacobianBaseline {
    cfg: BaselineConfig,
}

impl JacobianBaseline {
    /// A controller with these parameters.
    pub fn new(cfg: BaselineConfig) -> Self {
        Self { cfg }
    }
}

impl Controller for JacobianBaseline {
    fn act_batch(&mut self, envs: &[&Env], _obs: &[f32], actions: &mut [f32]) {
        for (env, out) in envs.iter().zip(actions.chunks_exact_mut(SECTIONS)) {
            out.copy_from_slice(&self.act(env));
        }
    }
}

impl JacobianBaseline {
    /// The action for one environment's current state.
    pub fn act(&self, env: &Env) -> [f32; SECTIONS] {
        let c = &self.cfg;
        let tip = env.tip();
        let goal = env.episode().goal;
        let to_goal = [goal[0] - tip[0], goal[1] - tip[1]];
        let e = to_goal[0].hypot(to_goal[1]);
        let scale = if e > c.step_length { c.step_length / e } else { 1.0 };
        let mut dx = [to_goal[0] * scale, to_goal[1] * scale];
        let d_col = env.config().d_col();
        for o in env.obstacles() {
            let away = [tip[0] - o[0], tip[1] - o[1]];
            let d = away[0].hypot(away[1]);
            if d >= c.influence || d == 0.0 {
                continue;
            }
            let n = [away[0] / d, away[1] / d];
            let mut t = [n[1], -n[0]];
            if t[0] * to_goal[0] + t[1] * to_goal[1] < 0.0 {
                t = [-t[0], -t[1]];
            }
            let strength = c.repulsion * c.step_length * ((c.influence - d) / (c.influence - d_col).max(1e-9)).clamp(0.0, 2.0);
            dx[0] += strength * (n[0] + c.swirl * t[0]);
            dx[1] += strength * (n[1] + c.swirl * t[1]);
        }
        let r = &env.config().robot;
        let j = jacobian(env.q(), &r.section_lengths);
        rate_limited_action(damped_inverse(&j, dx, c.damping), r.kdot_max * r.dt).map(|v| v as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::EnvConfig;
    use crate::env::Status;
    use crate::scenario::ScenarioRegistry;

    /// A controller that answers every row with the same action.
    struct Constant([f32; SECTIONS]);
    impl Controller for Constant {
        fn act_batch(&mut self, _: &[&Env], _: &[f32], actions: &mut [f32]) {
            actions.chunks_exact_mut(SECTIONS).for_each(|row| row.copy_from_slice(&self.0));
        }
    }

    /// The ensemble's action is the members' mean, row by row; one member is itself; none is
    /// refused.
    #[test]
    fn an_ensemble_acts_with_its_members_mean_action() {
        let env = Env::new(EnvConfig::default(), ScenarioRegistry::default().get("easy").unwrap().clone(), 3).unwrap();
        let envs = [&env, &env];
        let obs = [env.observation(), env.observation()].concat();
        let (mut a, mut b, mut c) = (Constant([1.0, -0.5, 0.0]), Constant([0.0, 0.5, 0.25]), Constant([-0.4, 0.2, 0.6]));
        let mut actions = [9.0; 2 * SECTIONS];
        MeanAction::new(vec![&mut a, &mut b]).unwrap().act_batch(&envs, &obs, &mut actions);
        assert_eq!(actions, [0.5, 0.0, 0.125, 0.5, 0.0, 0.125]);
        MeanAction::new(vec![&mut c]).unwrap().act_batch(&envs, &obs, &mut actions);
        assert_eq!(actions, [-0.4, 0.2, 0.6, -0.4, 0.2, 0.6]);
        assert!(MeanAction::new(vec![]).is_err());
    }

    /// The gain scales every component and clamps it to the action range; a gain that is not a
    /// positive number is refused.
    #[test]
    fn an_action_gain_scales_and_clamps() {
        let env = Env::new(EnvConfig::default(), ScenarioRegistry::default().get("easy").unwrap().clone(), 3).unwrap();
        let mut c = Constant([0.6, -0.3, 0.1]);
        let mut actions = [9.0; SECTIONS];
        ActionGain::new(&mut c, 2.0).unwrap().act_batch(&[&env], &env.observation(), &mut actions);
        assert_eq!(actions, [1.0, -0.6, 0.2]);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(ActionGain::new(&mut c, bad).err().unwrap().contains("action gain"), "{bad}");
        }
    }

    /// The worker uses the baseline's actions as labels without a clamp of its own.
    #[test]
    fn baseline_actions_stay_within_the_action_range() {
        let baseline = JacobianBaseline::default();
        let mut peak = 0.0f32;
        for name in ["easy", "medium", "hard"] {
            let scenario = ScenarioRegistry::default().get(name).unwrap().clone();
            for seed in 0..6 {
                let mut env = Env::new(EnvConfig::default(), scenario.clone(), seed).unwrap();
                while env.status() == Status::Running {
                    let a = baseline.act(&env);
                    assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)), "{name} seed {seed} step {}: {a:?}", env.steps());
                    peak = a.iter().fold(peak, |m, v| m.max(v.abs()));
                    env.step(&a).unwrap();
                }
            }
        }
        // The rate limit binds somewhere, so the range is reached, not merely respected.
        assert_eq!(peak, 1.0);
    }
}
