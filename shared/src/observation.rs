//! Observation layouts (`environment.md` section 4). The layout is data ([`ObservationLayout`]):
//! the actor's input size, and the field names and scales exported with a trained policy.

use serde::Serialize;

use crate::config::{EnvConfig, FeatureConfig, ObservationPreset, ObstacleOrder};
use crate::geometry::Point;
use crate::kinematics::{damped_inverse, jacobian, point_jacobian, rate_limited_action, Curvatures, SECTIONS};

/// What an observation is made from.
#[derive(Debug, Clone, Copy)]
pub struct ObservationInputs<'a> {
    /// Tip `[x, y]`, metres.
    pub tip: Point,
    /// Goal `[x, y]`, metres.
    pub goal: Point,
    /// Current curvatures, 1/m.
    pub q: &'a Curvatures,
    /// Obstacle centres, metres.
    pub obstacles: &'a [Point],
    /// Obstacle velocities, m/s (empty: they stay put; read only with `observe_velocities`).
    pub velocities: &'a [Point],
    /// Tip-to-centre distance of each obstacle, metres.
    pub tip_distances: &'a [f64],
    /// Per obstacle, the distance from its centre to the nearest checked point (the tip with tip
    /// collision, the backbone with body collision), metres: what collides.
    pub contact_distances: &'a [f64],
    /// Per obstacle, that nearest checked point (`body` only; may be empty otherwise).
    pub nearest: &'a [NearestPoint],
    /// The clipped action of the last step (read only with `observe_last_action`).
    pub last_action: [f32; SECTIONS],
}

/// Where the robot comes nearest to one obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NearestPoint {
    /// The point, metres.
    pub point: Point,
    /// Its arc length from the base over the robot's length, in `(0, 1]` (1: the tip).
    pub arc: f64,
}

/// Where the per-obstacle fields start in the scaled presets (`rich` and those after it): after
/// the tip, the goal offset and the curvatures.
const OBSTACLE_FIELDS: usize = 4 + SECTIONS;

/// The layout of one observation vector: preset, obstacle count and scales.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObservationLayout {
    /// The preset.
    pub preset: ObservationPreset,
    /// Obstacle slots: the scenario's obstacle count, or `env.obstacle_slots` when set.
    pub obstacles: usize,
    /// Whether a presence flag per slot ends the vector (`env.obstacle_slots` set).
    pub masked: bool,
    /// Order of the per-obstacle slots.
    pub order: ObstacleOrder,
    /// `rich`: positions and distances are divided by this (the robot's length, metres).
    pub length_scale: f64,
    /// `rich`: curvatures are mapped from `[k_min, k_max]` to `[-1, 1]`.
    pub k_range: [f64; 2],
    /// `rich`: clearances are reported as `(d_i - d_col) / length_scale`.
    pub d_col: f64,
    /// `kinematic`: section lengths, for the Jacobian.
    pub section_lengths: [f64; SECTIONS],
    /// `kinematic`: the per-step curvature limit `kdot_max dt` actions are scaled by.
    pub max_step: f64,
    /// `kinematic`: feature parameters.
    pub features: FeatureConfig,
    /// When set, each obstacle's velocity divided by this (m/s) follows the preset's fields.
    pub velocity_scale: Option<f64>,
    /// Whether the last step's action follows them.
    pub last_action: bool,
}

impl ObservationLayout {
    /// The layout for `cfg` in a scenario with `obstacles` obstacles (with `cfg.obstacle_slots`
    /// set, the slot count is that whatever `obstacles` is).
    pub fn new(cfg: &EnvConfig, obstacles: usize) -> Self {
        let masked = cfg.obstacle_slots > 0;
        Self {
            preset: cfg.observation,
            obstacles: if masked { cfg.obstacle_slots } else { obstacles },
            masked,
            order: cfg.obstacle_order,
            length_scale: cfg.robot.total_length(),
            k_range: [cfg.robot.k_min, cfg.robot.k_max],
            d_col: cfg.d_col(),
            section_lengths: cfg.robot.section_lengths,
            max_step: cfg.robot.kdot_max * cfg.robot.dt,
            features: cfg.features,
            velocity_scale: cfg.observe_velocities.then_some(cfg.velocity_scale),
            last_action: cfg.observe_last_action,
        }
    }

