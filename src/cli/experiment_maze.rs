//! `hilt experiment maze`: Le et al.'s (2018) maze benchmark — success on held-out maps
//! against expert cost (high- plus low-level labels, counted as they count them) for flat BC,
//! h-BC, flat DAgger and hg-DAgger, and beyond the paper HVIL from unannotated demonstrations
//! and bc-lstm at the same label counts.
//!
//! The schedule (the authors refit one epoch over the whole aggregate after every episode, for
//! 1,000 rounds: hours on two cores) is a list of cumulative episode counts (`--schedule`):
//! every method starts from the first count's teacher demonstrations, and at every later count
//! has gathered that many episodes (demonstrations for the behaviour-cloning methods, the
//! learner's own rollouts with the teacher's feedback for the DAgger ones), refits warm from
//! its last policy for `--epochs` passes over everything aggregated, and is evaluated.
//! hg-DAgger (`--hg-schedule`) and flat DAgger (`--dagger-schedule`, whose first count is its
//! own warm start: the authors' is 200 demonstrations) may have schedules of their own.
//!
//! Encoders: `--conv` for the root (and the flat policies), `--option-encoder` for the
//! hierarchy's options; `--flat-window` gives the flat policies the options' encoder beside
//! the root's (`conv.beside`), so that a flat network sees what the hierarchy's procedures see
//! together.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use super::driver::{fit, Interactive, LabelCount, Method};
use super::experiment::parse_json;
use crate::domain::{Hierarchy, Schema, Trace};
use crate::envs::maze;
use crate::envs::Environment;
use crate::learn::rollout::Teaching;
use crate::learn::{self, Algorithm, LrSchedule, PolicyArtifact, TrainConfig};

/// The methods of the comparison.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, ValueEnum)]
pub enum MazeMethod {
    /// Flat behaviour cloning: a flat policy on the teacher's demonstrations.
    FlatBc,
    /// Hierarchical behaviour cloning on annotated demonstrations (Algorithm 1).
    HBc,
    /// Flat DAgger: a flat policy, every state of its rollouts labelled.
    FlatDagger,
    /// Hierarchically guided DAgger (Algorithm 2 with the authors' labelling rule).
    HgDagger,
    /// HVIL on the same demonstrations as flat BC, without their annotation.
    Hvil,
    /// bc-lstm on the same demonstrations as flat BC.
    BcLstm,
    /// hg-DAgger/Q (Algorithm 3): high-level labels only, the options by Q-learning
    /// (`super::hgq`).
    HgDaggerQ,
    /// h-BC in the maze with one parametrized option, `go(direction)` and `stay`
    /// (`maze::go_hierarchy`; issue 13).
    HBcGo,
    /// HVIL on unannotated demonstrations in `maze::go_hierarchy`: the directions of `go`
    /// are latent.
    HvilGo,
}

impl MazeMethod {
    const ALL: [MazeMethod; 9] = [
        MazeMethod::FlatBc,
        MazeMethod::HBc,
        MazeMethod::FlatDagger,
        MazeMethod::HgDagger,
        MazeMethod::Hvil,
        MazeMethod::BcLstm,
        MazeMethod::HgDaggerQ,
        MazeMethod::HBcGo,
        MazeMethod::HvilGo,
    ];
    pub fn name(&self) -> &'static str {
        match self {
            MazeMethod::FlatBc => "flat-bc",
            MazeMethod::HBc => "h-bc",
            MazeMethod::FlatDagger => "flat-dagger",
            MazeMethod::HgDagger => "hg-dagger",
            MazeMethod::Hvil => "hvil",
            MazeMethod::BcLstm => "bc-lstm",
            MazeMethod::HgDaggerQ => "hg-dagger-q",
            MazeMethod::HBcGo => "h-bc-go",
            MazeMethod::HvilGo => "hvil-go",
        }
    }
    /// The interactive driver's method and its policy's hierarchy, for the four of the
    /// paper and h-BC over `go(direction)`.
    fn driver(&self) -> Option<(Method, Hierarchy)> {
        match self {
            MazeMethod::FlatBc => Some((Method::HBc, maze::flat_hierarchy())),
            MazeMethod::HBc => Some((Method::HBc, maze::hierarchy())),
            MazeMethod::FlatDagger => Some((Method::Dagger, maze::flat_hierarchy())),
            MazeMethod::HgDagger => Some((Method::HgDaggerAuthors, maze::hierarchy())),
            MazeMethod::HBcGo => Some((Method::HBc, maze::go_hierarchy())),
            MazeMethod::Hvil | MazeMethod::BcLstm | MazeMethod::HgDaggerQ | MazeMethod::HvilGo => {
                None
            }
        }
    }
}

