//! Tests of HVIL's sampling and losses together.

use candle_core::{Device, Tensor, D};
use rand::Rng;

use super::loss::score_weights;
use super::*;
use crate::domain::Hierarchy;
use crate::domain::{ActionSpec, HierarchySpec, ProcedureSpec, Schema, StepSpec, TraceSpec};
use crate::envs::bubblesort;
use crate::learn::params::Params;
use rand::SeedableRng;

fn tiny() -> (Schema, Hierarchy, Vec<Trace>) {
    let a = |n: &str| ActionSpec {
        name: n.into(),
        arg_choices: 0,
    };
    let schema = Schema::new(2, vec![a("l"), a("r")], 1).unwrap();
    let p = |name: &str, calls: &[&str], clocked| ProcedureSpec {
        name: name.into(),
        calls: calls.iter().map(|s| s.to_string()).collect(),
        clocked,
        arg_size: 0,
    };
    let spec = HierarchySpec {
        root: "top".into(),
        procedures: vec![
            p("top", &["pair", "r"], true),
            p("pair", &["l", "r"], false),
        ],
    };
    let h = Hierarchy::new(spec, &schema).unwrap();
    let trace = |acts: &[&str]| {
        let mut steps: Vec<StepSpec> = acts
            .iter()
            .enumerate()
            .map(|(i, a)| StepSpec {
                observation: vec![i as f32 * 0.1, 1.0 - i as f32 * 0.2],
                action: Some(a.to_string()),
                arg: None,
            })
            .collect();
        steps.push(StepSpec {
            observation: vec![0.5, 0.5],
            action: None,
            arg: None,
        });
        Trace::parse(
            TraceSpec {
                task: vec![acts.len() as f32],
                steps,
                annotation: None,
            },
            &schema,
        )
        .unwrap()
    };
    let traces = vec![trace(&["l", "r", "r"]), trace(&["r", "l", "l", "r"])];
    (schema, h, traces)
}

fn sampled(model: &HvilModel, traces: &[Trace], seed: u64) -> (Packed, BatchDecisions) {
    let refs: Vec<&Trace> = traces.iter().collect();
    let packed = Packed::new(&refs, model.hierarchy.num_actions());
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let cpu = model.to_cpu().unwrap();
    let none = vec![None; refs.len()];
    let ctx = model.packed_context(&packed).unwrap();
    let ctx = ctx.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let d = sample_batch(model, &cpu, &refs, &packed, &ctx, &mut rng, &none).unwrap();
    (packed, d)
}

#[test]
fn the_analytic_kl_is_non_negative_and_zero_when_q_equals_p() {
    let dev = Device::Cpu;
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let logits = |rng: &mut rand::rngs::StdRng| {
        let v: Vec<f32> = (0..40).map(|_| rng.random_range(-3.0..3.0)).collect();
        candle_nn::ops::log_softmax(&Tensor::from_vec(v, (8, 5), &dev).unwrap(), D::Minus1).unwrap()
    };
    let (q, p) = (logits(&mut rng), logits(&mut rng));
    let kl = analytic_kl(&q, &p).unwrap().to_vec1::<f32>().unwrap();
    assert!(kl.iter().all(|&k| k >= 0.0), "{kl:?}");
    assert!(kl.iter().any(|&k| k > 1e-3));
    let same = analytic_kl(&q, &q).unwrap().to_vec1::<f32>().unwrap();
    assert!(same.iter().all(|&k| k.abs() < 1e-6), "{same:?}");
    // A masked choice (q = 0 there) contributes nothing, not NaN.
    let masked = Tensor::new(&[[0.0f32, MASKED, 0.0]], &dev).unwrap();
    let lq = candle_nn::ops::log_softmax(&masked, D::Minus1).unwrap();
    let lp = candle_nn::ops::log_softmax(
        &Tensor::new(&[[0.0f32, 0.0, 0.0]], &dev).unwrap(),
        D::Minus1,
    )
    .unwrap();
    let k = analytic_kl(&lq, &lp).unwrap().to_vec1::<f32>().unwrap()[0];
    assert!((k - (1.5f32).ln()).abs() < 1e-5, "{k}");
}

#[test]
fn the_batched_loss_equals_the_decision_by_decision_loss() {
    let h = bubblesort::hierarchy();
    let (_, vb) = Params::seeded(5);
    let model = HvilModel::new(HvilConfig::default(), h, bubblesort::OBSERVATION_DIM, vb).unwrap();
    let mut traces: Vec<Trace> = bubblesort::generate(4, 8)
        .into_iter()
        .map(|t| t.without_annotation())
        .collect();
    // One annotated trace, so both kinds of decision are compared.
    traces[1] = bubblesort::generate(2, 9).pop().unwrap();
    let refs: Vec<&Trace> = traces.iter().collect();
    let packed = Packed::new(&refs, 5);
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let cpu = model.to_cpu().unwrap();
    let ann: Vec<_> = traces
        .iter()
        .map(|t| {
            t.annotation()
                .map(|_| crate::policy::replay_annotation(&model.hierarchy, t).unwrap())
        })
        .collect();
    let ctx_t = model.packed_context(&packed).unwrap();
    let ctx = ctx_t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let d = sample_batch(&model, &cpu, &refs, &packed, &ctx, &mut rng, &ann).unwrap();
    assert!(d.decisions.iter().any(|x| x.2 == DecisionKind::Annotated));
    let batched = batch_loss(
        &model,
        &packed,
        &model.packed_context(&packed).unwrap(),
        &d,
        None,
        None,
    )
    .unwrap()
    .loss
    .to_scalar::<f32>()
    .unwrap();
    let (seq, _) = sequential_loss(&model, &packed, &d).unwrap();
    let seq = seq.to_scalar::<f32>().unwrap();
    assert!(
        ((batched - seq) / seq.abs().max(1.0)).abs() < 1e-5,
        "batched {batched} vs sequential {seq}"
    );
}

