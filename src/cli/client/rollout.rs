//! `hilt rollout`: runs the built-in BubbleSort environment here and asks the server for every
//! action over the session API, then compares each episode with the teacher's.

use anyhow::Context;
use clap::{Args, ValueEnum};
use futures::StreamExt;
use rand::SeedableRng;

use super::{block_on, Client, Connection};
use crate::envs::bubblesort::{self, Env};
use crate::wire::{CreateSession, Step};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum RolloutEnv {
    Bubblesort,
}

#[derive(Args, Debug)]
pub struct RolloutArgs {
    #[command(flatten)]
    pub conn: Connection,
    #[arg(long)]
    pub policy: i64,
    #[arg(long, value_enum, default_value = "bubblesort")]
    pub env: RolloutEnv,
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Draws the instances: the same seed gives the arrays `hilt gen --seed` demonstrates.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Episodes stepped at once.
    #[arg(long, default_value_t = 4)]
    pub parallel: usize,
}

/// How one episode went.
#[derive(Debug)]
struct Episode {
    /// Every action and the termination equal the teacher's.
    exact: bool,
    sorted: bool,
    steps: usize,
    teacher_steps: usize,
}

async fn episode(client: &Client, policy: i64, env: Env) -> anyhow::Result<Episode> {
    let teacher = bubblesort::demonstrate(env.clone());
    let expected = teacher.actions();
    // A policy that never terminates is cut off well past the teacher's length.
    let limit = 2 * teacher.len() + 10;
    let session = client
        .open_session(policy, &CreateSession { task: env.task() })
        .await?;
    let sid = session.id.as_str();
    let mut env = env;
    let mut actions = Vec::new();
    let mut terminated = false;
    while actions.len() < limit {
        let answer = client
            .step(
                sid,
                &Step {
                    observation: env.observation().to_vec(),
                },
            )
            .await?;
        match answer.action.as_deref() {
            None => {
                terminated = true;
                break;
            }
            Some(name) => {
                let a = bubblesort::ACTIONS
                    .iter()
                    .position(|n| *n == name)
                    .with_context(|| format!("the policy answered an unknown action {name:?}"))?;
                env.act(a);
                actions.push(a);
            }
        }
    }
    // Closed now rather than left to the idle expiry.
    client.close_session(sid).await?;
    Ok(Episode {
        exact: terminated && actions == expected,
        sorted: terminated && env.is_sorted(),
        steps: actions.len() + usize::from(terminated),
        teacher_steps: teacher.len(),
    })
}

pub fn run(args: RolloutArgs) -> anyhow::Result<()> {
    let RolloutEnv::Bubblesort = args.env;
    anyhow::ensure!(args.episodes >= 1, "--episodes must be at least 1");
    let client = args.conn.client()?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed);
    let envs: Vec<Env> = (0..args.episodes).map(|_| Env::random(&mut rng)).collect();
    block_on(async move {
        let started = std::time::Instant::now();
        let client = &client;
        let results: Vec<Episode> = futures::stream::iter(envs)
            .map(|env| episode(client, args.policy, env))
            .buffered(args.parallel.max(1))
            .collect::<Vec<_>>()
            .await
            .into_iter()
            .collect::<anyhow::Result<_>>()?;
        let n = results.len();
        let exact = results.iter().filter(|e| e.exact).count();
        let sorted = results.iter().filter(|e| e.sorted).count();
        let steps: usize = results.iter().map(|e| e.steps).sum();
        let teacher: usize = results.iter().map(|e| e.teacher_steps).sum();
        let secs = started.elapsed().as_secs_f64();
        println!(
            "policy {} on {n} BubbleSort episodes (seed {}): exact match {exact}/{n} ({:.3}), \
             sorted {sorted}/{n} ({:.3})",
            args.policy,
            args.seed,
            exact as f64 / n as f64,
            sorted as f64 / n as f64,
        );
        println!(
            "steps: policy {steps}, teacher {teacher}; {:.0} steps/s over the API",
            steps as f64 / secs
        );
        Ok(())
    })
}
