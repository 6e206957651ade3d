//! HVIL's networks: the generator and posterior PHPs, the posterior's bidirectional LSTM over
//! a trace, their plain-Rust copies for sampling and serving, and the packing of a batch's
//! traces row after row.

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::domain::{Callee, Hierarchy, ObservationShape, Schema, Trace};
use crate::learn::algorithm::{ArgHead, CpuArgHead};
use crate::learn::continuous::{CpuValueHead, Squash, ValueHead, ValueStd};
use crate::learn::conv::{ConvConfig, ConvEncoder, CpuConv, EncoderConfig};
use crate::learn::kernels::Seq;
use crate::learn::lstm::{CpuDense, CpuLstm, Dense, LstmLayer};
use crate::policy::executor;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HvilConfig {
    /// Hidden units of every PHP's MLP (the paper: 16; hilt's default: 128, which with
    /// `posterior_samples: 4` learns BubbleSort from 20 demos at 0.712 on fresh demo pools
    /// where the paper's settings give 0.590; the README's issue-16 section).
    pub php_hidden: usize,
    /// Units of each direction of the posterior's LSTM (the paper: 32).
    pub lstm_hidden: usize,
    /// Subtract a control variate from the score-function weights: per trace and time step, a
    /// running mean of the KL still to come after that step. It does not depend on the current
    /// sample, so the gradient stays unbiased; it cuts the variance of the long sums of future
    /// KLs. Off in the authors' method.
    pub score_baseline: bool,
    /// The encoder of image observations (used when the schema has an observation shape):
    /// the generator's PHPs read `[frame features ‖ conv(o_t)]`, the posterior's LSTM
    /// `conv'(o_t)` in place of `o_t` (its own encoder).
    pub conv: ConvConfig,
    /// Whether the generator's procedures share one encoder (`true`) or each has its own.
    pub shared_encoder: bool,
    /// Image observations: the encoder of the generator's procedures below the root, one
    /// shared by them (e.g. an egocentric crop, for options that need only the agent's
    /// neighbourhood), while the root reads the image through `conv`. `None` (the default):
    /// every procedure as `shared_encoder` says.
    pub option_encoder: Option<EncoderConfig>,
    /// Continuous actions: the standard deviation of a generator's value heads (see
    /// [`ValueStd`]).
    pub value_std: ValueStd,
    /// Call stacks sampled from the posterior per training trace (the paper: 1; hilt's
    /// default: 4). With `K > 1`
    /// the trace's loss is the mean over its `K` samples, and each sample's score-function
    /// weights are less the mean of its siblings' (a leave-one-out control variate, in place
    /// of `score_baseline`); the posterior's LSTM still runs once per trace.
    pub posterior_samples: usize,
    /// A linear path from every PHP's input straight to its choice logits, beside the hidden
    /// layer (`out(relu(hidden(x))) + linear(x)`; off in the authors' method). A decision that
    /// is additive in one-hot inputs (a comparison of two digits, say) is then one weight per
    /// input value, learnt from the pairs seen and carried over to pairs never seen together.
    /// Off by default: on BubbleSort it helped on the demo pools it was tried on and lost 0.05
    /// on fresh ones (the README's issue-16 section).
    pub php_linear: bool,
    /// Whether annotated traces train the posterior (its encoder, LSTM and PHPs) beside the
    /// generator. An annotated trace's generator term `−log p(z)` does not read the posterior,
    /// so `false` trains the generator exactly as `true` does, at the generator's cost alone
    /// (on the maze the posterior's encoder runs at every step, the root's at one in four);
    /// the posterior then learns only from unannotated traces, and without any its structure
    /// recovery on held-out traces means nothing. A flat hierarchy's call stacks are its
    /// actions, so its posterior has nothing to learn and is skipped either way. Annotated
    /// traces with continuous actions always take the full path.
    pub train_posterior: bool,
}

impl Default for HvilConfig {
    fn default() -> Self {
        HvilConfig {
            php_hidden: 128,
            lstm_hidden: 32,
            score_baseline: false,
            conv: ConvConfig::default(),
            shared_encoder: true,
            option_encoder: None,
            value_std: ValueStd::Global,
            posterior_samples: 4,
            php_linear: false,
            train_posterior: true,
        }
    }
}

