//! Tests of several posterior samples per trace and the importance-sampled estimate of
//! `log p(x)`.

use super::tests::{log_softmax_masked, sampled, tiny};
use super::*;
use crate::learn::params::Params;

#[test]
fn log_mean_exp_matches_a_hand_computation() {
    // log((1 + 3) / 2) = log 2.
    let w = [0.0, 3f64.ln()];
    assert!((log_mean_exp(&w) - 2f64.ln()).abs() < 1e-12);
    // Stable far from 0: the same weights shifted by −1000 (exp underflows in f64).
    let far = [-1000.0, -1000.0 + 3f64.ln()];
    assert!((log_mean_exp(&far) - (-1000.0 + 2f64.ln())).abs() < 1e-9);
    // One sample: its own weight.
    assert_eq!(log_mean_exp(&[-7.5]), -7.5);
}

#[test]
fn sibling_baselines_are_the_mean_of_the_other_samples_of_the_group() {
    // Two groups of three samples, two steps each.
    let f = vec![
        vec![1.0, 0.0],
        vec![2.0, 3.0],
        vec![6.0, 0.0],
        vec![0.0, 1.0],
        vec![0.0, 1.0],
        vec![3.0, 4.0],
    ];
    let b = sibling_baselines(&f, 3);
    let expected = [
        [4.0, 1.5],
        [3.5, 0.0],
        [1.5, 1.5],
        [1.5, 2.5],
        [1.5, 2.5],
        [0.0, 1.0],
    ];
    for (got, want) in b.iter().zip(expected) {
        assert_eq!(got.as_slice(), want.as_slice());
    }
}

#[test]
fn the_log_weights_are_log_p_minus_log_q_of_the_sampled_stack_by_hand() {
    let (schema, h, traces) = tiny();
    let (_, vb) = Params::seeded(5);
    let model = HvilModel::new(HvilConfig::default(), h, schema.observation_dim(), vb).unwrap();
    let (packed, d) = sampled(&model, &traces, 9);
    let ctx = model.packed_context(&packed).unwrap();
    let ctx_v = ctx.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let out = batch_loss(&model, &packed, &ctx, &d, None, None).unwrap();
    let cpu = model.to_cpu().unwrap();
    let cw = 2 * model.cfg.lstm_hidden;
    let mut by_hand = vec![0.0f64; traces.len()];
    for (trace, row, _, r) in &d.decisions {
        let t = row - packed.seqs[*trace].start;
        let mut xp = r.features.clone();
        xp.extend_from_slice(traces[*trace].observation(t));
        let mut xq = r.features.clone();
        xq.extend_from_slice(&ctx_v[row * cw..(row + 1) * cw]);
        let mut allowed_p = vec![true; r.mask_q.len()];
        allowed_p[0] = !r.fresh;
        let lp = log_softmax_masked(&cpu.generator[r.proc].logits(&xp), &allowed_p);
        let lq = log_softmax_masked(&cpu.posterior[r.proc].logits(&xq), &r.mask_q);
        by_hand[*trace] += lp[r.choice].unwrap() - lq[r.choice].unwrap();
    }
    for (got, want) in out.log_weights.iter().zip(&by_hand) {
        assert!((got - want).abs() < 1e-3, "{got} vs {want}");
    }
    // A weight is a log-probability ratio of a whole trace's actions: below 0 on average, and
    // the estimate from one sample is that sample's weight.
    assert!(by_hand.iter().all(|w| w.is_finite()));
}

#[test]
fn identical_sibling_samples_give_the_loss_of_one_sample_with_its_own_baseline() {
    let (schema, h, traces) = tiny();
    let (_, vb) = Params::seeded(7);
    let model = HvilModel::new(HvilConfig::default(), h, schema.observation_dim(), vb).unwrap();
    let (packed, d) = sampled(&model, &traces, 3);
    let ctx = model.packed_context(&packed).unwrap();
    let single = batch_loss(&model, &packed, &ctx, &d, None, None).unwrap();
    let own: Vec<Option<Vec<f32>>> = single.future_kl.iter().cloned().map(Some).collect();
    let with_own = batch_loss(&model, &packed, &ctx, &d, None, Some(&own)).unwrap();

    // Three copies of each trace, each with the very same sampled stack.
    let k = 3;
    let dup: Vec<&Trace> = traces
        .iter()
        .flat_map(|t| std::iter::repeat_n(t, k))
        .collect();
    let packed_k = Packed::new(&dup, &model.hierarchy);
    let rows = packed.repeated_rows(k);
    let n = rows.len();
    let ctx_k = ctx
        .index_select(
            &candle_core::Tensor::from_vec(rows, n, &candle_core::Device::Cpu).unwrap(),
            0,
        )
        .unwrap();
    let mut decisions = Vec::new();
    for (i, seq) in packed.seqs.iter().enumerate() {
        for c in 0..k {
            let j = i * k + c;
            for (trace, row, kind, r) in &d.decisions {
                if *trace == i {
                    let row = packed_k.seqs[j].start + (row - seq.start);
                    decisions.push((j, row, *kind, r.clone()));
                }
            }
        }
    }
    let dk = BatchDecisions { decisions };
    let grouped = batch_loss_grouped(&model, &packed_k, &ctx_k, &dk, None, None, k).unwrap();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs().max(1.0);
    assert!(
        close(grouped.kl_sum, single.kl_sum),
        "{} vs {}",
        grouped.kl_sum,
        single.kl_sum
    );
    let (g, w) = (
        f64::from(grouped.loss.to_scalar::<f32>().unwrap()),
        f64::from(with_own.loss.to_scalar::<f32>().unwrap()),
    );
    assert!(close(g, w), "{g} vs {w}");
    // The baseline matters: without it the loss differs.
    let plain = f64::from(single.loss.to_scalar::<f32>().unwrap());
    assert!(!close(g, plain), "{g} vs {plain}");
}

