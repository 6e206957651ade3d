//! The learning core through its public API: fitting, determinism, checkpoints, rollouts.

use hilt::envs::bubblesort;
use hilt::learn::{
    self, Algorithm, Checkpoint, Control, NoObserver, PolicyArtifact, Progress, TrainConfig,
    TrainObserver, TrainRequest, TrainResult,
};

fn train(
    algorithm: Algorithm,
    traces: &[hilt::domain::Trace],
    config: &TrainConfig,
    observer: &mut dyn TrainObserver,
    resume: Option<&Checkpoint>,
) -> TrainResult {
    let schema = bubblesort::schema();
    let hierarchy = bubblesort::hierarchy();
    learn::train(
        TrainRequest {
            algorithm,
            schema: &schema,
            hierarchy: Some(&hierarchy),
            traces,
            config,
            resume,
            labelled: &[],
            warm_start: None,
        },
        observer,
    )
    .expect("training runs")
}

fn finished(r: TrainResult) -> PolicyArtifact {
    match r {
        TrainResult::Finished { policy, .. } => policy,
        TrainResult::Cancelled { .. } => panic!("cancelled"),
    }
}

/// A handful of short demos (arrays of length 2 and 3).
fn short_demos(count: usize) -> Vec<hilt::domain::Trace> {
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(4);
    (0..count)
        .map(|_| {
            use rand::Rng;
            let n = rng.random_range(2..=3);
            let values = (0..n).map(|_| rng.random_range(0..10u8)).collect();
            bubblesort::demonstrate(bubblesort::Env::new(values)).without_annotation()
        })
        .collect()
}

/// Trains `algorithm` on four short demos for `steps` traces and checks it reproduces them all.
fn fits_a_tiny_dataset_exactly(algorithm: Algorithm, steps: usize) {
    let demos = short_demos(4);
    let config = TrainConfig {
        steps,
        seed: 1,
        ..TrainConfig::default()
    };
    let artifact = finished(train(algorithm, &demos, &config, &mut NoObserver, None));
    let policy = learn::Policy::load(&artifact).unwrap();
    let eval = learn::evaluate(&policy, &demos).unwrap();
    assert_eq!(eval.exact_match, 1.0, "{algorithm:?}: {eval:?}");
}

#[test]
fn hvil_fits_a_tiny_dataset_exactly() {
    fits_a_tiny_dataset_exactly(Algorithm::Hvil, 3_000);
}

#[test]
fn bc_lstm_fits_a_tiny_dataset_exactly() {
    fits_a_tiny_dataset_exactly(Algorithm::BcLstm, 5_000);
}

#[test]
fn the_same_seed_gives_the_same_weights() {
    let demos = short_demos(3);
    let config = TrainConfig {
        steps: 200,
        seed: 9,
        ..TrainConfig::default()
    };
    for algorithm in [Algorithm::Hvil, Algorithm::BcLstm, Algorithm::BcMlp] {
        let a = finished(train(algorithm, &demos, &config, &mut NoObserver, None));
        let b = finished(train(algorithm, &demos, &config, &mut NoObserver, None));
        assert_eq!(a.weights, b.weights, "{algorithm:?}");
        let other = TrainConfig {
            seed: 10,
            ..config.clone()
        };
        let c = finished(train(algorithm, &demos, &other, &mut NoObserver, None));
        assert_ne!(a.weights, c.weights, "{algorithm:?}");
    }
}

/// Keeps every checkpoint; cancels after `cancel_at` traces if set.
struct Recorder {
    checkpoints: Vec<Checkpoint>,
    cancel_at: Option<usize>,
    last: Option<Progress>,
}

impl TrainObserver for Recorder {
    fn progress(&mut self, p: &Progress) -> Control {
        self.last = Some(p.clone());
        match self.cancel_at {
            Some(s) if p.step >= s => Control::Cancel,
            _ => Control::Continue,
        }
    }
    fn checkpoint(&mut self, c: &Checkpoint) -> anyhow::Result<()> {
        self.checkpoints.push(c.clone());
        Ok(())
    }
}

#[test]
fn a_run_resumed_from_a_checkpoint_ends_with_the_same_weights() {
    let demos = short_demos(3);
    let config = TrainConfig {
        steps: 400,
        seed: 3,
        checkpoint_every: 100,
        ..TrainConfig::default()
    };
    for algorithm in [Algorithm::Hvil, Algorithm::BcLstm] {
        let mut rec = Recorder {
            checkpoints: Vec::new(),
            cancel_at: None,
            last: None,
        };
        let whole = finished(train(algorithm, &demos, &config, &mut rec, None));
        assert_eq!(
            rec.checkpoints.iter().map(|c| c.step).collect::<Vec<_>>(),
            vec![100, 200, 300]
        );
        let resumed = finished(train(
            algorithm,
            &demos,
            &config,
            &mut NoObserver,
            Some(&rec.checkpoints[1]),
        ));
        assert_eq!(whole.weights, resumed.weights, "{algorithm:?}");
    }
}