/// One parametrized hierarchical procedure: `[features ‖ context] → hidden → choices`, and,
/// when some callee takes an argument, the argument head: a linear layer from the same input
/// to every such callee's argument logits (as the authors' code: no hidden layer), the
/// argument conditioned on the callee chosen.
///
/// A generator's PHP whose callees include continuous actions also has a value head
/// ([`ValueHead`]), one Gaussian per such callee, over `[input ‖ relu(hidden)]`: the linear
/// path reads the input as the argument head does, the hidden layer adds a nonlinear one.
#[derive(Debug, Clone)]
pub struct Php {
    hidden: Dense,
    out: Dense,
    /// [`HvilConfig::php_linear`]: `input → choices`, no bias (`out` has one).
    linear: Option<Tensor>,
    pub args: Option<ArgHead>,
    pub values: Option<ValueHead>,
}

impl Php {
    /// `(hidden, linear)`: the hidden layer's width and whether a linear path runs beside it;
    /// `arg_sizes`: per callee, the values its argument takes (0: none); `values`: per callee,
    /// its continuous value (empty: no value head, as for the posterior).
    pub fn new(
        input: usize,
        (hidden, linear): (usize, bool),
        choices: usize,
        arg_sizes: &[u32],
        values: (&[Option<&crate::domain::ContinuousSpec>], ValueStd),
        vb: VarBuilder,
    ) -> Result<Self> {
        let linear = linear
            .then(|| {
                let k = 1.0 / (input.max(1) as f64).sqrt();
                let init = candle_nn::Init::Uniform { lo: -k, up: k };
                vb.get_with_hints((input, choices), "linear", init)
            })
            .transpose()?;
        Ok(Php {
            hidden: Dense::new(input, hidden, vb.pp("hidden"))?,
            out: Dense::new(hidden, choices, vb.pp("out"))?,
            linear,
            args: ArgHead::new(input, arg_sizes, vb.pp("args"))?,
            values: ValueHead::new(input + hidden, values.0, values.1, vb.pp("values"))?,
        })
    }

    /// `x`: `n × input` → logits `n × choices` (unmasked).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.hidden_logits(x)?;
        match &self.linear {
            Some(w) => y + x.matmul(w)?,
            None => Ok(y),
        }
    }

    /// The width of the input rows [`Php::forward`] takes.
    #[cfg(test)]
    pub fn hidden_input_dim(&self) -> usize {
        self.hidden.input_dim()
    }

    /// `x`: `n × input` → the hidden layer's share of the logits (all of them without the
    /// linear path), `n × choices`.
    pub fn hidden_logits(&self, x: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.hidden.forward(x)?.relu()?)
    }

    /// The value head's input for `x` (`n × input`): `[x ‖ relu(hidden(x))]`.
    pub fn value_input(&self, x: &Tensor) -> Result<Tensor> {
        Tensor::cat(&[x, &self.hidden.forward(x)?.relu()?], 1)
    }

    pub fn to_cpu(&self) -> Result<CpuPhp> {
        Ok(CpuPhp {
            hidden: self.hidden.to_cpu()?,
            out: self.out.to_cpu()?,
            linear: self
                .linear
                .as_ref()
                .map(|w| w.flatten_all()?.to_vec1())
                .transpose()?,
            args: self.args.as_ref().map(ArgHead::to_cpu).transpose()?,
            values: self.values.as_ref().map(ValueHead::to_cpu).transpose()?,
        })
    }
}

/// A PHP's weights as plain vectors, for per-decision evaluation while sampling and serving.
#[derive(Debug, Clone)]
pub struct CpuPhp {
    hidden: CpuDense,
    out: CpuDense,
    /// The linear path's `input × choices` weights, row-major (`None`: no linear path).
    linear: Option<Vec<f32>>,
    pub args: Option<CpuArgHead>,
    pub values: Option<CpuValueHead>,
}

