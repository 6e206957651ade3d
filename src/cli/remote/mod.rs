//! `hilt dagger`, `hilt hg-dagger` and `hilt h-bc`: interactive rounds against a server with
//! the teacher on the client side, as a program speaking the teacher protocol
//! ([`protocol`]; `hilt teacher ENV` is the built-in one, [`builtin`]).
//!
//! A round rolls the current policy out over sessions on the teacher's instances (the teacher
//! steps its environment, the server picks the actions), reads each session's trajectory,
//! asks the teacher for feedback as the method prescribes (the strategies of
//! [`crate::learn::feedback`], as in process), posts it to the dataset with the round number
//! (each piece's cost checked against the one the server counts), and retrains an HVIL policy
//! from the current one on the dataset's traces and labelled rollouts. h-BC instead uploads
//! more annotated demonstrations. Seeds follow `hilt experiment interactive`: round `r`
//! retrains with seed `1000·seed + r`, so the two reproduce each other.

pub mod builtin;
pub mod protocol;

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use futures::StreamExt;
use serde::Serialize;

use super::client::{block_on, Client, Connection};
use super::driver::{self, Method};
use crate::domain::{Hierarchy, HierarchySpec, Schema, Trace, TraceSpec};
use crate::learn::feedback::{choice_name, demonstration_cost, Cost, Feedback, FeedbackKind};
use crate::learn::rollout::Rollout;
use crate::learn::TrainConfig;
use crate::policy::executor::Choice;
use crate::store::jobs::JobStatus;
use crate::wire::{
    CreateFeedback, CreateJob, CreateSession, Evaluate, Job, JobEvent, LabelRequest, Problem, Step,
    UploadTraces, WarmStart,
};
use protocol::{Demonstration, Observed, RemoteExpert, Request, TeacherProcess};

#[derive(Args, Debug)]
pub struct RemoteArgs {
    #[command(flatten)]
    pub conn: Connection,
    /// The teacher: a shell command answering the teacher protocol in JSON lines on its
    /// standard input and output (see the README), e.g. `hilt teacher bubblesort --seed 1`
    /// or `python3 -m hilt_client.teacher bubblesort --seed 1`.
    #[arg(long)]
    pub teacher: String,
    /// The dataset the feedback (or, for h-BC, the demonstrations) goes to, and the retrains
    /// train on.
    #[arg(long)]
    pub dataset: i64,
    /// The policy the first round rolls out (an HVIL policy).
    #[arg(long)]
    pub policy: i64,
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// Rollouts (DAgger, hg-DAgger) or new demonstrations (h-BC) per round.
    #[arg(long, default_value_t = 5)]
    pub episodes: usize,
    /// The first round's number (feedback is stored with it; seeds derive from it).
    #[arg(long, default_value_t = 1)]
    pub first_round: i64,
    /// Training items (traces or labelled rollouts) of each round's warm retrain.
    #[arg(long, default_value_t = 1_500)]
    pub round_steps: usize,
    /// Round `r` retrains with seed `1000·seed + r` (as `hilt experiment interactive` does for
    /// its seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Exact match of every round's policy (and the first) on this dataset's traces.
    #[arg(long)]
    pub evaluate: Option<i64>,
    /// Also write one JSON object a round here (JSON lines).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// An alias of the dataset (e.g. `production`), created if need be: rounds roll out
    /// through it, and after each round's retrain it moves to the new policy, so that a
    /// client using the alias gets the newest policy. The server only lets an alias point at a
    /// policy trained on the dataset: if `--policy` is one, the alias moves to it first;
    /// otherwise the first round rolls out `--policy` by its id and the alias starts at the
    /// first retrain.
    #[arg(long)]
    pub alias: Option<String>,
}

/// What one round did (a line of `--out`); round `first_round - 1` is the start.
#[derive(Debug, Clone, Serialize)]
pub struct RoundRow {
    pub method: &'static str,
    pub round: i64,
    /// The policy after the round (the one it rolled out, for the start).
    pub policy_id: i64,
    pub job_id: Option<i64>,
    pub rollouts: usize,
    /// Rollouts that needed no correction (see [`driver::clean`]).
    pub passed: usize,
    pub demos: usize,
    /// The round's expert cost, as the client counted it.
    pub round_cost: Cost,
    /// The same, as the server counts the dataset's feedback of that round.
    pub server_round_cost: Cost,
    /// The dataset's expert cost so far: its annotated demonstrations (`HierDemo`) and its
    /// feedback, every round.
    pub cost: Cost,
    pub labels: u64,
    pub inspections: u64,
    pub exact_match: Option<f64>,
    pub per_step_accuracy: Option<f64>,
}

