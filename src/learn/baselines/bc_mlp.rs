//! `bc-mlp`: the reactive baseline, an MLP from `(task, observation)` to the action.

use anyhow::bail;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::{
    arg_head, arg_head_footprint, arg_nll, cross_entropy_sum, greedy, target, value_head,
    value_nll, BcModel,
};
use crate::domain::{FieldError, Schema, Trace};
use crate::learn::algorithm::{
    at_least_one, at_most, ArgHead, CpuArgHead, Footprint, ServedModel, MAX_WIDTH,
};
use crate::learn::api::{RolloutState, StepResult};
use crate::learn::continuous::{CpuValueHead, ValueHead, ValueStd};
use crate::learn::conv::{ConvConfig, CpuObsInput, ObsInput};
use crate::learn::lstm::{CpuDense, Dense};
use crate::policy::executor::RecordedDecision;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcMlpConfig {
    pub hidden: usize,
    /// The encoder of image observations (used when the schema has an observation shape).
    pub conv: ConvConfig,
    /// Continuous actions: the standard deviation of the value head (see [`ValueStd`]).
    pub value_std: ValueStd,
}

impl Default for BcMlpConfig {
    fn default() -> Self {
        BcMlpConfig {
            hidden: 64,
            conv: ConvConfig::default(),
            value_std: ValueStd::Global,
        }
    }
}

/// The reactive baseline: `[task ‖ o_t] → hidden → hidden → A + 1`, `o_t` embedded by the
/// convolutional encoder when observations are images; the actions' arguments from the second
/// hidden layer.
pub struct BcMlp {
    pub cfg: BcMlpConfig,
    obs: ObsInput,
    l1: Dense,
    l2: Dense,
    out: Dense,
    args: Option<ArgHead>,
    values: Option<ValueHead>,
    num_actions: usize,
    in_dim: usize,
}

impl BcMlp {
    pub fn new(cfg: BcMlpConfig, schema: &Schema, vb: VarBuilder) -> Result<Self> {
        let obs = ObsInput::new(schema, &cfg.conv, vb.pp("encoder"))?;
        let (task_dim, num_actions) = (schema.task_dim(), schema.num_actions());
        let in_dim = task_dim + obs.dim();
        Ok(BcMlp {
            obs,
            l1: Dense::new(in_dim, cfg.hidden, vb.pp("l1"))?,
            l2: Dense::new(cfg.hidden, cfg.hidden, vb.pp("l2"))?,
            out: Dense::new(cfg.hidden, num_actions + 1, vb.pp("out"))?,
            args: arg_head(cfg.hidden, schema, vb.clone())?,
            values: value_head(cfg.hidden, schema, cfg.value_std, vb)?,
            num_actions,
            in_dim,
            cfg,
        })
    }

    pub fn loss(&self, traces: &[&Trace]) -> Result<Tensor> {
        let mut x = Vec::new();
        let mut targets = Vec::new();
        let x = if self.obs.is_flat() {
            for tr in traces {
                for t in 0..tr.len() {
                    x.extend_from_slice(tr.task());
                    x.extend_from_slice(tr.observation(t));
                    targets.push(target(tr, t, self.num_actions));
                }
            }
            Tensor::from_vec(x, (targets.len(), self.in_dim), &Device::Cpu)?
        } else {
            let mut obs = Vec::new();
            for tr in traces {
                for t in 0..tr.len() {
                    x.extend_from_slice(tr.task());
                    targets.push(target(tr, t, self.num_actions));
                }
                obs.extend_from_slice(tr.observations());
            }
            let rows = targets.len();
            let task = Tensor::from_vec(x, (rows, self.in_dim - self.obs.dim()), &Device::Cpu)?;
            let od = obs.len() / rows;
            let obs = Tensor::from_vec(obs, (rows, od), &Device::Cpu)?;
            Tensor::cat(&[task, self.obs.forward(&obs)?], 1)?
        };
        let h = self.l2.forward(&self.l1.forward(&x)?.relu()?)?.relu()?;
        let mut loss = cross_entropy_sum(&self.out.forward(&h)?, &targets)?;
        if let Some(head) = &self.args {
            loss = (loss + arg_nll(head, &h, traces)?)?;
        }
        if let Some(head) = &self.values {
            loss = (loss + value_nll(head, &h, traces)?)?;
        }
        Ok(loss)
    }

    pub fn to_cpu(&self) -> Result<CpuBcMlp> {
        Ok(CpuBcMlp {
            obs: self.obs.to_cpu()?,
            l1: self.l1.to_cpu()?,
            l2: self.l2.to_cpu()?,
            out: self.out.to_cpu()?,
            args: self.args.as_ref().map(ArgHead::to_cpu).transpose()?,
            values: self.values.as_ref().map(ValueHead::to_cpu).transpose()?,
        })
    }
}