/// Which policies' procedures `--no-last-call` makes blind to their last call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Policies {
    /// Flat BC's and flat DAgger's one procedure.
    Flat,
    /// Every procedure of the hierarchical methods (h-BC, hg-DAgger, hvil and their `go`
    /// variants).
    Hierarchical,
}

/// The observation encoder of every policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Encoder {
    /// The 867 floats through the procedures' dense layers (the schema without its shape).
    Flat,
    /// The image through a convolutional encoder (`--conv`; the default: the authors' stack).
    Conv,
}

#[derive(Args, Debug)]
pub struct MazeArgs {
    /// Seeds (each: its own training maps, model initialisation and sampling).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Run only these of the seeds (comma-separated, each below `--seeds`), e.g. to add seeds
    /// to a comparison in a directory of their own.
    #[arg(long, value_delimiter = ',')]
    pub only_seeds: Option<Vec<u64>>,
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "flat-bc,h-bc,flat-dagger,hg-dagger,hvil,bc-lstm"
    )]
    pub methods: Vec<MazeMethod>,
    /// Cumulative episodes at which every method refits and is evaluated; the first are the
    /// teacher's demonstrations every method starts from (DAgger's warm start).
    #[arg(long, value_delimiter = ',', default_value = "20,40,80,140,220,320")]
    pub schedule: Vec<usize>,
    /// hg-DAgger's own schedule (default: `--schedule`), starting from the same first count:
    /// a rollout that passes the full inspection costs no label, so at the others' label
    /// counts hg-DAgger has run many more episodes.
    #[arg(long, value_delimiter = ',')]
    pub hg_schedule: Option<Vec<usize>>,
    /// Flat DAgger's own schedule (default: `--schedule`). Its first count is its warm start,
    /// teacher demonstrations, and may be larger than the others' (the authors: 200).
    #[arg(long, value_delimiter = ',')]
    pub dagger_schedule: Option<Vec<usize>>,
    /// Passes over the aggregate (traces and labelled rollouts) per refit.
    #[arg(long, default_value_t = 4.0)]
    pub epochs: f64,
    /// Passes over the aggregate per warm refit after the first fit (default: `--epochs`).
    #[arg(long)]
    pub refit_epochs: Option<f64>,
    /// Fewest training items of a refit.
    #[arg(long, default_value_t = 200)]
    pub min_steps: usize,
    /// Between two counts of a schedule, refit after every this many new episodes (the
    /// authors' schedule: 1, with `--refit-epochs 1 --min-steps 1`), evaluating only at the
    /// counts. Default: once, at the count.
    #[arg(long)]
    pub refit_every: Option<usize>,
    /// No refit after rollouts that all passed (nothing new in the aggregate), as the
    /// authors' code does.
    #[arg(long)]
    pub no_refit_on_pass: bool,
    /// Training items per batch.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub learning_rate: f64,
    /// The learning rate of every warm refit after the first fit (default: `--learning-rate`):
    /// a refit starts from a policy that already fits most of the aggregate.
    #[arg(long)]
    pub refit_learning_rate: Option<f64>,
    /// The learning rate over each refit: `constant`, or `cosine` (down to a twentieth).
    #[arg(long, value_parser = parse_lr_schedule, default_value = "constant")]
    pub lr_schedule: LrSchedule,
    #[arg(long, value_enum, default_value = "flat")]
    pub encoder: Encoder,
    /// Hidden units of HVIL's procedures (and the flat policy's).
    #[arg(long, default_value_t = 64)]
    pub php_hidden: usize,
    /// HVIL's call stacks sampled per training trace (`posterior_samples`). The maze's figures
    /// were measured with 1, the paper's (hilt's default is 4, chosen on BubbleSort).
    #[arg(long, default_value_t = 1)]
    pub posterior_samples: usize,
    /// HVIL's linear path beside each procedure's hidden layer (`php_linear`). The maze's
    /// figures were measured without it.
    #[arg(long)]
    pub php_linear: bool,
    /// The convolutional encoder as JSON (`--encoder conv`), e.g. `{"blocks": [16], "dense": 64}`.
    #[arg(long, value_parser = parse_json)]
    pub conv: Option<serde_json::Value>,
    /// The hierarchical policies' encoder of the procedures below the root as JSON (HVIL's
    /// `option_encoder`), e.g. `{"conv": {"blocks": [32], "dense": 128}, "crop": {"size": 9,
    /// "channel": 0}}`: the options see a window centred on the agent, the root the image.
    #[arg(long, value_parser = parse_json)]
    pub option_encoder: Option<serde_json::Value>,
    /// The flat policies (flat BC, flat DAgger, bc-lstm) read `--option-encoder` beside
    /// `--conv` (`conv.beside`): the views the hierarchy's root and options have, in one
    /// network.
    #[arg(long, requires = "option_encoder")]
    pub flat_window: bool,
    /// Flat DAgger asks the teacher once per state of a rollout: a state its policy reads
    /// exactly as an earlier one of the same rollout (a learner stuck in a wall) gets no
    /// label and no copy in the aggregate. Le et al. label every state.
    #[arg(long)]
    pub dagger_once_per_state: bool,
    /// Flat DAgger gathers teacher demonstrations, exactly as flat BC does, up to this count
    /// of its schedule, and rolls out from there on: its warm start is then flat BC's own
    /// run, and what follows compares rollouts with more demonstrations from the same policy.
    /// Default: only the schedule's first count is demonstrations.
    #[arg(long)]
    pub dagger_demos: Option<usize>,
    /// Flat DAgger's rounds of rollouts refit after every this many rollouts (default: as
    /// `--refit-every`), so that later rollouts come from a policy that learned from the
    /// earlier ones.
    #[arg(long)]
    pub dagger_refit_every: Option<usize>,
    /// Passes over the aggregate per refit of flat DAgger's rounds of rollouts (default: as
    /// `--refit-epochs`): with `--dagger-refit-every`, e.g. a fifth of `--epochs` at a fifth of
    /// the rollouts keeps the gradient steps of a round.
    #[arg(long)]
    pub dagger_refit_epochs: Option<f64>,
    /// Policies whose procedures do not read their last callee (`sees_last_call: false`), as
    /// Le et al.'s networks read the image alone: `flat`, `hierarchical`, or both.
    #[arg(long, value_delimiter = ',')]
    pub no_last_call: Vec<Policies>,
    /// Train every method on the aggregate and its images under the maze's eight symmetries
    /// (the same labels; a refit's gradient steps are still counted on the aggregate).
    #[arg(long)]
    pub symmetries: bool,
    /// Held-out test maps (seed 1's first ones).
    #[arg(long, default_value_t = 100)]
    pub test: usize,
    /// The seed of the held-out maps: 1, the test maps; another (e.g. 2) gives validation
    /// maps to tune settings on without touching the test maps.
    #[arg(long, default_value_t = maze::TEST_SEED)]
    pub test_seed: u64,
    /// Runs at once (one core each).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// hg-DAgger/Q's settings as JSON (`learn::hgq::HgqConfig`; the defaults where absent).
    #[arg(long, value_parser = parse_json)]
    pub hgq: Option<serde_json::Value>,
    /// Where `maze.csv` and `maze.svg` go.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
}