pub fn run(method: Method, args: RemoteArgs) -> Result<()> {
    ensure!(args.first_round >= 1, "--first-round must be at least 1");
    if let Some(alias) = &args.alias {
        ensure!(
            crate::http::policies::valid_alias_name(alias),
            "--alias {alias:?}: an alias name is 1 to {} letters, digits, '.', '_' or '-', \
             starting with a letter or a digit",
            crate::http::policies::MAX_ALIAS_CHARS
        );
    }
    let client = args.conn.client()?;
    let mut teacher = TeacherProcess::spawn(&args.teacher)?;
    block_on(async move {
        let rows = drive(method, &client, &mut teacher, &args).await?;
        print_table(&rows);
        Ok(())
    })
}

/// The policy's hierarchy (the retrains keep it) and schema.
async fn skeleton(client: &Client, policy: i64) -> Result<(Schema, HierarchySpec, Hierarchy)> {
    let p = client.policy(policy).await?;
    let spec = p.config.hierarchy.with_context(|| {
        format!("policy {policy} is not hierarchical: interactive rounds retrain an HVIL policy")
    })?;
    let h = Hierarchy::new(spec.clone(), &p.config.schema)
        .map_err(|e| anyhow::anyhow!("policy {policy}'s hierarchy{}: {}", e.pointer, e.message))?;
    Ok((p.config.schema, spec, h))
}

fn add(total: &mut Cost, c: &Cost) {
    total.full_inspections += c.full_inspections;
    total.full_labels += c.full_labels;
    total.high_level_labels += c.high_level_labels;
    total.low_level_labels += c.low_level_labels;
    total.low_level_inspections += c.low_level_inspections;
}

fn cost_of(by_kind: &std::collections::BTreeMap<String, i64>) -> Cost {
    let mut c = Cost::default();
    for (kind, units) in by_kind {
        if let Some(k) = FeedbackKind::from_name(kind) {
            c.add(k, *units as u64);
        }
    }
    c
}

/// The cost of the dataset's annotated demonstrations.
async fn demos_cost(client: &Client, dataset: i64, schema: &Schema, h: &Hierarchy) -> Result<Cost> {
    let text = client.download_traces(dataset).await?;
    let mut cost = Cost::default();
    for (i, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
        let spec: TraceSpec = serde_json::from_str(line)
            .with_context(|| format!("reading trace {i} of dataset {dataset}"))?;
        if spec.annotation.is_none() {
            continue;
        }
        let trace = Trace::parse(spec, schema)
            .map_err(|e| anyhow::anyhow!("trace {i}{}: {}", e.pointer, e.message))?;
        let c = demonstration_cost(h, &trace)
            .map_err(|e| anyhow::anyhow!("trace {i}{}: {}", e.pointer, e.message))?;
        add(&mut cost, &c);
    }
    Ok(cost)
}

/// The feedback as the API takes it.
fn feedback_request(
    h: &Hierarchy,
    rollout: &Rollout,
    dataset: i64,
    round: i64,
    f: &Feedback,
) -> CreateFeedback {
    let labels = (!f.kind().is_inspection()).then(|| {
        f.labels()
            .iter()
            .map(|l| {
                let d = rollout
                    .decision(l.at)
                    .expect("a label of a recorded decision");
                LabelRequest {
                    step: l.at.step,
                    decision: l.at.decision,
                    choice: choice_name(h, &d.frame, l.choice).map(str::to_string),
                    arg: match l.choice {
                        Choice::Call { arg, .. } => arg,
                        Choice::Terminate => None,
                    },
                }
            })
            .collect()
    });
    let (passed, segment) = match f {
        Feedback::FullInspection { passed } => (Some(*passed), None),
        Feedback::LowLevelInspection { segment, passed } => (Some(*passed), Some(*segment)),
        Feedback::LowLevelLabels { segment, .. } => (None, Some(*segment)),
        Feedback::FullLabels { .. } | Feedback::HighLevelLabels { .. } => (None, None),
    };
    CreateFeedback {
        dataset_id: dataset,
        round,
        kind: f.kind().name().to_string(),
        passed,
        segment,
        labels,
    }
}

