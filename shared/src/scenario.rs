//! Scenarios as data: a name and an obstacle placement rule with its ranges (`environment.md`
//! section 3). The six of the spec (plus an obstacle-free `free`) are built in; more load from a
//! TOML file:
//!
//! ```toml
//! [[scenario]]
//! name = "narrow"
//! [scenario.placement]
//! kind = "near-path"
//! slots = [{ u = [0.3, 0.5], v = [-0.01, 0.01] }]
//!
//! [[scenario]]
//! name = "cluster-4"
//! [scenario.placement]
//! kind = "near-goal"
//! count = 4
//!
//! [[scenario]]
//! name = "drifting"
//! [scenario.placement]
//! kind = "near-path"
//! slots = [{ u = [0.3, 0.5], v = [-0.01, 0.01] }]
//! [scenario.motion]
//! speed = [0.002, 0.01]
//! bounds = [[-0.25, 0.35], [-0.2, 0.4]]
//! ```
//!
//! A scenario with `motion` has moving obstacles (the paper's future work): each keeps a constant
//! velocity, drawn per episode, and is reflected at the walls of the bounding box.

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, EnvError};

/// One obstacle slot of a near-path rule: the centre is `p0 + u (g - p0) + v n`, with `n` the unit
/// normal of the start-goal segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathSlot {
    /// Fraction along the start-goal segment, drawn uniformly from `[low, high]` within `[0, 1]`.
    pub u: [f64; 2],
    /// Offset across the segment in metres, drawn uniformly from `[low, high]`.
    pub v: [f64; 2],
}

/// How a scenario places its obstacles for each episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Placement {
    /// One obstacle per slot near the start-goal segment (`easy`, `medium`).
    NearPath {
        /// The slots, in observation order.
        slots: Vec<PathSlot>,
    },
    /// Obstacles around the goal at `g + rho (sin a, cos a)` (`hard`): the first within
    /// `first_within_deg` of the direction from the goal to the start, the rest at uniform angles.
    NearGoal {
        /// Number of obstacles (the paper: 3 or more).
        count: usize,
        /// Distance from the goal in metres, drawn uniformly from `[low, high]`.
        #[serde(default = "default_rho")]
        rho: [f64; 2],
        /// Half-width in degrees of the first obstacle's angle window.
        #[serde(default = "default_first_within_deg")]
        first_within_deg: f64,
        /// Least centre-to-centre distance, in obstacle radii.
        #[serde(default = "default_min_separation_radii")]
        min_separation_radii: f64,
    },
    /// The same centres in every episode (the `-fixed` variants); may be empty.
    Fixed {
        /// Obstacle centres `[x, y]` in metres.
        centres: Vec<[f64; 2]>,
    },
}

fn default_rho() -> [f64; 2] {
    [0.04, 0.06]
}
fn default_first_within_deg() -> f64 {
    30.0
}
fn default_min_separation_radii() -> f64 {
    2.0
}

/// Moving obstacles: each obstacle of an episode moves at a constant velocity, with a speed
/// drawn uniformly from `speed` and a uniform direction, and bounces off the walls of `bounds`
/// (the velocity component across a wall flips). Obstacles pass through each other.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Motion {
    /// Speed in m/s, drawn uniformly from `[low, high]`.
    pub speed: [f64; 2],
    /// The box obstacle centres stay in: `[[x_low, x_high], [y_low, y_high]]`, metres.
    pub bounds: [[f64; 2]; 2],
}

impl Motion {
    /// Whether `p` lies in the box, walls included.
    pub fn holds(&self, p: &[f64; 2]) -> bool {
        (0..2).all(|k| (self.bounds[k][0]..=self.bounds[k][1]).contains(&p[k]))
    }
}

/// A named obstacle scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name used on the command line and in configs (lowercase letters, digits, `-`, `_`).
    pub name: String,
    /// The placement rule.
    pub placement: Placement,
    /// Moving obstacles; absent: they stay where they were placed (every scenario of the paper).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<Motion>,
}

/// The authors' fixed obstacle points mirrored into this project's convention.
const FIXED_CENTRES: [[f64; 2]; 3] = [[0.16, 0.22], [0.22, 0.02], [0.16, 0.08]];

