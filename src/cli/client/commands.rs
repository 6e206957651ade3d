//! `hilt upload`, `hilt train`, `hilt jobs list|watch` and `hilt policies`.

use std::io::Read;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use serde::de::DeserializeOwned;

use super::{block_on, watch, Connection};
use crate::domain::HierarchySpec;
use crate::envs::env_arg;
use crate::envs::Environment;
use crate::learn::TrainConfig;
use crate::wire::{CreateDataset, CreateJob, DatasetHierarchy, Job, Policy};

#[derive(Args, Debug)]
pub struct UploadArgs {
    #[command(flatten)]
    pub conn: Connection,
    /// The dataset to add the traces to.
    #[arg(long, conflicts_with = "create", required_unless_present = "create")]
    pub dataset: Option<i64>,
    /// Create a dataset with this name first (its schema from --preset or --schema).
    #[arg(long)]
    pub create: Option<String>,
    /// The schema of the dataset --create makes.
    #[arg(long, requires = "create", conflicts_with = "schema", value_parser = env_arg())]
    pub preset: Option<&'static dyn Environment>,
    /// A JSON file `{"observation_dim", "actions", "task_dim"}`: the schema of the dataset
    /// --create makes.
    #[arg(long, requires = "create")]
    pub schema: Option<PathBuf>,
    /// A JSON file `{"root", "procedures": [...]}`: the hierarchy every annotated upload to the
    /// dataset --create makes is replayed through (an upload that does not replay is refused).
    #[arg(long, requires = "create", conflicts_with = "hierarchy_preset")]
    pub hierarchy: Option<PathBuf>,
    /// As --hierarchy, a built-in environment's hierarchy.
    #[arg(long, requires = "create", value_parser = env_arg())]
    pub hierarchy_preset: Option<&'static dyn Environment>,
    /// NDJSON traces, one a line (`-` for standard input), as `hilt gen` writes them.
    pub file: PathBuf,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    pub conn: Connection,
    #[arg(long)]
    pub dataset: i64,
    /// An algorithm name: hvil, bc-lstm, bc-mlp or hg-dagger-q (h-BC is hvil on annotated demos).
    #[arg(long, default_value = "hvil")]
    pub algorithm: String,
    /// A built-in hierarchy.
    #[arg(long, conflicts_with = "hierarchy", value_parser = env_arg())]
    pub preset: Option<&'static dyn Environment>,
    /// A JSON file with the hierarchy `{"root", "procedures": [...]}`.
    #[arg(long)]
    pub hierarchy: Option<PathBuf>,
    /// Training traces to see.
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Train on at most this many of the dataset's traces (the first ones).
    #[arg(long)]
    pub max_traces: Option<usize>,
    /// Follow the job to its end (as `hilt jobs watch`).
    #[arg(long)]
    pub watch: bool,
}

#[derive(Subcommand, Debug)]
pub enum JobsCommand {
    /// Follow a job live (a progress bar on a terminal, plain lines otherwise); exits 0 when it
    /// succeeds and 1 when it fails or is cancelled.
    Watch {
        #[command(flatten)]
        conn: Connection,
        id: i64,
    },
    /// Every job, newest last.
    List {
        #[command(flatten)]
        conn: Connection,
        #[arg(long)]
        dataset: Option<i64>,
        /// queued, running, succeeded, failed or cancelled.
        #[arg(long)]
        status: Option<String>,
    },
}

#[derive(Args, Debug)]
pub struct PoliciesArgs {
    #[command(flatten)]
    pub conn: Connection,
    /// Only the policies trained on this dataset.
    #[arg(long)]
    pub dataset: Option<i64>,
}

fn read_json_file<T: DeserializeOwned>(path: &PathBuf, what: &str) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not {what}", path.display()))
}

pub fn upload(args: UploadArgs) -> anyhow::Result<()> {
    let body = if args.file.as_os_str() == "-" {
        let mut buf = Vec::new();
        std::io::stdin()
            .read_to_end(&mut buf)
            .context("reading standard input")?;
        buf
    } else {
        std::fs::read(&args.file).with_context(|| format!("reading {}", args.file.display()))?
    };
    let client = args.conn.client()?;
    block_on(async move {
        let dataset = match (args.dataset, &args.create) {
            (Some(id), _) => id,
            (None, Some(name)) => {
                let mut create = match (args.preset, &args.schema) {
                    (Some(env), _) => CreateDataset::preset(name, env.name()),
                    (None, Some(path)) => {
                        CreateDataset::schema(name, read_json_file(path, "a schema")?)
                    }
                    (None, None) => anyhow::bail!("--create needs --preset or --schema"),
                };
                match (args.hierarchy_preset, &args.hierarchy) {
                    (Some(env), _) => {
                        create.hierarchy = Some(DatasetHierarchy::Preset(env.name().into()))
                    }
                    (None, Some(path)) => {
                        create.hierarchy =
                            Some(DatasetHierarchy::Spec(read_json_file(path, "a hierarchy")?))
                    }
                    (None, None) => {}
                }
                let id = client.create_dataset(&create).await?.id;
                println!("created dataset {id} ({name})");
                id
            }
            (None, None) => anyhow::bail!("give --dataset ID or --create NAME"),
        };
        let res = client.upload(dataset, "application/x-ndjson", body).await?;
        println!(
            "uploaded {} traces ({} steps) to dataset {dataset}",
            res.inserted, res.steps
        );
        Ok(())
    })
}

pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let mut body = CreateJob::new(args.dataset, args.algorithm.clone());
    match (args.preset, &args.hierarchy) {
        (Some(env), _) => body.preset = Some(env.name().into()),
        (None, Some(path)) => {
            body.hierarchy = Some(read_json_file::<HierarchySpec>(path, "a hierarchy")?)
        }
        (None, None) => {}
    }
    let given = args.steps.is_some()
        || args.seed.is_some()
        || args.batch_size.is_some()
        || args.max_traces.is_some();
    if given {
        // The flags left out keep the server's defaults, which are the config's.
        let defaults = TrainConfig::default();
        body.config = Some(TrainConfig {
            steps: args.steps.unwrap_or(defaults.steps),
            seed: args.seed.unwrap_or(defaults.seed),
            batch_size: args.batch_size.unwrap_or(defaults.batch_size),
            max_traces: args.max_traces.or(defaults.max_traces),
            ..defaults
        });
    }
    let client = args.conn.client()?;
    block_on(async move {
        let job = client.create_job(&body).await?;
        let id = job.id;
        println!(
            "job {id} queued: {} on dataset {}, {} steps",
            job.algorithm, job.dataset_id, job.progress.total_steps
        );
        if args.watch {
            watch::watch(&client, id).await?;
        }
        Ok(())
    })
}

pub fn jobs(command: JobsCommand) -> anyhow::Result<()> {
    match command {
        JobsCommand::Watch { conn, id } => {
            let client = conn.client()?;
            block_on(async move { watch::watch(&client, id).await })
        }
        JobsCommand::List {
            conn,
            dataset,
            status,
        } => {
            let client = conn.client()?;
            let mut query = Vec::new();
            if let Some(d) = dataset {
                query.push(format!("dataset_id={d}"));
            }
            if let Some(s) = status {
                query.push(format!("status={s}"));
            }
            let path = if query.is_empty() {
                "/v1/jobs".to_string()
            } else {
                format!("/v1/jobs?{}", query.join("&"))
            };
            block_on(async move { print_jobs(&client.list_all::<Job>(&path).await?) })
        }
    }
}

/// A listing's cell: `-` for none, floats to three places.
fn or_dash(v: &serde_json::Value) -> String {
    use serde_json::Value;
    match v {
        Value::Null => "-".into(),
        Value::String(s) => s.clone(),
        Value::Number(n) => match n.as_f64() {
            Some(f) if n.is_f64() => format!("{f:.3}"),
            _ => n.to_string(),
        },
        other => other.to_string(),
    }
}

fn dash<T: ToString>(v: Option<T>) -> String {
    v.map_or_else(|| "-".into(), |v| v.to_string())
}

fn print_jobs(jobs: &[Job]) -> anyhow::Result<()> {
    println!(
        "{:>5}  {:<10}  {:<8}  {:>7}  {:>15}  {:>6}  {:>4}  error",
        "id", "status", "algo", "dataset", "step", "policy", "fit"
    );
    for j in jobs {
        let p = &j.progress;
        let fit = j.training_fit.as_ref();
        // An underfitting policy is flagged where an error would be.
        let note = match (&j.error, fit) {
            (Some(e), _) => e.as_str(),
            (None, Some(f)) if f.underfits => "underfits its training demos",
            _ => "",
        };
        println!(
            "{:>5}  {:<10}  {:<8}  {:>7}  {:>15}  {:>6}  {:>4}  {}",
            j.id,
            j.status.as_str(),
            j.algorithm,
            j.dataset_id,
            format!("{}/{}", p.step, p.total_steps),
            dash(j.policy_id),
            dash(fit.map(|f| format!("{:.2}", f.exact_match))),
            note,
        );
    }
    Ok(())
}

pub fn policies(args: PoliciesArgs) -> anyhow::Result<()> {
    let client = args.conn.client()?;
    block_on(async move {
        let items: Vec<Policy> = client.policies(args.dataset).await?;
        println!(
            "{:>5}  {:<8}  {:>7}  {:>5}  {:>8}  {:>9}  created",
            "id", "algo", "dataset", "job", "steps", "val exact"
        );
        for p in &items {
            let m = &p.metrics;
            println!(
                "{:>5}  {:<8}  {:>7}  {:>5}  {:>8}  {:>9}  {}",
                p.id,
                p.algorithm,
                p.dataset_id,
                p.job_id,
                or_dash(&m["steps"]),
                or_dash(&m["validation_exact_match"]),
                p.created_at,
            );
        }
        Ok(())
    })
}
