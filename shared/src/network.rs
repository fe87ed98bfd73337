//! The multilayer perceptrons of the paper (section 3.3, Table 2), on candle: the actor that
//! workers run and the learner trains, and the critic.
//!
//! Shapes: input `(batch, in_dim)`, output `(batch, out_dim)`. Parameters are candle `Var`s in a
//! fixed order with the names `l{i}.weight` `(out, in)` and `l{i}.bias` `(out,)`, i = 0 for the
//! first layer; these names (with an `actor.` / `critic.` prefix) are the safetensors export
//! contract, and the `(out, in)` layout matches `torch.nn.Linear`.
//!
//! Initialisation is seeded (candle's own initialisers draw from the thread RNG, which would break
//! bit-for-bit reproduction): hidden layers `U(-1/sqrt(in), 1/sqrt(in))` for weights and biases
//! (PyTorch's `Linear` default), the output layer `U(-final_init, final_init)` (3e-3 in the DDPG
//! paper of Lillicrap et al.).

use candle_core::{DType, Device, Result, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Hidden-layer activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// `max(0, x)` (A1, A2: the paper's choice).
    Relu,
    /// `max(0.01 x, x)` (A3).
    LeakyRelu,
    /// `tanh(x)` (A4).
    Tanh,
}

impl Activation {
    fn apply(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Relu => x.relu(),
            Activation::LeakyRelu => {
                let neg = (x.minimum(0.0)? * 0.01)?;
                x.relu()? + neg
            }
            Activation::Tanh => x.tanh(),
        }
    }
}

/// The paper's Table 2 architectures, selectable by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Architecture {
    /// `[256, 128]` ReLU ("unstable convergence").
    A1,
    /// `[400, 300, 200]` ReLU ("best performance", the paper's final choice).
    A2,
    /// `[512, 512]` Leaky ReLU ("slower training").
    A3,
    /// `[128, 128, 128]` Tanh ("poor learning").
    A4,
}

impl Architecture {
    /// Hidden sizes and activation of this architecture.
    pub fn spec(self) -> (Vec<usize>, Activation) {
        match self {
            Architecture::A1 => (vec![256, 128], Activation::Relu),
            Architecture::A2 => (vec![400, 300, 200], Activation::Relu),
            Architecture::A3 => (vec![512, 512], Activation::LeakyRelu),
            Architecture::A4 => (vec![128, 128, 128], Activation::Tanh),
        }
    }
}

/// What sits on the output layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutputActivation {
    /// Bounded actions in `[-1, 1]` (the actor).
    Tanh,
    /// Unbounded values (the critic).
    Linear,
}

/// Shape of an MLP: everything needed to rebuild it from its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpSpec {
    /// Input size.
    pub in_dim: usize,
    /// Hidden layer sizes.
    pub hidden: Vec<usize>,
    /// Output size.
    pub out_dim: usize,
    /// Hidden activation.
    pub activation: Activation,
    /// Output activation.
    pub output: OutputActivation,
}

impl MlpSpec {
    /// `(in, out)` of each layer in order.
    pub fn layer_dims(&self) -> Vec<(usize, usize)> {
        let mut dims = Vec::with_capacity(self.hidden.len() + 1);
        let mut prev = self.in_dim;
        for &h in self.hidden.iter().chain(std::iter::once(&self.out_dim)) {
            dims.push((prev, h));
            prev = h;
        }
        dims
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.layer_dims().iter().map(|(i, o)| i * o + o).sum()
    }
}

/// One dense layer's parameters.
#[derive(Debug, Clone)]
pub struct Dense {
    /// `(out, in)`.
    pub weight: Var,
    /// `(out,)`.
    pub bias: Var,
}

/// A multilayer perceptron with seeded initialisation.
#[derive(Debug, Clone)]
pub struct Mlp {
    spec: MlpSpec,
    layers: Vec<Dense>,
}

