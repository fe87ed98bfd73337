//! Named f32 tensors with string metadata as safetensors bytes: the format of exported actors and
//! of checkpoints. Loading validates everything and never panics on a bad file.
//!
//! An exported actor (`format = continuum-rl.actor.v1`) holds `actor.l{i}.weight` `(out, in)` and
//! `actor.l{i}.bias` `(out,)`, f32 little-endian, and these metadata keys (JSON strings):
//! `spec` (the `MlpSpec`), `observation` (the `ObservationLayout`; its `order` says whether the
//! obstacle slots are in the scenario's order or nearest first), `observation_fields` (component
//! names), `env` (the full `EnvConfig` it was trained on), `scenario`, `version`. The last
//! layer is 3 wide (the action) or `4K` wide (a multiple-choice actor with `K` heads:
//! `crate::action_heads`). From Python:
//! `safetensors.numpy.load_file(path)` and `safe_open(path, "np").metadata()`.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::config::EnvConfig;
use crate::network::{MlpSpec, MlpWeights};
use crate::observation::ObservationLayout;

/// Format tag of an exported actor.
pub const ACTOR_FORMAT: &str = "continuum-rl.actor.v1";

/// A named tensor: `(name, shape, values)`.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Serialises tensors and metadata to safetensors bytes.
pub fn to_safetensors(tensors: &[NamedTensor], metadata: HashMap<String, String>) -> Result<Vec<u8>, String> {
    let bytes: Vec<Vec<u8>> = tensors.iter().map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect()).collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            TensorView::new(Dtype::F32, shape.clone(), b).map(|v| (name.clone(), v)).map_err(|e| format!("tensor `{name}`: {e}"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::tensor::serialize(views, Some(metadata)).map_err(|e| e.to_string())
}

/// Parses safetensors bytes into f32 tensors (in file order) and metadata.
pub fn from_safetensors(bytes: &[u8]) -> Result<(Vec<NamedTensor>, HashMap<String, String>), String> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| format!("not a valid safetensors file: {e}"))?;
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| format!("not a valid safetensors file: {e}"))?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(format!("tensor `{name}` is {:?}, expected F32", view.dtype()));
        }
        let values: Vec<f32> = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        out.push((name, view.shape().to_vec(), values));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok((out, meta.metadata().clone().unwrap_or_default()))
}

/// A trained actor with what is needed to run it.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportedActor {
    /// The weights.
    pub weights: MlpWeights,
    /// The environment configuration it was trained with (observation preset, reward, robot).
    pub env: EnvConfig,
    /// Scenario it was trained on.
    pub scenario: String,
    /// Policy version (updates when exported).
    pub version: u64,
}

