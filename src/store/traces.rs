//! Traces: one row a trace, its steps packed into little-endian blobs.
//!
//! Packing is exact: f32 values are stored bit for bit, so a trace read back and written as
//! JSON is the same text `Trace::to_spec` gives.

use anyhow::Context;
use sqlx::{Any, Executor, Row};

use crate::domain::{Schema, StepSpec, Trace, TraceSpec};

/// Marks "no argument" in the packed argument blob.
const NO_ARG: u32 = u32::MAX;

/// A validated trace packed for its row.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedTrace {
    pub steps: i64,
    pub task: Vec<u8>,
    pub observations: Vec<u8>,
    pub actions: Vec<u8>,
    pub args: Option<Vec<u8>>,
    /// The continuous steps' values, packed step after step (see migration 0007).
    pub values: Option<Vec<u8>>,
    pub annotation: Option<String>,
}

fn pack_f32(values: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(values.len() * 4);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

fn unpack_f32(bytes: &[u8]) -> anyhow::Result<Vec<f32>> {
    anyhow::ensure!(
        bytes.len().is_multiple_of(4),
        "a packed f32 blob has {} bytes",
        bytes.len()
    );
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

impl PackedTrace {
    pub fn pack(trace: &Trace) -> PackedTrace {
        let mut actions = Vec::with_capacity(trace.actions().len() * 2);
        for &a in trace.actions() {
            // Schemas hold at most 1,024 actions, so an id fits in a u16.
            actions.extend_from_slice(&(a as u16).to_le_bytes());
        }
        let args = trace.action_args().iter().any(Option::is_some).then(|| {
            let mut out = Vec::with_capacity(trace.action_args().len() * 4);
            for a in trace.action_args() {
                out.extend_from_slice(&a.unwrap_or(NO_ARG).to_le_bytes());
            }
            out
        });
        let annotation = trace
            .annotation()
            .map(|a| serde_json::to_string(&a.to_spec()).expect("an annotation serialises"));
        let values = trace.has_values().then(|| {
            let all: Vec<f32> = (0..trace.len())
                .filter_map(|t| trace.action_value(t))
                .flatten()
                .copied()
                .collect();
            pack_f32(&all)
        });
        PackedTrace {
            steps: trace.len() as i64,
            task: pack_f32(trace.task()),
            observations: pack_f32(trace.observations()),
            actions,
            args,
            values,
            annotation,
        }
    }

    /// The trace as JSON, exactly as it was uploaded (after validation).
    pub fn to_spec(&self, schema: &Schema) -> anyhow::Result<TraceSpec> {
        let steps = usize::try_from(self.steps)?;
        let dim = schema.observation_dim();
        let obs = unpack_f32(&self.observations)?;
        anyhow::ensure!(
            obs.len() == steps * dim,
            "stored observations do not fit the schema"
        );
        anyhow::ensure!(
            self.actions.len() == (steps - 1) * 2,
            "stored actions do not fit"
        );
        let args = match &self.args {
            Some(b) => {
                anyhow::ensure!(b.len() == (steps - 1) * 4, "stored arguments do not fit");
                b.chunks_exact(4)
                    .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .map(|v| (v != NO_ARG).then_some(v))
                    .collect()
            }
            None => vec![None; steps - 1],
        };
        let values = match &self.values {
            Some(b) => unpack_f32(b)?,
            None => Vec::new(),
        };
        let mut next_value = 0;
        let mut out = Vec::with_capacity(steps);
        for t in 0..steps {
            let (action, arg, value) = if t + 1 < steps {
                let a = u16::from_le_bytes([self.actions[2 * t], self.actions[2 * t + 1]]) as usize;
                anyhow::ensure!(
                    a < schema.num_actions(),
                    "stored action {a} is not in the schema"
                );
                let value = match schema.value_dim(a) {
                    0 => None,
                    d => {
                        let v = values.get(next_value..next_value + d);
                        next_value += d;
                        Some(v.context("stored values do not fit the schema")?.to_vec())
                    }
                };
                (Some(schema.action_name(a).to_string()), args[t], value)
            } else {
                (None, None, None)
            };
            out.push(StepSpec {
                observation: obs[t * dim..(t + 1) * dim].to_vec(),
                action,
                arg,
                value,
            });
        }
        anyhow::ensure!(
            next_value == values.len(),
            "stored values do not fit the schema"
        );
        let annotation = self
            .annotation
            .as_deref()
            .map(serde_json::from_str)
            .transpose()?;
        Ok(TraceSpec {
            task: unpack_f32(&self.task)?,
            steps: out,
            annotation,
        })
    }

    /// The validated trace back.
    pub fn to_trace(&self, schema: &Schema) -> anyhow::Result<Trace> {
        Trace::parse(self.to_spec(schema)?, schema)
            .map_err(|e| anyhow::anyhow!("stored trace: {e}"))
    }
}

/// Inserts one packed trace; returns its id.
pub async fn insert<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
    t: &PackedTrace,
    created_at: i64,
) -> sqlx::Result<i64> {
    sqlx::query_scalar(
        "INSERT INTO traces (dataset_id, steps, task, observations, actions, args, annotation, created_at, vals)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) RETURNING id",
    )
    .bind(dataset_id)
    .bind(t.steps)
    .bind(&t.task)
    .bind(&t.observations)
    .bind(&t.actions)
    .bind(&t.args)
    .bind(&t.annotation)
    .bind(created_at)
    .bind(&t.values)
    .fetch_one(ex)
    .await
}

/// A stored trace's dataset, steps and whether it is annotated (what deleting it takes off the
/// dataset's counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TraceMeta {
    pub dataset_id: i64,
    pub steps: i64,
    pub annotated: bool,
}

