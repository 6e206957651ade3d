//! `hg-dagger-q` as a training job and a served policy: hg-DAgger/Q with the environment on
//! the client's side (issue 17, item 3).
//!
//! **What a job trains on.** Its dataset's hierarchy must be two levels, root → options →
//! actions ([`Shape`]). The meta-controller (a classifier over the root's callees) learns the
//! high-level labels: every step of the annotated demonstrations with the option in force
//! there, and the teacher's high-level labels of recorded rollouts (feedback). Each option's
//! Q-network learns, by Double DQN over prioritized replay, from the transitions of the
//! dataset's recorded sessions whose client sent the environment's reward
//! ([`crate::store::experience`]): `(s_t, a_t, r_t, s_{t+1})` under the option in force at
//! `t`, the reward being **the reward the client sent**. The server cannot evaluate a
//! client's subgoal test, but the client can: each step's answer names the option in force
//! (`stack`), so a client that knows its subgoals sends the option's pseudo-reward (Le et
//! al.'s +1 on reaching the subgoal), and one that does not sends the task's reward. A
//! transition does not bootstrap when the client said the episode ended (`terminated`) or
//! when the option's segment ended there (the meta-controller chose another option at
//! `s_{t+1}`): an option's value is its return within its own segment, as in Algorithm 3.
//!
//! **Hierarchical guidance** (Algorithm 3, lines 19–22): a session's segments enter their
//! options' buffers up to the first root decision the teacher's high-level labels correct;
//! a session without high-level labels enters whole (no teacher has said its meta-controller
//! went wrong).
//!
//! **The training loop** is the shared one ([`crate::learn::train`]): a batch of
//! `batch_size` training items (demonstrations, then labelled or experienced rollouts) gives
//! the meta-controller's cross-entropy on their labels; every batch also draws
//! `model.learning.batch` transitions from each option's buffer by priority and adds the
//! importance-weighted Huber loss of their Double-DQN targets (scaled by the batch's items).
//! The TD errors update the priorities once the batch is done; the target networks are copied
//! from the online ones every `model.learning.target_sync` batches. Adam's step size is the
//! job's `learning_rate`. Exploration (`model.exploration`), freezing (`model.freeze`) and
//! `option_steps` are the in-process learner's: a job does not act, the clients do.
//!
//! **Checkpoints**: the weights and Adam's moments as for every job, plus the target
//! networks, each buffer's priorities and the batch counter. The buffers' transitions are
//! rebuilt from the stored data (the recorded sessions and their rewards) when the job
//! resumes, in the same order, so the priorities fit them again.
//!
//! **Serving**: at every step the meta-controller picks an option from the observation (the
//! server knows no termination test, so it is consulted each step and the option in force
//! changes when it picks another one: a root decision is recorded only then), and the option
//! acts greedily on its Q-values — ε-greedily only when the session asked for `epsilon`. The
//! policy never terminates by itself: the client ends the episode (`terminated` on a step,
//! or `/finish`).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;

use super::dqn::{argmax, double_dqn_targets, weighted_huber, QNet};
use super::meta::MetaNet;
use super::replay::{PrioritizedReplay, Transition};
use super::HgqConfig;
use crate::domain::{ActionId, Callee, FieldError, Hierarchy, ProcId, Schema, Trace};
use crate::learn::algorithm::{
    parse_model, AlgorithmModule, Footprint, Learner, LearnerInput, LossOut, ModelInput,
    ServedModel,
};
use crate::learn::api::{RolloutState, StepResult, MAX_ROLLOUT_STEPS};
use crate::learn::feedback::LabelledRollout;
use crate::learn::params::Params;
use crate::policy::executor::{Choice, Frame, RecordedDecision};

/// The name jobs and policies carry.
pub const NAME: &str = "hg-dagger-q";

/// The two levels hg-DAgger/Q needs: the root calls options only, each option takes actions
/// only (none with an argument or a continuous value).
#[derive(Debug, Clone, PartialEq)]
pub struct Shape {
    pub root: ProcId,
    /// Per root callee: the option's procedure and the actions its callees take.
    pub options: Vec<(ProcId, Vec<ActionId>)>,
}

