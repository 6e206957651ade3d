//! `bc-lstm`: the paper's end-to-end recurrent baseline, a 4-layer 64-unit LSTM between 64-unit
//! MLPs in and out, fed the task, the observation and its own previous action.

use anyhow::bail;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::{
    arg_head, arg_head_footprint, arg_nll, cross_entropy_sum, greedy, target, value_head,
    value_nll, BcModel,
};
use crate::domain::{ActionId, FieldError, Schema, Trace};
use crate::learn::algorithm::{
    at_least_one, at_most, ArgHead, CpuArgHead, Footprint, ServedModel, MAX_LAYERS, MAX_WIDTH,
};
use crate::learn::api::{RolloutState, StepResult};
use crate::learn::continuous::{CpuValueHead, ValueHead, ValueStd};
use crate::learn::conv::{ConvConfig, CpuObsInput, ObsInput};
use crate::learn::kernels::Seq;
use crate::learn::lstm::{CpuDense, CpuLstm, Dense, LstmLayer};
use crate::policy::executor::RecordedDecision;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcLstmConfig {
    /// Units of every LSTM layer (the paper: 64).
    pub hidden: usize,
    /// Stacked LSTM layers (the paper: 4).
    pub layers: usize,
    /// Units of the input and output MLPs (the paper: 64).
    pub mlp: usize,
    /// The encoder of image observations (used when the schema has an observation shape).
    pub conv: ConvConfig,
    /// Continuous actions: the standard deviation of the value head (see [`ValueStd`]).
    pub value_std: ValueStd,
}

impl Default for BcLstmConfig {
    fn default() -> Self {
        BcLstmConfig {
            hidden: 64,
            layers: 4,
            mlp: 64,
            conv: ConvConfig::default(),
            value_std: ValueStd::Global,
        }
    }
}

/// Input row of the recurrent baseline at step `t`: `[task ‖ o_t ‖ onehot(a_{t−1}, with none)]`.
/// Giving it its own previous action makes it a stronger baseline than observations alone.
pub fn push_lstm_input(
    task: &[f32],
    obs: &[f32],
    prev: Option<ActionId>,
    num_actions: usize,
    out: &mut Vec<f32>,
) {
    out.extend_from_slice(task);
    out.extend_from_slice(obs);
    let s = out.len();
    out.resize(s + num_actions + 1, 0.0);
    out[s + prev.unwrap_or(num_actions)] = 1.0;
}

pub fn lstm_input_dim(task_dim: usize, obs_dim: usize, num_actions: usize) -> usize {
    task_dim + obs_dim + num_actions + 1
}

/// The paper's RNN baseline: MLP in, stacked LSTM, MLP out; `o_t` embedded by the
/// convolutional encoder when observations are images; the actions' arguments from the output
/// MLP's hidden layer.
pub struct BcLstm {
    pub cfg: BcLstmConfig,
    obs: ObsInput,
    input: Dense,
    layers: Vec<LstmLayer>,
    post: Dense,
    out: Dense,
    args: Option<ArgHead>,
    values: Option<ValueHead>,
    num_actions: usize,
    in_dim: usize,
}

impl BcLstm {
    pub fn new(cfg: BcLstmConfig, schema: &Schema, vb: VarBuilder) -> Result<Self> {
        let obs = ObsInput::new(schema, &cfg.conv, vb.pp("encoder"))?;
        let (task_dim, num_actions) = (schema.task_dim(), schema.num_actions());
        let in_dim = lstm_input_dim(task_dim, obs.dim(), num_actions);
        let layers = (0..cfg.layers)
            .map(|l| {
                let input = if l == 0 { cfg.mlp } else { cfg.hidden };
                LstmLayer::new(input, cfg.hidden, vb.pp(format!("lstm{l}")))
            })
            .collect::<Result<_>>()?;
        Ok(BcLstm {
            obs,
            input: Dense::new(in_dim, cfg.mlp, vb.pp("input"))?,
            post: Dense::new(cfg.hidden, cfg.mlp, vb.pp("post"))?,
            out: Dense::new(cfg.mlp, num_actions + 1, vb.pp("out"))?,
            args: arg_head(cfg.mlp, schema, vb.clone())?,
            values: value_head(cfg.mlp, schema, cfg.value_std, vb)?,
            layers,
            num_actions,
            in_dim,
            cfg,
        })
    }