impl CpuPhp {
    /// Callee `c`'s value on input row `x` (greedy, or drawn with `rng`); `None` unless `c`
    /// is a continuous action.
    pub fn value(
        &self,
        x: &[f32],
        c: usize,
        rng: Option<&mut dyn rand::RngCore>,
    ) -> Option<Vec<f32>> {
        let head = self.values.as_ref()?;
        head.layout.get(c)?;
        let mut row = x.to_vec();
        let start = row.len();
        row.resize(start + self.hidden.out_dim(), 0.0);
        self.hidden.apply(x, &mut row[start..]);
        row[start..].iter_mut().for_each(|v| *v = v.max(0.0));
        head.value(&row, c, rng)
    }

    /// Logits for one input row.
    pub fn logits(&self, x: &[f32]) -> Vec<f32> {
        let mut h = vec![0.0; self.hidden.out_dim()];
        self.hidden.apply(x, &mut h);
        h.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut y = vec![0.0; self.out.out_dim()];
        self.out.apply(&h, &mut y);
        if let Some(w) = &self.linear {
            let c = y.len();
            for (xi, row) in x.iter().zip(w.chunks_exact(c)) {
                y.iter_mut().zip(row).for_each(|(v, wi)| *v += xi * wi);
            }
        }
        y
    }
}

/// The generator and posterior PHPs and the posterior's bidirectional LSTM.
pub struct HvilModel {
    pub cfg: HvilConfig,
    pub hierarchy: Hierarchy,
    pub observation_dim: usize,
    pub(super) generator: Vec<Php>,
    pub(super) posterior: Vec<Php>,
    /// Image observations: the generator's encoders (one shared, or one per procedure);
    /// empty for flat observations.
    pub(super) generator_encoders: Vec<ConvEncoder>,
    /// Per procedure, the index of its encoder in `generator_encoders` (empty: none).
    pub(super) encoder_of: Vec<usize>,
    /// Image observations: the posterior's encoder.
    posterior_encoder: Option<ConvEncoder>,
    lstm_fwd: LstmLayer,
    lstm_bwd: LstmLayer,
}

/// Width of the posterior LSTM's input row: previous action (with "none"), `o_t`, `a_t`
/// (with "terminate") and `a_t`'s argument one-hot and value (`extra` wide: the most values
/// an action's argument takes plus the most components an action's value has,
/// [`action_extra`]).
pub fn lstm_input_dim(num_actions: usize, extra: usize, observation_dim: usize) -> usize {
    2 * (num_actions + 1) + observation_dim + extra
}

/// The most components a continuous action's value has in `h`'s schema (0: none is).
pub fn max_action_value(h: &Hierarchy) -> usize {
    (0..h.num_actions())
        .filter_map(|a| h.action_value(a).map(|c| c.dim))
        .max()
        .unwrap_or(0)
}

/// The width of the posterior LSTM's input for the step's action beyond its one-hot: its
/// argument's one-hot and its value.
pub fn action_extra(h: &Hierarchy) -> usize {
    max_action_arg(h) + max_action_value(h)
}

/// Per callee of procedure `k`, its continuous value (`None`: not a continuous action).
pub fn callee_values(h: &Hierarchy, k: usize) -> Vec<Option<&crate::domain::ContinuousSpec>> {
    h.procedure(k)
        .callees
        .iter()
        .map(|&c| h.callee_value(c))
        .collect()
}

/// The most values an action's argument takes in `h`'s schema (0: no action takes one).
pub fn max_action_arg(h: &Hierarchy) -> usize {
    (0..h.num_actions())
        .map(|a| h.callee_arg_size(Callee::Action(a)) as usize)
        .max()
        .unwrap_or(0)
}

/// Per callee of procedure `k`, the values its argument takes (0: none).
pub fn callee_arg_sizes(h: &Hierarchy, k: usize) -> Vec<u32> {
    let p = h.procedure(k);
    p.callees.iter().map(|&c| h.callee_arg_size(c)).collect()
}