pub async fn meta<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    id: i64,
) -> sqlx::Result<Option<TraceMeta>> {
    let row = sqlx::query(
        "SELECT dataset_id, steps, CASE WHEN annotation IS NULL THEN 0 ELSE 1 END FROM traces
         WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(ex)
    .await?;
    Ok(row.map(|r| TraceMeta {
        dataset_id: r.get(0),
        steps: r.get(1),
        annotated: r.get::<i64, _>(2) != 0,
    }))
}

/// Deletes one trace; false when there is none.
pub async fn delete<'e, E: Executor<'e, Database = Any>>(ex: E, id: i64) -> sqlx::Result<bool> {
    let done = sqlx::query("DELETE FROM traces WHERE id = $1")
        .bind(id)
        .execute(ex)
        .await?;
    Ok(done.rows_affected() == 1)
}

/// Deletes every trace of a dataset.
pub async fn delete_all<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
) -> sqlx::Result<u64> {
    let done = sqlx::query("DELETE FROM traces WHERE dataset_id = $1")
        .bind(dataset_id)
        .execute(ex)
        .await?;
    Ok(done.rows_affected())
}

/// A trace's summary for listings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TraceSummary {
    pub id: i64,
    pub steps: i64,
    pub annotated: bool,
    pub created_at: String,
}

/// Traces of a dataset with `id > after`, in upload order, at most `limit`.
pub async fn list<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
    after: i64,
    limit: i64,
) -> sqlx::Result<Vec<TraceSummary>> {
    let rows = sqlx::query(
        "SELECT id, steps, CASE WHEN annotation IS NULL THEN 0 ELSE 1 END, created_at FROM traces
         WHERE dataset_id = $1 AND id > $2 ORDER BY id LIMIT $3",
    )
    .bind(dataset_id)
    .bind(after)
    .bind(limit)
    .fetch_all(ex)
    .await?;
    Ok(rows
        .into_iter()
        .map(|r| TraceSummary {
            id: r.get(0),
            steps: r.get(1),
            annotated: r.get::<i64, _>(2) != 0,
            created_at: super::rfc3339(r.get(3)),
        })
        .collect())
}

