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

pub(super) fn tiny() -> (Schema, Hierarchy, Vec<Trace>) {
    let a = ActionSpec::named;
    let schema = Schema::new(2, vec![a("l"), a("r")], 1).unwrap();
    let p = |name: &str, calls: &[&str], clocked| ProcedureSpec {
        name: name.into(),
        calls: calls.iter().map(|s| s.to_string()).collect(),
        clocked,
        sees_last_call: true,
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
                value: None,
            })
            .collect();
        steps.push(StepSpec {
            observation: vec![0.5, 0.5],
            action: None,
            arg: None,
            value: None,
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

/// A hierarchy whose callees take arguments: `top{go, put}`, `go(2){l, r}`, where `put`
/// takes one of 3 values; traces without annotations.
fn tiny_args() -> (Schema, Hierarchy, Vec<Trace>) {
    let a = |n: &str, arg_choices| ActionSpec {
        arg_choices,
        ..ActionSpec::named(n)
    };
    let schema = Schema::new(2, vec![a("l", 0), a("r", 0), a("put", 3)], 1).unwrap();
    let spec: HierarchySpec = serde_json::from_value(serde_json::json!({
        "root": "top",
        "procedures": [
            {"name": "top", "calls": ["go", "put"], "clocked": true},
            {"name": "go", "calls": ["l", "r"], "arg_size": 2}
        ]
    }))
    .unwrap();
    let h = Hierarchy::new(spec, &schema).unwrap();
    let traces = [
        r#"[["r",null],["r",null],["put",2],["l",null]]"#,
        r#"[["put",0],["l",null],["l",null],["put",1],["r",null]]"#,
    ]
    .iter()
    .map(|acts| arg_trace(&schema, acts, None))
    .collect();
    (schema, h, traces)
}

/// A trace of `tiny_args`'s schema: `acts` is a JSON list of `[action, arg]`.
fn arg_trace(schema: &Schema, acts: &str, annotation: Option<&str>) -> Trace {
    let acts: Vec<(String, Option<u32>)> = serde_json::from_str(acts).unwrap();
    let mut steps: Vec<StepSpec> = acts
        .iter()
        .enumerate()
        .map(|(i, (a, arg))| StepSpec {
            observation: vec![i as f32 * 0.3, 1.0 - i as f32 * 0.1],
            action: Some(a.clone()),
            arg: *arg,
            value: None,
        })
        .collect();
    steps.push(StepSpec {
        observation: vec![0.5, 0.5],
        action: None,
        arg: None,
        value: None,
    });
    let spec = TraceSpec {
        task: vec![0.5],
        steps,
        annotation: annotation.map(|a| serde_json::from_str(a).unwrap()),
    };
    Trace::parse(spec, schema).unwrap()
}

/// Call stacks of `traces` from the posterior, the annotated ones replayed; the packed batch
/// and its posterior context.
fn sampled_with_annotations(
    model: &HvilModel,
    traces: &[Trace],
    seed: u64,
) -> (Packed, Tensor, BatchDecisions) {
    let refs: Vec<&Trace> = traces.iter().collect();
    let packed = Packed::new(&refs, &model.hierarchy);
    let ann: Vec<_> = traces
        .iter()
        .map(|t| {
            t.annotation()
                .map(|_| crate::policy::replay_annotation(&model.hierarchy, t).unwrap())
        })
        .collect();
    let cpu = model.to_cpu().unwrap();
    let ctx = model.packed_context(&packed).unwrap();
    let ctx_v = ctx.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let d = sample_batch(model, &cpu, &refs, &packed, &ctx_v, &mut rng, &ann).unwrap();
    (packed, ctx, d)
}

pub(super) fn sampled(model: &HvilModel, traces: &[Trace], seed: u64) -> (Packed, BatchDecisions) {
    let refs: Vec<&Trace> = traces.iter().collect();
    let packed = Packed::new(&refs, &model.hierarchy);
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
    let packed = Packed::new(&refs, &model.hierarchy);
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
    check_gradients(&schema, h, &traces, 11);
}

#[test]
fn a_procedure_that_does_not_see_its_last_call_reads_no_last_callee_and_trains_as_the_others() {
    let (schema, h, traces) = tiny();
    let mut spec = h.spec().clone();
    spec.procedures[1].sees_last_call = false;
    let blind = Hierarchy::new(spec, &schema).unwrap();
    let frame = |last| crate::policy::executor::Frame {
        proc: 1,
        arg: vec![],
        tau: 2,
        last,
    };
    let features = |h: &Hierarchy, last| {
        let mut x = Vec::new();
        crate::policy::executor::push_frame_features(h, &frame(last), &mut x);
        x
    };
    // `pair` calls two actions: "none" and their one-hot go; `top` keeps its own.
    let dim = crate::policy::executor::frame_feature_dim;
    assert_eq!(dim(&h, 1), 3);
    assert_eq!(dim(&blind, 1), 0);
    assert_eq!(dim(&blind, 0), dim(&h, 0));
    assert_eq!(features(&h, Some(0)), vec![0.0, 1.0, 0.0]);
    assert!(features(&blind, Some(0)).is_empty());
    assert_eq!(features(&blind, Some(1)), features(&blind, None));
    // The written form omits the default and keeps the change.
    let json = serde_json::to_value(blind.spec()).unwrap();
    assert_eq!(json["procedures"][1]["sees_last_call"], false);
    assert!(json["procedures"][0].get("sees_last_call").is_none());
    // (At some seeds, e.g. 12 and 16, the check's step of 1e-2 crosses a ReLU kink, with or
    // without the last calls; 13 crosses none.)
    check_gradients(&schema, blind, &traces, 13);
}

#[test]
fn the_loss_gradient_matches_finite_differences_with_latent_and_observed_arguments() {
    let (schema, h, traces) = tiny_args();
    // A seed whose ReLUs sit clear of their kinks at every decision (with some seeds a hidden
    // unit's input is within the step of zero, and a central difference straddles the kink).
    check_gradients(&schema, h, &traces, 12);
}

#[test]
fn the_loss_gradient_matches_finite_differences_through_the_linear_path() {
    let (schema, h, traces) = tiny();
    // As below: a seed whose ReLUs sit clear of their kinks (seeds 11–13 put a hidden unit
    // within the step of zero, and the central difference of its weight straddles the kink).
    check_gradients_of(
        HvilConfig {
            php_linear: true,
            ..gradient_config()
        },
        &schema,
        h,
        &traces,
        14,
    );
}

#[test]
fn a_php_with_a_linear_path_gives_the_same_logits_on_the_cpu_copy_as_in_training() {
    let h = bubblesort::hierarchy();
    let (_, vb) = Params::seeded(3);
    let cfg = HvilConfig {
        php_linear: true,
        ..HvilConfig::default()
    };
    let model = HvilModel::new(cfg, h, bubblesort::OBSERVATION_DIM, vb).unwrap();
    let cpu = model.to_cpu().unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(4);
    for (php, cpu_php) in model.generator.iter().zip(&cpu.generator) {
        let input = php.hidden_input_dim();
        let x: Vec<f32> = (0..input).map(|_| rng.random_range(-1.0..1.0)).collect();
        let t = Tensor::from_slice(&x, (1, input), &Device::Cpu).unwrap();
        let want = php.forward(&t).unwrap().flatten_all().unwrap();
        let want = want.to_vec1::<f32>().unwrap();
        // Without the linear path the logits differ: the path is read, not ignored.
        let hidden_only = php.hidden_logits(&t).unwrap().flatten_all().unwrap();
        assert_ne!(want, hidden_only.to_vec1::<f32>().unwrap());
        let got = cpu_php.logits(&x);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "{got:?} vs {want:?}");
        }
    }
}