impl ExportedActor {
    /// The safetensors bytes of this actor.
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        let obstacles = self.obstacles()?;
        let layout = ObservationLayout::new(&self.env, obstacles);
        let mut meta = HashMap::new();
        meta.insert("format".into(), ACTOR_FORMAT.into());
        meta.insert("spec".into(), json(&self.weights.spec));
        meta.insert("observation".into(), json(&layout));
        meta.insert("observation_fields".into(), json(&layout.field_names()));
        meta.insert("env".into(), json(&self.env));
        meta.insert("scenario".into(), self.scenario.clone());
        meta.insert("version".into(), self.version.to_string());
        let tensors: Vec<NamedTensor> = self.weights.tensors.iter().map(|(n, s, v)| (format!("actor.{n}"), s.clone(), v.clone())).collect();
        to_safetensors(&tensors, meta)
    }

    /// Parses and validates an exported actor.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        let (tensors, meta) = from_safetensors(bytes)?;
        let get = |k: &str| meta.get(k).ok_or_else(|| format!("metadata key `{k}` is missing; is this a continuum-rl actor file?"));
        if get("format")? != ACTOR_FORMAT {
            return Err(format!("format is {:?}, expected {ACTOR_FORMAT:?}", get("format")?));
        }
        let spec: MlpSpec = serde_json::from_str(get("spec")?).map_err(|e| format!("metadata `spec`: {e}"))?;
        crate::action_heads::heads_for_width(spec.out_dim).map_err(|e| format!("metadata `spec`: {e}"))?;
        let env: EnvConfig = serde_json::from_str(get("env")?).map_err(|e| format!("metadata `env`: {e}"))?;
        env.validate().map_err(|e| format!("metadata `env`: {e}"))?;
        let version: u64 = get("version")?.parse().map_err(|e| format!("metadata `version`: {e}"))?;
        let by_name: HashMap<&str, &NamedTensor> = tensors.iter().map(|t| (t.0.as_str(), t)).collect();
        let mut ordered = Vec::new();
        for (i, (inp, out)) in spec.layer_dims().into_iter().enumerate() {
            for (suffix, shape) in [("weight", vec![out, inp]), ("bias", vec![out])] {
                let name = format!("actor.l{i}.{suffix}");
                let t = by_name.get(name.as_str()).ok_or_else(|| format!("tensor `{name}` is missing"))?;
                if t.1 != shape {
                    return Err(format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.1));
                }
                if let Some(bad) = t.2.iter().find(|v| !v.is_finite()) {
                    return Err(format!("tensor `{name}` holds {bad}, expected finite values"));
                }
                ordered.push((format!("l{i}.{suffix}"), shape, t.2.clone()));
            }
        }
        let actor = Self { weights: MlpWeights { spec, tensors: ordered }, env, scenario: get("scenario")?.clone(), version };
        actor.obstacles()?;
        Ok(actor)
    }

    /// Whether this actor can act in `scenario`: its input is laid out for the scenario's
    /// obstacle count, or has at least that many fixed slots. The error says both counts.
    pub fn check_fits(&self, scenario: &crate::Scenario) -> Result<(), String> {
        let slots = self.env.obstacle_slots;
        if slots > 0 {
            if scenario.obstacle_count() > slots {
                return Err(format!(
                    "policy has {slots} obstacle slots but scenario `{}` has {}",
                    scenario.name,
                    scenario.obstacle_count()
                ));
            }
            return Ok(());
        }
        let needed = self.obstacles()?;
        if scenario.obstacle_count() != needed {
            return Err(format!("policy expects {needed} obstacles but scenario `{}` has {}", scenario.name, scenario.obstacle_count()));
        }
        Ok(())
    }

    /// The weights for a run whose observation is `env`'s layout, which may add fields to this
    /// actor's (velocities, say): each added field gets a zero column in the first layer, so the
    /// widened actor acts exactly as this one whatever the new fields hold, and training starts
    /// from it. A field of this actor's that `env`'s layout lacks is refused, naming it.
    pub fn widened_to(&self, env: &EnvConfig) -> Result<MlpWeights, String> {
        let obstacles = self.obstacles()?;
        let (own, wanted) =
            (ObservationLayout::new(&self.env, obstacles).field_names(), ObservationLayout::new(env, obstacles).field_names());
        if own == wanted {
            return Ok(self.weights.clone());
        }
        let column = |name: &String| own.iter().position(|f| f == name);
        if let Some(lost) = own.iter().find(|f| !wanted.contains(f)) {
            return Err(format!("the run's observation has no `{lost}`, which this actor reads (its fields can only be added to)"));
        }
        let mut weights = self.weights.clone();
        weights.spec.in_dim = wanted.len();
        let (_, shape, values) = weights.tensors.iter_mut().find(|(n, _, _)| n == "l0.weight").ok_or("no first layer `l0.weight`")?;
        let old_in = shape[1];
        *values = values.chunks_exact(old_in).flat_map(|row| wanted.iter().map(move |name| column(name).map_or(0.0, |j| row[j]))).collect();
        shape[1] = wanted.len();
        Ok(weights)
    }

    /// Obstacle count (or fixed slot count) implied by the network input size and the
    /// observation preset.
    pub fn obstacles(&self) -> Result<usize, String> {
        let in_dim = self.weights.spec.in_dim;
        let slots = self.env.obstacle_slots;
        let candidates = if slots > 0 { slots..=slots } else { 0..=crate::config::MAX_OBSTACLE_SLOTS };
        candidates
            .into_iter()
            .find(|&n| ObservationLayout::new(&self.env, n).dim() == in_dim)
            .ok_or_else(|| format!("actor input size {in_dim} matches no {:?} observation layout", self.env.observation))
    }
}