/// Full traces of a dataset with `id > after`, in upload order, at most `limit`.
pub async fn fetch_packed<'e, E: Executor<'e, Database = Any>>(
    ex: E,
    dataset_id: i64,
    after: i64,
    limit: i64,
) -> sqlx::Result<Vec<(i64, PackedTrace)>> {
    let rows = sqlx::query(
        "SELECT id, steps, task, observations, actions, args, annotation, vals FROM traces
         WHERE dataset_id = $1 AND id > $2 ORDER BY id LIMIT $3",
    )
    .bind(dataset_id)
    .bind(after)
    .bind(limit)
    .fetch_all(ex)
    .await?;
    Ok(rows
        .into_iter()
        .map(|r| {
            (
                r.get(0),
                PackedTrace {
                    steps: r.get(1),
                    task: r.get(2),
                    observations: r.get(3),
                    actions: r.get(4),
                    args: r.get(5),
                    annotation: r.get(6),
                    values: r.get(7),
                },
            )
        })
        .collect())
}

/// The first `limit` traces of a dataset (all when `None`), validated, in upload order.
pub async fn load_all<'e, E>(
    ex: E,
    dataset_id: i64,
    schema: &Schema,
    limit: Option<usize>,
) -> anyhow::Result<Vec<(i64, Trace)>>
where
    E: Executor<'e, Database = Any>,
{
    let limit = limit
        .map(|l| l.min(i64::MAX as usize) as i64)
        .unwrap_or(i64::MAX);
    let rows = fetch_packed(ex, dataset_id, 0, limit).await?;
    rows.into_iter()
        .map(|(id, p)| Ok((id, p.to_trace(schema)?)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::bubblesort;

    #[test]
    fn packed_traces_give_back_the_same_json() {
        let schema = bubblesort::schema();
        for trace in bubblesort::generate(5, 3) {
            let packed = PackedTrace::pack(&trace);
            assert!(packed.args.is_none());
            let spec = packed.to_spec(&schema).unwrap();
            assert_eq!(
                serde_json::to_string(&spec).unwrap(),
                serde_json::to_string(&trace.to_spec(&schema)).unwrap()
            );
            assert_eq!(packed.to_trace(&schema).unwrap(), trace);
        }
    }

    #[test]
    fn arguments_and_odd_floats_survive_packing() {
        let schema: Schema = serde_json::from_str(
            r#"{"observation_dim":2,"actions":["a",{"name":"put","arg_choices":3}],"task_dim":1}"#,
        )
        .unwrap();
        let spec: TraceSpec = serde_json::from_str(
            r#"{"task":[-0.0],"steps":[{"observation":[1e-38,3.4028235e38],"action":"put","arg":2},
               {"observation":[0.1,-7],"action":"a"},{"observation":[0,0],"action":null}]}"#,
        )
        .unwrap();
        let trace = Trace::parse(spec.clone(), &schema).unwrap();
        let back = PackedTrace::pack(&trace).to_spec(&schema).unwrap();
        assert_eq!(back, spec);
        assert_eq!(back.steps[0].observation[0].to_bits(), 1e-38f32.to_bits());
        assert!(back.task[0].is_sign_negative());
    }

    #[test]
    fn continuous_values_survive_packing() {
        let schema: Schema = serde_json::from_str(
            r#"{"observation_dim":1,"actions":["stop",{"name":"move","continuous":{"dim":2}}]}"#,
        )
        .unwrap();
        let spec: TraceSpec = serde_json::from_str(
            r#"{"steps":[{"observation":[0],"action":"move","value":[0.1,-3e20]},
               {"observation":[1],"action":"stop"},{"observation":[2],"action":"move","value":[1e-40,2]},
               {"observation":[0],"action":null}]}"#,
        )
        .unwrap();
        let trace = Trace::parse(spec.clone(), &schema).unwrap();
        let packed = PackedTrace::pack(&trace);
        assert_eq!(packed.values.as_ref().map(Vec::len), Some(16));
        assert_eq!(packed.to_spec(&schema).unwrap(), spec);
        assert_eq!(packed.to_trace(&schema).unwrap(), trace);
    }
}