fn parse_lr_schedule(s: &str) -> Result<LrSchedule, String> {
    serde_json::from_value(serde_json::Value::String(s.into()))
        .map_err(|_| format!("{s:?}: constant or cosine"))
}

#[derive(Debug, Clone)]
struct Row {
    method: MazeMethod,
    seed: u64,
    /// Episodes so far: demonstrations and the learner's rollouts.
    episodes: usize,
    labels: LabelCount,
    /// The learner's rollouts since the last count that needed no labels.
    passed: usize,
    success: f64,
    /// Per-step accuracy on the teacher's demonstrations on the test maps.
    accuracy: f64,
    /// Wall time of the run so far.
    seconds: f64,
}

/// The first training map of experiment seed `seed` (each seed walks the 1,000 training maps
/// from its own place).
fn first_map(seed: u64) -> u64 {
    seed * 333
}

impl MazeArgs {
    /// `h` as the policy of a flat method (`flat`) or a hierarchical one reads it: blind to
    /// its last calls under `--no-last-call`.
    fn sighted(&self, h: Hierarchy, flat: bool) -> Hierarchy {
        let which = if flat {
            Policies::Flat
        } else {
            Policies::Hierarchical
        };
        if self.no_last_call.contains(&which) {
            h.blind_to_last_calls()
        } else {
            h
        }
    }
    /// The seeds this run trains: `0..--seeds`, or those of `--only-seeds`.
    fn seeds_to_run(&self) -> Vec<u64> {
        (0..self.seeds)
            .filter(|s| self.only_seeds.as_ref().is_none_or(|o| o.contains(s)))
            .collect()
    }

    /// The cumulative episode counts `method` refits and is evaluated at.
    fn schedule(&self, method: MazeMethod) -> &[usize] {
        match (method, &self.hg_schedule, &self.dagger_schedule) {
            (MazeMethod::HgDagger, Some(s), _) | (MazeMethod::FlatDagger, _, Some(s)) => s,
            _ => &self.schedule,
        }
    }

    /// Every count of every method's schedule, in order (the table's rows).
    fn all_counts(&self) -> Vec<usize> {
        let mut all: Vec<usize> = self
            .methods
            .iter()
            .flat_map(|&m| self.schedule(m).iter().copied())
            .collect();
        all.sort_unstable();
        all.dedup();
        all
    }
}