/// Appends the posterior LSTM's input rows for `trace` to `out`.
pub fn push_lstm_inputs(trace: &Trace, h: &Hierarchy, out: &mut Vec<f32>) {
    let (num_actions, max_arg, max_value) =
        (h.num_actions(), max_action_arg(h), max_action_value(h));
    let a1 = num_actions + 1;
    for t in 0..trace.len() {
        let start = out.len();
        out.resize(start + a1, 0.0);
        let prev = if t == 0 {
            num_actions
        } else {
            trace.actions()[t - 1]
        };
        out[start + prev] = 1.0;
        out.extend_from_slice(trace.observation(t));
        let start = out.len();
        out.resize(start + a1, 0.0);
        out[start + trace.action(t).unwrap_or(num_actions)] = 1.0;
        if max_arg > 0 {
            let start = out.len();
            out.resize(start + max_arg, 0.0);
            if let Some(v) = trace.action_arg(t) {
                out[start + v as usize] = 1.0;
            }
        }
        if max_value > 0 {
            // The observed value, normalised into [-1, 1] where bounded.
            let start = out.len();
            out.resize(start + max_value, 0.0);
            if let (Some(a), Some(v)) = (trace.action(t), trace.action_value(t)) {
                let spec = h
                    .action_value(a)
                    .expect("a value is of a continuous action");
                for (k, &y) in v.iter().enumerate() {
                    out[start + k] = Squash::of(spec, k).normalise(y);
                }
            }
        }
    }
}

impl HvilModel {
    /// The model over flat observations of `observation_dim` values.
    pub fn new(
        cfg: HvilConfig,
        hierarchy: Hierarchy,
        observation_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::build(cfg, hierarchy, observation_dim, None, vb)
    }

    /// The model for `schema`'s observations: through convolutional encoders when they are
    /// images.
    pub fn for_schema(
        cfg: HvilConfig,
        hierarchy: Hierarchy,
        schema: &Schema,
        vb: VarBuilder,
    ) -> Result<Self> {
        let od = schema.observation_dim();
        Self::build(cfg, hierarchy, od, schema.observation_shape(), vb)
    }

    fn build(
        cfg: HvilConfig,
        hierarchy: Hierarchy,
        observation_dim: usize,
        shape: Option<ObservationShape>,
        vb: VarBuilder,
    ) -> Result<Self> {
        let ctx = 2 * cfg.lstm_hidden;
        let na = hierarchy.num_actions();
        // Encoders first: flat observations create none, so their weights are drawn as before.
        let mut generator_encoders = Vec::new();
        let mut encoder_of = Vec::new();
        let mut posterior_encoder = None;
        if let Some(shape) = shape {
            let root = hierarchy.root();
            if let Some(local) = &cfg.option_encoder {
                let vb = vb.pp("generator");
                generator_encoders.push(ConvEncoder::new(&cfg.conv, shape, vb.pp("encoder"))?);
                generator_encoders.push(ConvEncoder::cropped(
                    &local.conv,
                    local.crop,
                    shape,
                    vb.pp("option_encoder"),
                )?);
                encoder_of = (0..hierarchy.procedures().len())
                    .map(|k| usize::from(k != root))
                    .collect();
            } else if cfg.shared_encoder {
                let vb = vb.pp("generator").pp("encoder");
                generator_encoders.push(ConvEncoder::new(&cfg.conv, shape, vb)?);
                encoder_of = vec![0; hierarchy.procedures().len()];
            } else {
                for p in hierarchy.procedures() {
                    let vb = vb.pp("generator").pp(&p.name).pp("encoder");
                    generator_encoders.push(ConvEncoder::new(&cfg.conv, shape, vb)?);
                }
                encoder_of = (0..hierarchy.procedures().len()).collect();
            }
            let vb = vb.pp("posterior").pp("encoder");
            posterior_encoder = Some(ConvEncoder::new(&cfg.conv, shape, vb)?);
        }
        let obs_width = generator_encoders
            .first()
            .map_or(observation_dim, ConvEncoder::out_dim);
        let width_of = |k: usize| {
            encoder_of
                .get(k)
                .map_or(observation_dim, |&e| generator_encoders[e].out_dim())
        };
        let mut generator = Vec::new();
        let mut posterior = Vec::new();
        for (k, p) in hierarchy.procedures().iter().enumerate() {
            let f = executor::frame_feature_dim(&hierarchy, k);
            let choices = p.num_choices();
            let args = callee_arg_sizes(&hierarchy, k);
            let values = callee_values(&hierarchy, k);
            generator.push(Php::new(
                f + width_of(k),
                (cfg.php_hidden, cfg.php_linear),
                choices,
                &args,
                (&values, cfg.value_std),
                vb.pp("generator").pp(&p.name),
            )?);
            posterior.push(Php::new(
                f + ctx,
                (cfg.php_hidden, cfg.php_linear),
                choices,
                &args,
                (&[], cfg.value_std),
                vb.pp("posterior").pp(&p.name),
            )?);
        }
        let lin = lstm_input_dim(na, action_extra(&hierarchy), obs_width);
        Ok(HvilModel {
            generator_encoders,
            encoder_of,
            posterior_encoder,
            lstm_fwd: LstmLayer::new(lin, cfg.lstm_hidden, vb.pp("posterior").pp("lstm_fwd"))?,
            lstm_bwd: LstmLayer::new(lin, cfg.lstm_hidden, vb.pp("posterior").pp("lstm_bwd"))?,
            cfg,
            hierarchy,
            observation_dim,
            generator,
            posterior,
        })
    }

