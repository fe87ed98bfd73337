//! Request validation: every size against the announced layout, every float finite, every
//! count in range. A bad request gets INVALID_ARGUMENT with a message that says what to fix, and
//! nothing it carried reaches the learner.

use crl_proto::v1 as pb;
use crl_rollout_worker::client::status_from_name;
use crl_rollout_worker::TransitionBlock;
use crl_shared::episode::Episode;
use crl_shared::kinematics::{forward, SECTIONS};
use crl_shared::lookahead::LookaheadConfig;
use crl_shared::{EnvConfig, Scenario};
use tonic::Status;

/// Largest number of rows one `Act` may ask for.
pub const MAX_ACT_ROWS: usize = 4096;
/// Largest number of transitions one message may carry (a worker sends `rows_per_message`).
pub const MAX_BATCH_ROWS: usize = 16_384;

/// Env steps per transition message for a worker of `num_envs` instances: up to `wanted`, as
/// many as keep a message within [`MAX_BATCH_ROWS`] rows and half the message-size bound (the
/// rest is headroom for protobuf's framing). A worker too wide for even one step per message is
/// refused, with the largest width that fits.
pub fn steps_per_message(num_envs: u32, obs_dim: usize, wanted: u32) -> Result<u32, Status> {
    // obs, next_obs, action, label, reward as f32; episode id (up to 10 bytes); two flags.
    let row_bytes = 4 * (2 * obs_dim + 2 * SECTIONS + 1) + 12;
    let max_rows = MAX_BATCH_ROWS.min(super::MAX_MESSAGE_BYTES / 2 / row_bytes);
    let steps = (max_rows / num_envs.max(1) as usize).min(wanted as usize) as u32;
    if steps == 0 {
        return Err(bad(format!(
            "num_envs = {num_envs} is too wide for one message with obs_dim {obs_dim}; run at most {max_rows} instances per worker"
        )));
    }
    Ok(steps)
}
/// Largest number of env instances one worker may run.
pub const MAX_NUM_ENVS: u32 = 4096;

fn bad(msg: String) -> Status {
    Status::invalid_argument(msg)
}

fn finite(name: &str, v: &[f32]) -> Result<(), Status> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(bad(format!("{name}[{i}] is {}; every value must be a finite number", v[i]))),
        None => Ok(()),
    }
}

/// Checks one transition message from a worker with `num_envs` instances and splits it into
/// per-step blocks of `num_envs` rows.
pub fn transitions(b: pb::TransitionBatch, worker: u64, num_envs: usize, obs_dim: usize) -> Result<Vec<TransitionBlock>, Status> {
    let rows = b.rewards.len();
    if rows > MAX_BATCH_ROWS {
        return Err(bad(format!("a transition batch may hold at most {MAX_BATCH_ROWS} rows, got {rows}; send smaller batches")));
    }
    if rows == 0 || !rows.is_multiple_of(num_envs) {
        return Err(bad(format!("a transition batch must hold a positive multiple of num_envs = {num_envs} rows, got {rows}")));
    }
    let want = [
        ("episode_ids", b.episode_ids.len(), rows),
        ("obs", b.obs.len(), rows * obs_dim),
        ("actions", b.actions.len(), rows * SECTIONS),
        ("next_obs", b.next_obs.len(), rows * obs_dim),
        ("terminal", b.terminal.len(), rows),
        ("truncated", b.truncated.len(), rows),
    ];
    for (name, got, expect) in want {
        if got != expect {
            return Err(bad(format!("{name} has {got} values; {rows} rows need {expect} (obs_dim {obs_dim}, act_dim {SECTIONS})")));
        }
    }
    if !b.labels.is_empty() && b.labels.len() != rows * SECTIONS {
        return Err(bad(format!("labels has {} values; expected 0 or {}", b.labels.len(), rows * SECTIONS)));
    }
    finite("obs", &b.obs)?;
    finite("actions", &b.actions)?;
    finite("rewards", &b.rewards)?;
    finite("next_obs", &b.next_obs)?;
    finite("labels", &b.labels)?;
    if let Some(i) = b.actions.iter().position(|a| a.abs() > 1.0) {
        return Err(bad(format!("actions[{i}] is {}; actions lie in [-1, 1]", b.actions[i])));
    }
    let steps = rows / num_envs;
    let labelled = !b.labels.is_empty();
    Ok((0..steps)
        .map(|k| {
            let (r0, r1) = (k * num_envs, (k + 1) * num_envs);
            TransitionBlock {
                worker_id: worker,
                policy_version: b.policy_version,
                episode_ids: b.episode_ids[r0..r1].to_vec(),
                obs: b.obs[r0 * obs_dim..r1 * obs_dim].to_vec(),
                actions: b.actions[r0 * SECTIONS..r1 * SECTIONS].to_vec(),
                rewards: b.rewards[r0..r1].to_vec(),
                next_obs: b.next_obs[r0 * obs_dim..r1 * obs_dim].to_vec(),
                terminal: b.terminal[r0..r1].to_vec(),
                truncated: b.truncated[r0..r1].to_vec(),
                labels: if labelled { b.labels[r0 * SECTIONS..r1 * SECTIONS].to_vec() } else { Vec::new() },
            }
        })
        .collect())
}