/// Every schedule increases; all but flat DAgger's start from the same demonstrations.
fn check_schedules(args: &MazeArgs) -> Result<()> {
    // (flag, schedule, whether it may start from more demonstrations than the others)
    let schedules = [
        ("--schedule", Some(&args.schedule), false),
        ("--hg-schedule", args.hg_schedule.as_ref(), false),
        ("--dagger-schedule", args.dagger_schedule.as_ref(), true),
    ];
    for (flag, s, own_start) in schedules {
        let Some(s) = s else { continue };
        anyhow::ensure!(!s.is_empty(), "{flag} needs at least one count");
        anyhow::ensure!(s.windows(2).all(|w| w[0] < w[1]), "{flag} must increase");
        anyhow::ensure!(
            own_start || s[0] == args.schedule[0],
            "{flag} starts from the demonstrations every method starts from: {}",
            args.schedule[0]
        );
    }
    anyhow::ensure!(args.refit_every != Some(0), "--refit-every is at least 1");
    super::experiment::check_only_seeds(args.only_seeds.as_deref(), args.seeds)?;
    anyhow::ensure!(
        args.dagger_refit_every != Some(0),
        "--dagger-refit-every is at least 1"
    );
    if let Some(n) = args.dagger_demos {
        anyhow::ensure!(
            args.schedule(MazeMethod::FlatDagger).contains(&n),
            "--dagger-demos {n} is not a count of flat DAgger's schedule"
        );
    }
    Ok(())
}

/// The new episodes of each fit that leads up to count `round` of `schedule`: all of the
/// first count's at once, then the chunks between two counts.
fn fits_up_to(args: &MazeArgs, schedule: &[usize], round: usize) -> Vec<usize> {
    match round {
        0 => vec![schedule[0]],
        _ => chunks(args, schedule[round] - schedule[round - 1]),
    }
}

/// The chunks of new episodes between two counts of a schedule, a refit after each.
fn chunks(args: &MazeArgs, new: usize) -> Vec<usize> {
    chunks_of(args.refit_every.unwrap_or(new), new)
}

/// `new` episodes in chunks of `every` (the last one shorter), a refit after each.
fn chunks_of(every: usize, new: usize) -> Vec<usize> {
    let every = every.max(1);
    let mut out = vec![every; new / every];
    if !new.is_multiple_of(every) {
        out.push(new % every);
    }
    out
}

pub fn run(args: MazeArgs) -> Result<()> {
    check_schedules(&args)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let image = maze::schema();
    let schema = match args.encoder {
        Encoder::Conv => image,
        Encoder::Flat => Schema::new(image.observation_dim(), image.actions().to_vec(), 0)?,
    };
    let csv = args.out.join("maze.csv");
    let rows: Mutex<Vec<Row>> = Mutex::new(Vec::new());
    let started = Instant::now();
    let seeds = args.seeds_to_run();
    let tasks: Vec<(u64, MazeMethod)> = seeds
        .iter()
        .flat_map(|&s| args.methods.iter().map(move |&m| (s, m)))
        .collect();
    println!(
        "{} runs: {} × {} seeds, schedule {:?}{}, {} encoder, {} at once",
        tasks.len(),
        args.methods
            .iter()
            .map(|m| m.name())
            .collect::<Vec<_>>()
            .join(","),
        seeds.len(),
        args.schedule,
        [
            ("hg-dagger", &args.hg_schedule),
            ("flat-dagger", &args.dagger_schedule)
        ]
        .iter()
        .filter_map(|(m, s)| s.as_ref().map(|s| format!(" ({m} {s:?})")))
        .collect::<String>(),
        match args.encoder {
            Encoder::Flat => "flat",
            Encoder::Conv => "conv",
        },
        args.jobs
    );
    super::interactive::parallel(tasks, args.jobs, |(seed, method)| {
        run_one(&args, &schema, seed, method, &mut |row| {
            println!(
                "{} seed {} at {} episodes: {} labels ({} HI + {} LO) → success {:.2}, per-step {:.3} ({:.0} s)",
                row.method.name(),
                row.seed,
                row.episodes,
                row.labels.total(),
                row.labels.high_level,
                row.labels.low_level,
                row.success,
                row.accuracy,
                row.seconds
            );
            let mut r = rows.lock().expect("rows");
            r.push(row);
            write_csv(&csv, &r)
        })
    })?;
    let rows = rows.into_inner().expect("rows");
    println!("\nall runs in {:.0} s\n", started.elapsed().as_secs_f64());
    print_table(&rows, &args.methods, &args.all_counts());
    plot(&args.out.join("maze.svg"), &rows, &args.methods)?;
    if args.methods.contains(&MazeMethod::HgDaggerQ) {
        super::hgq::figure(&args.out)?;
    }
    println!("\nwrote {} and maze.svg", csv.display());
    Ok(())
}

/// Gradient steps of a refit: `epochs` passes over `items`, at least `--min-steps`.
fn steps(args: &MazeArgs, epochs: f64, items: usize) -> usize {
    ((epochs * items as f64).ceil() as usize).max(args.min_steps)
}

