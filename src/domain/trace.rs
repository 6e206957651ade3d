use serde::{Deserialize, Serialize};

use super::{ActionId, FieldError, Schema};

/// Longest trace accepted, in steps (the final termination step included).
pub const MAX_TRACE_STEPS: usize = 100_000;

/// One step as written in JSON: an observation and the action taken on it (`null` = terminate).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepSpec {
    pub observation: Vec<f32>,
    pub action: Option<String>,
    /// The action's categorical argument, for actions that take one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arg: Option<u32>,
    /// The action's value, for continuous actions: exactly its `dim` values, within its
    /// bounds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<Vec<f32>>,
}

/// One call-stack decision of an annotation as written in JSON: `null` (the top procedure
/// returns), `"name"` (call a procedure or take an action) or `["name", arg]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum DecisionSpec {
    Call(String),
    CallWithArg(String, u32),
}

/// A trace as it arrives over HTTP or in NDJSON, one per line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TraceSpec {
    #[serde(default)]
    pub task: Vec<f32>,
    pub steps: Vec<StepSpec>,
    /// The teacher's call-stack decisions, one list per step (see [`Annotation`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub annotation: Option<Vec<Vec<Option<DecisionSpec>>>>,
}

/// One decision of the teacher's call stack.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum Decision {
    /// The top procedure terminates (returns to its caller).
    Return,
    /// The top procedure calls a sub-procedure or takes an action, by name.
    Call { name: String, arg: Option<u32> },
}

/// The teacher's own call-stack decisions: for every step, the decisions made before the step's
/// action, the action itself last (for the final step: only returns, one per open frame).
/// Lossless: replaying it through the call-stack executor rebuilds every stack of the trace.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Annotation {
    pub steps: Vec<Vec<Decision>>,
}

impl Annotation {
    /// The annotation as written in JSON.
    pub fn to_spec(&self) -> Vec<Vec<Option<DecisionSpec>>> {
        self.steps
            .iter()
            .map(|ds| {
                ds.iter()
                    .map(|d| match d {
                        Decision::Return => None,
                        Decision::Call { name, arg: None } => {
                            Some(DecisionSpec::Call(name.clone()))
                        }
                        Decision::Call { name, arg: Some(v) } => {
                            Some(DecisionSpec::CallWithArg(name.clone(), *v))
                        }
                    })
                    .collect()
            })
            .collect()
    }
}

/// A validated demonstration: `o_0,a_0,…,o_T,a_T` with `a_T` the termination.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    task: Vec<f32>,
    /// `len() × observation_dim` floats, row-major.
    observations: Vec<f32>,
    observation_dim: usize,
    /// The actions of steps `0..T` (the final termination is implicit).
    actions: Vec<ActionId>,
    /// Argument of each action (`None` for actions that take none).
    action_args: Vec<Option<u32>>,
    /// Value of each action (`None` for actions that are not continuous).
    action_values: Vec<Option<Vec<f32>>>,
    annotation: Option<Annotation>,
}

fn check_finite(values: &[f32], pointer: impl Fn() -> String) -> Result<(), FieldError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(FieldError::new(
            format!("{}/{i}", pointer()),
            "must be a finite number within the range of a 32-bit float",
        )),
    }
}