/// A small model of the paper's kind (one posterior sample, no linear path), whose seeds
/// below were chosen to keep the ReLUs clear of their kinks.
fn gradient_config() -> HvilConfig {
    HvilConfig {
        php_hidden: 6,
        lstm_hidden: 4,
        score_baseline: false,
        posterior_samples: 1,
        php_linear: false,
        ..HvilConfig::default()
    }
}

fn check_gradients(schema: &Schema, h: Hierarchy, traces: &[Trace], seed: u64) {
    check_gradients_of(gradient_config(), schema, h, traces, seed)
}

fn check_gradients_of(cfg: HvilConfig, schema: &Schema, h: Hierarchy, traces: &[Trace], seed: u64) {
    let (params, vb) = Params::seeded(seed);
    let model = HvilModel::new(cfg, h, schema.observation_dim(), vb).unwrap();
    let (packed, d) = sampled(&model, traces, 2);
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

#[test]
fn the_batched_loss_equals_the_decision_by_decision_loss_with_arguments() {
    let (schema, h, mut traces) = tiny_args();
    traces.push(arg_trace(
        &schema,
        r#"[["r",null],["r",null],["put",2],["l",null]]"#,
        Some(r#"[[["go",1],"r"],["r"],[null,["put",2]],[["go",0],"l"],[null,null]]"#),
    ));
    let (_, vb) = Params::seeded(21);
    let model = HvilModel::new(HvilConfig::default(), h, 2, vb).unwrap();
    let (packed, ctx, d) = sampled_with_annotations(&model, &traces, 4);
    // Latent arguments were sampled for `go`, observed ones given to `put`.
    assert!(d
        .decisions
        .iter()
        .any(|x| x.3.arg.is_some() && x.2 == DecisionKind::Sampled));
    let batched = batch_loss(&model, &packed, &ctx, &d, None, None).unwrap();
    let (seq, kls) = sequential_loss(&model, &packed, &d).unwrap();
    let (b, q) = (
        batched.loss.to_scalar::<f32>().unwrap(),
        seq.to_scalar::<f32>().unwrap(),
    );
    assert!(
        ((b - q) / q.abs().max(1.0)).abs() < 1e-5,
        "batched {b} vs sequential {q}"
    );
    let sampled_kl: f32 = kls.iter().sum();
    let annotated_nll = batched.kl_sum - f64::from(sampled_kl);
    assert!(annotated_nll > 0.0, "{annotated_nll}");
}

/// `log softmax(logits)` over the allowed entries, in f64 (`None` where masked).
pub(super) fn log_softmax_masked(logits: &[f32], allowed: &[bool]) -> Vec<Option<f64>> {
    let max = logits
        .iter()
        .zip(allowed)
        .filter(|(_, &a)| a)
        .map(|(&l, _)| f64::from(l))
        .fold(f64::NEG_INFINITY, f64::max);
    let z: f64 = logits
        .iter()
        .zip(allowed)
        .filter(|(_, &a)| a)
        .map(|(&l, _)| (f64::from(l) - max).exp())
        .sum();
    logits
        .iter()
        .zip(allowed)
        .map(|(&l, &a)| a.then(|| f64::from(l) - max - z.ln()))
        .collect()
}

/// `KL(q ‖ p)` of two masked log-distributions (q's support within p's).
fn kl_of(lq: &[Option<f64>], lp: &[Option<f64>]) -> f64 {
    lq.iter()
        .zip(lp)
        .filter_map(|(q, p)| q.map(|q| q.exp() * (q - p.expect("q's support is p's"))))
        .sum()
}

#[test]
fn the_argument_terms_match_a_hand_computation() {
    let (schema, h, _) = tiny_args();
    let acts = r#"[["r",null],["r",null],["put",2],["l",null]]"#;
    let annotated = arg_trace(
        &schema,
        acts,
        Some(r#"[[["go",1],"r"],["r"],[null,["put",2]],[["go",0],"l"],[null,null]]"#),
    );
    let (_, vb) = Params::seeded(8);
    let model = HvilModel::new(HvilConfig::default(), h, 2, vb).unwrap();
    let cpu = model.to_cpu().unwrap();
    let h = &model.hierarchy;
    for trace in [annotated.clone(), annotated.without_annotation()] {
        let refs = [&trace];
        let packed = Packed::new(&refs, h);
        let ann = [trace
            .annotation()
            .map(|_| crate::policy::replay_annotation(h, &trace).unwrap())];
        let ctx = model.packed_context(&packed).unwrap();
        let ctx_v = ctx.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let d = sample_batch(&model, &cpu, &refs, &packed, &ctx_v, &mut rng, &ann).unwrap();
        let out = batch_loss(&model, &packed, &ctx, &d, None, None).unwrap();
        // By hand, decision by decision, from the plain-Rust copies of the networks.
        let cw = 2 * model.cfg.lstm_hidden;
        let (mut kl_sum, mut supervised, mut arg_terms) = (0.0f64, 0.0f64, 0);
        for (_, row, kind, r) in &d.decisions {
            let mut xp = r.features.clone();
            xp.extend_from_slice(trace.observation(*row));
            let mut xq = r.features.clone();
            xq.extend_from_slice(&ctx_v[row * cw..(row + 1) * cw]);
            let (gp, gq) = (&cpu.generator[r.proc], &cpu.posterior[r.proc]);
            let mut allowed_p = vec![true; r.mask_q.len()];
            allowed_p[0] = !r.fresh;
            let lp = log_softmax_masked(&gp.logits(&xp), &allowed_p);
            let lq = log_softmax_masked(&gq.logits(&xq), &r.mask_q);
            let (mut kl, mut logp_z, mut logq_z) = (
                kl_of(&lq, &lp),
                lp[r.choice].unwrap(),
                lq[r.choice].unwrap(),
            );
            if let (Some(ap), Some(aq)) = (&gp.args, &gq.args) {
                let (yp, yq) = (ap.logits(&xp), aq.logits(&xq));
                for (c, o, size) in ap.slices.with_args() {
                    let lpa = log_softmax_masked(&yp[o..o + size], &vec![true; size]);
                    let lqa = log_softmax_masked(&yq[o..o + size], &r.arg_mask_q[o..o + size]);
                    kl += lq[1 + c].map_or(0.0, f64::exp) * kl_of(&lqa, &lpa);
                    if r.choice == 1 + c {
                        let v = r.arg.unwrap() as usize;
                        logp_z += lpa[v].unwrap();
                        logq_z += lqa[v].unwrap();
                        arg_terms += 1;
                    }
                }
            }
            match kind {
                DecisionKind::Sampled => kl_sum += kl,
                DecisionKind::Annotated => {
                    kl_sum -= logp_z;
                    supervised -= logp_z + logq_z;
                }
            }
        }
        // Every call of `go` (at least two) and the call of `put` carry an argument.
        assert!(arg_terms >= 3, "{arg_terms}");
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs().max(1.0);
        assert!(close(out.kl_sum, kl_sum), "{} vs {kl_sum}", out.kl_sum);
        if trace.annotation().is_some() {
            let loss = f64::from(out.loss.to_scalar::<f32>().unwrap());
            assert!(close(loss, supervised), "{loss} vs {supervised}");
        }
    }
}

#[test]
fn the_memory_footprint_counts_the_argument_heads() {
    use crate::learn::algorithm::AlgorithmModule;
    use crate::learn::baselines::bc_mlp::BcMlpAlgorithm;
    let (schema, h, _) = tiny_args();
    let (params, vb) = Params::seeded(1);
    HvilModel::new(HvilConfig::default(), h.clone(), 2, vb).unwrap();
    let with = HvilAlgorithm.footprint(None, &schema, Some(&h)).unwrap();
    // The estimate holds every weight the model draws, its argument heads among them.
    assert_eq!(with.params, params.count() as u64);
    let plain = |s: &Schema| {
        let (params, vb) = Params::seeded(1);
        crate::learn::baselines::BcMlp::new(Default::default(), s, vb).unwrap();
        (
            params.count() as u64,
            BcMlpAlgorithm::NEW.footprint(None, s, None).unwrap(),
        )
    };
    let (count, f) = plain(&schema);
    assert_eq!(f.params, count);
    let (_, tiny_h, _) = tiny();
    let without = HvilAlgorithm
        .footprint(None, &tiny().0, Some(&tiny_h))
        .unwrap();
    assert!(with.per_step > without.per_step, "{with:?} vs {without:?}");
    let (_, f_plain) = plain(&tiny().0);
    assert!(f.params > f_plain.params && f.per_step > f_plain.per_step);
}

/// A continuous schema: `move` (1-D, within [-1, 1]) and `stop`; `top{go, stop}`,
/// `go{move}`; an unannotated trace (one value on the bound), and an annotated one.
fn tiny_continuous() -> (Schema, Hierarchy, Vec<Trace>) {
    let schema: Schema = serde_json::from_value(serde_json::json!({
        "observation_dim": 2, "task_dim": 1, "actions": [
            {"name": "move", "continuous": {"dim": 1, "low": [-1.0], "high": [1.0]}}, "stop"]}))
    .unwrap();
    let spec: HierarchySpec = serde_json::from_value(serde_json::json!({
        "root": "top", "procedures": [
            {"name": "top", "calls": ["go", "stop"], "clocked": true},
            {"name": "go", "calls": ["move"]}]}))
    .unwrap();
    let h = Hierarchy::new(spec, &schema).unwrap();
    let traces = [
        r#"{"task":[0.5],"steps":[{"observation":[-1,0.5],"action":"move","value":[1.0]},
            {"observation":[0.2,0.5],"action":"move","value":[0.3]},
            {"observation":[0.5,0.5],"action":"stop"},{"observation":[0.5,0.5],"action":null}]}"#,
        r#"{"task":[0.5],"steps":[{"observation":[0.9,-0.2],"action":"move","value":[-0.6]},
            {"observation":[0.3,-0.2],"action":"move","value":[-0.25]},
            {"observation":[-0.1,-0.2],"action":"stop"},{"observation":[0,0],"action":null}],
            "annotation":[["go","move"],["move"],[null,"stop"],[null]]}"#,
    ]
    .iter()
    .map(|t| Trace::parse(serde_json::from_str(t).unwrap(), &schema).unwrap())
    .collect();
    (schema, h, traces)
}