fn config(args: &MazeArgs, seed: u64, round: usize, items: usize) -> TrainConfig {
    let mut model = serde_json::json!({});
    if let Some(conv) = &args.conv {
        model["conv"] = conv.clone();
    }
    let epochs = match (round, args.refit_epochs) {
        (1.., Some(e)) => e,
        _ => args.epochs,
    };
    TrainConfig {
        steps: steps(args, epochs, items),
        batch_size: args.batch,
        seed: seed * 1_000 + round as u64,
        learning_rate: match (round, args.refit_learning_rate) {
            (1.., Some(lr)) => lr,
            _ => args.learning_rate,
        },
        lr_schedule: args.lr_schedule,
        model: Some(model),
        ..TrainConfig::default()
    }
}

/// The model settings of `algorithm` (HVIL: procedure width; bc-lstm: its defaults), with the
/// convolutional encoder's if given (a flat policy's with the window beside it, under
/// `--flat-window`).
fn with_model(
    mut c: TrainConfig,
    args: &MazeArgs,
    algorithm: Algorithm,
    hierarchical: bool,
) -> TrainConfig {
    let m = c.model.get_or_insert_with(|| serde_json::json!({}));
    if let (false, true, Some(e)) = (hierarchical, args.flat_window, &args.option_encoder) {
        m["conv"]["beside"] = e.clone();
    }
    if algorithm == Algorithm::Hvil {
        m["php_hidden"] = args.php_hidden.into();
        m["posterior_samples"] = args.posterior_samples.into();
        m["php_linear"] = args.php_linear.into();
        if let (true, Some(e)) = (hierarchical, &args.option_encoder) {
            m["option_encoder"] = e.clone();
        }
    }
    c
}

/// One method on one seed, reporting a row per point of the schedule.
fn run_one(
    args: &MazeArgs,
    schema: &Schema,
    seed: u64,
    method: MazeMethod,
    report: &mut dyn FnMut(Row) -> Result<()>,
) -> Result<()> {
    let started = Instant::now();
    if method == MazeMethod::HgDaggerQ {
        let run = super::hgq::MazeRun {
            schedule: &args.schedule,
            test: args.test,
            hgq: args.hgq.as_ref(),
            out: &args.out,
        };
        return super::hgq::run_maze_method(&run, seed, first_map(seed), &mut |p| {
            report(Row {
                method,
                seed,
                episodes: p.episodes,
                labels: LabelCount {
                    high_level: p.high_level_labels,
                    low_level: 0,
                },
                passed: 0,
                success: p.success,
                accuracy: p.high_level_accuracy,
                seconds: p.seconds,
            })
        });
    }
    let env = crate::envs::get("maze").context("no maze in the registry")?;
    let teaching = |h: Hierarchy| {
        maze::Teaching::new(maze::TRAIN_SEED)
            .in_hierarchy(h)
            .starting_at(first_map(seed))
    };
    if let Some((driver, h)) = method.driver() {
        let flat = h.procedures().len() == 1;
        let h = args.sighted(h, flat);
        let mut teaching = teaching(h.clone());
        let schedule = args.schedule(method);
        let first = schedule[0];
        // Annotated demonstrations and labelled rollouts only: the posterior, which only
        // unannotated traces need, is not trained (the generator learns the same).
        let cfg = |round, items| {
            let mut c = with_model(
                config(args, seed, round, items),
                args,
                Algorithm::Hvil,
                !flat,
            );
            if let Some(m) = c.model.as_mut() {
                m["train_posterior"] = false.into();
            }
            c
        };
        let augment: Option<super::driver::Augment> =
            args.symmetries.then_some(maze::with_symmetric_copies);
        let mut state = Interactive::start_augmented(
            driver,
            schema,
            &h,
            &mut teaching,
            first,
            &cfg(0, first),
            augment,
        )?;
        state.retrain_unchanged = !args.no_refit_on_pass;
        state.once_per_state = args.dagger_once_per_state;
        let mut passed = 0;
        let mut refits = 0;
        for (round, &episodes) in schedule.iter().enumerate() {
            if round > 0 {
                passed = 0;
                let rolls_out = method == MazeMethod::FlatDagger
                    && args.dagger_demos.is_none_or(|n| episodes > n);
                if method == MazeMethod::FlatDagger {
                    state.method = if rolls_out {
                        Method::Dagger
                    } else {
                        Method::HBc
                    };
                }
                let fits = match (rolls_out, args.dagger_refit_every) {
                    (true, Some(every)) => chunks_of(every, episodes - schedule[round - 1]),
                    _ => fits_up_to(args, schedule, round),
                };
                for new in fits {
                    refits += 1;
                    // The aggregate after this refit: demonstrations and labelled rollouts.
                    let items = state.demos.len() + state.labelled.len() + new;
                    let mut c = cfg(refits, items);
                    if let (true, Some(e)) = (rolls_out, args.dagger_refit_epochs) {
                        c.steps = steps(args, e, items);
                    }
                    passed += state.round(schema, &h, &mut teaching, new, &c)?.passed;
                }
            }
            let (success, accuracy) = success(env, &state.policy, args.test, args.test_seed)?;
            report(Row {
                method,
                seed,
                episodes,
                labels: state.counted,
                passed,
                success,
                accuracy,
                seconds: started.elapsed().as_secs_f64(),
            })?;
        }
        return Ok(());
    }
    // HVIL and bc-lstm: the demonstrations flat BC gets, without their annotation, and the
    // same cost (one low-level label per action).
    let (algorithm, h) = match method {
        MazeMethod::Hvil => (Algorithm::Hvil, Some(maze::hierarchy())),
        MazeMethod::HvilGo => (Algorithm::Hvil, Some(maze::go_hierarchy())),
        _ => (Algorithm::BcLstm, None),
    };
    let h = h.map(|h| args.sighted(h, false));
    let mut teaching = teaching(maze::flat_hierarchy());
    let mut demos: Vec<Trace> = Vec::new();
    let mut labels = LabelCount::default();
    let flat = maze::flat_hierarchy();
    let mut policy: Option<PolicyArtifact> = None;
    let mut refits = 0;
    for (round, &episodes) in args.schedule.iter().enumerate() {
        for new in fits_up_to(args, &args.schedule, round) {
            for _ in 0..new {
                let d = teaching.demonstrate();
                labels.add_demonstration(&flat, &d);
                demos.push(d.without_annotation());
            }
            let cfg = with_model(
                config(args, seed, refits, demos.len()),
                args,
                algorithm,
                h.is_some(),
            );
            refits += 1;
            let copies;
            let train = if args.symmetries {
                copies = maze::with_symmetric_copies(schema, &flat, &demos, &[]).0;
                &copies
            } else {
                &demos
            };
            policy = Some(fit(
                algorithm,
                schema,
                h.as_ref(),
                train,
                &[],
                &cfg,
                policy.as_ref(),
            )?);
        }
        let trained = policy.as_ref().expect("a fit at every count");
        let (success, accuracy) = success(env, trained, args.test, args.test_seed)?;
        report(Row {
            method,
            seed,
            episodes,
            labels,
            passed: 0,
            success,
            accuracy,
            seconds: started.elapsed().as_secs_f64(),
        })?;
    }
    Ok(())
}