    /// Posterior context `b` of packed traces: `x` is `rows × lstm_input_dim` → `rows × 2H`.
    pub fn context(&self, x: &Tensor, seqs: &[Seq]) -> Result<Tensor> {
        let f = self.lstm_fwd.forward(x, seqs, false)?;
        let b = self.lstm_bwd.forward(x, seqs, true)?;
        Tensor::cat(&[f, b], 1)
    }

    /// Posterior context of a packed batch, with gradient: computed once, read (as values) by
    /// the sampler and (as a tensor) by the loss.
    pub fn packed_context(&self, packed: &Packed) -> Result<Tensor> {
        let lin = packed.lstm_inputs.len() / packed.rows;
        let x = Tensor::from_slice(&packed.lstm_inputs, (packed.rows, lin), &Device::Cpu)?;
        let Some(enc) = &self.posterior_encoder else {
            return self.context(&x, &packed.seqs);
        };
        // The rows' observations replaced by their embeddings.
        let (a1, od) = (self.hierarchy.num_actions() + 1, self.observation_dim);
        let obs = Tensor::from_slice(&packed.observations, (packed.rows, od), &Device::Cpu)?;
        let x = Tensor::cat(
            &[
                x.narrow(1, 0, a1)?,
                enc.forward(&obs)?,
                x.narrow(1, a1 + od, lin - a1 - od)?,
            ],
            1,
        )?;
        self.context(&x, &packed.seqs)
    }

    /// The generator's input for procedure `k`'s decisions at `rows` of `obs` (`rows_all ×
    /// observation_dim`): the observations, or their embeddings. `shared` is
    /// [`HvilModel::shared_embedding`] of `obs`, computed once for all procedures.
    pub fn generator_obs(
        &self,
        k: usize,
        obs: &Tensor,
        rows: &Tensor,
        shared: Option<&Tensor>,
    ) -> Result<Tensor> {
        match (self.generator_encoders.len(), shared) {
            (0, _) => obs.index_select(rows, 0),
            (1, Some(e)) => e.index_select(rows, 0),
            (1, None) => self.generator_encoders[0].forward(&obs.index_select(rows, 0)?),
            _ => self.generator_encoders[self.encoder_of[k]].forward(&obs.index_select(rows, 0)?),
        }
    }

    /// The shared generator encoder's embedding of every row of `obs` (`None` unless the
    /// procedures share one).
    pub fn shared_embedding(&self, obs: &Tensor) -> Result<Option<Tensor>> {
        match self.generator_encoders.as_slice() {
            [e] => e.forward(obs).map(Some),
            _ => Ok(None),
        }
    }

    /// Plain-Rust copies of the weights, for sampling, serving and evaluation.
    pub fn to_cpu(&self) -> Result<CpuHvil> {
        Ok(CpuHvil {
            generator: self
                .generator
                .iter()
                .map(Php::to_cpu)
                .collect::<Result<_>>()?,
            posterior: self
                .posterior
                .iter()
                .map(Php::to_cpu)
                .collect::<Result<_>>()?,
            generator_encoders: self
                .generator_encoders
                .iter()
                .map(ConvEncoder::to_cpu)
                .collect::<Result<_>>()?,
            encoder_of: self.encoder_of.clone(),
            posterior_encoder: self
                .posterior_encoder
                .as_ref()
                .map(ConvEncoder::to_cpu)
                .transpose()?,
            lstm_split: (
                self.hierarchy.num_actions() + 1,
                self.observation_dim,
                lstm_input_dim(
                    self.hierarchy.num_actions(),
                    action_extra(&self.hierarchy),
                    self.observation_dim,
                ),
            ),
            lstm_fwd: self.lstm_fwd.to_cpu()?,
            lstm_bwd: self.lstm_bwd.to_cpu()?,
        })
    }
}