pub struct CpuBcMlp {
    obs: CpuObsInput,
    l1: CpuDense,
    l2: CpuDense,
    out: CpuDense,
    args: Option<CpuArgHead>,
    values: Option<CpuValueHead>,
}

/// A flat model's greedy action (`None`: termination), its argument and its value.
pub type FlatAct = (Option<usize>, Option<u32>, Option<Vec<f32>>);

impl CpuBcMlp {
    /// The greedy action (`None`: termination), its argument and its value (the mean, or a
    /// draw with `noise`).
    pub fn act(
        &self,
        task: &[f32],
        obs: &[f32],
        num_actions: usize,
        noise: Option<&mut dyn rand::RngCore>,
    ) -> FlatAct {
        let (logits, hidden) = self.forward(task, obs);
        let action = greedy(&logits, num_actions);
        (
            action,
            super::greedy_arg(self.args.as_ref(), &hidden, action),
            super::value_of(self.values.as_ref(), &hidden, action, noise),
        )
    }

    /// Logits over actions and termination, and the last hidden layer.
    fn forward(&self, task: &[f32], obs: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let obs = self.obs.embed(obs);
        let x: Vec<f32> = task.iter().chain(obs.iter()).copied().collect();
        let mut a = vec![0.0; self.l1.out_dim()];
        self.l1.apply(&x, &mut a);
        a.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut b = vec![0.0; self.l2.out_dim()];
        self.l2.apply(&a, &mut b);
        b.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut y = vec![0.0; self.out.out_dim()];
        self.out.apply(&b, &mut y);
        (y, b)
    }
}

/// The `bc-mlp` algorithm.
pub type BcMlpAlgorithm = super::Flat<BcMlp>;

impl BcModel for BcMlp {
    const NAME: &'static str = "bc-mlp";
    type Config = BcMlpConfig;
    fn check(c: &BcMlpConfig) -> std::result::Result<(), FieldError> {
        at_least_one(&[("hidden", c.hidden)])?;
        at_most(&[("hidden", c.hidden, MAX_WIDTH)])?;
        c.conv.check().map_err(|e| e.under("/conv"))
    }
    fn footprint(c: &BcMlpConfig, schema: &Schema) -> Footprint {
        footprint(c, schema)
    }
    fn build(cfg: BcMlpConfig, s: &Schema, vb: VarBuilder) -> Result<Self> {
        BcMlp::new(cfg, s, vb)
    }
    fn loss(&self, traces: &[&Trace]) -> Result<Tensor> {
        BcMlp::loss(self, traces)
    }
    fn config(&self) -> &BcMlpConfig {
        &self.cfg
    }
    fn serve(self, s: &Schema) -> anyhow::Result<Box<dyn ServedModel>> {
        Ok(Box::new(ServedBcMlp {
            cpu: self.to_cpu()?,
            task_dim: s.task_dim(),
            num_actions: s.num_actions(),
        }))
    }
}

/// A trained `bc-mlp` policy: it only remembers the task.
struct ServedBcMlp {
    cpu: CpuBcMlp,
    task_dim: usize,
    num_actions: usize,
}

impl ServedModel for ServedBcMlp {
    fn start(&self, task: &[f32]) -> RolloutState {
        RolloutState::Reactive {
            task: task.to_vec(),
            steps: 0,
            done: false,
        }
    }

    fn check_state(&self, state: &RolloutState) -> anyhow::Result<()> {
        let RolloutState::Reactive { task, .. } = state else {
            bail!("the state is of another kind of policy");
        };
        if task.len() != self.task_dim || task.iter().any(|v| !v.is_finite()) {
            bail!("the state's task does not fit the policy");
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
        let RolloutState::Reactive { task, steps, done } = state else {
            bail!("the state is of another kind of policy");
        };
        super::check_step(*done, *steps)?;
        let (action, arg, value) = self.cpu.act(task, observation, self.num_actions, noise);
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

/// What a bc-mlp model of `c` holds while it trains on `schema` (the memory estimate of
/// a job, [`crate::learn::TrainConfig::check_memory`]).
fn footprint(c: &BcMlpConfig, schema: &Schema) -> Footprint {
    let hd = c.hidden as u64;
    let (enc_params, enc_acts, od) = Footprint::observations(&c.conv, schema, 1);
    let input = schema.task_dim() as u64 + od;
    let na = schema.num_actions() as u64 + 1;
    let (arg_params, arg_acts) = arg_head_footprint(hd, schema);
    let (value_params, value_acts) = super::value_head_footprint(hd, schema, c.value_std);
    Footprint {
        params: enc_params
            + Footprint::dense(input, hd)
            + Footprint::dense(hd, hd)
            + Footprint::dense(hd, na)
            + arg_params
            + value_params,
        per_step: input + 4 * hd + 2 * na + enc_acts + arg_acts + value_acts,
        widest: "hidden",
    }
}
