//! The maze through the binary and the public API: `hilt gen maze` writes traces that parse
//! against the maze's schema and replay through the executor, and a small model fits them.

use std::process::Command;

use hilt::domain::{Schema, Trace, TraceSpec};
use hilt::envs::{self, maze};
use hilt::learn::{self, Algorithm, NoObserver, TrainConfig, TrainRequest, TrainResult};

/// The traces `hilt gen maze` prints for `args`.
fn gen(args: &[&str]) -> Vec<TraceSpec> {
    let out = Command::new(env!("CARGO_BIN_EXE_hilt"))
        .args(["gen", "maze"])
        .args(args)
        .output()
        .expect("hilt runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).expect("an NDJSON trace"))
        .collect()
}

#[test]
fn hilt_gen_maze_writes_the_teachers_traces_with_or_without_annotation() {
    let env = envs::get("maze").expect("the maze is registered");
    let schema = env.schema();
    let h = env.hierarchy();
    let annotated = gen(&["--traces", "4", "--seed", "1"]);
    assert_eq!(annotated.len(), 4);
    for (spec, expected) in annotated.into_iter().zip(env.generate(4, 1, 0.0)) {
        let trace = Trace::parse(spec, &schema).unwrap();
        hilt::policy::replay_annotation(&h, &trace).unwrap();
        assert_eq!(trace, expected);
        assert_eq!(trace.observation_dim(), 867);
        assert!(trace.len() <= maze::HORIZON + 1);
    }
    let plain = gen(&["--traces", "2", "--seed", "1", "--no-annotation"]);
    assert!(plain.iter().all(|t| t.annotation.is_none()));
    assert_eq!(
        plain[0].steps,
        gen(&["--traces", "1", "--seed", "1"])[0].steps
    );
}

#[test]
fn bc_mlp_fits_a_few_generated_maps_well_above_chance() {
    // The maze's schema without its image shape: the flat 867-float vector through bc-mlp's
    // dense layers (the convolutional encoder has its own fit tests).
    let image = maze::schema();
    let schema = Schema::new(image.observation_dim(), image.actions().to_vec(), 0).unwrap();
    let demos: Vec<Trace> = gen(&["--traces", "6", "--seed", "0", "--no-annotation"])
        .into_iter()
        .map(|t| Trace::parse(t, &schema).unwrap())
        .collect();
    let config = TrainConfig {
        steps: 600,
        seed: 3,
        learning_rate: 3e-3,
        ..TrainConfig::default()
    };
    let policy = fit(Algorithm::BcMlp, &schema, &demos, &config);
    let eval = learn::evaluate(&policy, &demos).unwrap();
    eprintln!("bc-mlp on 6 maps: {eval:?}");
    // Chance is 1/5 per step (4 actions and termination).
    assert!(eval.per_step_accuracy > 0.8, "{eval:?}");
}

/// `algorithm` trained on `demos` (HVIL in the maze's hierarchy).
fn fit(
    algorithm: Algorithm,
    schema: &Schema,
    demos: &[Trace],
    config: &TrainConfig,
) -> learn::Policy {
    let h = maze::hierarchy();
    let result = learn::train(
        TrainRequest {
            algorithm,
            schema,
            hierarchy: (algorithm == Algorithm::Hvil).then_some(&h),
            traces: demos,
            config,
            resume: None,
            labelled: &[],
            warm_start: None,
        },
        &mut NoObserver,
    )
    .expect("training runs");
    let TrainResult::Finished { policy, .. } = result else {
        panic!("cancelled")
    };
    learn::Policy::load(&policy).unwrap()
}

#[test]
fn h_bc_with_the_convolutional_encoder_fits_a_few_maps_from_their_images() {
    // The image schema: every procedure reads the 3×17×17 image through one shared small
    // convolutional encoder. Few gradient steps leave it at chance (the benchmark's first
    // figures); at Adam 3e-3 and a batch of two it fits the maps.
    let schema = maze::schema();
    let demos = maze::generate(6, 0, 0.0);
    let config = TrainConfig {
        steps: 2_400,
        seed: 3,
        batch_size: 2,
        learning_rate: 3e-3,
        model: Some(serde_json::json!({
            "php_hidden": 64,
            "posterior_samples": 1,
            "php_linear": false,
            "conv": {"blocks": [16, 32], "dense": 128}
        })),
        ..TrainConfig::default()
    };
    let policy = fit(Algorithm::Hvil, &schema, &demos, &config);
    let eval = learn::evaluate(&policy, &demos).unwrap();
    eprintln!("h-bc, conv encoder, on 6 maps: {eval:?}");
    assert!(eval.per_step_accuracy > 0.95, "{eval:?}");
}

#[test]
fn the_patch_grid_at_the_root_and_the_agents_window_below_it_generalise_to_held_out_maps() {
    // The maze's recommended encoders (README "Maze"): the root reads the image through the
    // patch grid (a cell per room, propagation across rooms, read out at the agent's room),
    // the options a 7×7 window around the agent through one dense layer. Trained on 40 maps,
    // scored on 30 maps it never saw (the validation seed).
    let schema = maze::schema();
    let demos = maze::generate(40, maze::TRAIN_SEED, 0.0);
    let config = TrainConfig {
        steps: 800,
        seed: 5,
        batch_size: 1,
        learning_rate: 3e-3,
        model: Some(serde_json::json!({
            "php_hidden": 64,
            "posterior_samples": 1,
            "php_linear": false,
            "conv": {"grid": {"patch": 5, "stride": 4, "channels": 32, "rounds": 8, "marker": 0},
                     "dense": 128},
            "option_encoder": {"conv": {"blocks": [], "dense": 256},
                               "crop": {"size": 7, "channel": 0}}
        })),
        ..TrainConfig::default()
    };
    let policy = fit(Algorithm::Hvil, &schema, &demos, &config);
    let held_out: Vec<Trace> = maze::generate(30, 2, 0.0)
        .into_iter()
        .map(|t| t.without_annotation())
        .collect();
    let eval = learn::evaluate(&policy, &held_out).unwrap();
    eprintln!("h-bc, patch grid and window, 30 held-out maps: {eval:?}");
    // Measured: 0.84 (the authors' stack at this budget stays near chance, 0.25–0.3).
    assert!(eval.per_step_accuracy > 0.7, "{eval:?}");
}

#[test]
fn bc_lstm_learns_the_maze_well_above_chance_given_the_steps() {
    // The benchmark's bc-lstm sat at chance (0.25) for want of gradient steps, not a bug: the
    // same network on the flat 867 floats fits a few maps.
    let image = maze::schema();
    let schema = Schema::new(image.observation_dim(), image.actions().to_vec(), 0).unwrap();
    let demos: Vec<Trace> = maze::generate(6, 0, 0.0)
        .into_iter()
        .map(|t| t.without_annotation())
        .collect();
    let config = TrainConfig {
        steps: 2_400,
        seed: 3,
        batch_size: 2,
        learning_rate: 3e-3,
        ..TrainConfig::default()
    };
    let policy = fit(Algorithm::BcLstm, &schema, &demos, &config);
    let eval = learn::evaluate(&policy, &demos).unwrap();
    eprintln!("bc-lstm on 6 maps: {eval:?}");
    assert!(eval.per_step_accuracy > 0.6, "{eval:?}");
}