impl Trace {
    /// Parses a trace against the schema. Error pointers are relative to the trace
    /// (e.g. `/steps/17/observation`); prefix them with [`FieldError::under`].
    pub fn parse(spec: TraceSpec, schema: &Schema) -> Result<Trace, FieldError> {
        let obs_dim = schema.observation_dim();
        if spec.task.len() != schema.task_dim() {
            return Err(FieldError::new(
                "/task",
                format!(
                    "has {} values, the dataset's task_dim is {}",
                    spec.task.len(),
                    schema.task_dim()
                ),
            ));
        }
        check_finite(&spec.task, || "/task".into())?;
        let n = spec.steps.len();
        if n < 2 {
            return Err(FieldError::new(
                "/steps",
                "a trace needs at least one action and the final termination step",
            ));
        }
        if n > MAX_TRACE_STEPS {
            return Err(FieldError::new(
                "/steps",
                format!("has {n} steps, at most {MAX_TRACE_STEPS} are accepted"),
            ));
        }
        let mut observations = Vec::with_capacity(n * obs_dim);
        let mut actions = Vec::with_capacity(n - 1);
        let mut action_args = Vec::with_capacity(n - 1);
        let mut action_values = Vec::with_capacity(n - 1);
        for (t, step) in spec.steps.iter().enumerate() {
            if step.observation.len() != obs_dim {
                return Err(FieldError::new(
                    format!("/steps/{t}/observation"),
                    match schema.observation_shape() {
                        None => format!(
                            "has {} values, the dataset's observation_dim is {obs_dim}",
                            step.observation.len()
                        ),
                        Some(shape) => format!(
                            "has {} values, the dataset's observations are {shape:?} images \
                             ({obs_dim} values, row-major)",
                            step.observation.len()
                        ),
                    },
                ));
            }
            check_finite(&step.observation, || format!("/steps/{t}/observation"))?;
            observations.extend_from_slice(&step.observation);
            let last = t + 1 == n;
            match (&step.action, last) {
                (None, true) => {
                    if step.arg.is_some() {
                        return Err(FieldError::new(
                            format!("/steps/{t}/arg"),
                            "the termination step takes no argument",
                        ));
                    }
                    if step.value.is_some() {
                        return Err(FieldError::new(
                            format!("/steps/{t}/value"),
                            "the termination step takes no value",
                        ));
                    }
                }
                (None, false) => {
                    return Err(FieldError::new(
                        format!("/steps/{t}/action"),
                        format!("termination (null) before the last step ({} of {n})", t + 1),
                    ))
                }
                (Some(_), true) => {
                    return Err(FieldError::new(
                        format!("/steps/{t}/action"),
                        "the last step's action must be null (termination)",
                    ))
                }
                (Some(name), false) => {
                    let a = schema.action_id(name).ok_or_else(|| {
                        FieldError::new(
                            format!("/steps/{t}/action"),
                            format!("unknown action {name:?}"),
                        )
                    })?;
                    let choices = schema.arg_choices(a);
                    match (step.arg, choices) {
                        (None, 0) => {}
                        (Some(_), 0) => {
                            return Err(FieldError::new(
                                format!("/steps/{t}/arg"),
                                format!("action {name:?} takes no argument"),
                            ))
                        }
                        (None, _) => {
                            return Err(FieldError::new(
                                format!("/steps/{t}/arg"),
                                format!("action {name:?} needs an argument in 0..{choices}"),
                            ))
                        }
                        (Some(v), c) if v >= c => {
                            return Err(FieldError::new(
                                format!("/steps/{t}/arg"),
                                format!("argument {v} is out of range 0..{c}"),
                            ))
                        }
                        (Some(_), _) => {}
                    }
                    check_value(schema, a, step.value.as_deref(), t)?;
                    actions.push(a);
                    action_args.push(step.arg);
                    action_values.push(step.value.clone());
                }
            }
        }
        let annotation = match spec.annotation {
            None => None,
            Some(steps) => Some(parse_annotation(steps, &spec.steps)?),
        };
        Ok(Trace {
            task: spec.task,
            observations,
            observation_dim: obs_dim,
            actions,
            action_args,
            action_values,
            annotation,
        })
    }

    /// The trace as JSON; `Trace::parse(t.to_spec(s), s) == t`.
    pub fn to_spec(&self, schema: &Schema) -> TraceSpec {
        let steps = (0..self.len())
            .map(|t| StepSpec {
                observation: self.observation(t).to_vec(),
                action: self.action(t).map(|a| schema.action_name(a).to_string()),
                arg: self.action_arg(t),
                value: self.action_value(t).map(<[f32]>::to_vec),
            })
            .collect();
        let annotation = self.annotation.as_ref().map(Annotation::to_spec);
        TraceSpec {
            task: self.task.clone(),
            steps,
            annotation,
        }
    }

    /// Number of steps, the final termination step included (`T + 1`).
    pub fn len(&self) -> usize {
        self.actions.len() + 1
    }
    /// Never true: a trace has at least one action and its termination.
    pub fn is_empty(&self) -> bool {
        false
    }
    pub fn task(&self) -> &[f32] {
        &self.task
    }
    pub fn observation_dim(&self) -> usize {
        self.observation_dim
    }
    pub fn observation(&self, t: usize) -> &[f32] {
        &self.observations[t * self.observation_dim..(t + 1) * self.observation_dim]
    }
    /// All observations, `len() × observation_dim`, row-major.
    pub fn observations(&self) -> &[f32] {
        &self.observations
    }
    /// The action of step `t`; `None` at the final step (termination).
    pub fn action(&self, t: usize) -> Option<ActionId> {
        self.actions.get(t).copied()
    }
    pub fn action_arg(&self, t: usize) -> Option<u32> {
        self.action_args.get(t).copied().flatten()
    }
    /// The actions of steps `0..T`.
    pub fn actions(&self) -> &[ActionId] {
        &self.actions
    }
    pub fn action_args(&self) -> &[Option<u32>] {
        &self.action_args
    }
    /// The value of step `t`'s action when it is continuous.
    pub fn action_value(&self, t: usize) -> Option<&[f32]> {
        self.action_values.get(t).and_then(|v| v.as_deref())
    }
    /// Whether some step takes a continuous action.
    pub fn has_values(&self) -> bool {
        self.action_values.iter().any(Option::is_some)
    }
    pub fn annotation(&self) -> Option<&Annotation> {
        self.annotation.as_ref()
    }
    /// The same trace with `annotation` (not checked here: replaying it through the hierarchy,
    /// [`crate::policy::replay_annotation`], does that).
    pub fn with_annotation(&self, annotation: Annotation) -> Trace {
        Trace {
            annotation: Some(annotation),
            ..self.clone()
        }
    }
    /// The same trace without its annotation (what an unannotated demo looks like).
    pub fn without_annotation(&self) -> Trace {
        Trace {
            annotation: None,
            ..self.clone()
        }
    }
    /// The same trace with every observation passed through `f` (in place, one step's
    /// observation at a time): the image of a demonstration under an invariance of its task
    /// (`learn::invariance`).
    pub fn map_observations(&self, mut f: impl FnMut(&mut [f32])) -> Trace {
        let mut image = self.clone();
        for o in image.observations.chunks_exact_mut(self.observation_dim) {
            f(o);
        }
        image
    }
}