impl Shape {
    /// The shape of `h`, or why it is not one (pointer relative to the hierarchy).
    pub fn of(h: &Hierarchy) -> Result<Shape, FieldError> {
        let root = h.root();
        let r = h.procedure(root);
        let bad = |m: String| Err(FieldError::new("", m));
        let mut options = Vec::new();
        for &c in &r.callees {
            let Callee::Proc(p) = c else {
                return bad(format!(
                    "{NAME} needs a root that calls options only: {:?} calls action {:?}",
                    r.name,
                    h.callee_name(c)
                ));
            };
            if p == root || h.callee_arg_size(c) != 0 {
                return bad(format!(
                    "{NAME}'s options take no argument and are not the root: {:?}",
                    h.procedure(p).name
                ));
            }
            let mut actions = Vec::new();
            for &a in &h.procedure(p).callees {
                match a {
                    Callee::Action(a)
                        if h.callee_arg_size(Callee::Action(a)) == 0
                            && h.action_value(a).is_none() =>
                    {
                        actions.push(a)
                    }
                    _ => {
                        return bad(format!(
                            "{NAME}'s options take discrete actions without arguments only: \
                             option {:?} calls {:?}",
                            h.procedure(p).name,
                            h.callee_name(a)
                        ))
                    }
                }
            }
            options.push((p, actions));
        }
        if options.is_empty() {
            return bad(format!("{NAME} needs a root with at least one option"));
        }
        Ok(Shape { root, options })
    }
}

/// The `hg-dagger-q` algorithm.
pub struct HgqAlgorithm;

fn config(model: Option<&serde_json::Value>) -> Result<HgqConfig, FieldError> {
    parse_model::<HgqConfig>(model)
}

impl AlgorithmModule for HgqAlgorithm {
    fn name(&self) -> &'static str {
        NAME
    }
    fn needs_hierarchy(&self) -> bool {
        true
    }
    fn learns_labels(&self) -> bool {
        true
    }
    fn learns_experience(&self) -> bool {
        true
    }
    fn check_job(
        &self,
        validation_split: f64,
        hierarchy: Option<&Hierarchy>,
    ) -> Result<(), FieldError> {
        if validation_split > 0.0 {
            return Err(FieldError::new(
                "/config/validation_split",
                format!(
                    "must be 0 for {NAME}: its policies never terminate by themselves (the \
                     client ends the episode), so exact match on held-out demonstrations \
                     cannot rank them"
                ),
            ));
        }
        if let Some(h) = hierarchy {
            Shape::of(h).map_err(|e| e.under("/hierarchy"))?;
        }
        Ok(())
    }
    fn check_model(&self, model: Option<&serde_json::Value>) -> Result<(), FieldError> {
        config(model).map(|_| ())
    }
    fn footprint(
        &self,
        model: Option<&serde_json::Value>,
        schema: &Schema,
        hierarchy: Option<&Hierarchy>,
    ) -> Result<Footprint, FieldError> {
        let cfg = config(model)?;
        cfg.check(schema)?;
        let options = hierarchy
            .map(|h| h.procedure(h.root()).callees.len())
            .unwrap_or(1) as u64;
        let (me, ma, mw) = Footprint::observations(&cfg.meta.conv, schema, 1);
        let meta = me
            + Footprint::dense(mw, cfg.meta.hidden as u64)
            + Footprint::dense(cfg.meta.hidden as u64, options);
        let qs = cfg.q.input_schema(schema);
        let (qe, qa, qw) = Footprint::observations(&cfg.q.conv, &qs, 1);
        let actions = schema.num_actions() as u64;
        let q = qe
            + Footprint::dense(qw, cfg.q.hidden as u64)
            + Footprint::dense(cfg.q.hidden as u64, actions);
        // Online and target networks per option; the replay's draws are activations of
        // `learning.batch` rows per option on top of the items'.
        Ok(Footprint {
            params: meta + 2 * options * q,
            per_step: ma
                + mw
                + 2 * cfg.meta.hidden as u64
                + options * (qa + qw + 2 * cfg.q.hidden as u64) * cfg.learning.batch as u64,
            widest: "q/hidden",
        })
    }
    fn learner<'a>(&self, input: LearnerInput<'a>) -> Result<Box<dyn Learner + 'a>> {
        Ok(Box::new(HgqLearner::new(input)?))
    }
    fn load(&self, input: ModelInput<'_>) -> Result<Box<dyn ServedModel>> {
        let cfg: HgqConfig = serde_json::from_value(input.model.clone())
            .context("decoding the hg-dagger-q model")?;
        let spec = input
            .hierarchy
            .context("an hg-dagger-q policy has a hierarchy")?;
        let h = Hierarchy::new(spec.clone(), input.schema).map_err(|e| anyhow::anyhow!("{e}"))?;
        let shape = Shape::of(&h).map_err(|e| anyhow::anyhow!("{}", e.message))?;
        let nets = Nets::new(&cfg, input.schema, shape.options.len(), input.vb)?;
        Ok(Box::new(ServedHgq {
            cfg,
            schema: input.schema.clone(),
            h,
            shape,
            nets,
        }))
    }
}