    /// Summed cross-entropy of the traces (packed): `rows × in` → scalar.
    pub fn loss(&self, traces: &[&Trace]) -> Result<Tensor> {
        let mut x = Vec::new();
        let mut targets = Vec::new();
        let mut seqs = Vec::new();
        let mut rows = 0;
        let flat = self.obs.is_flat();
        let mut obs = Vec::new();
        for tr in traces {
            seqs.push(Seq {
                start: rows,
                len: tr.len(),
            });
            rows += tr.len();
            for t in 0..tr.len() {
                let prev = t.checked_sub(1).and_then(|p| tr.action(p));
                // Images: the row without its observation, which the encoder fills in.
                let o = if flat { tr.observation(t) } else { &[] };
                push_lstm_input(tr.task(), o, prev, self.num_actions, &mut x);
                targets.push(target(tr, t, self.num_actions));
            }
            if !flat {
                obs.extend_from_slice(tr.observations());
            }
        }
        let x = if flat {
            Tensor::from_vec(x, (rows, self.in_dim), &Device::Cpu)?
        } else {
            let e = self.obs.dim();
            let x = Tensor::from_vec(x, (rows, self.in_dim - e), &Device::Cpu)?;
            let od = obs.len() / rows;
            let obs = Tensor::from_vec(obs, (rows, od), &Device::Cpu)?;
            let td = self.in_dim - e - self.num_actions - 1;
            let parts = [
                x.narrow(1, 0, td)?,
                self.obs.forward(&obs)?,
                x.narrow(1, td, self.num_actions + 1)?,
            ];
            Tensor::cat(&parts, 1)?
        };
        let mut h = self.input.forward(&x)?.relu()?;
        for layer in &self.layers {
            h = layer.forward(&h, &seqs, false)?;
        }
        let post = self.post.forward(&h)?.relu()?;
        let mut loss = cross_entropy_sum(&self.out.forward(&post)?, &targets)?;
        if let Some(head) = &self.args {
            loss = (loss + arg_nll(head, &post, traces)?)?;
        }
        if let Some(head) = &self.values {
            loss = (loss + value_nll(head, &post, traces)?)?;
        }
        Ok(loss)
    }

    pub fn to_cpu(&self) -> Result<CpuBcLstm> {
        Ok(CpuBcLstm {
            obs: self.obs.to_cpu()?,
            input: self.input.to_cpu()?,
            layers: self
                .layers
                .iter()
                .map(LstmLayer::to_cpu)
                .collect::<Result<_>>()?,
            post: self.post.to_cpu()?,
            out: self.out.to_cpu()?,
            args: self.args.as_ref().map(ArgHead::to_cpu).transpose()?,
            values: self.values.as_ref().map(ValueHead::to_cpu).transpose()?,
            num_actions: self.num_actions,
        })
    }
}

/// The recurrent baseline's weights as plain vectors, for step-by-step inference.
pub struct CpuBcLstm {
    obs: CpuObsInput,
    input: CpuDense,
    layers: Vec<CpuLstm>,
    post: CpuDense,
    out: CpuDense,
    args: Option<CpuArgHead>,
    values: Option<CpuValueHead>,
    num_actions: usize,
}

impl CpuBcLstm {
    /// Size of the state vectors `h` and `c` (all layers concatenated).
    pub fn state_size(&self) -> usize {
        self.layers.iter().map(|l| l.hidden).sum()
    }

    /// One step: updates the state, returns the greedy action (`None`: termination), its
    /// argument and its value (the mean, or a draw with `noise`).
    pub fn act(
        &self,
        task: &[f32],
        obs: &[f32],
        prev: Option<ActionId>,
        (h, c): (&mut [f32], &mut [f32]),
        noise: Option<&mut dyn rand::RngCore>,
    ) -> super::bc_mlp::FlatAct {
        let (logits, post) = self.forward(task, obs, prev, h, c);
        let action = greedy(&logits, self.num_actions);
        (
            action,
            super::greedy_arg(self.args.as_ref(), &post, action),
            super::value_of(self.values.as_ref(), &post, action, noise),
        )
    }