/// One rollout of `policy` on a fresh instance of the teacher's, over a session: stops when
/// the policy terminates, the teacher's environment ends the episode, the horizon is reached
/// (the rollout is then cut, not terminated) or the server answers a step 409 (the policy
/// cannot go on; the in-process rollout stops there too). Returns the session and its
/// trajectory read back as a rollout.
async fn roll_out(
    client: &Client,
    teacher: &mut TeacherProcess,
    policy: i64,
    through: Option<(i64, &str)>,
    h: &Hierarchy,
) -> Result<(String, crate::wire::Trajectory, Rollout)> {
    let instance: protocol::Instance = teacher.ask(&Request::Reset)?;
    let body = CreateSession {
        task: instance.task.clone(),
        ..Default::default()
    };
    let session = match through {
        None => client.open_session(policy, &body).await?.id,
        Some((dataset, alias)) => {
            let created = client.open_alias_session(dataset, alias, &body).await?;
            if created.policy_id != policy {
                client.close_session(&created.id).await?;
                bail!(
                    "alias {alias:?} of dataset {dataset} points at policy {}, not at policy \
                     {policy} this run moved it to: something else moved it",
                    created.policy_id
                );
            }
            created.id
        }
    };
    let mut observation = instance.observation;
    let mut steps = 0;
    let mut terminated = false;
    while instance.horizon.is_none_or(|horizon| steps < horizon) {
        let answer = match client.step(&session, &Step::new(observation)).await {
            Ok(a) => a,
            Err(e) if e.downcast_ref::<Problem>().is_some_and(|p| p.status == 409) => break,
            Err(e) => return Err(e),
        };
        steps += 1;
        let Some(action) = answer.action else {
            terminated = true;
            break;
        };
        let o: Observed = teacher.ask(&Request::Step {
            action,
            arg: answer.arg,
        })?;
        observation = o.observation;
        if o.done {
            break;
        }
    }
    let t = if terminated {
        client.trajectory(&session).await?
    } else {
        finish(client, &session).await?
    };
    let rollout = Rollout::from_view(t.task.clone(), &t.steps, t.terminated, h).map_err(|e| {
        anyhow::anyhow!("session {session}'s trajectory{}: {}", e.pointer, e.message)
    })?;
    Ok((session, t, rollout))
}

/// Ends a session the client cut off (its horizon, its environment's end, a 409) and reads
/// its trajectory: `POST /v1/sessions/{id}/finish` where the server has it (feedback is on
/// finished sessions), else `GET /v1/sessions/{id}/trajectory` (a server without the route,
/// which judges a running session as it stands).
async fn finish(client: &Client, session: &str) -> Result<crate::wire::Trajectory> {
    match client.finish_session(session).await {
        Ok(t) => Ok(t),
        Err(e)
            if e.downcast_ref::<Problem>()
                .is_some_and(|p| matches!(p.status, 404 | 405)) =>
        {
            client.trajectory(session).await
        }
        Err(e) => Err(e),
    }
}

/// Follows job `id` to its end; the job when it succeeded.
async fn wait(client: &Client, id: i64) -> Result<Job> {
    let mut events = client.job_events(id).await?;
    while let Some(ev) = events.next().await {
        match ev? {
            JobEvent::End(job) if job.status == JobStatus::Succeeded => return Ok(*job),
            JobEvent::End(job) => bail!(
                "job {id} {}: {}",
                job.status.as_str(),
                job.error.as_deref().unwrap_or("no error given")
            ),
            JobEvent::Error(message) => bail!("job {id}: {message}"),
            _ => {}
        }
    }
    bail!("the server closed the event stream of job {id} before the job ended")
}