#[test]
fn restarts_keep_the_model_with_the_lowest_training_objective_and_resume_exactly() {
    let demos = short_demos(3);
    let config = TrainConfig {
        steps: 300,
        seed: 5,
        restarts: 2,
        checkpoint_every: 100,
        ..TrainConfig::default()
    };
    let mut rec = Recorder {
        checkpoints: Vec::new(),
        cancel_at: None,
        last: None,
    };
    let both = finished(train(Algorithm::Hvil, &demos, &config, &mut rec, None));
    // Progress and checkpoints count steps over both restarts.
    assert_eq!(rec.last.as_ref().unwrap().total_steps, 600);
    assert_eq!(
        rec.checkpoints.iter().map(|c| c.step).collect::<Vec<_>>(),
        vec![100, 200, 400, 500]
    );
    // The kept model is one of the two single runs: the first restart uses the seed itself.
    let one = |seed| {
        let c = TrainConfig {
            steps: 300,
            seed,
            ..TrainConfig::default()
        };
        finished(train(Algorithm::Hvil, &demos, &c, &mut NoObserver, None))
    };
    let first = one(5);
    let second = one(5u64.wrapping_add(0x9E37_79B9_7F4A_7C15));
    assert!(both.weights == first.weights || both.weights == second.weights);
    // Resuming inside the second restart ends with the same choice.
    let resumed = finished(train(
        Algorithm::Hvil,
        &demos,
        &config,
        &mut NoObserver,
        Some(&rec.checkpoints[3]),
    ));
    assert_eq!(resumed.weights, both.weights);
}

/// Asks for a suspend (checkpoint, then stop) after `at` traces.
struct Suspender {
    at: usize,
    checkpoints: Vec<Checkpoint>,
}

impl TrainObserver for Suspender {
    fn progress(&mut self, p: &Progress) -> Control {
        if p.step >= self.at {
            Control::Suspend
        } else {
            Control::Continue
        }
    }
    fn checkpoint(&mut self, c: &Checkpoint) -> anyhow::Result<()> {
        self.checkpoints.push(c.clone());
        Ok(())
    }
}

#[test]
fn suspending_checkpoints_at_the_current_step_and_the_resumed_run_loses_nothing() {
    let demos = short_demos(3);
    let config = TrainConfig {
        steps: 200,
        seed: 8,
        ..TrainConfig::default()
    };
    let mut s = Suspender {
        at: 44,
        checkpoints: Vec::new(),
    };
    match train(Algorithm::Hvil, &demos, &config, &mut s, None) {
        TrainResult::Cancelled { step } => assert_eq!(step, 44),
        TrainResult::Finished { .. } => panic!("should have stopped"),
    }
    assert_eq!(
        s.checkpoints.iter().map(|c| c.step).collect::<Vec<_>>(),
        vec![44]
    );
    let resumed = finished(train(
        Algorithm::Hvil,
        &demos,
        &config,
        &mut NoObserver,
        Some(&s.checkpoints[0]),
    ));
    let whole = finished(train(
        Algorithm::Hvil,
        &demos,
        &config,
        &mut NoObserver,
        None,
    ));
    assert_eq!(resumed.weights, whole.weights);
}

#[test]
fn cancelling_stops_training_at_the_next_batch() {
    let demos = short_demos(2);
    let config = TrainConfig {
        steps: 10_000,
        seed: 3,
        ..TrainConfig::default()
    };
    let mut rec = Recorder {
        checkpoints: Vec::new(),
        cancel_at: Some(40),
        last: None,
    };
    match train(Algorithm::Hvil, &demos, &config, &mut rec, None) {
        TrainResult::Cancelled { step } => assert_eq!(step, 40),
        TrainResult::Finished { .. } => panic!("should have been cancelled"),
    }
    let p = rec.last.unwrap();
    assert_eq!(p.total_steps, 10_000);
    assert!(p.kl.is_some_and(f64::is_finite) && p.traces_per_second > 0.0);
}

#[test]
fn validation_keeps_the_best_model_and_stops_when_perfect() {
    // Three copies each of two demos: whatever the split, validation holds demos seen in training.
    let two = short_demos(2);
    let demos: Vec<_> = (0..3).flat_map(|_| two.clone()).collect();
    let config = TrainConfig {
        steps: 20_000,
        seed: 2,
        validation_split: 0.34,
        eval_every: 200,
        ..TrainConfig::default()
    };
    match train(Algorithm::Hvil, &demos, &config, &mut NoObserver, None) {
        TrainResult::Finished { metrics, .. } => {
            assert_eq!(metrics.validation_traces, 2);
            assert_eq!(metrics.train_traces, 4);
            assert_eq!(metrics.validation_exact_match, Some(1.0), "{metrics:?}");
            assert_eq!(metrics.stop_reason, learn::StopReason::PerfectValidation);
            assert!(metrics.steps < 20_000);
        }
        TrainResult::Cancelled { .. } => panic!(),
    }
}

#[test]
fn a_loaded_policy_rolls_out_step_by_step_with_its_call_stack() {
    let demos = short_demos(4);
    let config = TrainConfig {
        steps: 3_000,
        seed: 1,
        ..TrainConfig::default()
    };
    let artifact = finished(train(
        Algorithm::Hvil,
        &demos,
        &config,
        &mut NoObserver,
        None,
    ));
    // The artifact survives a trip through JSON and bytes.
    let json = serde_json::to_string(&artifact.config).unwrap();
    let again = PolicyArtifact {
        config: serde_json::from_str(&json).unwrap(),
        weights: artifact.weights.clone(),
    };
    let policy = learn::Policy::load(&again).unwrap();
    let trace = &demos[0];
    let mut state = policy.start(trace.task()).unwrap();
    for t in 0..trace.len() {
        let r = policy.step(&mut state, trace.observation(t)).unwrap();
        assert_eq!(r.action, trace.action(t));
        assert_eq!(r.done, t + 1 == trace.len());
        if !r.done {
            assert_eq!(r.stack[0], "bubblesort");
        }
        // The state survives serialisation (the stateless API hands it to clients).
        let s = serde_json::to_string(&state).unwrap();
        state = serde_json::from_str(&s).unwrap();
        policy.check_state(&state).unwrap();
    }
    assert!(
        policy.step(&mut state, trace.observation(0)).is_err(),
        "no steps after termination"
    );
}