/// The meta-controller and one Q-network per option, under one builder.
struct Nets {
    meta: MetaNet,
    options: Vec<QNet>,
}

impl Nets {
    fn new(cfg: &HgqConfig, schema: &Schema, options: usize, vb: VarBuilder) -> Result<Nets> {
        let meta = MetaNet::new(&cfg.meta, schema, options, vb.pp("meta"))?;
        let options = (0..options)
            .map(|g| QNet::new(&cfg.q, schema, vb.pp(format!("option{g}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Nets { meta, options })
    }
}

/// The meta-controller's labels of an annotated trace: every step's observation with the
/// option in force when its action was taken.
pub fn trace_labels(h: &Hierarchy, trace: &Trace) -> Result<Vec<(Arc<[f32]>, usize)>> {
    if trace.annotation().is_none() {
        return Ok(Vec::new());
    }
    let choices = crate::policy::replay_annotation(h, trace)
        .map_err(|e| anyhow::anyhow!("annotation{}: {}", e.pointer, e.message))?;
    let mut out = Vec::new();
    let mut option = None;
    for (t, cs) in choices.iter().enumerate() {
        for c in cs {
            match (option, *c) {
                (None, Choice::Call { callee, .. }) => option = Some(callee),
                (None, Choice::Terminate) => {}
                (Some(_), Choice::Terminate) => option = None,
                (Some(g), Choice::Call { .. }) => {
                    out.push((Arc::from(trace.observation(t)), g));
                }
            }
        }
    }
    Ok(out)
}

/// Per step of a recorded rollout: the option in force when its action was taken (`None`: no
/// action under an option), and the index of the root decision that chose it.
fn options_in_force(l: &LabelledRollout) -> Vec<Option<(usize, usize)>> {
    let mut cur: Option<(usize, usize)> = None;
    let mut roots = 0;
    l.rollout
        .steps
        .iter()
        .map(|s| {
            let mut acted = false;
            for d in &s.decisions {
                if d.depth == 0 {
                    cur = match d.choice {
                        Choice::Call { callee, .. } => Some((callee, roots)),
                        Choice::Terminate => None,
                    };
                    roots += 1;
                } else {
                    acted = true;
                }
            }
            cur.filter(|_| acted && s.action.is_some())
        })
        .collect()
}

/// The meta-controller's labels of a labelled rollout: the teacher's choices at root decisions.
fn rollout_labels(l: &LabelledRollout, options: usize) -> Vec<(Arc<[f32]>, usize)> {
    l.labels
        .iter()
        .filter_map(|lab| {
            let d = l.rollout.decision(lab.at)?;
            match lab.choice {
                Choice::Call { callee, .. } if d.depth == 0 && callee < options => Some((
                    Arc::from(l.rollout.steps[lab.at.step].observation.as_slice()),
                    callee,
                )),
                _ => None,
            }
        })
        .collect()
}

/// The first root decision (counted in execution order) that the teacher's high-level labels
/// correct: experience from its segment on stays out (hierarchical guidance).
fn first_disagreement(l: &LabelledRollout) -> Option<usize> {
    let roots: Vec<_> = l.rollout.high_level();
    l.labels
        .iter()
        .filter_map(|lab| {
            let k = roots.iter().position(|&r| r == lab.at)?;
            let d = l.rollout.decision(lab.at)?;
            (d.choice != lab.choice).then_some(k)
        })
        .min()
}

/// The transitions a rollout's rewards give each option, after hierarchical guidance.
pub fn transitions(
    cfg: &HgqConfig,
    schema: &Schema,
    shape: &Shape,
    l: &LabelledRollout,
) -> Vec<(usize, Transition)> {
    let in_force = options_in_force(l);
    let cut = first_disagreement(l).unwrap_or(usize::MAX);
    let steps = &l.rollout.steps;
    let prepare = |o: &[f32]| -> Arc<[f32]> { Arc::from(cfg.q.prepare(schema, o)) };
    let mut out = Vec::new();
    for r in &l.rewards {
        let (k, next) = (r.step, r.step + 1);
        let (Some(Some((g, root))), Some(n)) = (in_force.get(k), steps.get(next)) else {
            continue;
        };
        let Some(action) = steps[k].action else {
            continue;
        };
        if *root >= cut || *g >= shape.options.len() || action >= schema.num_actions() {
            continue;
        }
        let segment_over = in_force
            .get(next)
            .copied()
            .flatten()
            .is_none_or(|(g2, root2)| g2 != *g || root2 != *root);
        out.push((
            *g,
            Transition {
                obs: prepare(&steps[k].observation),
                action,
                reward: r.reward,
                next: prepare(&n.observation),
                done: r.terminal || segment_over,
            },
        ));
    }
    out
}

/// The target networks: their own parameter store, copied from the online one.
struct Targets {
    params: Params,
    nets: Vec<QNet>,
}

/// An hg-dagger-q job's learner.
struct HgqLearner {
    cfg: HgqConfig,
    params: Params,
    nets: Nets,
    targets: Mutex<Targets>,
    /// The targets have been copied from the online networks (after a warm start or a resume).
    synced: AtomicBool,
    replay: Mutex<Vec<PrioritizedReplay>>,
    /// Batches done (the target networks' clock, and β's).
    batches: AtomicU64,
    /// The meta-controller's labels, per training item.
    items: Vec<Vec<(Arc<[f32]>, usize)>>,
    obs_dim: usize,
    q_dim: usize,
}

impl HgqLearner {
    fn new(input: LearnerInput<'_>) -> Result<HgqLearner> {
        let cfg = config(input.model).map_err(|e| anyhow::anyhow!("model{e}"))?;
        let h = input.hierarchy.context("hg-dagger-q needs a hierarchy")?;
        let shape = Shape::of(h).map_err(|e| anyhow::anyhow!("hierarchy: {}", e.message))?;
        let n = shape.options.len();
        let nets = Nets::new(&cfg, input.schema, n, input.vb.clone())?;
        let (tparams, tvb) = Params::seeded(0);
        let tnets = (0..n)
            .map(|g| QNet::new(&cfg.q, input.schema, tvb.pp(format!("option{g}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut items = Vec::new();
        for t in &input.traces {
            items.push(trace_labels(h, t)?);
        }
        let mut replay: Vec<PrioritizedReplay> = (0..n)
            .map(|_| PrioritizedReplay::new(cfg.replay.clone()))
            .collect();
        for l in input.labelled {
            items.push(rollout_labels(l, n));
            for (g, t) in transitions(&cfg, input.schema, &shape, l) {
                replay[g].push(t);
            }
        }
        let q_dim = cfg.q.input_schema(input.schema).observation_dim();
        Ok(HgqLearner {
            params: input.params,
            nets,
            targets: Mutex::new(Targets {
                params: tparams,
                nets: tnets,
            }),
            synced: AtomicBool::new(false),
            replay: Mutex::new(replay),
            batches: AtomicU64::new(0),
            items,
            obs_dim: input.schema.observation_dim(),
            q_dim,
            cfg,
        })
    }

    fn sync_targets(&self) -> Result<()> {
        let t = self.targets.lock().unwrap();
        t.params.load(&self.params.tensors())?;
        self.synced.store(true, Ordering::Release);
        Ok(())
    }

    /// The meta-controller's summed cross-entropy on the items' labels.
    fn meta_loss(&self, batch: &[usize]) -> Result<Option<Tensor>> {
        let labels: Vec<&(Arc<[f32]>, usize)> =
            batch.iter().flat_map(|&i| self.items[i].iter()).collect();
        if labels.is_empty() {
            return Ok(None);
        }
        let flat: Vec<f32> = labels.iter().flat_map(|(o, _)| o.iter().copied()).collect();
        let x = Tensor::from_vec(flat, (labels.len(), self.obs_dim), &Device::Cpu)?;
        let lp = candle_nn::ops::log_softmax(&self.nets.meta.forward(&x)?, 1)?;
        let t: Vec<u32> = labels.iter().map(|(_, g)| *g as u32).collect();
        let t = Tensor::from_vec(t, (labels.len(), 1), &Device::Cpu)?;
        Ok(Some((lp.gather(&t, 1)?.sum_all()? * -1.0)?))
    }
}

impl Learner for HgqLearner {
    fn params(&self) -> &Params {
        &self.params
    }

    fn loss(&self, batch: &[usize], rng: &mut rand::rngs::StdRng) -> Result<LossOut> {
        if !self.synced.load(Ordering::Acquire) {
            self.sync_targets()?;
        }
        let mut loss = self.meta_loss(batch)?;
        let mut updates = Vec::new();
        let l = &self.cfg.learning;
        let beta = self
            .cfg
            .replay
            .beta_at(self.batches.load(Ordering::Relaxed));
        for g in 0..self.nets.options.len() {
            let drawn = {
                let replay = self.replay.lock().unwrap();
                if replay[g].is_empty() {
                    continue;
                }
                let b = replay[g].sample(l.batch, beta, rng);
                let ts: Vec<Transition> = b
                    .indices
                    .iter()
                    .map(|&i| replay[g].get(i).clone())
                    .collect();
                (b, ts)
            };
            let (b, ts) = drawn;
            let next: Vec<&[f32]> = ts.iter().map(|t| &*t.next).collect();
            let online_next = self.nets.options[g].values(&next)?;
            let target_next = self.targets.lock().unwrap().nets[g].values(&next)?;
            let rewards: Vec<f32> = ts.iter().map(|t| t.reward).collect();
            let done: Vec<bool> = ts.iter().map(|t| t.done).collect();
            let y = double_dqn_targets(&rewards, &done, &online_next, &target_next, l.gamma as f32);
            let flat: Vec<f32> = ts.iter().flat_map(|t| t.obs.iter().copied()).collect();
            let x = Tensor::from_vec(flat, (ts.len(), self.q_dim), &Device::Cpu)?;
            let actions: Vec<usize> = ts.iter().map(|t| t.action).collect();
            let q = self.nets.options[g].forward(&x)?;
            let (huber, td) = weighted_huber(&q, &actions, &y, &b.weights)?;
            let huber = (huber * batch.len() as f64)?;
            loss = Some(match loss {
                Some(acc) => (acc + huber)?,
                None => huber,
            });
            let mut packed = Vec::with_capacity(2 * td.len());
            for (&i, &d) in b.indices.iter().zip(&td) {
                packed.push(i as f32);
                packed.push(d);
            }
            updates.push((g, packed));
        }
        let loss = match loss {
            Some(l) => l,
            // Nothing to learn in this batch: a zero that still reaches every parameter.
            None => Tensor::zeros((), candle_core::DType::F32, &Device::Cpu)?,
        };
        let report = f64::from(loss.to_scalar::<f32>()?);
        Ok(LossOut {
            loss,
            report,
            updates,
        })
    }

    fn apply(&self, updates: Vec<(usize, Vec<f32>)>) {
        {
            let mut replay = self.replay.lock().unwrap();
            for (g, packed) in updates {
                let (idx, td): (Vec<usize>, Vec<f32>) =
                    packed.chunks(2).map(|p| (p[0] as usize, p[1])).unzip();
                replay[g].update(&idx, &td);
            }
        }
        let done = self.batches.fetch_add(1, Ordering::Relaxed) + 1;
        if done.is_multiple_of(self.cfg.learning.target_sync.max(1)) {
            // A copy of tensors that exist: it cannot fail but for a shape mismatch, which
            // `new` rules out.
            self.sync_targets()
                .expect("the target networks take the online weights");
        }
    }

    fn model_config(&self) -> serde_json::Value {
        serde_json::to_value(&self.cfg).expect("a model configuration serialises")
    }

    fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out: HashMap<String, Tensor> = self
            .targets
            .lock()
            .unwrap()
            .params
            .tensors()
            .into_iter()
            .map(|(k, v)| (format!("target.{k}"), v))
            .collect();
        for (g, r) in self.replay.lock().unwrap().iter().enumerate() {
            let (masses, max) = r.priorities();
            let mut v = vec![max];
            v.extend(masses);
            let n = v.len();
            out.insert(
                format!("priorities.{g}"),
                Tensor::from_vec(v, n, &Device::Cpu)?,
            );
        }
        let b = self.batches.load(Ordering::Relaxed);
        out.insert(
            "batches".into(),
            Tensor::from_vec(vec![(b >> 32) as u32, b as u32], 2, &Device::Cpu)?,
        );
        Ok(out)
    }

    fn load_state(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let targets: HashMap<String, Tensor> = tensors
            .iter()
            .filter_map(|(k, v)| Some((k.strip_prefix("target.")?.to_string(), v.clone())))
            .collect();
        self.targets.lock().unwrap().params.load(&targets)?;
        self.synced.store(true, Ordering::Release);
        let mut replay = self.replay.lock().unwrap();
        for (g, r) in replay.iter_mut().enumerate() {
            let v: Vec<f64> = tensors
                .get(&format!("priorities.{g}"))
                .with_context(|| format!("the checkpoint lacks option {g}'s priorities"))?
                .to_vec1()?;
            if v.is_empty() || !r.set_priorities(&v[1..], v[0]) {
                bail!(
                    "option {g}'s replay holds {} transitions, the checkpoint's priorities {}: \
                     the stored experience changed",
                    r.len(),
                    v.len().saturating_sub(1)
                );
            }
        }
        let b: Vec<u32> = tensors
            .get("batches")
            .context("the checkpoint lacks the batch count")?
            .to_vec1()?;
        anyhow::ensure!(b.len() == 2, "a bad batch count in the checkpoint");
        self.batches
            .store((u64::from(b[0]) << 32) | u64::from(b[1]), Ordering::Relaxed);
        Ok(())
    }
}

/// A trained hg-dagger-q policy.
struct ServedHgq {
    cfg: HgqConfig,
    schema: Schema,
    h: Hierarchy,
    shape: Shape,
    nets: Nets,
}

impl ServedModel for ServedHgq {
    fn hierarchy(&self) -> Option<&Hierarchy> {
        Some(&self.h)
    }

    fn start(&self, task: &[f32]) -> RolloutState {
        RolloutState::Options {
            task: task.to_vec(),
            option: None,
            calls: 0,
            option_steps: 0,
            last_action: None,
            steps: 0,
            done: false,
            epsilon: 0.0,
        }
    }

    fn check_state(&self, state: &RolloutState) -> Result<()> {
        let RolloutState::Options {
            task,
            option,
            last_action,
            steps,
            epsilon,
            ..
        } = state
        else {
            bail!("the state is of another kind of policy");
        };
        anyhow::ensure!(
            task.len() == self.schema.task_dim() && task.iter().all(|v| v.is_finite()),
            "the state's task does not fit the policy"
        );
        anyhow::ensure!(
            option.is_none_or(|g| g < self.shape.options.len()),
            "the state's option does not fit the policy"
        );
        anyhow::ensure!(
            match (option, last_action) {
                (Some(g), Some(c)) => *c < self.shape.options[*g].1.len(),
                (_, None) => true,
                (None, Some(_)) => false,
            },
            "the state's last action does not fit the policy"
        );
        anyhow::ensure!(*steps <= MAX_ROLLOUT_STEPS, "step count beyond its limit");
        anyhow::ensure!((0.0..=1.0).contains(epsilon), "a bad epsilon in the state");
        Ok(())
    }

    fn step(
        &self,
        state: &mut RolloutState,
        observation: &[f32],
        record: Option<&mut Vec<RecordedDecision>>,
        noise: Option<&mut dyn rand::RngCore>,
    ) -> Result<StepResult> {
        let RolloutState::Options {
            task,
            option,
            calls,
            option_steps,
            last_action,
            steps,
            done,
            epsilon,
        } = state
        else {
            bail!("the state is of another kind of policy");
        };
        anyhow::ensure!(!*done, "the episode is over");
        anyhow::ensure!(
            *steps < MAX_ROLLOUT_STEPS,
            "the episode exceeded its limit of {MAX_ROLLOUT_STEPS} steps"
        );
        let mut decisions = Vec::new();
        let g = argmax(&self.nets.meta.logits(observation)?);
        if *option != Some(g) {
            decisions.push(RecordedDecision {
                depth: 0,
                frame: Frame {
                    proc: self.shape.root,
                    arg: task.clone(),
                    tau: *calls,
                    last: *option,
                },
                choice: Choice::Call {
                    callee: g,
                    arg: None,
                },
            });
            *calls += 1;
            *option = Some(g);
            *option_steps = 0;
            *last_action = None;
        }
        let (proc, allowed) = &self.shape.options[g];
        let x = self.cfg.q.prepare(&self.schema, observation);
        let q = self.nets.options[g].values(&[&x])?.remove(0);
        let greedy = (0..allowed.len())
            .max_by(|&a, &b| q[allowed[a]].total_cmp(&q[allowed[b]]).then(b.cmp(&a)))
            .expect("an option takes at least one action");
        let c = match noise {
            Some(rng) if *epsilon > 0.0 => {
                if rng.random::<f64>() < *epsilon {
                    rng.random_range(0..allowed.len())
                } else {
                    greedy
                }
            }
            _ => greedy,
        };
        decisions.push(RecordedDecision {
            depth: 1,
            frame: Frame {
                proc: *proc,
                arg: Vec::new(),
                tau: *option_steps,
                last: *last_action,
            },
            choice: Choice::Call {
                callee: c,
                arg: None,
            },
        });
        *option_steps += 1;
        *last_action = Some(c);
        *steps += 1;
        if let Some(r) = record {
            r.extend(decisions);
        }
        Ok(StepResult {
            action: Some(allowed[c]),
            arg: None,
            value: None,
            done: false,
            stack: vec![
                self.h.procedure(self.shape.root).name.clone(),
                self.h.procedure(*proc).name.clone(),
            ],
        })
    }
}

/// Whether the rollouts' experience and labels fit `shape`: `Err` holds the index of the
/// first that does not (an option or action out of range: given on a policy of another
/// hierarchy).
pub fn check_rollouts(
    shape: &Shape,
    schema: &Schema,
    rollouts: &[LabelledRollout],
) -> Result<(), usize> {
    for (i, l) in rollouts.iter().enumerate() {
        for (g, _) in options_in_force(l).into_iter().flatten() {
            if g >= shape.options.len() {
                return Err(i);
            }
        }
        if l.rollout.steps.iter().any(|s| {
            s.action.is_some_and(|a| a >= schema.num_actions())
                || s.observation.len() != schema.observation_dim()
        }) {
            return Err(i);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::feedback::{Label, StepReward};
    use crate::learn::rollout::{DecisionRef, Rollout, RolloutStep};

    fn decision(depth: usize, proc: ProcId, callee: usize) -> RecordedDecision {
        RecordedDecision {
            depth,
            frame: Frame {
                proc,
                arg: Vec::new(),
                tau: 0,
                last: None,
            },
            choice: Choice::Call { callee, arg: None },
        }
    }

    /// Four steps: option 0 for two, then option 1 for two; rewards on every action.
    fn rollout() -> LabelledRollout {
        let step = |o: f32, ds: Vec<RecordedDecision>, a: Option<usize>| RolloutStep {
            observation: vec![o, 0.0],
            action: a,
            decisions: ds,
            value: None,
        };
        let steps = vec![
            step(0.0, vec![decision(0, 0, 0), decision(1, 1, 0)], Some(0)),
            step(1.0, vec![decision(1, 1, 1)], Some(1)),
            step(2.0, vec![decision(0, 0, 1), decision(1, 2, 0)], Some(0)),
            step(3.0, vec![decision(1, 2, 0)], Some(0)),
            step(4.0, vec![], None),
        ];
        LabelledRollout {
            rollout: Rollout {
                task: Vec::new(),
                steps,
                terminated: true,
            },
            labels: Vec::new(),
            rewards: (0..4)
                .map(|k| StepReward {
                    step: k,
                    reward: k as f32,
                    terminal: k == 3,
                })
                .collect(),
        }
    }

    fn shape() -> Shape {
        Shape {
            root: 0,
            options: vec![(1, vec![0, 1]), (2, vec![0, 1])],
        }
    }

    fn cfg() -> HgqConfig {
        HgqConfig {
            q: super::super::dqn::QConfig {
                crop: None,
                ..Default::default()
            },
            ..HgqConfig::default()
        }
    }

    #[test]
    fn a_sessions_rewards_become_transitions_of_the_option_in_force_ending_with_its_segment() {
        let schema = super::super::tests::schema(2, 2);
        let ts = transitions(&cfg(), &schema, &shape(), &rollout());
        let got: Vec<(usize, f32, f32, f32, bool)> = ts
            .iter()
            .map(|(g, t)| (*g, t.obs[0], t.next[0], t.reward, t.done))
            .collect();
        assert_eq!(
            got,
            vec![
                (0, 0.0, 1.0, 0.0, false),
                // Option 1 takes over at step 2: option 0's segment ends here.
                (0, 1.0, 2.0, 1.0, true),
                (1, 2.0, 3.0, 2.0, false),
                // The client said the episode ended.
                (1, 3.0, 4.0, 3.0, true),
            ]
        );
    }

    #[test]
    fn experience_enters_only_up_to_the_first_root_decision_the_teacher_corrects() {
        let schema = super::super::tests::schema(2, 2);
        let mut l = rollout();
        // The teacher agrees with the first root decision and corrects the second.
        l.labels = vec![
            Label {
                at: DecisionRef {
                    step: 0,
                    decision: 0,
                },
                choice: Choice::Call {
                    callee: 0,
                    arg: None,
                },
            },
            Label {
                at: DecisionRef {
                    step: 2,
                    decision: 0,
                },
                choice: Choice::Call {
                    callee: 0,
                    arg: None,
                },
            },
        ];
        let ts = transitions(&cfg(), &schema, &shape(), &l);
        assert_eq!(ts.len(), 2);
        assert!(ts.iter().all(|(g, _)| *g == 0));
        // And the labels train the meta-controller.
        let labels = rollout_labels(&l, 2);
        assert_eq!(labels.len(), 2);
        assert_eq!(labels[1].1, 0);
        assert_eq!(&*labels[1].0, &[2.0, 0.0]);
    }
}
