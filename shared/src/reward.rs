//! The per-step reward (`environment.md` section 5, paper eq. 12-17), as a pure function of the
//! tip-goal errors and obstacle distances, so a stored transition can be re-scored (for example
//! with a relabelled goal) without the simulator.

use crate::config::RewardConfig;

/// What the reward of one step depends on.
#[derive(Debug, Clone, Copy)]
pub struct RewardInputs<'a> {
    /// Tip-goal distance before the action, metres.
    pub error_before: f64,
    /// Tip-goal distance after the action, metres.
    pub error_after: f64,
    /// Initial tip-goal distance of the episode, metres (floored by `e0_floor` here).
    pub initial_error: f64,
    /// Distance from the collision point(s) to each obstacle centre after the action, metres.
    pub obstacle_distances: &'a [f64],
    /// Penalty radius in force, metres.
    pub d_safe: f64,
    /// Control period, seconds.
    pub dt: f64,
    /// The step ended the episode at the goal.
    pub success: bool,
    /// The step ended the episode in a collision.
    pub collision: bool,
}

/// Reward of one step: goal (eq. 13), progress (eq. 14), time (eq. 15), proximity (eq. 17),
/// obstacle (eq. 16), then the terminal terms.
pub fn step_reward(w: &RewardConfig, x: &RewardInputs<'_>) -> f64 {
    let e0 = x.initial_error.max(w.e0_floor);
    let mut r = -w.goal_weight * x.error_after / e0;
    r += w.progress_weight * (x.error_before - x.error_after) / e0;
    r -= w.time_weight * x.dt;
    if x.error_after <= w.proximity_radius {
        r += w.proximity_weight * (w.proximity_radius - x.error_after);
    }
    for &d in x.obstacle_distances {
        if d <= x.d_safe {
            r -= w.obstacle_weight * (1.0 - d / x.d_safe);
        }
    }
    if x.success {
        r += w.success_bonus;
    }
    if x.collision {
        r -= w.collision_penalty;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inputs(d: &[f64]) -> RewardInputs<'_> {
        RewardInputs {
            error_before: 0.1,
            error_after: 0.09,
            initial_error: 0.2,
            obstacle_distances: d,
            d_safe: 0.05,
            dt: 0.05,
            success: false,
            collision: false,
        }
    }

    #[test]
    fn literal_terms_add_up_by_hand() {
        let w = RewardConfig::paper();
        // -0.09/0.2 + 2 * 0.01/0.2 - 0.1 * 0.05 = -0.45 + 0.1 - 0.005
        let r = step_reward(&w, &inputs(&[1.0]));
        assert!((r - (-0.355)).abs() < 1e-12, "{r}");
    }

    #[test]
    fn obstacle_penalty_grows_linearly_inside_d_safe_only() {
        let w = RewardConfig::paper();
        let base = step_reward(&w, &inputs(&[1.0]));
        let at_half = step_reward(&w, &inputs(&[0.025]));
        assert!((base - at_half - 2.0 * 0.5).abs() < 1e-12);
        assert_eq!(step_reward(&w, &inputs(&[0.05])), base, "no penalty at exactly d_safe");
    }

    #[test]
    fn floor_bounds_the_goal_term_for_short_starts() {
        let floored = RewardConfig::default();
        let x = RewardInputs { initial_error: 0.02, error_before: 0.5, error_after: 0.5, ..inputs(&[]) };
        assert!(step_reward(&floored, &x) > -11.0, "0.5/0.05 = 10, not 0.5/0.02 = 25");
        assert!(step_reward(&RewardConfig::paper(), &x) < -24.0);
    }

    #[test]
    fn success_bonus_beats_hovering_in_the_default_but_not_in_the_paper_preset() {
        // Hovering 5 mm from the goal with e0 = 0.3: the best non-terminal step reward.
        let hover = RewardInputs { error_before: 0.005, error_after: 0.005, initial_error: 0.3, ..inputs(&[]) };
        let gamma: f64 = 0.99;
        for (w, bonus_wins) in [(RewardConfig::default(), true), (RewardConfig::paper(), false)] {
            let per_step = step_reward(&w, &hover);
            let hover_value = per_step / (1.0 - gamma);
            let arrive = step_reward(&w, &RewardInputs { success: true, error_after: 0.004, ..hover });
            assert_eq!(arrive > hover_value, bonus_wins, "step {per_step}, hover {hover_value}, arrive {arrive}");
        }
    }
}