/// A step's `value`: present exactly when its action is continuous, `dim` finite values within
/// the action's bounds.
fn check_value(
    schema: &Schema,
    a: ActionId,
    value: Option<&[f32]>,
    t: usize,
) -> Result<(), FieldError> {
    let pointer = format!("/steps/{t}/value");
    let name = schema.action_name(a);
    match (schema.continuous(a), value) {
        (None, None) => Ok(()),
        (None, Some(_)) => Err(FieldError::new(
            pointer,
            format!("action {name:?} is not continuous: it takes no value"),
        )),
        (Some(c), None) => Err(FieldError::new(
            pointer,
            format!(
                "action {name:?} is continuous: the step needs its value ({} numbers)",
                c.dim
            ),
        )),
        (Some(c), Some(v)) => {
            if v.len() != c.dim {
                return Err(FieldError::new(
                    pointer,
                    format!("has {} values, action {name:?} has dim {}", v.len(), c.dim),
                ));
            }
            check_finite(v, || pointer.clone())?;
            for (k, &x) in v.iter().enumerate() {
                if let Some((lo, hi)) = c.bounds(k) {
                    if !(lo..=hi).contains(&x) {
                        return Err(FieldError::new(
                            format!("{pointer}/{k}"),
                            format!("{x} is outside action {name:?}'s bounds [{lo}, {hi}]"),
                        ));
                    }
                }
            }
            Ok(())
        }
    }
}

