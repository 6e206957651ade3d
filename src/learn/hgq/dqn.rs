//! One option's Q-network and its Double-DQN update.
//!
//! The network reads the observation through the convolutional encoder of image observations
//! ([`crate::learn::conv`]) — optionally on an agent-centred window of the image
//! ([`QConfig::crop`]) — then a hidden ReLU layer and one linear output per action:
//! `Q(s, ·)`. The update is van Hasselt et al.'s Double DQN as Le et al.'s code runs it: the
//! online network picks the next action, the target network values it,
//! `y = r + γ (1 − done) Q_target(s', argmax_a Q_online(s', a))`, and the loss is the Huber
//! loss (δ = 1) of `Q(s, a) − y`, weighted by the replay's importance weights and averaged.

use candle_core::{Device, Result, Tensor};
use candle_nn::{Module, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::domain::{FieldError, Schema};
use crate::learn::conv::{ConvConfig, ObsInput};
use crate::learn::lstm::Dense;

/// Sizes of an option's Q-network (`config.model.q` of an hg-DAgger/Q job).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QConfig {
    /// The convolutional encoder (used when the schema has an observation shape).
    pub conv: ConvConfig,
    /// Side of the window of the image the network sees, centred on the cell where channel
    /// `crop_channel` is largest (the agent; zeros beyond the image); `null`: the whole image.
    pub crop: Option<usize>,
    pub crop_channel: usize,
    /// Units of the hidden ReLU layer after the encoder.
    pub hidden: usize,
}

impl Default for QConfig {
    fn default() -> Self {
        QConfig {
            conv: ConvConfig {
                blocks: vec![16],
                kernel: 3,
                dense: 64,
                grid: None,
                beside: None,
            },
            crop: Some(9),
            crop_channel: 0,
            hidden: 64,
        }
    }
}

impl QConfig {
    pub const MAX_HIDDEN: usize = 4_096;

    /// Checks the sizes against `schema`; pointers are relative to the `q` object.
    pub fn check(&self, schema: &Schema) -> std::result::Result<(), FieldError> {
        self.conv.check().map_err(|e| e.under("/conv"))?;
        if !(1..=Self::MAX_HIDDEN).contains(&self.hidden) {
            return Err(FieldError::new(
                "/hidden",
                format!("must be between 1 and {}", Self::MAX_HIDDEN),
            ));
        }
        if let Some(side) = self.crop {
            let Some([c, h, w]) = schema.observation_shape() else {
                return Err(FieldError::new(
                    "/crop",
                    "needs a schema with an observation shape (or null)",
                ));
            };
            if side.is_multiple_of(2) || side > h.max(w) * 2 + 1 {
                return Err(FieldError::new(
                    "/crop",
                    format!("must be odd and at most {}", h.max(w) * 2 + 1),
                ));
            }
            if self.crop_channel >= c {
                return Err(FieldError::new(
                    "/crop_channel",
                    format!("must be below the image's {c} channels"),
                ));
            }
        }
        Ok(())
    }

    /// The schema of what the network reads: the window's shape when cropping.
    pub fn input_schema(&self, schema: &Schema) -> Schema {
        match (self.crop, schema.observation_shape()) {
            (Some(side), Some([c, _, _])) => {
                Schema::new(c * side * side, schema.actions().to_vec(), 0)
                    .and_then(|s| s.with_observation_shape([c, side, side]))
                    .expect("a window of a valid image is a valid schema")
            }
            _ => schema.clone(),
        }
    }

    /// What the network reads for observation `obs` of `schema`: the window around the agent
    /// when cropping, else the observation itself.
    pub fn prepare(&self, schema: &Schema, obs: &[f32]) -> Vec<f32> {
        match (self.crop, schema.observation_shape()) {
            (Some(side), Some(shape)) => crop(obs, shape, side, self.crop_channel),
            _ => obs.to_vec(),
        }
    }
}

/// The `side × side` window of every channel of the `[c][h][w]` image `obs`, centred on the
/// first cell where channel `channel` is largest; zero beyond the image.
pub fn crop(obs: &[f32], [c, h, w]: [usize; 3], side: usize, channel: usize) -> Vec<f32> {
    let plane = &obs[channel * h * w..(channel + 1) * h * w];
    let mut at = 0;
    for (i, &v) in plane.iter().enumerate() {
        if v > plane[at] {
            at = i;
        }
    }
    let (cy, cx) = ((at / w) as isize, (at % w) as isize);
    let r = (side / 2) as isize;
    let mut out = vec![0.0f32; c * side * side];
    for ch in 0..c {
        for dy in 0..side {
            let y = cy - r + dy as isize;
            if y < 0 || y >= h as isize {
                continue;
            }
            for dx in 0..side {
                let x = cx - r + dx as isize;
                if x < 0 || x >= w as isize {
                    continue;
                }
                out[(ch * side + dy) * side + dx] = obs[(ch * h + y as usize) * w + x as usize];
            }
        }
    }
    out
}

/// An option's Q-network.
pub struct QNet {
    input: ObsInput,
    hidden: Dense,
    out: Dense,
    in_dim: usize,
    actions: usize,
}

impl QNet {
    /// The network for observations of `schema` (the window's schema when cropping, see
    /// [`QConfig::input_schema`]); weights `enc.*`, `hidden.*`, `out.*` under `vb`.
    pub fn new(cfg: &QConfig, schema: &Schema, vb: VarBuilder) -> Result<QNet> {
        let schema = cfg.input_schema(schema);
        let input = ObsInput::new(&schema, &cfg.conv, vb.pp("enc"))?;
        let hidden = Dense::new(input.dim(), cfg.hidden, vb.pp("hidden"))?;
        let actions = schema.actions().len();
        let out = Dense::new(cfg.hidden, actions, vb.pp("out"))?;
        Ok(QNet {
            input,
            hidden,
            out,
            in_dim: schema.observation_dim(),
            actions,
        })
    }