async fn drive(
    method: Method,
    client: &Client,
    teacher: &mut TeacherProcess,
    args: &RemoteArgs,
) -> Result<Vec<RoundRow>> {
    let (schema, spec, h) = skeleton(client, args.policy).await?;
    let dataset = args.dataset;
    let mut cost = demos_cost(client, dataset, &schema, &h).await?;
    add(
        &mut cost,
        &cost_of(&client.feedback_summary(dataset).await?.cost),
    );
    let mut out = match &args.out {
        Some(path) => Some(std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        )),
        None => None,
    };
    let mut policy = args.policy;
    // Whether the alias points at `policy` (the rollouts then go through it).
    let mut aliased = false;
    if let Some(alias) = &args.alias {
        if client.policy(policy).await?.dataset_id == dataset {
            client.move_alias(dataset, alias, policy).await?;
            aliased = true;
        } else {
            eprintln!(
                "note: policy {policy} was not trained on dataset {dataset}: round {} rolls it \
                 out by its id, alias {alias:?} starts at its retrain",
                args.first_round
            );
        }
    }
    let mut rows = Vec::new();
    let last = args.first_round + args.rounds as i64;
    for round in args.first_round - 1..last {
        let mut row = RoundRow {
            method: method.name(),
            round,
            policy_id: policy,
            job_id: None,
            rollouts: 0,
            passed: 0,
            demos: 0,
            round_cost: Cost::default(),
            server_round_cost: Cost::default(),
            cost,
            labels: 0,
            inspections: 0,
            exact_match: None,
            per_step_accuracy: None,
        };
        if round >= args.first_round {
            let mut round_cost = Cost::default();
            if method == Method::HBc {
                let mut traces = Vec::with_capacity(args.episodes);
                for _ in 0..args.episodes {
                    let d: Demonstration = teacher.ask(&Request::Demonstrate)?;
                    let trace = Trace::parse(d.trace.clone(), &schema).map_err(|e| {
                        anyhow::anyhow!("the teacher's demonstration{}: {}", e.pointer, e.message)
                    })?;
                    let c = demonstration_cost(&h, &trace).map_err(|e| {
                        anyhow::anyhow!("the teacher's demonstration{}: {}", e.pointer, e.message)
                    })?;
                    add(&mut round_cost, &c);
                    traces.push(d.trace);
                }
                row.demos = traces.len();
                if !traces.is_empty() {
                    client
                        .upload_traces(dataset, &UploadTraces { traces })
                        .await?;
                }
            } else {
                let through = args
                    .alias
                    .as_deref()
                    .filter(|_| aliased)
                    .map(|a| (dataset, a));
                for _ in 0..args.episodes {
                    let (session, trajectory, rollout) =
                        roll_out(client, teacher, policy, through, &h).await?;
                    let feedback = {
                        let expert = RemoteExpert::new(teacher, &h, &trajectory, &rollout)?;
                        let fb = driver::feedback(method, &expert, &rollout, &h, false);
                        expert.finish()?;
                        fb
                    };
                    for f in &feedback {
                        let body = feedback_request(&h, &rollout, dataset, round, f);
                        let created = client.post_feedback(&session, &body).await?;
                        ensure!(
                            created.cost as u64 == f.cost(),
                            "the server counted {} for {} feedback, the client {}",
                            created.cost,
                            created.kind,
                            f.cost()
                        );
                        round_cost.add_feedback(f);
                    }
                    row.rollouts += 1;
                    row.passed += usize::from(driver::clean(method, &rollout, &feedback));
                    client.close_session(&session).await?;
                }
                let summary = client.feedback_summary(dataset).await?;
                if let Some(r) = summary.rounds.iter().find(|r| r.round == round) {
                    row.server_round_cost = cost_of(&r.cost);
                }
                if row.server_round_cost != round_cost {
                    eprintln!(
                        "note: dataset {dataset} holds other feedback of round {round} too: \
                         the server counts {:?} for it, this run {round_cost:?}",
                        row.server_round_cost
                    );
                }
            }
            row.round_cost = round_cost;
            add(&mut cost, &round_cost);
            row.cost = cost;

            let mut job = CreateJob::new(dataset, "hvil");
            job.hierarchy = Some(spec.clone());
            job.config = Some(TrainConfig {
                steps: args.round_steps,
                seed: args.seed * 1_000 + round as u64,
                ..TrainConfig::default()
            });
            job.warm_start = Some(WarmStart { policy_id: policy });
            let queued = client.create_job(&job).await?;
            let done = wait(client, queued.id).await?;
            policy = done
                .policy_id
                .with_context(|| format!("job {} succeeded without a policy", done.id))?;
            row.job_id = Some(done.id);
            row.policy_id = policy;
            if let Some(alias) = &args.alias {
                client.move_alias(dataset, alias, policy).await?;
                aliased = true;
            }
        }
        row.labels = cost.labels();
        row.inspections = cost.inspections();
        if let Some(on) = args.evaluate {
            let e = client
                .evaluate(
                    policy,
                    &Evaluate {
                        dataset_id: Some(on),
                        max_traces: None,
                        traces: None,
                    },
                )
                .await?
                .evaluation;
            row.exact_match = Some(e.exact_match);
            row.per_step_accuracy = Some(e.per_step_accuracy);
        }
        eprintln!(
            "{} round {round}: policy {policy}, {} labels, {} inspections{}",
            method.name(),
            row.labels,
            row.inspections,
            row.exact_match
                .map(|m| format!(" → exact match {m:.2}"))
                .unwrap_or_default()
        );
        if let Some(out) = out.as_mut() {
            serde_json::to_writer(&mut *out, &row)?;
            out.write_all(b"\n")?;
            out.flush()?;
        }
        rows.push(row);
    }
    Ok(rows)
}

fn print_table(rows: &[RoundRow]) {
    println!("| method | round | policy | labels | inspections | rollouts passed | exact match |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for r in rows {
        println!(
            "| {} | {} | {} | {} | {} | {} | {} |",
            r.method,
            r.round,
            r.policy_id,
            r.labels,
            r.inspections,
            if r.rollouts > 0 {
                format!("{}/{}", r.passed, r.rollouts)
            } else {
                "-".into()
            },
            r.exact_match
                .map_or_else(|| "-".into(), |m| format!("{m:.3}"))
        );
    }
}