    /// The layout of `cfg` whose vectors have `dim` entries: the one obstacle count that gives
    /// that length (with fixed slots, the slot count's), or `None` when none does.
    pub fn for_dim(cfg: &EnvConfig, dim: usize) -> Option<Self> {
        let none = Self::new(cfg, 0);
        let per_obstacle = Self::new(cfg, 1).dim() - none.dim();
        if none.masked {
            return (none.dim() == dim).then_some(none);
        }
        let extra = dim.checked_sub(none.dim())?;
        (extra % per_obstacle == 0).then(|| Self::new(cfg, extra / per_obstacle))
    }

    /// The smallest clearance beyond `d_col`, metres, that the observation `obs` carries over
    /// the obstacles present: the backbone's with `body` and `body-away`, the tip's otherwise
    /// (what the env checks is the backbone's under body collision; the preset decides what the
    /// vector holds). Infinite with no obstacle present.
    pub fn nearest_clearance(&self, obs: &[f32]) -> f64 {
        debug_assert_eq!(obs.len(), self.dim());
        let present = |i: usize| !self.masked || obs[obs.len() - self.obstacles + i] > 0.5;
        let clearance = |i: usize| match self.preset {
            ObservationPreset::Paper => obs[4 + i] as f64 - self.d_col,
            ObservationPreset::Rich | ObservationPreset::Kinematic => obs[OBSTACLE_FIELDS + 3 * i + 2] as f64 * self.length_scale,
            ObservationPreset::Body | ObservationPreset::BodyAway => obs[self.body_fields() + 4 * i + 2] as f64 * self.length_scale,
        };
        (0..self.obstacles).filter(|&i| present(i)).map(clearance).fold(f64::INFINITY, f64::min)
    }

    /// Length of the vector: `4 + N` (`paper`), `7 + 3N` (`rich`), `10 + 6N` (`kinematic`) or
    /// `10 + 10N` (`body`) or `10 + 13N` (`body-away`), plus `2N` with observed velocities, plus
    /// `N` presence flags with fixed slots, plus 3 with the last action observed.
    pub fn dim(&self) -> usize {
        self.dim_without_velocities() + self.velocity_fields() + self.last_action_fields() + self.mask_fields()
    }

    fn last_action_fields(&self) -> usize {
        if self.last_action {
            SECTIONS
        } else {
            0
        }
    }

    fn mask_fields(&self) -> usize {
        if self.masked {
            self.obstacles
        } else {
            0
        }
    }

    fn dim_without_velocities(&self) -> usize {
        match self.preset {
            ObservationPreset::Paper => 4 + self.obstacles,
            ObservationPreset::Rich => 4 + SECTIONS + 3 * self.obstacles,
            ObservationPreset::Kinematic => 4 + 2 * SECTIONS + 6 * self.obstacles,
            ObservationPreset::Body => 4 + 2 * SECTIONS + 10 * self.obstacles,
            ObservationPreset::BodyAway => 4 + 2 * SECTIONS + 13 * self.obstacles,
        }
    }

    fn velocity_fields(&self) -> usize {
        if self.velocity_scale.is_some() {
            2 * self.obstacles
        } else {
            0
        }
    }