    /// One step: logits over actions and termination, and the output MLP's hidden layer.
    fn forward(
        &self,
        task: &[f32],
        obs: &[f32],
        prev: Option<ActionId>,
        h: &mut [f32],
        c: &mut [f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let mut x = Vec::new();
        push_lstm_input(task, &self.obs.embed(obs), prev, self.num_actions, &mut x);
        let mut z = vec![0.0; self.input.out_dim()];
        self.input.apply(&x, &mut z);
        z.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut off = 0;
        for layer in &self.layers {
            let (hs, cs) = (
                &mut h[off..off + layer.hidden],
                &mut c[off..off + layer.hidden],
            );
            layer.step(&z, hs, cs);
            z = hs.to_vec();
            off += layer.hidden;
        }
        let mut p = vec![0.0; self.post.out_dim()];
        self.post.apply(&z, &mut p);
        p.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut y = vec![0.0; self.out.out_dim()];
        self.out.apply(&p, &mut y);
        (y, p)
    }
}

/// The `bc-lstm` algorithm.
pub type BcLstmAlgorithm = super::Flat<BcLstm>;

impl BcModel for BcLstm {
    const NAME: &'static str = "bc-lstm";
    type Config = BcLstmConfig;
    fn check(c: &BcLstmConfig) -> std::result::Result<(), FieldError> {
        at_least_one(&[("hidden", c.hidden), ("layers", c.layers), ("mlp", c.mlp)])?;
        at_most(&[
            ("hidden", c.hidden, MAX_WIDTH),
            ("layers", c.layers, MAX_LAYERS),
            ("mlp", c.mlp, MAX_WIDTH),
        ])?;
        c.conv.check().map_err(|e| e.under("/conv"))
    }
    fn footprint(c: &BcLstmConfig, schema: &Schema) -> Footprint {
        footprint(c, schema)
    }
    fn build(cfg: BcLstmConfig, s: &Schema, vb: VarBuilder) -> Result<Self> {
        BcLstm::new(cfg, s, vb)
    }
    fn loss(&self, traces: &[&Trace]) -> Result<Tensor> {
        BcLstm::loss(self, traces)
    }
    fn config(&self) -> &BcLstmConfig {
        &self.cfg
    }
    fn serve(self, s: &Schema) -> anyhow::Result<Box<dyn ServedModel>> {
        Ok(Box::new(ServedBcLstm {
            cpu: self.to_cpu()?,
            task_dim: s.task_dim(),
            num_actions: s.num_actions(),
        }))
    }
}

/// A trained `bc-lstm` policy: its state is the LSTM's and its previous action.
struct ServedBcLstm {
    cpu: CpuBcLstm,
    task_dim: usize,
    num_actions: usize,
}

impl ServedModel for ServedBcLstm {
    fn start(&self, task: &[f32]) -> RolloutState {
        RolloutState::Recurrent {
            task: task.to_vec(),
            h: vec![0.0; self.cpu.state_size()],
            c: vec![0.0; self.cpu.state_size()],
            prev_action: None,
            steps: 0,
            done: false,
        }
    }

    fn check_state(&self, state: &RolloutState) -> anyhow::Result<()> {
        let RolloutState::Recurrent {
            task,
            h,
            c,
            prev_action,
            ..
        } = state
        else {
            bail!("the state is of another kind of policy");
        };
        let n = self.cpu.state_size();
        if h.len() != n || c.len() != n {
            bail!("the recurrent state must have {n} values in h and c");
        }
        if task.len() != self.task_dim {
            bail!("the state's task has the wrong length");
        }
        if prev_action.is_some_and(|a| a >= self.num_actions) {
            bail!("the state's previous action is out of range");
        }
        if h.iter().chain(c).chain(task).any(|v| !v.is_finite()) {
            bail!("the state holds non-finite numbers");
        }
        Ok(())
    }

    fn step(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        _: Option<&mut Vec<RecordedDecision>>,
        noise: Option<&mut dyn rand::RngCore>,
    ) -> anyhow::Result<StepResult> {
        let RolloutState::Recurrent {
            task,
            h,
            c,
            prev_action,
            steps,
            done,
        } = state
        else {
            bail!("the state is of another kind of policy");
        };
        super::check_step(*done, *steps)?;
        let (action, arg, value) = self.cpu.act(task, observation, *prev_action, (h, c), noise);
        *prev_action = action;
        *steps += 1;
        *done = action.is_none();
        Ok(StepResult {
            action,
            arg,
            value,
            done: *done,
            stack: Vec::new(),
        })
    }
}

/// What a bc-lstm model of `c` holds while it trains on `schema` (the memory estimate of
/// a job, [`crate::learn::TrainConfig::check_memory`]).
fn footprint(c: &BcLstmConfig, schema: &Schema) -> Footprint {
    let (hd, m, layers) = (c.hidden as u64, c.mlp as u64, c.layers as u64);
    let na = schema.num_actions() as u64 + 1;
    let (enc_params, enc_acts, od) = Footprint::observations(&c.conv, schema, 1);
    let input = crate::learn::baselines::bc_lstm::lstm_input_dim(
        schema.task_dim(),
        od as usize,
        schema.num_actions(),
    ) as u64;
    let lstm_params = Footprint::lstm(m, hd) + layers.saturating_sub(1) * Footprint::lstm(hd, hd);
    let (arg_params, arg_acts) = arg_head_footprint(m, schema);
    let (value_params, value_acts) = super::value_head_footprint(m, schema, c.value_std);
    let mlp_params = Footprint::dense(input, m)
        + Footprint::dense(hd, m)
        + Footprint::dense(m, na)
        + enc_params
        + arg_params
        + value_params;
    Footprint {
        params: lstm_params + mlp_params,
        per_step: input
            + 2 * m
            + layers * 6 * hd
            + 2 * m
            + 2 * na
            + enc_acts
            + arg_acts
            + value_acts,
        widest: if lstm_params >= mlp_params {
            "hidden"
        } else {
            "mlp"
        },
    }
}