/// Checks a worker's episode summaries: a bounded count, finite returns, a known status.
pub fn episodes(e: &pb::EpisodeSummaries) -> Result<(), Status> {
    if e.episodes.len() > MAX_BATCH_ROWS {
        return Err(bad(format!("one message may summarise at most {MAX_BATCH_ROWS} episodes, got {}", e.episodes.len())));
    }
    for (i, s) in e.episodes.iter().enumerate() {
        if !s.episode_return.is_finite() {
            return Err(bad(format!("episodes[{i}].episode_return is {}; it must be a finite number", s.episode_return)));
        }
        if !status_from_name(&s.status).is_some_and(|st| st.done()) {
            return Err(bad(format!("episodes[{i}].status is {:?}; expected \"success\", \"collision\" or \"timeout\"", s.status)));
        }
    }
    Ok(())
}

/// Checks `Act`'s observation batch.
pub fn observations(o: &pb::Observations, obs_dim: usize) -> Result<usize, Status> {
    let rows = o.rows as usize;
    if rows == 0 || rows > MAX_ACT_ROWS {
        return Err(bad(format!("rows must lie in 1..={MAX_ACT_ROWS}, got {rows}")));
    }
    if o.values.len() != rows * obs_dim {
        return Err(bad(format!("values has {} entries; {rows} rows of obs_dim {obs_dim} need {}", o.values.len(), rows * obs_dim)));
    }
    finite("values", &o.values)?;
    Ok(rows)
}

/// A request's shield margin, when it asks for one: a finite number of metres, 0 or more.
pub fn shield_margin(margin: Option<f64>) -> Result<Option<f64>, Status> {
    match margin.map(crl_shared::shield::check_margin) {
        Some(Err(why)) => Err(bad(format!("shield_margin: {why}"))),
        _ => Ok(margin),
    }
}

/// The most rollouts a served look-ahead plans with: each plan costs this many episodes of the
/// policy, and one Rollout holds a query slot while it plans.
pub const MAX_SERVED_ROLLOUTS: u32 = 256;

/// A Rollout's look-ahead: none, or `rollouts` (1 to [`MAX_SERVED_ROLLOUTS`]) with the default
/// perturbations; not together with a shield (a rollout's detour would step past it).
pub fn lookahead(rollouts: Option<u32>, margin: Option<f64>) -> Result<Option<LookaheadConfig>, Status> {
    let Some(rollouts) = rollouts else { return Ok(None) };
    if margin.is_some() {
        return Err(bad("lookahead_rollouts cannot be used with shield_margin; ask for one of them".into()));
    }
    if !(1..=MAX_SERVED_ROLLOUTS).contains(&rollouts) {
        return Err(bad(format!("lookahead_rollouts must be 1 to {MAX_SERVED_ROLLOUTS}, got {rollouts}")));
    }
    Ok(Some(LookaheadConfig { rollouts: rollouts as usize, ..LookaheadConfig::default() }))
}