    /// Name of every component, in order (exported with a trained actor).
    pub fn field_names(&self) -> Vec<String> {
        let mut names: Vec<String> = Vec::with_capacity(self.dim());
        match self.preset {
            ObservationPreset::Paper => {
                names.extend(["x", "y", "x_goal", "y_goal"].map(String::from));
                names.extend((1..=self.obstacles).map(|i| format!("d_{i}")));
            }
            ObservationPreset::Rich | ObservationPreset::Kinematic | ObservationPreset::Body | ObservationPreset::BodyAway => {
                names.extend(["x/L", "y/L", "(x_goal-x)/L", "(y_goal-y)/L"].map(String::from));
                names.extend((1..=SECTIONS).map(|i| format!("k{i}_scaled")));
                for i in 1..=self.obstacles {
                    names.extend([format!("(x_obs{i}-x)/L"), format!("(y_obs{i}-y)/L"), format!("(d_{i}-d_col)/L")]);
                }
                if self.preset != ObservationPreset::Rich {
                    names.extend((1..=SECTIONS).map(|k| format!("goal_action_{k}")));
                    for i in 1..=self.obstacles {
                        names.extend((1..=SECTIONS).map(|k| format!("away{i}_action_{k}")));
                    }
                }
                if self.sees_the_body() {
                    for i in 1..=self.obstacles {
                        names.extend([
                            format!("(x_obs{i}-x_near{i})/L"),
                            format!("(y_obs{i}-y_near{i})/L"),
                            format!("(d_near{i}-d_col)/L"),
                            format!("s_near{i}/L"),
                        ]);
                    }
                }
                if self.preset == ObservationPreset::BodyAway {
                    for i in 1..=self.obstacles {
                        names.extend((1..=SECTIONS).map(|k| format!("near_away{i}_action_{k}")));
                    }
                }
            }
        }
        if self.velocity_scale.is_some() {
            for i in 1..=self.obstacles {
                names.extend([format!("vx_obs{i}/V"), format!("vy_obs{i}/V")]);
            }
        }
        if self.last_action {
            names.extend((1..=SECTIONS).map(|k| format!("last_action_{k}")));
        }
        if self.masked {
            names.extend((1..=self.obstacles).map(|i| format!("present_{i}")));
        }
        names
    }

    /// Writes the observation into `out`, which must be exactly [`Self::dim`] long. With fixed
    /// slots, `x` may hold fewer obstacles than there are slots: they fill the first slots and the
    /// rest are zeros with a presence flag of 0.
    pub fn write(&self, x: &ObservationInputs<'_>, out: &mut [f32]) {
        match self.order {
            ObstacleOrder::Scenario => self.write_in_order(x, out),
            ObstacleOrder::NearestFirst => {
                let mut slots: Vec<usize> = (0..x.obstacles.len()).collect();
                slots.sort_by(|&a, &b| x.contact_distances[a].total_cmp(&x.contact_distances[b]));
                let (obstacles, nearest) = (by_slot(x.obstacles, &slots), by_slot(x.nearest, &slots));
                let (tip_distances, contact_distances) = (by_slot(x.tip_distances, &slots), by_slot(x.contact_distances, &slots));
                let velocities = by_slot(x.velocities, &slots);
                let sorted = ObservationInputs {
                    obstacles: &obstacles,
                    velocities: &velocities,
                    tip_distances: &tip_distances,
                    contact_distances: &contact_distances,
                    nearest: &nearest,
                    ..*x
                };
                self.write_in_order(&sorted, out)
            }
        }
    }