#[test]
fn the_batched_loss_equals_the_decision_by_decision_loss_with_continuous_values() {
    let (schema, h, traces) = tiny_continuous();
    let (_, vb) = Params::seeded(8);
    let model = HvilModel::new(HvilConfig::default(), h, schema.observation_dim(), vb).unwrap();
    assert!(model.generator[1].values.is_some() && model.posterior[1].values.is_none());
    let (packed, ctx, d) = sampled_with_annotations(&model, &traces, 4);
    let batched = batch_loss(&model, &packed, &ctx, &d, None, None).unwrap();
    let (seq, _) = sequential_loss(&model, &packed, &d).unwrap();
    let (b, q) = (
        batched.loss.to_scalar::<f32>().unwrap(),
        seq.to_scalar::<f32>().unwrap(),
    );
    assert!(
        ((b - q) / q.abs().max(1.0)).abs() < 1e-5,
        "batched {b} vs sequential {q}"
    );
    // The values are in the ELBO: moving one demonstrated value changes it.
    let mut moved = traces.clone();
    let mut spec = moved[0].to_spec(&schema);
    spec.steps[1].value = Some(vec![-0.9]);
    moved[0] = Trace::parse(spec, &schema).unwrap();
    let refs: Vec<&Trace> = moved.iter().collect();
    let packed = Packed::new(&refs, &model.hierarchy);
    let other = batch_loss(&model, &packed, &ctx, &d, None, None).unwrap();
    assert!(
        (other.kl_sum - batched.kl_sum).abs() > 1e-3,
        "{} {}",
        other.kl_sum,
        batched.kl_sum
    );
}