/// The scenario of the served `mix` a task is checked against and run in: one with the task's
/// obstacle count, and among those one whose obstacles move exactly when the task gives
/// velocities; the first of the mix (whose count the error then gives) when none has the count.
pub fn task_scenario<'a>(mix: &'a [Scenario], t: &pb::Task) -> &'a Scenario {
    let moving = t.obstacles.iter().any(|o| o.vx != 0.0 || o.vy != 0.0);
    let mut fits = mix.iter().filter(|m| m.obstacle_count() == t.obstacles.len());
    let first_fit = fits.clone().next();
    fits.find(|m| m.motion.is_some() == moving).or(first_fit).unwrap_or(&mix[0])
}

/// Turns a task into the episode it describes, checking it against the robot and scenario.
pub fn task(t: &pb::Task, env: &EnvConfig, scenario: &Scenario) -> Result<Episode, Status> {
    if t.curvatures.len() != SECTIONS {
        return Err(bad(format!("curvatures must have {SECTIONS} entries, got {}", t.curvatures.len())));
    }
    let (lo, hi) = (env.robot.k_min, env.robot.k_max);
    for (i, k) in t.curvatures.iter().enumerate() {
        if !k.is_finite() || *k < lo || *k > hi {
            return Err(bad(format!("curvatures[{i}] is {k}; curvatures lie in [{lo}, {hi}] 1/m")));
        }
    }
    if !(t.goal_x.is_finite() && t.goal_y.is_finite()) {
        return Err(bad(format!("goal ({}, {}) must be finite", t.goal_x, t.goal_y)));
    }
    let n = scenario.obstacle_count();
    if t.obstacles.len() != n {
        return Err(bad(format!("scenario {:?} has {n} obstacles; the task gives {}", scenario.name, t.obstacles.len())));
    }
    if let Some(i) = t.obstacles.iter().position(|o| ![o.x, o.y, o.vx, o.vy].iter().all(|v| v.is_finite())) {
        return Err(bad(format!("obstacles[{i}] must be finite (position and velocity)")));
    }
    let moving = t.obstacles.iter().any(|o| o.vx != 0.0 || o.vy != 0.0);
    if moving {
        let Some(motion) = &scenario.motion else {
            return Err(bad(format!(
                "scenario {:?}, the one served for {} obstacles, has still obstacles: send no velocities, or serve a scenario whose obstacles move",
                scenario.name,
                t.obstacles.len()
            )));
        };
        // Outside the box the reflection at its walls would not bring the obstacle back.
        if let Some(i) = t.obstacles.iter().position(|o| !motion.holds(&[o.x, o.y])) {
            let o = &t.obstacles[i];
            return Err(bad(format!(
                "obstacles[{i}] at ({}, {}) lies outside the motion box {:?} that moving obstacles bounce in",
                o.x, o.y, motion.bounds
            )));
        }
        // One reflection per step brings an obstacle back only if a step crosses the box at most.
        let dt = env.robot.dt;
        let width = |k: usize| motion.bounds[k][1] - motion.bounds[k][0];
        if let Some(i) = t.obstacles.iter().position(|o| [o.vx, o.vy].iter().enumerate().any(|(k, v)| v.abs() * dt > width(k))) {
            let o = &t.obstacles[i];
            return Err(bad(format!(
                "obstacles[{i}] at ({}, {}) m/s would cross the motion box {:?} in less than one control period ({dt} s); give a speed of at most {} m/s across x and {} m/s across y",
                o.vx, o.vy, motion.bounds, width(0) / dt, width(1) / dt
            )));
        }
    }
    let q0 = [t.curvatures[0], t.curvatures[1], t.curvatures[2]];
    Ok(Episode {
        seed: 0,
        q0,
        start: forward(&q0, &env.robot.section_lengths).point(),
        goal_q: q0,
        goal: [t.goal_x, t.goal_y],
        obstacles: t.obstacles.iter().map(|o| [o.x, o.y]).collect(),
        // Without velocities a task's obstacles stay where it puts them, even in a scenario with
        // motion.
        velocities: if moving { t.obstacles.iter().map(|o| [o.vx, o.vy]).collect() } else { Vec::new() },
    })
}