impl Mlp {
    /// A freshly initialised network; `final_init` bounds the output layer's uniform init.
    pub fn new(spec: MlpSpec, final_init: f64, seed: u64, device: &Device) -> Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dims = spec.layer_dims();
        let last = dims.len() - 1;
        let mut layers = Vec::with_capacity(dims.len());
        for (i, &(inp, out)) in dims.iter().enumerate() {
            let bound = if i == last { final_init } else { 1.0 / (inp as f64).sqrt() };
            let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-bound..=bound) as f32).collect() };
            let w = Tensor::from_vec(draw(out * inp), (out, inp), device)?;
            let b = Tensor::from_vec(draw(out), out, device)?;
            layers.push(Dense { weight: Var::from_tensor(&w)?, bias: Var::from_tensor(&b)? });
        }
        Ok(Self { spec, layers })
    }

    /// Rebuilds a network from named tensors (`l{i}.weight`, `l{i}.bias`, after `prefix`),
    /// checking every shape against `spec`.
    pub fn from_tensors(spec: MlpSpec, prefix: &str, get: impl Fn(&str) -> Option<Tensor>) -> std::result::Result<Self, String> {
        let mut layers = Vec::new();
        for (i, (inp, out)) in spec.layer_dims().into_iter().enumerate() {
            let fetch = |name: String, shape: &[usize]| -> std::result::Result<Var, String> {
                let t = get(&name).ok_or_else(|| format!("tensor `{name}` is missing"))?;
                if t.dims() != shape {
                    return Err(format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.dims()));
                }
                let t = t.to_dtype(DType::F32).map_err(|e| e.to_string())?;
                Var::from_tensor(&t).map_err(|e| e.to_string())
            };
            layers.push(Dense {
                weight: fetch(format!("{prefix}l{i}.weight"), &[out, inp])?,
                bias: fetch(format!("{prefix}l{i}.bias"), &[out])?,
            });
        }
        Ok(Self { spec, layers })
    }

    /// The network's shape.
    pub fn spec(&self) -> &MlpSpec {
        &self.spec
    }

    /// The layers, first to last.
    pub fn layers(&self) -> &[Dense] {
        &self.layers
    }

    /// Every parameter in a fixed order (weight then bias, layer by layer) with its name.
    pub fn named_vars(&self) -> Vec<(String, &Var)> {
        self.layers.iter().enumerate().flat_map(|(i, l)| [(format!("l{i}.weight"), &l.weight), (format!("l{i}.bias"), &l.bias)]).collect()
    }

    /// Every parameter in the order of [`Self::named_vars`].
    pub fn vars(&self) -> Vec<Var> {
        self.layers.iter().flat_map(|l| [l.weight.clone(), l.bias.clone()]).collect()
    }

    /// `(batch, in_dim) -> (batch, out_dim)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.forward_pre_output(x)?;
        match self.spec.output {
            OutputActivation::Tanh => h.tanh(),
            OutputActivation::Linear => Ok(h),
        }
    }

    /// The last layer's output before the output activation (SAC samples around it before
    /// squashing).
    pub fn forward_pre_output(&self, x: &Tensor) -> Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = h.matmul(&l.weight.as_tensor().t()?)?.broadcast_add(l.bias.as_tensor())?;
            if i < last {
                h = self.spec.activation.apply(&h)?;
            }
        }
        Ok(h)
    }

    /// A deep copy with its own parameters (for target networks).
    pub fn deep_clone(&self) -> Result<Self> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(Dense { weight: Var::from_tensor(&l.weight.as_tensor().copy()?)?, bias: Var::from_tensor(&l.bias.as_tensor().copy()?)? })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { spec: self.spec.clone(), layers })
    }

    /// Copies `other`'s parameter values into this network (same spec).
    pub fn copy_from(&self, other: &Mlp) -> Result<()> {
        for (a, b) in self.vars().iter().zip(other.vars()) {
            a.set(&b.as_tensor().copy()?)?;
        }
        Ok(())
    }
}

