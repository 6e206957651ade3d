//! The proof that a restructuring changed no arithmetic: every algorithm, trained from a fixed
//! seed, gives weights whose sha256 was recorded before the restructuring.
//!
//! The bytes depend on the CPU as well as on the code: the matrix kernels under candle pick
//! their instruction set at run time, and an AVX-512 machine sums in another order than an
//! AVX2-only one. Each case therefore lists the hash recorded on each kind of machine the
//! project has run on (AVX2 first, then AVX-512, both from commit 3c3c799); a change of
//! arithmetic moves the hash on every machine, so it fails wherever the suite runs.

use sha2::{Digest, Sha256};

use hilt::envs::bubblesort;
use hilt::learn::feedback::{aggregate, dagger_feedback, LabelledRollout};
use hilt::learn::{
    params, train, Algorithm, Checkpoint, Control, NoObserver, Policy, PolicyArtifact, Progress,
    TrainConfig, TrainObserver, TrainRequest, TrainResult,
};

fn sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn run(
    algorithm: Algorithm,
    config: &TrainConfig,
    labelled: &[LabelledRollout],
    warm_start: Option<&PolicyArtifact>,
    observer: &mut dyn TrainObserver,
) -> TrainResult {
    let schema = bubblesort::schema();
    let h = bubblesort::hierarchy();
    let traces = bubblesort::generate(12, 3);
    let req = TrainRequest {
        algorithm,
        schema: &schema,
        hierarchy: algorithm.needs_hierarchy().then_some(&h),
        traces: &traces,
        config,
        resume: None,
        labelled,
        warm_start,
    };
    train(req, observer).unwrap()
}

fn finished(r: TrainResult) -> PolicyArtifact {
    match r {
        TrainResult::Finished { policy, .. } => policy,
        TrainResult::Cancelled { .. } => panic!("cancelled"),
    }
}

fn weights(algorithm: Algorithm, config: &TrainConfig) -> String {
    sha256(&finished(run(algorithm, config, &[], None, &mut NoObserver)).weights)
}

/// `actual` is one of the hashes recorded for this case (one per kind of machine).
fn assert_recorded(actual: &str, recorded: &[&str]) {
    assert!(
        recorded.contains(&actual),
        "sha256 {actual} is none of the recorded {recorded:?}"
    );
}

/// Without the images BubbleSort's schema has declared since (`invariant_images`, on by
/// default there): the recorded hashes are of the demos alone.
fn config(steps: usize) -> TrainConfig {
    TrainConfig {
        steps,
        seed: 7,
        invariant_images: Some(0),
        ..TrainConfig::default()
    }
}

/// HVIL's cases train the paper's model, hilt's default when the hashes were recorded (the
/// default has since grown; these cases guard the arithmetic, not the default).
fn paper_hvil(steps: usize) -> TrainConfig {
    TrainConfig {
        model: Some(serde_json::json!(
            {"php_hidden": 16, "posterior_samples": 1, "php_linear": false}
        )),
        ..config(steps)
    }
}

#[test]
fn hvil_trained_from_a_fixed_seed_gives_the_recorded_weights() {
    assert_recorded(
        &weights(Algorithm::Hvil, &paper_hvil(200)),
        &[
            "4643165ec9da852b05175e5617c23fb7e38b92c64ebe5f5b4cde34250cb04035",
            "526f0f32e81262270d6b04284923cb682239bdeadd739f567f0496e9fb268160",
        ],
    );
}

#[test]
fn bc_lstm_trained_from_a_fixed_seed_gives_the_recorded_weights() {
    assert_recorded(
        &weights(Algorithm::BcLstm, &config(300)),
        &[
            "fdd2f7c0db66a5bda3a345695c27735d275ef7756009673c97af4d3abf1b2e84",
            "74bc92a35908d85d0768bdbf7e734c63cb4ac206ec1e851d77ee3af1cc048650",
        ],
    );
}

#[test]
fn bc_mlp_trained_from_a_fixed_seed_gives_the_recorded_weights() {
    assert_recorded(
        &weights(Algorithm::BcMlp, &config(300)),
        &["4b91825dfc6973c7070967e73636b34dab0a33a58263691428a2eb625ab33b51"],
    );
}

#[test]
fn restarts_validation_and_two_threads_give_the_recorded_weights() {
    let c = TrainConfig {
        restarts: 2,
        validation_split: 0.25,
        eval_every: 40,
        threads: 2,
        batch_size: 8,
        model: Some(serde_json::json!(
            {"php_hidden": 8, "lstm_hidden": 16, "posterior_samples": 1, "php_linear": false}
        )),
        ..config(120)
    };
    assert_recorded(
        &weights(Algorithm::Hvil, &c),
        &["9397448989f4728ea850e8785f55ffa5964942dcd1b25fbff712ed17cbba7c67"],
    );
}

/// Suspends at the first progress past `at` and keeps the checkpoint.
struct SuspendAt {
    at: usize,
    taken: Option<Checkpoint>,
}

impl TrainObserver for SuspendAt {
    fn progress(&mut self, p: &Progress) -> Control {
        if p.step >= self.at {
            Control::Suspend
        } else {
            Control::Continue
        }
    }
    fn checkpoint(&mut self, c: &Checkpoint) -> anyhow::Result<()> {
        self.taken = Some(c.clone());
        Ok(())
    }
}

#[test]
fn a_checkpoint_and_a_labelled_warm_retrain_give_the_recorded_bytes() {
    let mut obs = SuspendAt {
        at: 100,
        taken: None,
    };
    let c = TrainConfig {
        eval_every: 50,
        validation_split: 0.2,
        ..paper_hvil(200)
    };
    assert!(matches!(
        run(Algorithm::Hvil, &c, &[], None, &mut obs),
        TrainResult::Cancelled { .. }
    ));
    let ckpt = obs.taken.expect("a checkpoint");
    // The metadata is a map without order: hash the tensors (sorted) and the sorted metadata.
    let (tensors, meta) = params::from_safetensors(&ckpt.bytes).unwrap();
    let mut meta: Vec<_> = meta.into_iter().collect();
    meta.sort();
    let mut bytes = params::to_safetensors(&tensors, None).unwrap();
    bytes.extend(format!("{meta:?}").into_bytes());
    assert_recorded(
        &sha256(&bytes),
        &[
            "716735d129f990b0d08cd2f510e7b756f15a6cbb83a4261baf0633fd1a7c9575",
            "d432ba1263f00bcaf157cd78f208b8f7b3563ea25fa87b8251690d4890ad42f4",
        ],
    );

    let first = finished(run(
        Algorithm::Hvil,
        &paper_hvil(100),
        &[],
        None,
        &mut NoObserver,
    ));
    let policy = Policy::load(&first).unwrap();
    let mut env = bubblesort::Env::new(vec![3, 1, 2, 0]);
    let judge = bubblesort::Judge::new(env.clone());
    let r = policy.rollout(&mut env, 60).unwrap();
    let data: Vec<LabelledRollout> = aggregate(&r, &dagger_feedback(&judge, &r))
        .into_iter()
        .collect();
    let again = finished(run(
        Algorithm::Hvil,
        &paper_hvil(100),
        &data,
        Some(&first),
        &mut NoObserver,
    ));
    assert_recorded(
        &sha256(&again.weights),
        &[
            "4cb7950f867b3559df30c7a520510032881ec53ab8f7f427948b72f52d1d413a",
            "26847f6d6a33336cb34bcda378e33686c2cae55326c9639059dcfc6914090323",
        ],
    );
}