/// The task that starts `e` (the inverse of [`task`], for clients that draw their episodes by
/// seed): its curvatures, goal and obstacles, with their velocities where they move.
pub fn task_message(e: &Episode) -> pb::Task {
    let velocity = |i: usize| e.velocities.get(i).copied().unwrap_or_default();
    let obstacles = e.obstacles.iter().enumerate().map(|(i, o)| pb::Obstacle { x: o[0], y: o[1], vx: velocity(i)[0], vy: velocity(i)[1] });
    pb::Task { curvatures: e.q0.to_vec(), goal_x: e.goal[0], goal_y: e.goal[1], obstacles: obstacles.collect() }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(rows: usize, obs_dim: usize) -> pb::TransitionBatch {
        pb::TransitionBatch {
            policy_version: 3,
            episode_ids: vec![0; rows],
            obs: vec![0.1; rows * obs_dim],
            actions: vec![0.5; rows * 3],
            rewards: vec![-1.0; rows],
            next_obs: vec![0.2; rows * obs_dim],
            terminal: vec![false; rows],
            truncated: vec![false; rows],
            labels: vec![],
            demonstration: false,
        }
    }

    #[test]
    fn a_well_formed_batch_splits_into_steps() {
        let blocks = transitions(batch(8, 5), 7, 4, 5).unwrap();
        assert_eq!(blocks.len(), 2);
        assert!(blocks.iter().all(|b| b.len() == 4 && b.obs.len() == 20 && b.worker_id == 7 && b.policy_version == 3));
    }

    #[test]
    fn bad_batches_are_refused_with_the_field_named() {
        type Breaker = Box<dyn Fn(&mut pb::TransitionBatch)>;
        let cases: Vec<(Breaker, &str)> = vec![
            (Box::new(|b| b.obs.pop().map(|_| ()).unwrap()), "obs has"),
            (Box::new(|b| b.next_obs[3] = f32::NAN), "next_obs[3] is NaN"),
            (Box::new(|b| b.rewards[0] = f32::INFINITY), "rewards[0] is inf"),
            (Box::new(|b| b.actions[1] = 1.5), "actions[1] is 1.5"),
            (Box::new(|b| b.labels = vec![0.0; 5]), "labels has 5"),
            (Box::new(|b| b.terminal.push(true)), "terminal has 9"),
        ];
        for (break_it, want) in cases {
            let mut b = batch(8, 5);
            break_it(&mut b);
            let err = transitions(b, 0, 4, 5).unwrap_err();
            assert_eq!(err.code(), tonic::Code::InvalidArgument);
            assert!(err.message().contains(want), "{:?} lacks {want:?}", err.message());
        }
        let err = transitions(batch(6, 5), 0, 4, 5).unwrap_err();
        assert!(err.message().contains("multiple of num_envs = 4"), "{}", err.message());
    }

    #[test]
    fn messages_are_as_long_as_the_bounds_allow_and_too_wide_a_worker_is_refused() {
        assert_eq!(steps_per_message(4, 20, 8).unwrap(), 8, "small workers send the steps asked for");
        let wide = steps_per_message(MAX_NUM_ENVS, 20, 8).unwrap();
        assert!((1..8).contains(&wide), "{wide}");
        let rows = MAX_NUM_ENVS as usize * wide as usize;
        assert!(rows <= MAX_BATCH_ROWS && rows * (4 * (2 * 20 + 7) + 12) <= super::super::MAX_MESSAGE_BYTES / 2);
        let err = steps_per_message(MAX_NUM_ENVS, 4000, 8).unwrap_err();
        assert!(err.message().contains("too wide") && err.message().contains("at most"), "{}", err.message());
    }

    #[test]
    fn tasks_are_checked_against_robot_and_scenario() {
        let env = EnvConfig::default();
        let easy = crl_shared::ScenarioRegistry::default().get("easy").unwrap().clone();
        let ok = pb::Task {
            curvatures: vec![1.0, 2.0, 3.0],
            goal_x: 0.1,
            goal_y: 0.2,
            obstacles: vec![pb::Obstacle { x: 0.1, y: 0.1, ..Default::default() }],
        };
        assert_eq!(task(&ok, &env, &easy).unwrap().obstacles.len(), 1);
        let mut far = ok.clone();
        far.curvatures[1] = 40.0;
        assert!(task(&far, &env, &easy).unwrap_err().message().contains("curvatures[1] is 40"));
        let mut two = ok.clone();
        two.obstacles.push(pb::Obstacle::default());
        assert!(task(&two, &env, &easy).unwrap_err().message().contains("has 1 obstacles"));
        let mut nan = ok.clone();
        nan.goal_x = f64::NAN;
        assert!(task(&nan, &env, &easy).unwrap_err().message().contains("finite"));
        // Velocities: only in a moving scenario, finite, from inside its motion box.
        let reg = crl_shared::ScenarioRegistry::default();
        let easy_moving = reg.get("easy-moving").unwrap();
        let mut moving = ok.clone();
        moving.obstacles[0].vx = 0.004;
        assert!(task(&moving, &env, &easy).unwrap_err().message().contains("still obstacles"));
        assert_eq!(task(&moving, &env, easy_moving).unwrap().velocities, vec![[0.004, 0.0]]);
        assert!(task(&ok, &env, easy_moving).unwrap().velocities.is_empty(), "no velocity: the obstacles stay put");
        let mut outside = moving.clone();
        outside.obstacles[0].x = 1.0;
        assert!(task(&outside, &env, easy_moving).unwrap_err().message().contains("outside the motion box"));
        let mut fast = moving.clone();
        fast.obstacles[0].vx = 1e6;
        assert!(task(&fast, &env, easy_moving).unwrap_err().message().contains("less than one control period"));
        moving.obstacles[0].vy = f64::INFINITY;
        assert!(task(&moving, &env, easy_moving).unwrap_err().message().contains("obstacles[0] must be finite"));
        // A drawn episode survives the trip through its task, still or moving.
        for name in ["hard", "medium-moving"] {
            let scenario = reg.get(name).unwrap();
            let e = crl_shared::episode::generate(scenario, &env, 17).unwrap();
            let back = task(&task_message(&e), &env, scenario).unwrap();
            assert_eq!(Episode { seed: e.seed, goal_q: e.goal_q, ..back }, e, "{name}");
        }
        // In a mix of a still scenario and its moving twin, a task with velocities runs in the
        // moving one and a still task in the still one, whichever comes first.
        let twins = [reg.get("easy-moving").unwrap().clone(), easy.clone()];
        assert_eq!(task_scenario(&twins, &ok).name, "easy");
        let mut moving_task = ok.clone();
        moving_task.obstacles[0].vy = -0.003;
        assert_eq!(task_scenario(&twins, &moving_task).name, "easy-moving");
        assert_eq!(task_scenario(&[easy.clone(), easy_moving.clone()], &moving_task).name, "easy-moving");
        assert_eq!(task_scenario(&twins[1..], &moving_task).name, "easy", "no moving scenario: refused by task()");
        let medium_too = [easy.clone(), reg.get("medium").unwrap().clone()];
        assert_eq!(task_scenario(&medium_too, &two).name, "medium");
        let mut three = two.clone();
        three.obstacles.push(pb::Obstacle::default());
        assert_eq!(task_scenario(&medium_too, &three).name, "easy", "no count fits: the first, whose count the error gives");
        let o = pb::Observations { rows: 2, values: vec![0.0; 9] };
        assert!(observations(&o, 5).unwrap_err().message().contains("need 10"));
    }
}