/// The model's weights as plain vectors.
#[derive(Debug, Clone)]
pub struct CpuHvil {
    pub generator: Vec<CpuPhp>,
    pub posterior: Vec<CpuPhp>,
    /// The generator's encoders (none, one shared, or one per procedure).
    pub generator_encoders: Vec<CpuConv>,
    /// Per procedure, its encoder's index in `generator_encoders` (empty: none).
    pub encoder_of: Vec<usize>,
    posterior_encoder: Option<CpuConv>,
    /// `(A + 1, observation_dim, row width)`: where a raw LSTM input row holds its
    /// observation.
    lstm_split: (usize, usize, usize),
    lstm_fwd: CpuLstm,
    lstm_bwd: CpuLstm,
}

impl CpuHvil {
    /// Posterior context of packed traces (`x`: [`Packed::lstm_inputs`]; `rows × 2H`,
    /// row-major), without gradient.
    pub fn context(&self, x: &[f32], seqs: &[Seq]) -> Vec<f32> {
        let embedded;
        let x = match &self.posterior_encoder {
            None => x,
            Some(enc) => {
                let (a1, od, width) = self.lstm_split;
                embedded = x
                    .chunks_exact(width)
                    .flat_map(|r| {
                        let mut row = r[..a1].to_vec();
                        row.extend(enc.embed(&r[a1..a1 + od]));
                        row.extend_from_slice(&r[a1 + od..]);
                        row
                    })
                    .collect::<Vec<f32>>();
                &embedded
            }
        };
        let f = self.lstm_fwd.run(x, seqs, false);
        let b = self.lstm_bwd.run(x, seqs, true);
        let hd = self.lstm_fwd.hidden;
        let rows = f.len() / hd;
        let mut out = Vec::with_capacity(rows * 2 * hd);
        for r in 0..rows {
            out.extend_from_slice(&f[r * hd..(r + 1) * hd]);
            out.extend_from_slice(&b[r * hd..(r + 1) * hd]);
        }
        out
    }
}

/// The traces of a batch, packed row after row.
pub struct Packed {
    pub seqs: Vec<Seq>,
    /// Per row: the step's action and, for a continuous one, its value (`None` at the final
    /// step).
    pub actions: Vec<Option<(crate::domain::ActionId, Option<Vec<f32>>)>>,
    /// `rows × observation_dim`.
    pub observations: Vec<f32>,
    /// `rows × lstm_input_dim`.
    pub lstm_inputs: Vec<f32>,
    pub rows: usize,
}

impl Packed {
    /// The rows of this packing that a packing of its traces each repeated `k` times (`t₀ ×
    /// k, t₁ × k, …`) reads, row by row: what gathers this packing's context for that one.
    pub fn repeated_rows(&self, k: usize) -> Vec<u32> {
        self.seqs
            .iter()
            .flat_map(|q| std::iter::repeat_n(q.start as u32..(q.start + q.len) as u32, k))
            .flatten()
            .collect()
    }

    pub fn new(traces: &[&Trace], h: &Hierarchy) -> Self {
        let mut seqs = Vec::with_capacity(traces.len());
        let mut actions = Vec::new();
        let mut observations = Vec::new();
        let mut lstm_inputs = Vec::new();
        let mut rows = 0;
        for t in traces {
            seqs.push(Seq {
                start: rows,
                len: t.len(),
            });
            rows += t.len();
            observations.extend_from_slice(t.observations());
            push_lstm_inputs(t, h, &mut lstm_inputs);
            actions.extend((0..t.len()).map(|s| {
                t.action(s)
                    .map(|a| (a, t.action_value(s).map(<[f32]>::to_vec)))
            }));
        }
        Packed {
            seqs,
            actions,
            observations,
            lstm_inputs,
            rows,
        }
    }
}