/// The motion of the built-in `-moving` scenarios: 2 to 10 mm/s (0.1 to 0.5 mm per control step),
/// inside a box that holds the robot's reach (x in [-0.16, 0.27],
/// y in [-0.11, 0.30]) with a collision distance to spare, and every obstacle's start
/// (`moving_bounds_hold_the_workspace` and the episode rules check both).
pub const BUILTIN_MOTION: Motion = Motion { speed: [0.002, 0.01], bounds: [[-0.25, 0.35], [-0.2, 0.4]] };

impl Scenario {
    /// Number of obstacles every episode of this scenario has.
    pub fn obstacle_count(&self) -> usize {
        match &self.placement {
            Placement::NearPath { slots } => slots.len(),
            Placement::NearGoal { count, .. } => *count,
            Placement::Fixed { centres } => centres.len(),
        }
    }

    /// The built-in scenarios: `easy`, `medium`, `hard`, their `-fixed` variants, and `free`.
    pub fn builtins() -> Vec<Scenario> {
        let slot = |u: [f64; 2], v: f64| PathSlot { u, v: [-v, v] };
        let fixed = |name: &str, n: usize| Scenario::still(name, Placement::Fixed { centres: FIXED_CENTRES[..n].to_vec() });
        let paper = [
            Scenario::still("easy", Placement::NearPath { slots: vec![slot([0.35, 0.65], 0.01)] }),
            Scenario::still("medium", Placement::NearPath { slots: vec![slot([0.25, 0.45], 0.015), slot([0.55, 0.75], 0.015)] }),
            Scenario::still(
                "hard",
                Placement::NearGoal {
                    count: 3,
                    rho: default_rho(),
                    first_within_deg: default_first_within_deg(),
                    min_separation_radii: default_min_separation_radii(),
                },
            ),
        ];
        let moving = paper.clone().map(|s| Scenario { name: format!("{}-moving", s.name), motion: Some(BUILTIN_MOTION), ..s });
        let mut all = paper.to_vec();
        all.extend([
            fixed("easy-fixed", 1),
            fixed("medium-fixed", 2),
            fixed("hard-fixed", 3),
            Scenario::still("free", Placement::Fixed { centres: vec![] }),
        ]);
        all.extend(moving);
        all
    }

    /// A scenario whose obstacles stay where they are placed.
    pub fn still(name: &str, placement: Placement) -> Self {
        Self { name: name.into(), placement, motion: None }
    }

    /// Checks names and ranges; `field` prefixes the error path (e.g. `scenario[2]`).
    pub fn validate(&self, field: &str) -> Result<(), ConfigError> {
        let ok_name =
            !self.name.is_empty() && self.name.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_');
        if !ok_name {
            return Err(ConfigError::invalid(
                format!("{field}.name"),
                format!("must be non-empty lowercase letters, digits, '-' or '_', got {:?}", self.name),
            ));
        }
        let p = format!("{field}.placement");
        match &self.placement {
            Placement::NearPath { slots } => {
                if slots.is_empty() {
                    return Err(ConfigError::invalid(format!("{p}.slots"), "needs at least one slot"));
                }
                for (i, s) in slots.iter().enumerate() {
                    range(&format!("{p}.slots[{i}].u"), s.u, Some((0.0, 1.0)))?;
                    range(&format!("{p}.slots[{i}].v"), s.v, None)?;
                }
            }
            Placement::NearGoal { count, rho, first_within_deg, min_separation_radii } => {
                if *count == 0 {
                    return Err(ConfigError::invalid(format!("{p}.count"), "must be at least 1, got 0"));
                }
                range(&format!("{p}.rho"), *rho, Some((f64::MIN_POSITIVE, f64::INFINITY)))?;
                if !(0.0..=180.0).contains(first_within_deg) {
                    return Err(ConfigError::invalid(
                        format!("{p}.first_within_deg"),
                        format!("must lie in [0, 180] degrees, got {first_within_deg}"),
                    ));
                }
                if !(min_separation_radii.is_finite() && *min_separation_radii >= 0.0) {
                    return Err(ConfigError::invalid(
                        format!("{p}.min_separation_radii"),
                        format!("must be a finite number of 0 or more, got {min_separation_radii}"),
                    ));
                }
            }
            Placement::Fixed { centres } => {
                for (i, c) in centres.iter().enumerate() {
                    if !(c[0].is_finite() && c[1].is_finite()) {
                        return Err(ConfigError::invalid(format!("{p}.centres[{i}]"), format!("must be finite, got {c:?}")));
                    }
                }
            }
        }
        if let Some(m) = &self.motion {
            range(&format!("{field}.motion.speed"), m.speed, Some((0.0, f64::INFINITY)))?;
            for (axis, b) in ["x", "y"].iter().zip(m.bounds) {
                let name = format!("{field}.motion.bounds ({axis})");
                range(&name, b, None)?;
                if b[0] >= b[1] {
                    return Err(ConfigError::invalid(name, format!("must be [low, high] with low < high, got {b:?}")));
                }
            }
        }
        Ok(())
    }
}

