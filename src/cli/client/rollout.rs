//! `hilt rollout`: runs a built-in environment here and asks the server for every action over
//! the session API, then compares each episode with the teacher's.

use anyhow::Context;
use clap::Args;
use futures::StreamExt;

use super::{block_on, Client, Connection};
use crate::envs::env_arg;
use crate::envs::{Environment, Instance};
use crate::learn::rollout::{Rollout, RolloutStep};
use crate::wire::{CreateSession, Step};

#[derive(Args, Debug)]
pub struct RolloutArgs {
    #[command(flatten)]
    pub conn: Connection,
    #[arg(long)]
    pub policy: i64,
    #[arg(long, default_value = "bubblesort", value_parser = env_arg())]
    pub env: &'static dyn Environment,
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Draws the instances: the same seed gives the ones `hilt gen --seed` demonstrates.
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
    /// The policy terminated and the teacher's judge says the episode achieved the task.
    achieved: bool,
    steps: usize,
    teacher_steps: usize,
}

async fn episode(
    client: &Client,
    env: &dyn Environment,
    policy: i64,
    instance: Instance,
) -> anyhow::Result<Episode> {
    let Instance {
        mut episode,
        demonstration: teacher,
        judge,
    } = instance;
    let schema = env.schema();
    let expected = teacher.actions();
    // Cut off where the in-process judge cuts it off (`Environment::success`).
    let limit = env.episode_limit(&teacher);
    let task = episode.task();
    let session = client
        .open_session(
            policy,
            &CreateSession {
                task: task.clone(),
                ..Default::default()
            },
        )
        .await?;
    let sid = session.id.as_str();
    let mut steps = Vec::new();
    let mut terminated = false;
    while steps.len() < limit {
        let observation = episode.observation();
        let answer = client.step(sid, &Step::new(observation.clone())).await?;
        let action = match answer.action.as_deref() {
            None => None,
            Some(name) => Some(
                schema
                    .action_id(name)
                    .with_context(|| format!("the policy answered an unknown action {name:?}"))?,
            ),
        };
        steps.push(RolloutStep {
            observation,
            action,
            decisions: Vec::new(),
            value: None,
        });
        match action {
            None => {
                terminated = true;
                break;
            }
            Some(a) => episode.act(a, answer.arg),
        }
    }
    // Closed now rather than left to the idle expiry.
    client.close_session(sid).await?;
    let actions: Vec<_> = steps.iter().filter_map(|s| s.action).collect();
    let rollout = Rollout {
        task,
        steps,
        terminated,
    };
    Ok(Episode {
        exact: terminated && actions == expected,
        achieved: judge.inspect_full(&rollout),
        steps: actions.len() + usize::from(terminated),
        teacher_steps: teacher.len(),
    })
}

pub fn run(args: RolloutArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.episodes >= 1, "--episodes must be at least 1");
    let client = args.conn.client()?;
    let env = args.env;
    let instances = env.instances(args.episodes, args.seed);
    block_on(async move {
        let started = std::time::Instant::now();
        let client = &client;
        let results: Vec<Episode> = futures::stream::iter(instances)
            .map(|instance| episode(client, env, args.policy, instance))
            .buffered(args.parallel.max(1))
            .collect::<Vec<_>>()
            .await
            .into_iter()
            .collect::<anyhow::Result<_>>()?;
        let n = results.len();
        let exact = results.iter().filter(|e| e.exact).count();
        let achieved = results.iter().filter(|e| e.achieved).count();
        let steps: usize = results.iter().map(|e| e.steps).sum();
        let teacher: usize = results.iter().map(|e| e.teacher_steps).sum();
        let secs = started.elapsed().as_secs_f64();
        println!(
            "policy {} on {n} {} episodes (seed {}): exact match {exact}/{n} ({:.3}), \
             {} {achieved}/{n} ({:.3})",
            args.policy,
            env.title(),
            args.seed,
            exact as f64 / n as f64,
            env.goal_reached(),
            achieved as f64 / n as f64,
        );
        println!(
            "steps: policy {steps}, teacher {teacher}; {:.0} steps/s over the API",
            steps as f64 / secs
        );
        Ok(())
    })
}