#[test]
fn the_loss_gradient_matches_finite_differences_with_continuous_values() {
    let (schema, h, traces) = tiny_continuous();
    // As above, a seed whose ReLUs sit clear of their kinks (about half of seeds 14–29 have a
    // hidden unit within the step of one; the value heads' parameters matched in all 16).
    check_gradients(&schema, h, &traces, 14);
}

/// The gradient of every parameter (by name) after `loss`, zero where none reached it.
fn gradients(
    params: &Params,
    loss: &candle_core::Tensor,
) -> std::collections::HashMap<String, Vec<f32>> {
    let grads = loss.backward().unwrap();
    params
        .vars()
        .into_iter()
        .map(|(name, v)| {
            let g = match grads.get(v.as_tensor()) {
                Some(g) => g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                None => vec![0.0; v.as_tensor().elem_count()],
            };
            (name, g)
        })
        .collect()
}

#[test]
fn annotated_traces_without_the_posterior_train_the_generator_exactly_as_with_it() {
    use crate::learn::algorithm::{AlgorithmModule, LearnerInput};
    let schema = bubblesort::schema();
    let h = bubblesort::hierarchy();
    let traces = bubblesort::generate(3, 5);
    assert!(traces.iter().all(|t| t.annotation().is_some()));
    let refs: Vec<&Trace> = traces.iter().collect();
    let run = |train_posterior: bool| {
        let model = serde_json::json!({ "train_posterior": train_posterior });
        let (params, vb) = Params::seeded(21);
        let learner = HvilAlgorithm
            .learner(LearnerInput {
                schema: &schema,
                hierarchy: Some(&h),
                traces: refs.clone(),
                labelled: &[],
                model: Some(&model),
                params: params.clone(),
                vb,
            })
            .unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let out = learner.loss(&[0, 1, 2], &mut rng).unwrap();
        (out.report, gradients(&params, &out.loss))
    };
    let (full_report, full) = run(true);
    let (alone_report, alone) = run(false);
    // The same reported −Σ log p(z), the same generator gradient, and no posterior gradient.
    assert!(
        (full_report - alone_report).abs() < 1e-3 * full_report.abs(),
        "{full_report} vs {alone_report}"
    );
    let norm = |g: &[f32]| g.iter().map(|x| x * x).sum::<f32>().sqrt();
    let (mut generator, mut posterior) = (0.0, 0.0);
    for (name, g) in &full {
        let a = &alone[name];
        if name.starts_with("generator") {
            generator += norm(g);
            let d: Vec<f32> = g.iter().zip(a).map(|(x, y)| x - y).collect();
            assert!(
                norm(&d) <= 1e-4 * norm(g).max(1.0),
                "{name}: {} vs {}",
                norm(g),
                norm(a)
            );
        } else {
            posterior += norm(g);
            assert_eq!(norm(a), 0.0, "{name} learns without the posterior");
        }
    }
    assert!(
        generator > 0.0 && posterior > 0.0,
        "{generator} {posterior}"
    );
}