    pub fn actions(&self) -> usize {
        self.actions
    }
    /// Width of one prepared observation.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// `x`: `n × in_dim` prepared observations → `n × actions` Q-values.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let e = self.input.forward(x)?;
        self.out.forward(&self.hidden.forward(&e)?.relu()?)
    }

    /// Q-values of prepared observations given as rows, without a gradient: `rows × actions`.
    pub fn values(&self, rows: &[&[f32]]) -> Result<Vec<Vec<f32>>> {
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        let x = Tensor::from_vec(flat, (rows.len(), self.in_dim), &Device::Cpu)?;
        self.forward(&x)?.detach().to_vec2()
    }
}

/// The index of the largest value (the first of equals).
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// Double-DQN targets: per transition `i`,
/// `y_i = r_i + γ (1 − done_i) · Q_target(s'_i, argmax_a Q_online(s'_i, a))`.
pub fn double_dqn_targets(
    rewards: &[f32],
    done: &[bool],
    online_next: &[Vec<f32>],
    target_next: &[Vec<f32>],
    gamma: f32,
) -> Vec<f32> {
    (0..rewards.len())
        .map(|i| {
            if done[i] {
                rewards[i]
            } else {
                rewards[i] + gamma * target_next[i][argmax(&online_next[i])]
            }
        })
        .collect()
}

/// The importance-weighted Huber loss of `q(s, a) − y` (mean over the batch) and the TD
/// errors `q(s, a) − y`. `q`: `n × actions`.
pub fn weighted_huber(
    q: &Tensor,
    actions: &[usize],
    targets: &[f32],
    weights: &[f32],
) -> Result<(Tensor, Vec<f32>)> {
    let (n, a) = q.dims2()?;
    let mut onehot = vec![0.0f32; n * a];
    for (i, &act) in actions.iter().enumerate() {
        onehot[i * a + act] = 1.0;
    }
    let onehot = Tensor::from_vec(onehot, (n, a), &Device::Cpu)?;
    let q_sa = (q * onehot)?.sum(1)?;
    let y = Tensor::from_slice(targets, n, &Device::Cpu)?;
    let d = (q_sa - y)?;
    let td = d.to_vec1::<f32>()?;
    let abs = d.abs()?;
    let quad = abs.minimum(1.0)?;
    // 0.5 d² where |d| ≤ 1, |d| − 0.5 beyond: quad · (|d| − 0.5 quad).
    let huber = (&quad * (abs - (&quad * 0.5)?)?)?;
    let w = Tensor::from_slice(weights, n, &Device::Cpu)?;
    Ok(((huber * w)?.mean_all()?, td))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_double_dqn_target_values_the_online_argmax_with_the_target_network() {
        let online = vec![
            vec![0.1, 0.9, 0.3],
            vec![2.0, 1.0, 0.0],
            vec![0.0, 0.0, 5.0],
        ];
        let target = vec![
            vec![7.0, 0.5, 9.0],
            vec![-1.0, 4.0, 3.0],
            vec![1.0, 1.0, 1.0],
        ];
        let y = double_dqn_targets(
            &[1.0, 0.0, 0.5],
            &[false, false, true],
            &online,
            &target,
            0.9,
        );
        // 1: online picks action 1 → target 0.5: 1 + 0.9·0.5 = 1.45 (plain DQN would take 9).
        // 2: online picks action 0 → −1: 0 + 0.9·(−1) = −0.9. 3: done, no bootstrap: 0.5.
        assert_eq!(y.len(), 3);
        assert!((y[0] - 1.45).abs() < 1e-6, "{}", y[0]);
        assert!((y[1] + 0.9).abs() < 1e-6, "{}", y[1]);
        assert_eq!(y[2], 0.5);
    }

    #[test]
    fn the_weighted_huber_loss_is_quadratic_inside_one_and_linear_beyond() {
        let q = Tensor::new(&[[1.0f32, 2.0], [0.0, 3.0]], &Device::Cpu).unwrap();
        // d = (2 − 1.5, 0 − 3) = (0.5, −3): huber (0.125, 2.5), weights (1, 0.5): mean 0.6875.
        let (loss, td) = weighted_huber(&q, &[1, 0], &[1.5, 3.0], &[1.0, 0.5]).unwrap();
        assert_eq!(td, vec![0.5, -3.0]);
        let l: f32 = loss.to_scalar().unwrap();
        assert!((l - 0.6875).abs() < 1e-6, "{l}");
    }

    #[test]
    fn a_crop_is_centred_on_the_agent_and_zero_beyond_the_image() {
        // Two 3×3 channels; the agent (channel 0's max) at row 0, column 2.
        let mut obs = vec![0.0f32; 18];
        obs[2] = 0.4;
        for (i, v) in obs[9..].iter_mut().enumerate() {
            *v = i as f32 + 1.0;
        }
        let w = crop(&obs, [2, 3, 3], 3, 0);
        assert_eq!(&w[..9], &[0.0, 0.0, 0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 0.0]);
        // Channel 1 around (0, 2): the row above and the column right are outside.
        assert_eq!(&w[9..], &[0.0, 0.0, 0.0, 2.0, 3.0, 0.0, 5.0, 6.0, 0.0]);
    }
}