/// JSON of a metadata value; these plain config types always serialise.
fn json<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::{Architecture, Mlp, OutputActivation};
    use candle_core::Device;

    fn actor() -> ExportedActor {
        let env = EnvConfig { observation: crate::config::ObservationPreset::Rich, ..EnvConfig::default() };
        let (hidden, activation) = Architecture::A1.spec();
        let spec =
            MlpSpec { in_dim: ObservationLayout::new(&env, 2).dim(), hidden, out_dim: 3, activation, output: OutputActivation::Tanh };
        let net = Mlp::new(spec, 3e-3, 4, &Device::Cpu).unwrap();
        ExportedActor { weights: net.to_weights().unwrap(), env, scenario: "medium".into(), version: 77 }
    }

    #[test]
    fn an_exported_actor_round_trips_with_its_metadata() {
        let a = actor();
        let bytes = a.to_bytes().unwrap();
        let b = ExportedActor::from_bytes(&bytes).unwrap();
        assert_eq!(a, b);
        let (_, meta) = from_safetensors(&bytes).unwrap();
        let fields: Vec<String> = serde_json::from_str(&meta["observation_fields"]).unwrap();
        assert_eq!(fields.len(), 13);
        assert_eq!(fields[2], "(x_goal-x)/L");
        let layout: serde_json::Value = serde_json::from_str(&meta["observation"]).unwrap();
        assert_eq!(layout["length_scale"].as_f64().unwrap(), 0.30000000000000004);
        assert_eq!(b.obstacles().unwrap(), 2);
    }

    #[test]
    fn an_actor_with_fixed_slots_fits_every_scenario_with_no_more_obstacles() {
        let reg = crate::ScenarioRegistry::default();
        let plain = actor();
        assert!(plain.check_fits(reg.get("medium").unwrap()).is_ok());
        assert_eq!(plain.check_fits(reg.get("hard").unwrap()).unwrap_err(), "policy expects 2 obstacles but scenario `hard` has 3");
        let env = EnvConfig { obstacle_slots: 2, ..plain.env.clone() };
        let spec = MlpSpec { in_dim: ObservationLayout::new(&env, 2).dim(), ..plain.weights.spec.clone() };
        let net = Mlp::new(spec, 3e-3, 4, &Device::Cpu).unwrap();
        let slotted = ExportedActor { weights: net.to_weights().unwrap(), env, scenario: "easy+medium".into(), version: 1 };
        let back = ExportedActor::from_bytes(&slotted.to_bytes().unwrap()).unwrap();
        assert_eq!(back.obstacles().unwrap(), 2);
        for name in ["free", "easy", "medium"] {
            back.check_fits(reg.get(name).unwrap()).unwrap();
        }
        assert_eq!(back.check_fits(reg.get("hard").unwrap()).unwrap_err(), "policy has 2 obstacle slots but scenario `hard` has 3");
    }

    /// Widened by the velocity fields, an actor acts as it did whatever velocities it is shown;
    /// narrowing is refused, naming the field the run would drop.
    #[test]
    fn an_actor_widened_by_velocity_fields_acts_as_before() {
        let env = EnvConfig { observation: crate::config::ObservationPreset::Kinematic, ..EnvConfig::default() };
        let (hidden, activation) = Architecture::A1.spec();
        let spec =
            MlpSpec { in_dim: ObservationLayout::new(&env, 2).dim(), hidden, out_dim: 3, activation, output: OutputActivation::Tanh };
        let net = Mlp::new(spec, 0.3, 5, &Device::Cpu).unwrap();
        let still = ExportedActor { weights: net.to_weights().unwrap(), env: env.clone(), scenario: "medium".into(), version: 1 };
        assert_eq!(still.widened_to(&env).unwrap(), still.weights, "the same layout is unchanged");
        let seeing = EnvConfig { observe_velocities: true, ..env.clone() };
        let widened = Mlp::from_weights(&still.widened_to(&seeing).unwrap()).unwrap();
        let (old_dim, new_dim) = (still.weights.spec.in_dim, ObservationLayout::new(&seeing, 2).dim());
        assert_eq!(widened.spec().in_dim, new_dim);
        let x: Vec<f32> = (0..new_dim).map(|i| ((i * 37 % 11) as f32 - 5.0) / 4.0).collect();
        let act = |n: &Mlp, x: &[f32]| {
            n.forward(&candle_core::Tensor::from_slice(x, (1, x.len()), &Device::Cpu).unwrap()).unwrap().to_vec2::<f32>().unwrap()
        };
        let before = act(&net, &x[..old_dim]);
        assert!(before[0].iter().any(|a| a.abs() > 1e-3), "the test needs an actor that acts: {before:?}");
        assert_eq!(act(&widened, &x), before, "the velocity fields (the last {}) change nothing", new_dim - old_dim);
        let back = ExportedActor { weights: still.widened_to(&seeing).unwrap(), env: seeing, scenario: "medium".into(), version: 1 };
        let err = back.widened_to(&env).unwrap_err();
        assert!(err.contains("`vx_obs1/V`"), "{err}");
    }

    /// A multiple-choice actor (4K outputs) round trips and acts with one of its candidates; a
    /// last layer of any other width than 3 or 4K is refused on load, before anything runs it.
    #[test]
    fn a_multiple_choice_actor_loads_and_other_output_widths_are_refused() {
        let one = actor();
        for (width, ok) in [(8, true), (16, true), (5, false), (6, false), (4, false)] {
            let spec = MlpSpec { out_dim: width, ..one.weights.spec.clone() };
            let net = Mlp::new(spec, 0.5, 4, &Device::Cpu).unwrap();
            let a = ExportedActor { weights: net.to_weights().unwrap(), ..one.clone() };
            match ExportedActor::from_bytes(&a.to_bytes().unwrap()) {
                Ok(back) => {
                    assert!(ok, "width {width} loaded");
                    let actor = crate::inference::MlpInference::from_weights(&back.weights).unwrap();
                    let x = vec![0.3; back.weights.spec.in_dim];
                    let (out, action) = (actor.forward(&x, 1).unwrap(), actor.act(&x, 1).unwrap());
                    let k = crate::action_heads::chosen_head(&out, width / 4);
                    assert_eq!(action, out[3 * k..3 * k + 3].to_vec(), "width {width}");
                }
                Err(e) => assert!(!ok && e.contains(&format!("got {width}")), "width {width}: {e}"),
            }
        }
    }

    #[test]
    fn garbage_truncated_or_wrong_files_are_refused_with_a_reason() {
        assert!(ExportedActor::from_bytes(b"not a file").unwrap_err().contains("not a valid safetensors"));
        let bytes = actor().to_bytes().unwrap();
        assert!(ExportedActor::from_bytes(&bytes[..bytes.len() - 10]).is_err());
        let (mut tensors, meta) = from_safetensors(&bytes).unwrap();
        tensors[0].2[0] = f32::NAN;
        let err = ExportedActor::from_bytes(&to_safetensors(&tensors, meta.clone()).unwrap()).unwrap_err();
        assert!(err.contains("finite"), "{err}");
        let mut m2 = meta.clone();
        m2.remove("env");
        assert!(ExportedActor::from_bytes(&to_safetensors(&tensors, m2).unwrap()).unwrap_err().contains("`env`"));
        tensors.remove(0);
        assert!(ExportedActor::from_bytes(&to_safetensors(&tensors, meta).unwrap()).unwrap_err().contains("missing"));
    }
}
