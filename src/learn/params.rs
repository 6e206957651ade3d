//! Parameters: seeded initialisation, the optimizer, and (de)serialisation.
//!
//! candle's CPU RNG cannot be seeded, so weights are drawn from our own seeded `StdRng` through
//! a [`SimpleBackend`]: models are built with `new(cfg, vb)` as usual, and the same seed gives
//! bit-identical weights.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::{backprop::GradStore, DType, Device, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use rand::{Rng, SeedableRng};

/// Every trainable variable of a model, in creation order, by name.
#[derive(Clone, Default)]
pub struct Params {
    inner: Arc<Mutex<ParamsInner>>,
}

#[derive(Default)]
struct ParamsInner {
    rng: Option<rand::rngs::StdRng>,
    vars: Vec<(String, Var)>,
}

impl Params {
    /// A parameter store whose variables are drawn from `seed`, and a builder that fills it.
    pub fn seeded(seed: u64) -> (Params, VarBuilder<'static>) {
        let params = Params {
            inner: Arc::new(Mutex::new(ParamsInner {
                rng: Some(rand::rngs::StdRng::seed_from_u64(seed)),
                vars: Vec::new(),
            })),
        };
        let vb = VarBuilder::from_backend(Box::new(params.clone()), DType::F32, Device::Cpu);
        (params, vb)
    }

    pub fn vars(&self) -> Vec<(String, Var)> {
        self.inner.lock().expect("params lock").vars.clone()
    }

    /// Current values by name.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.vars()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect()
    }

    /// Overwrites every variable with the tensor of the same name.
    pub fn load(&self, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        for (name, var) in self.vars() {
            let t = tensors
                .get(&name)
                .ok_or_else(|| anyhow::anyhow!("the weights lack tensor {name:?}"))?;
            var.set(t)?;
        }
        Ok(())
    }

    /// Number of scalar parameters.
    pub fn count(&self) -> usize {
        self.vars().iter().map(|(_, v)| v.elem_count()).sum()
    }
}

fn draw(rng: &mut impl Rng, shape: &Shape, init: Init) -> Vec<f32> {
    let n = shape.elem_count();
    match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => (0..n)
            .map(|_| rng.random_range(lo as f32..up as f32))
            .collect(),
        Init::Randn { mean, stdev } => (0..n)
            .map(|_| {
                // Box–Muller.
                let u1: f64 = rng.random_range(f64::EPSILON..1.0);
                let u2: f64 = rng.random();
                (mean + stdev * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
            })
            .collect(),
        Init::Kaiming { .. } => {
            // PyTorch's default for linear layers: U(±1/√fan_in).
            let fan_in = shape.dims().get(1).copied().unwrap_or(1).max(1);
            let k = 1.0 / (fan_in as f32).sqrt();
            (0..n).map(|_| rng.random_range(-k..k)).collect()
        }
    }
}