    /// [`Self::write`] with the obstacles in the order `x` gives them.
    fn write_in_order(&self, x: &ObservationInputs<'_>, out: &mut [f32]) {
        debug_assert_eq!(out.len(), self.dim());
        debug_assert!(x.obstacles.len() <= self.obstacles);
        let (out, mask_out) = out.split_at_mut(out.len() - self.mask_fields());
        if self.masked {
            // Empty slots are all zeros; the writers below fill only the slots in use.
            out.fill(0.0);
            for (i, m) in mask_out.iter_mut().enumerate() {
                *m = if i < x.obstacles.len() { 1.0 } else { 0.0 };
            }
        }
        let (out, last_action_out) = out.split_at_mut(out.len() - self.last_action_fields());
        last_action_out.copy_from_slice(&x.last_action[..last_action_out.len()]);
        let (out, velocity_out) = out.split_at_mut(self.dim_without_velocities());
        if let Some(scale) = self.velocity_scale {
            // Obstacles that stay put have no velocities: zeros.
            velocity_out.fill(0.0);
            for (o, v) in velocity_out.chunks_exact_mut(2).zip(x.velocities) {
                o[0] = (v[0] / scale) as f32;
                o[1] = (v[1] / scale) as f32;
            }
        }
        let [tx, ty] = x.tip;
        match self.preset {
            ObservationPreset::Paper => {
                out[..4].copy_from_slice(&[tx as f32, ty as f32, x.goal[0] as f32, x.goal[1] as f32]);
                for (o, d) in out[4..].iter_mut().zip(x.tip_distances) {
                    *o = *d as f32;
                }
            }
            ObservationPreset::Rich | ObservationPreset::Kinematic | ObservationPreset::Body | ObservationPreset::BodyAway => {
                let s = 1.0 / self.length_scale;
                out[0] = (tx * s) as f32;
                out[1] = (ty * s) as f32;
                out[2] = ((x.goal[0] - tx) * s) as f32;
                out[3] = ((x.goal[1] - ty) * s) as f32;
                let [lo, hi] = self.k_range;
                for i in 0..SECTIONS {
                    out[4 + i] = (2.0 * (x.q[i] - lo) / (hi - lo) - 1.0) as f32;
                }
                let rest = &mut out[OBSTACLE_FIELDS..];
                for (i, (c, d)) in x.obstacles.iter().zip(x.tip_distances).enumerate() {
                    rest[3 * i] = ((c[0] - tx) * s) as f32;
                    rest[3 * i + 1] = ((c[1] - ty) * s) as f32;
                    rest[3 * i + 2] = ((d - self.d_col) * s) as f32;
                }
                if self.preset != ObservationPreset::Rich {
                    let start = 4 + SECTIONS + 3 * self.obstacles;
                    self.write_features(x, &mut out[start..start + SECTIONS * (1 + self.obstacles)]);
                }
                if self.sees_the_body() {
                    let start = self.body_fields();
                    for (i, ((c, n), d)) in x.obstacles.iter().zip(x.nearest).zip(x.contact_distances).enumerate() {
                        let o = &mut out[start + 4 * i..start + 4 * i + 4];
                        o[0] = ((c[0] - n.point[0]) * s) as f32;
                        o[1] = ((c[1] - n.point[1]) * s) as f32;
                        o[2] = ((d - self.d_col) * s) as f32;
                        o[3] = n.arc as f32;
                    }
                }
                if self.preset == ObservationPreset::BodyAway {
                    let start = 4 + 2 * SECTIONS + 10 * self.obstacles;
                    self.write_near_away(x, &mut out[start..start + SECTIONS * self.obstacles]);
                }
            }
        }
    }

    /// Where the per-obstacle nearest-backbone-point fields start (`body`, `body-away`): after
    /// the obstacle, goal-action and away-action fields.
    fn body_fields(&self) -> usize {
        4 + 2 * SECTIONS + 6 * self.obstacles
    }

    /// Whether the per-obstacle nearest backbone points are in the vector (`body`, `body-away`).
    fn sees_the_body(&self) -> bool {
        matches!(self.preset, ObservationPreset::Body | ObservationPreset::BodyAway)
    }

    /// The rate-limited damped least-squares action that moves the point whose Jacobian is `jac`
    /// by `v` metres, `v` first capped at `cap` metres long.
    fn action_toward(&self, jac: &[[f64; SECTIONS]; 3], v: [f64; 2], cap: f64) -> [f64; SECTIONS] {
        let len = v[0].hypot(v[1]);
        let scale = if len > cap { cap / len } else { 1.0 };
        let dq = damped_inverse(jac, [v[0] * scale, v[1] * scale], self.features.damping);
        rate_limited_action(dq, self.max_step)
    }

    /// The action that moves the point `from` one feature step straight away from `c`.
    fn action_away(&self, jac: &[[f64; SECTIONS]; 3], from: Point, c: Point) -> [f64; SECTIONS] {
        let step = self.features.step_length;
        let away = [from[0] - c[0], from[1] - c[1]];
        let len = away[0].hypot(away[1]).max(1e-12);
        self.action_toward(jac, [away[0] / len * step, away[1] / len * step], step)
    }

    /// The `kinematic` features: the goal-seeking action, then one moving away from each obstacle.
    fn write_features(&self, x: &ObservationInputs<'_>, out: &mut [f32]) {
        let jac = jacobian(x.q, &self.section_lengths);
        let [tx, ty] = x.tip;
        let goal = self.action_toward(&jac, [x.goal[0] - tx, x.goal[1] - ty], self.features.step_length);
        for k in 0..SECTIONS {
            out[k] = goal[k] as f32;
        }
        for (i, c) in x.obstacles.iter().enumerate() {
            let a = self.action_away(&jac, x.tip, *c);
            for k in 0..SECTIONS {
                out[SECTIONS * (i + 1) + k] = a[k] as f32;
            }
        }
    }