/// The fraction of the first `test` held-out maps (of `seed`: [`maze::TEST_SEED`], or
/// validation maps) on which the
/// policy reaches the goal within the episode limit, and its per-step accuracy on the
/// teacher's demonstrations there.
fn success(
    env: &dyn Environment,
    policy: &PolicyArtifact,
    test: usize,
    seed: u64,
) -> Result<(f64, f64)> {
    let policy = learn::Policy::load(policy)?;
    let instances = env.instances(test, seed);
    let demos: Vec<Trace> = instances
        .iter()
        .map(|i| i.demonstration.without_annotation())
        .collect();
    let accuracy = learn::evaluate(&policy, &demos)?.per_step_accuracy;
    let mut reached = 0;
    for instance in instances {
        reached += usize::from(env.success(&policy, instance)?);
    }
    Ok((reached as f64 / test.max(1) as f64, accuracy))
}

fn write_csv(path: &Path, rows: &[Row]) -> Result<()> {
    let mut rows = rows.to_vec();
    rows.sort_by_key(|r| (r.method.name(), r.seed, r.episodes));
    let tmp = path.with_extension("csv.tmp");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
    writeln!(
        f,
        "method,seed,episodes,labels,high_level_labels,low_level_labels,rollouts_passed,success,\
         per_step_accuracy,seconds"
    )?;
    for r in &rows {
        writeln!(
            f,
            "{},{},{},{},{},{},{},{:.4},{:.4},{:.1}",
            r.method.name(),
            r.seed,
            r.episodes,
            r.labels.total(),
            r.labels.high_level,
            r.labels.low_level,
            r.passed,
            r.success,
            r.accuracy,
            r.seconds
        )?;
    }
    f.flush()?;
    drop(f);
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Per method and schedule point: mean labels, success mean [min, max] over seeds.
struct Cell {
    method: MazeMethod,
    episodes: usize,
    labels: f64,
    mean: f64,
    min: f64,
    max: f64,
    seeds: usize,
}

fn summarize(rows: &[Row], methods: &[MazeMethod]) -> Vec<Cell> {
    let mut out = Vec::new();
    for &m in methods {
        let mut points: Vec<usize> = rows
            .iter()
            .filter(|r| r.method == m)
            .map(|r| r.episodes)
            .collect();
        points.sort_unstable();
        points.dedup();
        for episodes in points {
            let rs: Vec<&Row> = rows
                .iter()
                .filter(|r| r.method == m && r.episodes == episodes)
                .collect();
            let n = rs.len() as f64;
            let s = rs.iter().map(|r| r.success);
            out.push(Cell {
                method: m,
                episodes,
                labels: rs.iter().map(|r| r.labels.total() as f64).sum::<f64>() / n,
                mean: s.clone().sum::<f64>() / n,
                min: s.clone().fold(f64::INFINITY, f64::min),
                max: s.fold(f64::NEG_INFINITY, f64::max),
                seeds: rs.len(),
            });
        }
    }
    out
}

fn print_table(rows: &[Row], methods: &[MazeMethod], schedule: &[usize]) {
    print!("| episodes |");
    for m in methods {
        print!(" {} |", m.name());
    }
    println!();
    print!("|---:|");
    for _ in methods {
        print!("---|");
    }
    println!();
    let cells = summarize(rows, methods);
    for &e in schedule {
        print!("| {e} |");
        for &m in methods {
            match cells.iter().find(|c| c.method == m && c.episodes == e) {
                Some(c) => print!(
                    " {:.2} [{:.2}, {:.2}] @ {:.0}{} |",
                    c.mean,
                    c.min,
                    c.max,
                    c.labels,
                    if c.seeds < 3 {
                        format!(" ({} seeds)", c.seeds)
                    } else {
                        String::new()
                    }
                ),
                None => print!(" - |"),
            }
        }
        println!();
    }
    println!("(success mean [min, max] over seeds @ mean labels, HI + LO)");
}

fn plot(path: &Path, rows: &[Row], methods: &[MazeMethod]) -> Result<()> {
    use plotters::prelude::*;
    let summary = summarize(rows, methods);
    let max_x = rows
        .iter()
        .map(|r| r.labels.total() as f64)
        .fold(1.0, f64::max);
    let root = SVGBackend::new(path, (720, 480)).into_drawing_area();
    let mut chart = super::experiment::exact_match_chart(
        &root,
        "Maze: success on held-out maps against expert cost",
        max_x,
        "expert cost: labels (high-level + low-level, as Le et al. count them)",
        "success rate (line: mean over seeds; dots: seeds)",
    )?;
    for (i, m) in methods.iter().enumerate() {
        let index = MazeMethod::ALL.iter().position(|a| a == m).unwrap_or(i);
        let color = super::experiment::PALETTE[index % super::experiment::PALETTE.len()];
        super::experiment::draw_mean_and_seeds(
            &mut chart,
            m.name(),
            color,
            summary
                .iter()
                .filter(|c| c.method == *m)
                .map(|c| (c.labels, c.mean))
                .collect(),
            rows.iter()
                .filter(|r| r.method == *m)
                .map(|r| (r.labels.total() as f64, r.success))
                .collect(),
        )?;
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        maze: MazeArgs,
    }

    fn args(extra: &[&str]) -> MazeArgs {
        let window = r#"{"conv":{"blocks":[],"dense":256},"crop":{"size":7,"channel":0}}"#;
        let mut argv = vec![
            "maze",
            "--conv",
            r#"{"dense":128}"#,
            "--option-encoder",
            window,
        ];
        argv.extend_from_slice(extra);
        Cli::try_parse_from(argv).expect("arguments").maze
    }

    #[test]
    fn no_last_call_blinds_the_procedures_of_the_policies_it_names_and_no_others() {
        let blind = |h: &Hierarchy| h.procedures().iter().all(|p| !p.sees_last_call);
        let sees = |h: &Hierarchy| h.procedures().iter().all(|p| p.sees_last_call);
        let flat_only = args(&["--no-last-call", "flat"]);
        assert!(blind(&flat_only.sighted(maze::flat_hierarchy(), true)));
        assert!(sees(&flat_only.sighted(maze::hierarchy(), false)));
        let both = args(&["--no-last-call", "flat,hierarchical"]);
        assert!(blind(&both.sighted(maze::hierarchy(), false)));
        assert!(blind(&both.sighted(maze::go_hierarchy(), false)));
        let none = args(&[]);
        assert!(sees(&none.sighted(maze::flat_hierarchy(), true)));
        assert!(sees(&none.sighted(maze::hierarchy(), false)));
    }

    #[test]
    fn flat_policies_read_the_options_window_beside_the_root_encoder_under_flat_window() {
        let window = args(&[]).option_encoder.unwrap();
        let a = args(&["--flat-window"]);
        let model = |hierarchical, algorithm| {
            with_model(config(&a, 0, 0, 10), &a, algorithm, hierarchical)
                .model
                .unwrap()
        };
        let flat = model(false, Algorithm::Hvil);
        assert_eq!(flat["conv"]["beside"], window);
        assert_eq!(flat["conv"]["dense"], 128);
        assert_eq!(model(false, Algorithm::BcLstm)["conv"]["beside"], window);
        // The hierarchy's root keeps its encoder; its options read the window.
        let deep = model(true, Algorithm::Hvil);
        assert!(deep["conv"].get("beside").is_none());
        assert_eq!(deep["option_encoder"], window);
        // Without the flag a flat policy reads the root's encoder alone.
        let plain = args(&[]);
        let m = with_model(config(&plain, 0, 0, 10), &plain, Algorithm::Hvil, false);
        assert!(m.model.unwrap()["conv"].get("beside").is_none());
    }

    #[test]
    fn refit_every_cuts_the_new_episodes_into_chunks_and_without_it_one_refit_takes_them_all() {
        assert_eq!(chunks(&args(&[]), 50), vec![50]);
        assert_eq!(chunks(&args(&["--refit-every", "1"]), 3), vec![1, 1, 1]);
        assert_eq!(
            chunks(&args(&["--refit-every", "20"]), 50),
            vec![20, 20, 10]
        );
        assert!(check_schedules(&args(&["--refit-every", "0"])).is_err());
        // The first fit takes `--epochs`, every refit after it `--refit-epochs`.
        let a = args(&["--epochs", "10", "--refit-epochs", "1", "--min-steps", "1"]);
        assert_eq!(config(&a, 0, 0, 50).steps, 500);
        assert_eq!(config(&a, 0, 7, 57).steps, 57);
    }

    #[test]
    fn flat_daggers_schedule_may_start_from_its_own_warm_start_and_hg_daggers_may_not() {
        let a = args(&["--schedule", "50,100", "--dagger-schedule", "200,300"]);
        check_schedules(&a).unwrap();
        assert_eq!(a.schedule(MazeMethod::FlatDagger), &[200, 300]);
        assert_eq!(a.schedule(MazeMethod::FlatBc), &[50, 100]);
        assert_eq!(a.all_counts(), vec![50, 100, 200, 300]);
        let a = args(&["--schedule", "50,100", "--hg-schedule", "200,300"]);
        assert!(check_schedules(&a).is_err());
        let a = args(&["--schedule", "50,100", "--dagger-schedule", "300,200"]);
        assert!(check_schedules(&a).is_err());
    }

    #[test]
    fn only_seeds_runs_those_seeds_and_each_must_be_below_seeds() {
        assert_eq!(args(&[]).seeds_to_run(), vec![0, 1, 2]);
        let a = args(&["--seeds", "9", "--only-seeds", "3,4,8"]);
        check_schedules(&a).unwrap();
        assert_eq!(a.seeds_to_run(), vec![3, 4, 8]);
        assert!(check_schedules(&args(&["--only-seeds", "3"])).is_err());
    }

    #[test]
    fn dagger_demos_must_be_a_count_of_flat_daggers_schedule() {
        let with = |n| {
            let schedules = ["--schedule", "50,100", "--dagger-schedule", "50,100,200"];
            args(&[&schedules[..], &["--dagger-demos", n]].concat())
        };
        check_schedules(&with("100")).unwrap();
        assert!(check_schedules(&with("150")).is_err());
        assert!(check_schedules(&args(&["--dagger-refit-every", "0"])).is_err());
    }

    #[test]
    fn flat_dagger_with_dagger_demos_is_flat_bc_up_to_that_count_and_rolls_out_after_it() {
        let a = args(&[
            "--schedule",
            "2,4",
            "--dagger-schedule",
            "2,4,6",
            "--dagger-demos",
            "4",
            "--encoder",
            "flat",
            "--epochs",
            "1",
            "--min-steps",
            "5",
            "--php-hidden",
            "8",
            "--test",
            "2",
            "--jobs",
            "1",
        ]);
        check_schedules(&a).unwrap();
        let schema = maze::schema();
        let schema = Schema::new(schema.observation_dim(), schema.actions().to_vec(), 0).unwrap();
        let rows = |method| {
            let mut rows = Vec::new();
            run_one(&a, &schema, 0, method, &mut |r: Row| {
                rows.push(r);
                Ok(())
            })
            .unwrap();
            rows
        };
        let (bc, dagger) = (rows(MazeMethod::FlatBc), rows(MazeMethod::FlatDagger));
        assert_eq!((bc.len(), dagger.len()), (2, 3));
        for (b, d) in bc.iter().zip(&dagger) {
            assert_eq!(b.episodes, d.episodes);
            assert_eq!(b.labels.low_level, d.labels.low_level);
            assert_eq!((b.success, b.accuracy), (d.success, d.accuracy));
        }
        // Two rollouts after the demonstrations: labelled, at no more than 100 steps each.
        let added = dagger[2].labels.low_level - dagger[1].labels.low_level;
        assert!(
            (1..=200).contains(&added),
            "{added} labels from two rollouts"
        );
    }
}