#[test]
fn the_loss_gradient_matches_finite_differences_on_a_tiny_hierarchy() {
    let (schema, h, traces) = tiny();
    let (params, vb) = Params::seeded(11);
    let model = HvilModel::new(
        HvilConfig {
            php_hidden: 6,
            lstm_hidden: 4,
            score_baseline: false,
            ..HvilConfig::default()
        },
        h,
        schema.observation_dim(),
        vb,
    )
    .unwrap();
    let (packed, d) = sampled(&model, &traces, 2);
    // Hold the score-function weights fixed at their sampled values, as the estimator does.
    let (_, kls) = sequential_loss(&model, &packed, &d).unwrap();
    let w = score_weights(&d, &kls);
    let loss_at = || {
        f64::from(
            batch_loss(
                &model,
                &packed,
                &model.packed_context(&packed).unwrap(),
                &d,
                Some(&w),
                None,
            )
            .unwrap()
            .loss
            .to_scalar::<f32>()
            .unwrap(),
        )
    };
    let loss = batch_loss(
        &model,
        &packed,
        &model.packed_context(&packed).unwrap(),
        &d,
        Some(&w),
        None,
    )
    .unwrap()
    .loss;
    let grads = loss.backward().unwrap();
    let mut checked = 0;
    for (name, var) in params.vars() {
        let g = grads
            .get(var.as_tensor())
            .map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let base = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for j in [0, base.len() / 2, base.len() - 1] {
            let eps = 1e-2f32;
            let set = |v: f32| {
                let mut x = base.clone();
                x[j] = v;
                var.set(&Tensor::from_vec(x, var.shape(), &Device::Cpu).unwrap())
                    .unwrap();
            };
            set(base[j] + eps);
            let up = loss_at();
            set(base[j] - eps);
            let down = loss_at();
            set(base[j]);
            let fd = (up - down) / (2.0 * f64::from(eps));
            let an = g.as_ref().map_or(0.0, |g| f64::from(g[j]));
            assert!(
                (fd - an).abs() <= 2e-2 * fd.abs().max(an.abs()).max(0.1),
                "{name}[{j}]: finite difference {fd}, backprop {an}"
            );
            checked += 1;
        }
    }
    assert!(checked > 20);
}

#[test]
fn sampled_stacks_respect_the_posterior_masks_and_reproduce_the_actions() {
    let (schema, h, traces) = tiny();
    let (_, vb) = Params::seeded(1);
    let model = HvilModel::new(HvilConfig::default(), h, schema.observation_dim(), vb).unwrap();
    let (_, d) = sampled(&model, &traces, 4);
    assert!(d.decisions.iter().all(|(_, _, _, r)| r.mask_q[r.choice]));
    // Each step ends in its action: as many action decisions as actions in the traces.
    let acts = d
        .decisions
        .iter()
        .filter(|(_, _, _, r)| {
            r.choice > 0
                && matches!(
                    model.hierarchy.procedure(r.proc).callees[r.choice - 1],
                    crate::domain::Callee::Action(_)
                )
        })
        .count();
    assert_eq!(
        acts,
        traces.iter().map(|t| t.actions().len()).sum::<usize>()
    );
}

#[test]
fn future_kl_sums_the_kl_of_every_later_step_of_its_trace() {
    let (schema, h, traces) = tiny();
    let (_, vb) = Params::seeded(3);
    let model = HvilModel::new(HvilConfig::default(), h, schema.observation_dim(), vb).unwrap();
    let (packed, d) = sampled(&model, &traces, 6);
    let (_, kls) = sequential_loss(&model, &packed, &d).unwrap();
    let out = batch_loss(
        &model,
        &packed,
        &model.packed_context(&packed).unwrap(),
        &d,
        None,
        None,
    )
    .unwrap();
    for (i, seq) in packed.seqs.iter().enumerate() {
        for t in 0..seq.len {
            let expected: f32 = d
                .decisions
                .iter()
                .zip(&kls)
                .filter(|((tr, row, _, _), _)| *tr == i && *row > seq.start + t)
                .map(|(_, k)| k)
                .sum();
            let got = out.future_kl[i][t];
            assert!(
                (got - expected).abs() < 1e-4,
                "trace {i} step {t}: {got} vs {expected}"
            );
        }
    }
    // A baseline shifts the loss (through the score-function weights) but not the KL report.
    let base: Vec<Option<Vec<f32>>> = out.future_kl.iter().map(|f| Some(f.clone())).collect();
    let with = batch_loss(
        &model,
        &packed,
        &model.packed_context(&packed).unwrap(),
        &d,
        None,
        Some(&base),
    )
    .unwrap();
    assert_eq!(with.kl_sum, out.kl_sum);
}