/// Runs an actor on a flat `(n, in_dim)` buffer of observations and returns `(n, out_dim)`
/// actions, flat.
pub fn act_batch(actor: &Mlp, obs: &[f32], n: usize) -> Result<Vec<f32>> {
    let x = Tensor::from_slice(obs, (n, actor.spec().in_dim), &Device::Cpu)?;
    actor.forward(&x)?.flatten_all()?.to_vec1::<f32>()
}

/// A network's parameters as plain data: what crosses threads and the wire, and what a
/// safetensors export holds. `tensors` follows [`Mlp::named_vars`] order.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpWeights {
    /// The shape.
    pub spec: MlpSpec,
    /// `(name, shape, values)` per parameter.
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
}

impl Mlp {
    /// A copy of the parameters as plain data.
    pub fn to_weights(&self) -> Result<MlpWeights> {
        let tensors = self
            .named_vars()
            .into_iter()
            .map(|(n, v)| Ok((n, v.dims().to_vec(), v.as_tensor().flatten_all()?.to_vec1::<f32>()?)))
            .collect::<Result<Vec<_>>>()?;
        Ok(MlpWeights { spec: self.spec.clone(), tensors })
    }

    /// A network from plain weights, checking names and shapes.
    pub fn from_weights(w: &MlpWeights) -> std::result::Result<Self, String> {
        Self::from_tensors(w.spec.clone(), "", |name| {
            let (_, shape, values) = w.tensors.iter().find(|(n, _, _)| n == name)?;
            if values.len() != shape.iter().product::<usize>() {
                return None;
            }
            Tensor::from_slice(values, shape.as_slice(), &Device::Cpu).ok()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(output: OutputActivation) -> MlpSpec {
        let (hidden, activation) = Architecture::A2.spec();
        MlpSpec { in_dim: 10, hidden, out_dim: 3, activation, output }
    }

    #[test]
    fn the_paper_networks_have_the_expected_size() {
        let s = spec(OutputActivation::Tanh);
        assert_eq!(s.parameter_count(), 10 * 400 + 400 + 400 * 300 + 300 + 300 * 200 + 200 + 200 * 3 + 3);
    }

    #[test]
    fn the_same_seed_gives_the_same_weights_and_actions_stay_bounded() {
        let a = Mlp::new(spec(OutputActivation::Tanh), 3e-3, 1, &Device::Cpu).unwrap();
        let b = Mlp::new(spec(OutputActivation::Tanh), 3e-3, 1, &Device::Cpu).unwrap();
        let obs: Vec<f32> = (0..40).map(|i| (i as f32 * 0.37).sin() * 50.0).collect();
        let (ya, yb) = (act_batch(&a, &obs, 4).unwrap(), act_batch(&b, &obs, 4).unwrap());
        assert_eq!(ya, yb);
        assert!(ya.iter().all(|v| (-1.0..=1.0).contains(v)));
    }

    #[test]
    fn rebuilding_from_tensors_checks_names_and_shapes() {
        let a = Mlp::new(spec(OutputActivation::Linear), 3e-3, 2, &Device::Cpu).unwrap();
        let named: Vec<(String, Tensor)> =
            a.named_vars().into_iter().map(|(n, v)| (format!("critic.{n}"), v.as_tensor().clone())).collect();
        let get = |n: &str| named.iter().find(|(k, _)| k == n).map(|(_, t)| t.clone());
        let b = Mlp::from_tensors(spec(OutputActivation::Linear), "critic.", get).unwrap();
        let x = Tensor::ones((2, 10), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(a.forward(&x).unwrap().to_vec2::<f32>().unwrap(), b.forward(&x).unwrap().to_vec2::<f32>().unwrap());
        let mut wrong = spec(OutputActivation::Linear);
        wrong.in_dim = 11;
        let err = Mlp::from_tensors(wrong, "critic.", get).unwrap_err();
        assert!(err.contains("critic.l0.weight") && err.contains("[400, 11]"), "{err}");
        let err = Mlp::from_tensors(spec(OutputActivation::Linear), "actor.", get).unwrap_err();
        assert!(err.contains("missing"), "{err}");
    }
}