#[test]
fn a_learner_with_several_posterior_samples_reports_the_kl_per_trace() {
    let (schema, h, traces) = tiny();
    let refs: Vec<&Trace> = traces.iter().collect();
    let models = [1, 16].map(|k| serde_json::json!({ "posterior_samples": k }));
    let learner = |k: usize| {
        let (params, vb) = Params::seeded(11);
        HvilAlgorithm
            .learner(LearnerInput {
                schema: &schema,
                hierarchy: Some(&h),
                traces: refs.clone(),
                labelled: &[],
                model: Some(&models[k]),
                params,
                vb,
            })
            .unwrap()
    };
    // Many samples average out: the reported KL per trace of 16 samples is close to the mean
    // of 64 one-sample reports, and finite with a gradient.
    let many = learner(1);
    let one = learner(0);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(1);
    let out = many.loss(&[0, 1], &mut rng).unwrap();
    assert!(out.loss.to_scalar::<f32>().unwrap().is_finite());
    let mean_one: f64 = (0..64)
        .map(|_| one.loss(&[0, 1], &mut rng).unwrap().report)
        .sum::<f64>()
        / 64.0;
    assert!(
        (out.report - mean_one).abs() < 0.1 * mean_one.abs().max(1.0),
        "{} vs {mean_one}",
        out.report
    );
    // The model config refuses 0 and more than the maximum.
    for bad in [0, MAX_POSTERIOR_SAMPLES + 1] {
        let m = serde_json::json!({ "posterior_samples": bad });
        let e = HvilAlgorithm.check_model(Some(&m)).unwrap_err();
        assert!(e.pointer.ends_with("/posterior_samples"), "{}", e.pointer);
    }
}

/// An HVIL learner of `h` over `traces`, weights drawn from `seed`.
fn learner<'a>(
    schema: &'a crate::domain::Schema,
    h: &'a crate::domain::Hierarchy,
    traces: &'a [Trace],
    seed: u64,
) -> Box<dyn crate::learn::algorithm::Learner + 'a> {
    use crate::learn::algorithm::{AlgorithmModule, LearnerInput};
    let (params, vb) = Params::seeded(seed);
    HvilAlgorithm
        .learner(LearnerInput {
            schema,
            hierarchy: Some(h),
            traces: traces.iter().collect(),
            labelled: &[],
            model: None,
            params,
            vb,
        })
        .unwrap()
}

#[test]
fn the_held_out_estimate_is_the_exact_likelihood_by_hand_where_no_call_is_latent() {
    use rand::SeedableRng;
    // The root calls the actions directly: the call stack is the actions, q has no choice,
    // and log p(x) = Σ_t log p(a_t | frame, o_t) + log p(terminate | …), whatever K.
    let (schema, _, traces) = tiny();
    let spec: crate::domain::HierarchySpec = serde_json::from_value(serde_json::json!({
        "root": "top", "procedures": [{"name": "top", "calls": ["l", "r"]}]
    }))
    .unwrap();
    let h = crate::domain::Hierarchy::new(spec, &schema).unwrap();
    let l = learner(&schema, &h, &traces, 4);
    let (_, vb) = Params::seeded(4);
    let model = HvilModel::new(
        HvilConfig::default(),
        h.clone(),
        schema.observation_dim(),
        vb,
    )
    .unwrap();
    let (packed, d) = sampled(&model, &traces, 1);
    let cpu = model.to_cpu().unwrap();
    let mut by_hand = vec![0.0f64; traces.len()];
    for (trace, row, _, r) in &d.decisions {
        let t = row - packed.seqs[*trace].start;
        let mut xp = r.features.clone();
        xp.extend_from_slice(traces[*trace].observation(t));
        let mut allowed = vec![true; r.mask_q.len()];
        allowed[0] = !r.fresh;
        let lp = log_softmax_masked(&cpu.generator[r.proc].logits(&xp), &allowed);
        by_hand[*trace] += lp[r.choice].unwrap();
    }
    let items: Vec<usize> = (0..traces.len()).collect();
    for k in [1, 8] {
        let mut rng = rand::rngs::StdRng::seed_from_u64(k as u64);
        let got = l.log_likelihood(&items, k, &mut rng).unwrap();
        for (g, w) in got.iter().zip(&by_hand) {
            assert!((g - w).abs() < 1e-3, "K = {k}: {g} vs {w} by hand");
        }
    }
    assert!(by_hand.iter().all(|&w| w < 0.0 && w.is_finite()));
}

#[test]
fn the_held_out_estimate_of_a_latent_stack_rises_with_the_posterior_samples_on_average() {
    use rand::SeedableRng;
    // log (1/K) Σ_k w_k is a lower bound on log p(x) in expectation that tightens with K
    // (Burda et al.): over many draws, K = 16 averages above K = 1 (the ELBO).
    let (schema, h, traces) = tiny();
    let l = learner(&schema, &h, &traces, 6);
    let mean = |k: usize| {
        let mut rng = rand::rngs::StdRng::seed_from_u64(21);
        let draws = 40;
        let mut total = 0.0;
        for _ in 0..draws {
            total += l
                .log_likelihood(&[0, 1], k, &mut rng)
                .unwrap()
                .iter()
                .sum::<f64>();
        }
        total / draws as f64
    };
    let (one, many) = (mean(1), mean(16));
    assert!(one < many, "K = 1: {one}, K = 16: {many}");
    assert!(many < 0.0, "a log-probability of discrete actions: {many}");
}