impl SimpleBackend for Params {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut inner = self.inner.lock().expect("params lock");
        if let Some((_, v)) = inner.vars.iter().find(|(n, _)| n == name) {
            if v.shape() != &s {
                candle_core::bail!("parameter {name}: shape {:?}, asked {s:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let Some(rng) = inner.rng.as_mut() else {
            candle_core::bail!("parameter {name} does not exist");
        };
        let data = draw(rng, &s, h);
        let var = Var::from_tensor(&Tensor::from_vec(data, s, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        inner.vars.push((name.to_string(), var));
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        let inner = self.inner.lock().expect("params lock");
        match inner.vars.iter().find(|(n, _)| n == name) {
            Some((_, v)) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("parameter {name} does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        let inner = self.inner.lock().expect("params lock");
        inner.vars.iter().any(|(n, _)| n == name)
    }
}

/// Adam with *coupled* L2 weight decay (`g += λθ`, as PyTorch's `Adam(weight_decay=λ)`), no
/// gradient clipping. Moments are plain vectors so checkpoints can store them.
pub struct Adam {
    pub lr: f64,
    pub weight_decay: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Updates taken so far.
    pub t: u64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    vars: Vec<(String, Var)>,
}

impl Adam {
    pub fn new(params: &Params, lr: f64, weight_decay: f64) -> Adam {
        let vars = params.vars();
        Adam {
            lr,
            weight_decay,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: vars
                .iter()
                .map(|(_, v)| vec![0.0; v.elem_count()])
                .collect(),
            v: vars
                .iter()
                .map(|(_, v)| vec![0.0; v.elem_count()])
                .collect(),
            vars,
        }
    }

    /// One update from summed gradients (`grads[i]` for variable `i`; `None`: no gradient).
    pub fn step_with(&mut self, grads: &[Option<Vec<f32>>]) -> Result<()> {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let step = (self.lr / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        let (b1, b2, eps, wd) = (
            self.beta1 as f32,
            self.beta2 as f32,
            self.eps as f32,
            self.weight_decay as f32,
        );
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let mut theta = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let (m, v) = (&mut self.m[i], &mut self.v[i]);
            let grad = grads[i].as_deref();
            for j in 0..theta.len() {
                // PyTorch applies weight decay even where the loss gives no gradient.
                let g = grad.map_or(0.0, |g| g[j]) + wd * theta[j];
                m[j] = b1 * m[j] + (1.0 - b1) * g;
                v[j] = b2 * v[j] + (1.0 - b2) * g * g;
                theta[j] -= step * m[j] / (v[j].sqrt() / bc2_sqrt + eps);
            }
            var.set(&Tensor::from_vec(theta, var.shape(), var.device())?)?;
        }
        Ok(())
    }

    /// Gradients of `vars` from a backward pass, flattened.
    pub fn collect(&self, grads: &GradStore) -> Result<Vec<Option<Vec<f32>>>> {
        self.vars
            .iter()
            .map(|(_, v)| {
                grads
                    .get(v.as_tensor())
                    .map(|g| g.flatten_all()?.to_vec1::<f32>())
                    .transpose()
            })
            .collect()
    }

    /// Moments by variable name, for checkpoints.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, (name, var)) in self.vars.iter().enumerate() {
            out.insert(
                format!("adam.m.{name}"),
                Tensor::from_vec(self.m[i].clone(), var.shape(), &Device::Cpu)?,
            );
            out.insert(
                format!("adam.v.{name}"),
                Tensor::from_vec(self.v[i].clone(), var.shape(), &Device::Cpu)?,
            );
        }
        Ok(out)
    }

    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, t: u64) -> anyhow::Result<()> {
        for (i, (name, _)) in self.vars.iter().enumerate() {
            for (key, dst) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let k = format!("adam.{key}.{name}");
                let t = state
                    .get(&k)
                    .ok_or_else(|| anyhow::anyhow!("the checkpoint lacks {k:?}"))?;
                *dst = t.flatten_all()?.to_vec1()?;
            }
        }
        self.t = t;
        Ok(())
    }
}

/// Serialises tensors (and string metadata) to safetensors bytes.
pub fn to_safetensors(
    tensors: &HashMap<String, Tensor>,
    metadata: Option<HashMap<String, String>>,
) -> anyhow::Result<Vec<u8>> {
    let mut entries: Vec<(&String, &Tensor)> = tensors.iter().collect();
    entries.sort_by(|a, b| a.0.cmp(b.0));
    Ok(safetensors::tensor::serialize(entries, metadata)?)
}

/// Reads tensors and metadata from safetensors bytes.
pub fn from_safetensors(
    bytes: &[u8],
) -> anyhow::Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)?;
    Ok((tensors, meta.metadata().clone().unwrap_or_default()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_weights() {
        let build = |seed| {
            let (p, vb) = Params::seeded(seed);
            crate::learn::lstm::Dense::new(7, 3, vb.pp("a")).unwrap();
            p.tensors()["a.w"]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(build(4), build(4));
        assert_ne!(build(4), build(5));
    }

    #[test]
    fn adam_with_coupled_weight_decay_matches_a_hand_computed_step() {
        let (p, vb) = Params::seeded(0);
        let w = vb.get_with_hints(2, "w", Init::Const(1.0)).unwrap();
        let _ = w;
        let mut adam = Adam::new(&p, 0.1, 0.5);
        adam.step_with(&[Some(vec![2.0, -1.0])]).unwrap();
        // First step: m̂ = g, v̂ = g², so θ -= lr·sign(g + λθ).
        let after = p.tensors()["w"].to_vec1::<f32>().unwrap();
        assert!(
            (after[0] - 0.9).abs() < 1e-6 && (after[1] - 1.1).abs() < 1e-6,
            "{after:?}"
        );
    }

    #[test]
    fn safetensors_round_trip_keeps_tensors_and_metadata() {
        let mut t = HashMap::new();
        t.insert(
            "x".to_string(),
            Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap(),
        );
        let meta = HashMap::from([("step".to_string(), "12".to_string())]);
        let bytes = to_safetensors(&t, Some(meta)).unwrap();
        let (back, meta) = from_safetensors(&bytes).unwrap();
        assert_eq!(back["x"].to_vec1::<f32>().unwrap(), vec![1.0, 2.0]);
        assert_eq!(meta["step"], "12");
    }
}