    /// The `body-away` features: per obstacle, the action that moves the backbone point nearest
    /// to it straight away from it (through that point's own Jacobian).
    fn write_near_away(&self, x: &ObservationInputs<'_>, out: &mut [f32]) {
        let length: f64 = self.section_lengths.iter().sum();
        for (i, (c, n)) in x.obstacles.iter().zip(x.nearest).enumerate() {
            let jac = point_jacobian(x.q, &self.section_lengths, n.arc * length);
            let a = self.action_away(&jac, n.point, *c);
            for k in 0..SECTIONS {
                out[SECTIONS * i + k] = a[k] as f32;
            }
        }
    }
}

/// `v` in the order `slots` gives; an empty `v` (`nearest` outside body mode) stays empty.
fn by_slot<T: Copy>(v: &[T], slots: &[usize]) -> Vec<T> {
    if v.is_empty() {
        Vec::new()
    } else {
        slots.iter().map(|&i| v[i]).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every preset.
    const PRESETS: [ObservationPreset; 5] = [
        ObservationPreset::Paper,
        ObservationPreset::Rich,
        ObservationPreset::Kinematic,
        ObservationPreset::Body,
        ObservationPreset::BodyAway,
    ];

    /// The clearance read back from a vector is the env's own, for every preset (the tip's for
    /// the tip presets under tip collision, the backbone's for the body presets under body
    /// collision), with scenario slots and with fixed slots holding fewer obstacles; and
    /// `for_dim` finds the layout back from the vector's length.
    #[test]
    fn the_nearest_clearance_read_from_a_vector_is_the_envs() {
        use crate::config::CollisionMode;
        let reg = crate::scenario::ScenarioRegistry::default();
        for preset in PRESETS {
            let collision = if matches!(preset, ObservationPreset::Body | ObservationPreset::BodyAway) {
                CollisionMode::Body
            } else {
                CollisionMode::Tip
            };
            for slots in [0, 8] {
                let cfg = EnvConfig { observation: preset, collision, obstacle_slots: slots, ..EnvConfig::default() };
                for name in ["easy", "hard"] {
                    let mut env = crate::env::Env::new(cfg.clone(), reg.get(name).unwrap().clone(), 77).unwrap();
                    let layout = ObservationLayout::for_dim(&cfg, env.obs_dim()).expect("the layout of its own length");
                    assert_eq!(&layout, env.layout(), "{preset:?} {name} slots {slots}");
                    for t in 0..40 {
                        let obs = env.observation();
                        let want = env.clearance() - (cfg.d_col() - cfg.r_obs);
                        let got = layout.nearest_clearance(&obs);
                        assert!((got - want).abs() < 1e-5, "{preset:?} {name} slots {slots} step {t}: {got} against {want}");
                        let a = [((t % 3) as f32 - 1.0) * 0.8, 0.6, -0.4];
                        if env.step(&a).unwrap().status.done() {
                            break;
                        }
                    }
                }
            }
            let cfg = EnvConfig { observation: preset, ..EnvConfig::default() };
            assert!(ObservationLayout::for_dim(&cfg, ObservationLayout::new(&cfg, 0).dim() - 1).is_none(), "{preset:?}");
        }
    }

    #[test]
    fn sizes_and_names_agree_for_both_presets() {
        for preset in PRESETS {
            for n in 0..4 {
                let cfg = EnvConfig { observation: preset, ..EnvConfig::default() };
                let l = ObservationLayout::new(&cfg, n);
                assert_eq!(l.field_names().len(), l.dim());
                let seeing = ObservationLayout::new(&EnvConfig { observe_velocities: true, ..cfg.clone() }, n);
                assert_eq!(seeing.field_names().len(), seeing.dim());
                assert_eq!(seeing.dim(), l.dim() + 2 * n);
                let acting = ObservationLayout::new(&EnvConfig { observe_last_action: true, ..cfg }, n);
                assert_eq!((acting.field_names().len(), acting.dim()), (l.dim() + SECTIONS, l.dim() + SECTIONS));
            }
        }
        let paper = ObservationLayout::new(&EnvConfig::paper(), 3);
        assert_eq!(paper.dim(), 7, "4 + N, not the 6 + N of the paper's text");
    }

    #[test]
    fn fixed_slots_hold_the_obstacles_first_and_zeros_with_a_flag_after() {
        let q = [2.0, 3.0, -1.0];
        let (nearest, far) = (NearestPoint { point: [0.1, 0.2], arc: 0.7 }, NearestPoint { point: [0.0, 0.1], arc: 0.3 });
        let x = ObservationInputs {
            tip: [0.05, 0.2],
            goal: [0.1, 0.15],
            q: &q,
            obstacles: &[[0.12, 0.22], [0.0, 0.12]],
            velocities: &[[0.004, -0.002], [0.001, 0.003]],
            tip_distances: &[0.07, 0.09],
            contact_distances: &[0.03, 0.02],
            nearest: &[nearest, far],
            last_action: [0.5, -1.0, 0.25],
        };
        for (preset, order) in PRESETS.into_iter().flat_map(|p| [(p, ObstacleOrder::Scenario), (p, ObstacleOrder::NearestFirst)]) {
            let cfg = EnvConfig {
                observation: preset,
                obstacle_order: order,
                observe_velocities: true,
                observe_last_action: true,
                ..EnvConfig::default()
            };
            let plain = ObservationLayout::new(&cfg, 2);
            let slotted = ObservationLayout::new(&EnvConfig { obstacle_slots: 4, ..cfg.clone() }, 2);
            assert_eq!(slotted, ObservationLayout::new(&EnvConfig { obstacle_slots: 4, ..cfg }, 3), "the slot count fixes the layout");
            assert_eq!((slotted.obstacles, slotted.dim()), (4, ObservationLayout { masked: false, ..slotted.clone() }.dim() + 4));
            let (mut a, mut b) = (vec![f32::NAN; plain.dim()], vec![f32::NAN; slotted.dim()]);
            plain.write(&x, &mut a);
            slotted.write(&x, &mut b);
            let value: std::collections::HashMap<String, f32> = plain.field_names().into_iter().zip(a).collect();
            for (name, v) in slotted.field_names().iter().zip(&b) {
                let slot: Option<usize> = name.chars().filter(char::is_ascii_digit).collect::<String>().parse().ok();
                let expected = match (value.get(name), name.starts_with("present_")) {
                    (Some(&v), _) => v,
                    (None, true) => f32::from(slot.is_some_and(|s| s <= 2)),
                    // Fields of slots 3 and 4: nothing is there.
                    (None, false) => 0.0,
                };
                assert_eq!(*v, expected, "{preset:?} {order:?} {name}");
            }
        }
    }

    #[test]
    fn kinematic_features_are_the_baseline_directions() {
        let cfg = EnvConfig { observation: ObservationPreset::Kinematic, ..EnvConfig::default() };
        let l = ObservationLayout::new(&cfg, 1);
        let q = [2.0, 3.0, -1.0];
        let tip = crate::kinematics::forward(&q, &cfg.robot.section_lengths).point();
        let goal = [tip[0] + 0.1, tip[1]];
        let x = ObservationInputs {
            tip,
            goal,
            q: &q,
            obstacles: &[[tip[0] + 0.05, tip[1]]],
            velocities: &[],
            tip_distances: &[0.05],
            contact_distances: &[0.05],
            nearest: &[],
            last_action: [0.0; SECTIONS],
        };
        let mut out = vec![0.0; l.dim()];
        l.write(&x, &mut out);
        let ga = &out[10..13];
        let away = &out[13..16];
        assert!(ga.iter().all(|v| v.abs() <= 1.0) && ga.iter().any(|v| v.abs() > 0.99), "the rate limit binds far from the goal: {ga:?}");
        // Moving by the goal action shifts the tip toward +x; the away action toward -x. (Along the
        // nearly straight backbone the robot can hardly move, so both test the sideways direction.)
        let step = |a: &[f32]| {
            let q2: Vec<f64> = (0..3).map(|k| q[k] + a[k] as f64 * 0.05).collect();
            let p = crate::kinematics::forward(&[q2[0], q2[1], q2[2]], &cfg.robot.section_lengths);
            [p.x - tip[0], p.y - tip[1]]
        };
        let g = step(ga);
        assert!(g[0] > 0.0 && g[0] > 2.0 * g[1].abs(), "{g:?}");
        let w = step(away);
        assert!(w[0] < 0.0 && -w[0] > 2.0 * w[1].abs(), "{w:?}");
    }

    /// The `body-away` action of each obstacle moves the backbone point nearest to it away from it,
    /// and moves only the sections at or below that point.
    #[test]
    fn body_away_features_move_the_nearest_backbone_point_off_its_obstacle() {
        let cfg = EnvConfig { observation: ObservationPreset::BodyAway, ..EnvConfig::default() };
        let lengths = cfg.robot.section_lengths;
        let (per, total) = (10, lengths.iter().sum::<f64>());
        let q = [2.0, 3.0, -1.0];
        let body = crate::kinematics::backbone(&q, &lengths, per);
        // One obstacle 3 cm to the side of a point on section 1, one beside a point on section 2.
        let (picked, side) = ([6usize, 16], [0.03, -0.03]);
        let mut obstacles = Vec::new();
        let mut nearest = Vec::new();
        for (&i, &off) in picked.iter().zip(&side) {
            let t = [body[i + 1][0] - body[i - 1][0], body[i + 1][1] - body[i - 1][1]];
            let n = t[0].hypot(t[1]);
            obstacles.push([body[i][0] - t[1] / n * off, body[i][1] + t[0] / n * off]);
            let arc = crate::kinematics::backbone_arc(&lengths, per, i - 1) / total;
            nearest.push(NearestPoint { point: body[i], arc });
        }
        let tip = *body.last().unwrap();
        let x = ObservationInputs {
            tip,
            goal: [0.0, 0.2],
            q: &q,
            obstacles: &obstacles,
            velocities: &[],
            tip_distances: &[0.1, 0.1],
            contact_distances: &[0.03, 0.03],
            nearest: &nearest,
            last_action: [0.0; SECTIONS],
        };
        let l = ObservationLayout::new(&cfg, 2);
        let mut out = vec![f32::NAN; l.dim()];
        l.write(&x, &mut out);
        let names = l.field_names();
        let start = names.iter().position(|n| n == "near_away1_action_1").unwrap();
        assert_eq!(start, 4 + 2 * SECTIONS + 10 * 2);
        for (o, &i) in picked.iter().enumerate() {
            let a = &out[start + SECTIONS * o..start + SECTIONS * (o + 1)];
            assert!(a.iter().all(|v| v.is_finite() && v.abs() <= 1.0), "{a:?}");
            let section = (i - 1) / per;
            assert!(a[section + 1..].iter().all(|&v| v == 0.0), "obstacle {o}: sections beyond {section} stay: {a:?}");
            let q2: Curvatures = std::array::from_fn(|k| q[k] + a[k] as f64 * l.max_step);
            let moved = crate::kinematics::backbone(&q2, &lengths, per)[i];
            let c = obstacles[o];
            let (away, shift) = ([body[i][0] - c[0], body[i][1] - c[1]], [moved[0] - body[i][0], moved[1] - body[i][1]]);
            // Near the base one step moves a point little (about u^2/2 per unit of curvature), but
            // straight off the obstacle.
            let along = (away[0] * shift[0] + away[1] * shift[1]) / away[0].hypot(away[1]);
            assert!(along > 1e-5 && along > 0.9 * shift[0].hypot(shift[1]), "obstacle {o}: moved {shift:?}, {along} away");
        }
    }

    #[test]
    fn rich_observation_is_scaled_to_unit_ranges() {
        let cfg = EnvConfig { observation: ObservationPreset::Rich, ..EnvConfig::default() };
        let l = ObservationLayout::new(&cfg, 1);
        let q = [16.0, -4.0, 6.0];
        let x = ObservationInputs {
            tip: [0.3, 0.0],
            goal: [0.0, 0.3],
            q: &q,
            obstacles: &[[0.3, 0.3]],
            velocities: &[],
            tip_distances: &[0.3],
            contact_distances: &[0.3],
            nearest: &[],
            last_action: [0.0; SECTIONS],
        };
        let mut out = vec![0.0; l.dim()];
        l.write(&x, &mut out);
        let want = [1.0, 0.0, -1.0, 1.0, 1.0, -1.0, 0.0, 0.0, 1.0, (0.3 - 0.025) / 0.3];
        for (a, b) in out.iter().zip(want) {
            assert!((a - b as f32).abs() < 1e-6, "{out:?}");
        }
    }
}