/// `[low, high]` with `low <= high`, both finite, optionally inside `bounds`.
fn range(field: &str, r: [f64; 2], bounds: Option<(f64, f64)>) -> Result<(), ConfigError> {
    if !(r[0].is_finite() && r[1].is_finite()) || r[0] > r[1] {
        return Err(ConfigError::invalid(field, format!("must be [low, high] with finite low <= high, got {r:?}")));
    }
    if let Some((lo, hi)) = bounds {
        if r[0] < lo || r[1] > hi {
            return Err(ConfigError::invalid(field, format!("must lie within [{lo}, {hi}], got {r:?}")));
        }
    }
    Ok(())
}

/// The scenarios a process knows: the built-ins plus any loaded from files. A loaded scenario
/// with a built-in's name replaces it.
#[derive(Debug, Clone)]
pub struct ScenarioRegistry {
    scenarios: Vec<Scenario>,
}

impl Default for ScenarioRegistry {
    fn default() -> Self {
        Self { scenarios: Scenario::builtins() }
    }
}

/// The name of a mix: its scenarios' names joined by `+` (one scenario: its name).
pub fn mix_name(scenarios: &[Scenario]) -> String {
    scenarios.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join("+")
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    #[serde(default)]
    scenario: Vec<Scenario>,
}

impl ScenarioRegistry {
    /// Adds the scenarios of a TOML document (`[[scenario]]` tables), validating each; nothing is
    /// added if any is invalid.
    pub fn load_toml_str(&mut self, text: &str) -> Result<usize, ConfigError> {
        let file: ScenarioFile = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        for (i, s) in file.scenario.iter().enumerate() {
            s.validate(&format!("scenario[{i}]"))?;
            if file.scenario[..i].iter().any(|o| o.name == s.name) {
                return Err(ConfigError::invalid(format!("scenario[{i}].name"), format!("{:?} is defined twice in this file", s.name)));
            }
        }
        let n = file.scenario.len();
        for s in file.scenario {
            self.scenarios.retain(|o| o.name != s.name);
            self.scenarios.push(s);
        }
        Ok(n)
    }

