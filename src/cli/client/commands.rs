//! `hilt upload`, `hilt train`, `hilt jobs list|watch` and `hilt policies`.

use std::io::Read;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use reqwest::Method;
use serde_json::{json, Value};

use super::{block_on, watch, Connection};
use crate::cli::gen::env_arg;
use crate::envs::Environment;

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
    /// NDJSON traces, one a line (`-` for standard input), as `hilt gen` writes them.
    pub file: PathBuf,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    pub conn: Connection,
    #[arg(long)]
    pub dataset: i64,
    /// hvil, bc-lstm, bc-mlp or hbc.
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

fn read_json_file(path: &PathBuf) -> anyhow::Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))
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
                let create = match (args.preset, &args.schema) {
                    (Some(env), _) => json!({"name": name, "preset": env.name()}),
                    (None, Some(path)) => {
                        let mut v = read_json_file(path)?;
                        v.as_object_mut()
                            .context("the schema file must hold a JSON object")?
                            .insert("name".into(), json!(name));
                        v
                    }
                    (None, None) => anyhow::bail!("--create needs --preset or --schema"),
                };
                let ds = client.post("/v1/datasets", &create).await?;
                let id = ds["id"].as_i64().context("the dataset has no id")?;
                println!("created dataset {id} ({name})");
                id
            }
            (None, None) => anyhow::bail!("give --dataset ID or --create NAME"),
        };
        let res = client
            .send(
                client
                    .request(Method::POST, &format!("/v1/datasets/{dataset}/traces"))
                    .header("content-type", "application/x-ndjson")
                    .body(body),
            )
            .await?;
        println!(
            "uploaded {} traces ({} steps) to dataset {dataset}",
            res["inserted"], res["steps"]
        );
        Ok(())
    })
}

pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let mut body = json!({"dataset_id": args.dataset, "algorithm": args.algorithm});
    match (args.preset, &args.hierarchy) {
        (Some(env), _) => body["preset"] = json!(env.name()),
        (None, Some(path)) => body["hierarchy"] = read_json_file(path)?,
        (None, None) => {}
    }
    let mut config = serde_json::Map::new();
    let options = [
        ("steps", args.steps.map(|v| json!(v))),
        ("seed", args.seed.map(|v| json!(v))),
        ("batch_size", args.batch_size.map(|v| json!(v))),
        ("max_traces", args.max_traces.map(|v| json!(v))),
    ];
    for (key, v) in options {
        if let Some(v) = v {
            config.insert(key.into(), v);
        }
    }
    if !config.is_empty() {
        body["config"] = Value::Object(config);
    }
    let client = args.conn.client()?;
    block_on(async move {
        let job = client.post("/v1/jobs", &body).await?;
        let id = job["id"].as_i64().context("the job has no id")?;
        println!(
            "job {id} queued: {} on dataset {}, {} steps",
            job["algorithm"].as_str().unwrap_or("?"),
            job["dataset_id"],
            job["progress"]["total_steps"]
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
            block_on(async move { print_jobs(&client.list_all(&path).await?) })
        }
    }
}

fn or_dash(v: &Value) -> String {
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

fn print_jobs(jobs: &[Value]) -> anyhow::Result<()> {
    println!(
        "{:>5}  {:<10}  {:<8}  {:>7}  {:>15}  {:>6}  error",
        "id", "status", "algo", "dataset", "step", "policy"
    );
    for j in jobs {
        let p = &j["progress"];
        println!(
            "{:>5}  {:<10}  {:<8}  {:>7}  {:>15}  {:>6}  {}",
            or_dash(&j["id"]),
            or_dash(&j["status"]),
            or_dash(&j["algorithm"]),
            or_dash(&j["dataset_id"]),
            format!("{}/{}", p["step"], p["total_steps"]),
            or_dash(&j["policy_id"]),
            j["error"].as_str().unwrap_or(""),
        );
    }
    Ok(())
}

pub fn policies(args: PoliciesArgs) -> anyhow::Result<()> {
    let client = args.conn.client()?;
    let path = match args.dataset {
        Some(d) => format!("/v1/datasets/{d}/policies"),
        None => "/v1/policies".into(),
    };
    block_on(async move {
        let items = client.list_all(&path).await?;
        println!(
            "{:>5}  {:<8}  {:>7}  {:>5}  {:>8}  {:>9}  created",
            "id", "algo", "dataset", "job", "steps", "val exact"
        );
        for p in &items {
            let m = &p["metrics"];
            println!(
                "{:>5}  {:<8}  {:>7}  {:>5}  {:>8}  {:>9}  {}",
                or_dash(&p["id"]),
                or_dash(&p["algorithm"]),
                or_dash(&p["dataset_id"]),
                or_dash(&p["job_id"]),
                or_dash(&m["steps"]),
                or_dash(&m["validation_exact_match"]),
                or_dash(&p["created_at"]),
            );
        }
        Ok(())
    })
}