fn parse_annotation(
    steps: Vec<Vec<Option<DecisionSpec>>>,
    trace_steps: &[StepSpec],
) -> Result<Annotation, FieldError> {
    if steps.len() != trace_steps.len() {
        return Err(FieldError::new(
            "/annotation",
            format!(
                "has {} steps, the trace has {}",
                steps.len(),
                trace_steps.len()
            ),
        ));
    }
    let mut out = Vec::with_capacity(steps.len());
    for (t, (decisions, step)) in steps.into_iter().zip(trace_steps).enumerate() {
        let pointer = format!("/annotation/{t}");
        if decisions.is_empty() {
            return Err(FieldError::new(
                pointer,
                "a step needs at least one decision",
            ));
        }
        let decisions: Vec<Decision> = decisions
            .into_iter()
            .map(|d| match d {
                None => Decision::Return,
                Some(DecisionSpec::Call(name)) => Decision::Call { name, arg: None },
                Some(DecisionSpec::CallWithArg(name, arg)) => Decision::Call {
                    name,
                    arg: Some(arg),
                },
            })
            .collect();
        match &step.action {
            None => {
                if let Some(i) = decisions.iter().position(|d| *d != Decision::Return) {
                    return Err(FieldError::new(
                        format!("{pointer}/{i}"),
                        "the final step's decisions must all be returns (null)",
                    ));
                }
            }
            Some(action) => {
                let last = decisions.len() - 1;
                let ends_in_action = matches!(&decisions[last],
                    Decision::Call { name, arg } if name == action && *arg == step.arg);
                if !ends_in_action {
                    return Err(FieldError::new(
                        format!("{pointer}/{last}"),
                        format!("the step's last decision must take its action {action:?}"),
                    ));
                }
            }
        }
        out.push(decisions);
    }
    Ok(Annotation { steps: out })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::ActionSpec;

    fn schema() -> Schema {
        Schema::new(
            2,
            vec![
                ActionSpec::named("left"),
                ActionSpec {
                    arg_choices: 3,
                    ..ActionSpec::named("put")
                },
                ActionSpec {
                    continuous: Some(crate::domain::ContinuousSpec {
                        dim: 2,
                        low: Some(vec![-1.0, -1.0]),
                        high: Some(vec![1.0, 1.0]),
                    }),
                    ..ActionSpec::named("move")
                },
            ],
            1,
        )
        .unwrap()
    }

    fn parse(json: &str) -> Result<Trace, FieldError> {
        Trace::parse(serde_json::from_str(json).unwrap(), &schema())
    }

    #[test]
    fn a_valid_trace_round_trips_through_json() {
        let t = parse(
            r#"{"task":[3],"steps":[{"observation":[0.1,1],"action":"left"},
                {"observation":[0,1e-3],"action":"put","arg":2},{"observation":[1,1],"action":null}],
                "annotation":[["go","left"],["put",null],[null]] }"#,
        );
        // The annotation's second step must end in the action: rejected with a pointer.
        assert_eq!(t.unwrap_err().pointer, "/annotation/1/1");
        let t = parse(
            r#"{"task":[3],"steps":[{"observation":[0.1,1],"action":"left"},
                {"observation":[0,1e-3],"action":"put","arg":2},{"observation":[1,1],"action":null}],
                "annotation":[["go","left"],[null,["put",2]],[null]] }"#,
        )
        .unwrap();
        assert_eq!(t.len(), 3);
        assert_eq!(t.action(1), Some(1));
        assert_eq!(t.action_arg(1), Some(2));
        assert_eq!(t.action(2), None);
        let again = Trace::parse(t.to_spec(&schema()), &schema()).unwrap();
        assert_eq!(again, t);
        let text = serde_json::to_string(&t.to_spec(&schema())).unwrap();
        assert!(
            text.contains("0.1,"),
            "f32 values print in their shortest form: {text}"
        );
    }

    #[test]
    fn wrong_observation_length_names_the_step() {
        let e = parse(
            r#"{"task":[1],"steps":[{"observation":[0,0],"action":"left"},{"observation":[0],"action":null}]}"#,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/steps/1/observation");
    }

    #[test]
    fn numbers_beyond_f32_are_rejected() {
        let e = parse(
            r#"{"task":[1],"steps":[{"observation":[0,1e39],"action":"left"},{"observation":[0,0],"action":null}]}"#,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/steps/0/observation/1");
    }

    #[test]
    fn termination_before_the_end_is_rejected() {
        let e = parse(
            r#"{"task":[1],"steps":[{"observation":[0,0],"action":null},{"observation":[0,0],"action":null}]}"#,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/steps/0/action");
    }

    #[test]
    fn unknown_actions_and_bad_arguments_are_rejected() {
        let e = parse(
            r#"{"task":[1],"steps":[{"observation":[0,0],"action":"jump"},{"observation":[0,0],"action":null}]}"#,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/steps/0/action");
        let e = parse(
            r#"{"task":[1],"steps":[{"observation":[0,0],"action":"put","arg":3},{"observation":[0,0],"action":null}]}"#,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/steps/0/arg");
        let e = parse(
            r#"{"task":[1],"steps":[{"observation":[0,0],"action":"left"},{"observation":[0,0],"action":"left"}]}"#,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/steps/1/action");
    }

    #[test]
    fn wrong_task_length_is_rejected() {
        let e = parse(
            r#"{"task":[],"steps":[{"observation":[0,0],"action":"left"},{"observation":[0,0],"action":null}]}"#,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/task");
    }

    #[test]
    fn a_continuous_step_carries_its_value_within_bounds() {
        let ok = r#"{"task":[1],"steps":[{"observation":[0,0],"action":"move","value":[0.5,-1]},
            {"observation":[0,0],"action":"left"},{"observation":[0,0],"action":null}],
            "annotation":[["go","move"],["left"],[null,null]]}"#;
        let t = parse(ok).unwrap();
        assert_eq!(t.action_value(0), Some(&[0.5f32, -1.0][..]));
        assert_eq!(t.action_value(1), None);
        assert!(t.has_values());
        assert_eq!(Trace::parse(t.to_spec(&schema()), &schema()).unwrap(), t);
        let at = |steps: &str| {
            let json = format!(
                r#"{{"task":[1],"steps":[{steps},{{"observation":[0,0],"action":null}}]}}"#
            );
            parse(&json).unwrap_err().pointer
        };
        let step = |rest: &str| format!(r#"{{"observation":[0,0],"action":{rest}}}"#);
        assert_eq!(at(&step(r#""move""#)), "/steps/0/value");
        assert_eq!(at(&step(r#""move","value":[0]"#)), "/steps/0/value");
        assert_eq!(at(&step(r#""move","value":[0,1.5]"#)), "/steps/0/value/1");
        assert_eq!(at(&step(r#""move","value":[1e39,0]"#)), "/steps/0/value/0");
        assert_eq!(at(&step(r#""left","value":[0,0]"#)), "/steps/0/value");
        let e = parse(
            r#"{"task":[1],"steps":[{"observation":[0,0],"action":"left"},
            {"observation":[0,0],"action":null,"value":[0,0]}]}"#,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/steps/1/value");
    }
}