    /// The scenario of that name.
    pub fn get(&self, name: &str) -> Result<&Scenario, EnvError> {
        self.scenarios
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| EnvError::UnknownScenario { name: name.to_string(), known: self.names().join(", ") })
    }

    /// The scenarios `name` lists, joined by `+` (`easy+medium+hard`: training across all three);
    /// a plain name gives that one scenario.
    pub fn get_mix(&self, name: &str) -> Result<Vec<Scenario>, EnvError> {
        if let Ok(s) = self.get(name) {
            return Ok(vec![s.clone()]);
        }
        name.split('+').map(|part| self.get(part.trim()).cloned()).collect()
    }

    /// All names, in registration order.
    pub fn names(&self) -> Vec<&str> {
        self.scenarios.iter().map(|s| s.name.as_str()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mix_is_its_scenarios_in_order_and_every_part_must_exist() {
        let reg = ScenarioRegistry::default();
        let names = |v: Vec<Scenario>| v.into_iter().map(|s| s.name).collect::<Vec<_>>();
        assert_eq!(names(reg.get_mix("hard").unwrap()), ["hard"]);
        assert_eq!(names(reg.get_mix("hard+easy+medium").unwrap()), ["hard", "easy", "medium"]);
        let err = reg.get_mix("easy+hardest").unwrap_err().to_string();
        assert!(err.contains("unknown scenario `hardest`"), "{err}");
    }

    #[test]
    fn builtins_are_valid_and_have_the_spec_counts() {
        let reg = ScenarioRegistry::default();
        for (name, n) in [("easy", 1), ("medium", 2), ("hard", 3), ("easy-fixed", 1), ("medium-fixed", 2), ("hard-fixed", 3), ("free", 0)] {
            let s = reg.get(name).unwrap();
            s.validate(name).unwrap();
            assert_eq!(s.obstacle_count(), n, "{name}");
            assert_eq!(s.motion, None, "{name}: the paper's obstacles stay put");
            let moving = reg.get(&format!("{name}-moving"));
            if n > 0 && !name.ends_with("-fixed") {
                let m = moving.unwrap();
                m.validate(name).unwrap();
                assert_eq!((&m.placement, m.motion.as_ref()), (&s.placement, Some(&BUILTIN_MOTION)), "{name}-moving is {name} in motion");
            } else {
                assert!(moving.is_err(), "{name}-moving");
            }
        }
    }

    #[test]
    fn bad_motion_names_the_field() {
        let text = |motion: &str| {
            format!("[[scenario]]\nname = \"m\"\n[scenario.placement]\nkind = \"fixed\"\ncentres = []\n[scenario.motion]\n{motion}\n")
        };
        let mut reg = ScenarioRegistry::default();
        reg.load_toml_str(&text("speed = [0.0, 0.01]\nbounds = [[-0.1, 0.3], [-0.1, 0.3]]")).unwrap();
        for (motion, field) in [
            ("speed = [-0.01, 0.01]\nbounds = [[-0.1, 0.3], [-0.1, 0.3]]", "scenario[0].motion.speed"),
            ("speed = [0.02, 0.01]\nbounds = [[-0.1, 0.3], [-0.1, 0.3]]", "scenario[0].motion.speed"),
            ("speed = [0.0, 0.01]\nbounds = [[-0.1, 0.3], [0.3, 0.3]]", "scenario[0].motion.bounds (y)"),
            ("speed = [0.0, 0.01]\nbounds = [[0.5, 0.3], [-0.1, 0.3]]", "scenario[0].motion.bounds (x)"),
        ] {
            let err = reg.load_toml_str(&text(motion)).unwrap_err().to_string();
            assert!(err.contains(field), "{motion}: {err}");
        }
        let err = reg.load_toml_str(&text("speed = [0.0, 0.01]\nbound = [[-0.1, 0.3], [-0.1, 0.3]]")).unwrap_err().to_string();
        assert!(err.contains("bound"), "{err}");
    }

    #[test]
    fn an_unknown_scenario_lists_the_known_ones() {
        let err = ScenarioRegistry::default().get("impossible").unwrap_err().to_string();
        assert!(err.contains("impossible") && err.contains("easy") && err.contains("hard-fixed"), "{err}");
    }

    #[test]
    fn a_scenario_file_adds_scenarios() {
        let mut reg = ScenarioRegistry::default();
        let n = reg
            .load_toml_str(
                r#"
[[scenario]]
name = "narrow"
[scenario.placement]
kind = "near-path"
slots = [{ u = [0.3, 0.5], v = [-0.01, 0.01] }]

[[scenario]]
name = "cluster-4"
[scenario.placement]
kind = "near-goal"
count = 4
"#,
            )
            .unwrap();
        assert_eq!(n, 2);
        assert_eq!(reg.get("cluster-4").unwrap().obstacle_count(), 4);
        assert_eq!(reg.get("narrow").unwrap().obstacle_count(), 1);
    }

    #[test]
    fn a_reversed_range_names_the_slot_field() {
        let err = ScenarioRegistry::default()
            .load_toml_str("[[scenario]]\nname = \"x\"\n[scenario.placement]\nkind = \"near-path\"\nslots = [{ u = [0.2, 0.4], v = [0.0, 0.0] }, { u = [0.7, 0.3], v = [0.0, 0.0] }]\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("scenario[0].placement.slots[1].u"), "{err}");
    }

    #[test]
    fn an_unknown_key_or_kind_is_a_parse_error_naming_it() {
        let mut reg = ScenarioRegistry::default();
        let err = reg
            .load_toml_str("[[scenario]]\nname = \"x\"\n[scenario.placement]\nkind = \"near-goal\"\ncount = 3\nrh = [0.1, 0.2]\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("rh"), "{err}");
        let err = reg.load_toml_str("[[scenario]]\nname = \"x\"\n[scenario.placement]\nkind = \"spiral\"\n").unwrap_err().to_string();
        assert!(err.contains("spiral"), "{err}");
        let err = reg
            .load_toml_str("[[scenario]]\nname = \"Bad Name\"\n[scenario.placement]\nkind = \"fixed\"\ncentres = []\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("scenario[0].name"), "{err}");
        assert_eq!(reg.names().len(), 10, "nothing was added by the failed loads");
    }
}
