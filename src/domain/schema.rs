use serde::{Deserialize, Serialize};

use super::FieldError;

/// Index of an elementary action in a [`Schema`].
pub type ActionId = usize;

/// An elementary action: a name and, optionally, a categorical argument with `arg_choices`
/// values (`0` means the action takes no argument) or a continuous value (a real vector, see
/// [`ContinuousSpec`]); not both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    pub name: String,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub arg_choices: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continuous: Option<ContinuousSpec>,
}

impl ActionSpec {
    /// An action without argument or value.
    pub fn named(name: impl Into<String>) -> ActionSpec {
        ActionSpec {
            name: name.into(),
            arg_choices: 0,
            continuous: None,
        }
    }
}

/// The value of a continuous action: `dim` reals, each within `[low[k], high[k]]` when the
/// bounds are given (both or neither; absent: unbounded).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContinuousSpec {
    pub dim: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub low: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub high: Option<Vec<f32>>,
}

impl ContinuousSpec {
    /// `(low, high)` of component `k`, `None` when unbounded.
    pub fn bounds(&self, k: usize) -> Option<(f32, f32)> {
        match (&self.low, &self.high) {
            (Some(l), Some(h)) => Some((l[k], h[k])),
            _ => None,
        }
    }

    /// Checks the spec (pointers relative to the spec object).
    fn check(&self) -> Result<(), FieldError> {
        if self.dim == 0 || self.dim > MAX_VALUE_DIM {
            return Err(FieldError::new(
                "/dim",
                format!("must be between 1 and {MAX_VALUE_DIM}"),
            ));
        }
        match (&self.low, &self.high) {
            (None, None) => return Ok(()),
            (Some(_), None) => {
                return Err(FieldError::new(
                    "/high",
                    "low and high come together (give both, or neither for unbounded values)",
                ))
            }
            (None, Some(_)) => {
                return Err(FieldError::new(
                    "/low",
                    "low and high come together (give both, or neither for unbounded values)",
                ))
            }
            (Some(_), Some(_)) => {}
        }
        for (name, v) in [("low", &self.low), ("high", &self.high)] {
            let v = v.as_deref().unwrap_or_default();
            if v.len() != self.dim {
                return Err(FieldError::new(
                    format!("/{name}"),
                    format!("has {} values, dim is {}", v.len(), self.dim),
                ));
            }
            if let Some(k) = v.iter().position(|x| !x.is_finite()) {
                return Err(FieldError::new(
                    format!("/{name}/{k}"),
                    "must be a finite number within the range of a 32-bit float \
                     (leave low and high out for unbounded values)",
                ));
            }
        }
        for k in 0..self.dim {
            let (l, h) = self.bounds(k).expect("both bounds are given");
            if l >= h {
                return Err(FieldError::new(
                    format!("/high/{k}"),
                    format!("must be greater than low ({l}), it is {h}"),
                ));
            }
        }
        Ok(())
    }
}

fn is_zero(v: &u32) -> bool {
    *v == 0
}

/// An action as written in JSON: a bare name, or `{name, arg_choices}`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ActionInput {
    Name(String),
    Full(ActionSpec),
}

/// The raw, unvalidated schema as it arrives over HTTP.
///
/// `observation_dim` may be left out when `observation_shape` is given (it is then the
/// shape's product); when both are given they must agree.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchemaSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observation_dim: Option<usize>,
    /// `[channels, height, width]` of an image observation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observation_shape: Option<Vec<usize>>,
    pub actions: Vec<ActionInput>,
    #[serde(default)]
    pub task_dim: usize,
    /// Which observation dimensions form the goal (goal-conditioned tasks; see [`GoalSpec`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<GoalSpec>,
    /// One-hot blocks over an ordered alphabet whose values matter only through their order
    /// (see [`OrdinalSpec`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ordinal: Option<OrdinalSpec>,
}

/// The goal of a goal-conditioned task, as observation dimensions: `achieved` are the
/// dimensions that say where the agent is in goal space (a ball's position), `desired` the
/// same number of dimensions holding the goal it is commanded to reach (in the same order).
/// Both sit in the observation, as Gymnasium's goal environments (and their Minari datasets,
/// flattened) put `achieved_goal`/`desired_goal` beside the observation: a session then feeds
/// the commanded goal with every observation, and hindsight relabelling
/// (`config.relabel` of a job) rewrites the `desired` dimensions of a demonstration with an
/// `achieved` value the demonstration actually reached.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalSpec {
    pub achieved: Vec<usize>,
    pub desired: Vec<usize>,
}

impl GoalSpec {
    /// Checks the dimensions against the observation width (pointers relative to the spec).
    fn check(&self, observation_dim: usize) -> Result<(), FieldError> {
        if self.achieved.is_empty() {
            return Err(FieldError::new(
                "/achieved",
                "a goal needs at least one dimension",
            ));
        }
        if self.desired.len() != self.achieved.len() {
            return Err(FieldError::new(
                "/desired",
                format!(
                    "has {} dimensions, achieved has {}: each desired dimension is the goal                      of the achieved one at the same place",
                    self.desired.len(),
                    self.achieved.len()
                ),
            ));
        }
        let mut seen = vec![false; observation_dim];
        for (name, dims) in [("achieved", &self.achieved), ("desired", &self.desired)] {
            for (k, &d) in dims.iter().enumerate() {
                if d >= observation_dim {
                    return Err(FieldError::new(
                        format!("/{name}/{k}"),
                        format!(
                            "observation dimension {d} does not exist (observation_dim is                              {observation_dim})"
                        ),
                    ));
                }
                if std::mem::replace(&mut seen[d], true) {
                    return Err(FieldError::new(
                        format!("/{name}/{k}"),
                        format!("observation dimension {d} is listed twice in the goal"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// An invariance of the task a schema may declare: `blocks` one-hot blocks of the
/// observation, each `size` dimensions starting at the listed index, over one alphabet of
/// `size` ordered values (BubbleSort: the digits under its two pointers, `size` 10 at 0 and
/// 11), which the teacher's choices depend on only through their order. Relabelling the
/// values a demonstration shows by any strictly increasing map of the alphabet then gives a
/// demonstration the teacher would have given just as well (same actions, same call stacks):
/// training adds such images of each demonstration (`config.invariant_images` of a job), which
/// shows the learner comparisons between values its demonstrations never compared. The
/// declaration is a promise about the task; a schema that makes it wrongly teaches the wrong
/// task.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrdinalSpec {
    /// The alphabet's size: each block's width.
    pub size: usize,
    /// The first observation dimension of each block.
    pub blocks: Vec<usize>,
}

/// The most blocks an [`OrdinalSpec`] lists.
pub const MAX_ORDINAL_BLOCKS: usize = 1_024;

impl OrdinalSpec {
    /// Checks the blocks against the observation width (pointers relative to the spec).
    fn check(&self, observation_dim: usize) -> Result<(), FieldError> {
        if self.size < 2 || self.size > observation_dim {
            return Err(FieldError::new(
                "/size",
                format!(
                    "must be between 2 and the observation_dim ({observation_dim}): an alphabet \
                     of one value has no order"
                ),
            ));
        }
        if self.blocks.is_empty() || self.blocks.len() > MAX_ORDINAL_BLOCKS {
            return Err(FieldError::new(
                "/blocks",
                format!("must list between 1 and {MAX_ORDINAL_BLOCKS} blocks"),
            ));
        }
        let mut seen = vec![false; observation_dim];
        for (k, &start) in self.blocks.iter().enumerate() {
            if start.saturating_add(self.size) > observation_dim {
                return Err(FieldError::new(
                    format!("/blocks/{k}"),
                    format!(
                        "a block of {} dimensions at {start} ends past the observation_dim \
                         ({observation_dim})",
                        self.size
                    ),
                ));
            }
            if let Some(d) = (start..start + self.size).find(|&d| seen[d]) {
                return Err(FieldError::new(
                    format!("/blocks/{k}"),
                    format!("overlaps an earlier block at observation dimension {d}"),
                ));
            }
            seen[start..start + self.size].fill(true);
        }
        Ok(())
    }
}

/// What every trace of a dataset shares: observation size (and, for images, shape),
/// elementary actions, task size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SchemaSpec", into = "SchemaSpec")]
pub struct Schema {
    observation_dim: usize,
    observation_shape: Option<ObservationShape>,
    actions: Vec<ActionSpec>,
    task_dim: usize,
    goal: Option<GoalSpec>,
    ordinal: Option<OrdinalSpec>,
}

/// The shape of an image observation, `[channels, height, width]`: an observation is the
/// image flattened row-major, value `(c, y, x)` at index `(c·H + y)·W + x` (channel planes,
/// each row after row). Rank 3 because that is what a 2-D convolution reads; a grey image is
/// `[1, H, W]`, and a 1-D signal `[C, 1, W]`.
pub type ObservationShape = [usize; 3];

/// Upper bounds that keep a schema (and so every model built on it) a sane size.
pub const MAX_OBSERVATION_DIM: usize = 65_536;
pub const MAX_ACTIONS: usize = 1_024;
pub const MAX_TASK_DIM: usize = 4_096;
pub const MAX_ARG_CHOICES: u32 = 1_024;
pub const MAX_NAME_LEN: usize = 64;
/// The most components a continuous action's value has.
pub const MAX_VALUE_DIM: usize = 256;

/// A name usable for an action or a procedure: non-empty, short, `[A-Za-z0-9_.-]`.
pub(crate) fn check_name(name: &str, pointer: &str) -> Result<(), FieldError> {
    if name.is_empty() || name.len() > MAX_NAME_LEN {
        return Err(FieldError::new(
            pointer,
            format!("a name must have 1 to {MAX_NAME_LEN} characters"),
        ));
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
    {
        return Err(FieldError::new(
            pointer,
            format!("name {name:?} may only use letters, digits, '_', '-' and '.'"),
        ));
    }
    Ok(())
}

impl Schema {
    pub fn new(
        observation_dim: usize,
        actions: Vec<ActionSpec>,
        task_dim: usize,
    ) -> Result<Self, FieldError> {
        if observation_dim == 0 || observation_dim > MAX_OBSERVATION_DIM {
            return Err(FieldError::new(
                "/observation_dim",
                format!("must be between 1 and {MAX_OBSERVATION_DIM}"),
            ));
        }
        if task_dim > MAX_TASK_DIM {
            return Err(FieldError::new(
                "/task_dim",
                format!("must be at most {MAX_TASK_DIM}"),
            ));
        }
        if actions.is_empty() || actions.len() > MAX_ACTIONS {
            return Err(FieldError::new(
                "/actions",
                format!("must list between 1 and {MAX_ACTIONS} actions"),
            ));
        }
        for (i, a) in actions.iter().enumerate() {
            check_name(&a.name, &format!("/actions/{i}"))?;
            if a.arg_choices > MAX_ARG_CHOICES {
                return Err(FieldError::new(
                    format!("/actions/{i}/arg_choices"),
                    format!("must be at most {MAX_ARG_CHOICES}"),
                ));
            }
            if let Some(c) = &a.continuous {
                if a.arg_choices > 0 {
                    return Err(FieldError::new(
                        format!("/actions/{i}/continuous"),
                        "an action takes a categorical argument (arg_choices) or a continuous \
                         value, not both",
                    ));
                }
                c.check()
                    .map_err(|e| e.under(&format!("/actions/{i}/continuous")))?;
            }
            if actions[..i].iter().any(|b| b.name == a.name) {
                return Err(FieldError::new(
                    format!("/actions/{i}"),
                    format!("action {:?} is listed twice", a.name),
                ));
            }
        }
        Ok(Self {
            observation_dim,
            observation_shape: None,
            actions,
            task_dim,
            goal: None,
            ordinal: None,
        })
    }

    /// The schema with goal dimensions (see [`GoalSpec`]).
    pub fn with_goal(self, goal: GoalSpec) -> Result<Self, FieldError> {
        goal.check(self.observation_dim)
            .map_err(|e| e.under("/goal"))?;
        Ok(Schema {
            goal: Some(goal),
            ..self
        })
    }

    /// The schema with an ordinal invariance (see [`OrdinalSpec`]).
    pub fn with_ordinal(self, ordinal: OrdinalSpec) -> Result<Self, FieldError> {
        ordinal
            .check(self.observation_dim)
            .map_err(|e| e.under("/ordinal"))?;
        Ok(Schema {
            ordinal: Some(ordinal),
            ..self
        })
    }

    /// The schema with image observations of `shape` (`[C, H, W]`, each at least 1, their
    /// product the observation dimension).
    pub fn with_observation_shape(self, shape: ObservationShape) -> Result<Self, FieldError> {
        check_shape(&shape)?;
        let product: usize = shape.iter().product();
        if product != self.observation_dim {
            return Err(FieldError::new(
                "/observation_shape",
                format!(
                    "{shape:?} holds {product} values, the observation_dim is {}",
                    self.observation_dim
                ),
            ));
        }
        Ok(Schema {
            observation_shape: Some(shape),
            ..self
        })
    }

    pub fn observation_dim(&self) -> usize {
        self.observation_dim
    }
    /// `[C, H, W]` when observations are images.
    pub fn observation_shape(&self) -> Option<ObservationShape> {
        self.observation_shape
    }
    pub fn task_dim(&self) -> usize {
        self.task_dim
    }
    /// The goal dimensions, when the schema declares them.
    pub fn goal(&self) -> Option<&GoalSpec> {
        self.goal.as_ref()
    }
    /// The ordinal invariance, when the schema declares one.
    pub fn ordinal(&self) -> Option<&OrdinalSpec> {
        self.ordinal.as_ref()
    }
    /// The same schema without its ordinal declaration: the data it describes.
    pub fn without_ordinal(&self) -> Schema {
        Schema {
            ordinal: None,
            ..self.clone()
        }
    }
    pub fn actions(&self) -> &[ActionSpec] {
        &self.actions
    }
    pub fn num_actions(&self) -> usize {
        self.actions.len()
    }
    pub fn action_name(&self, a: ActionId) -> &str {
        &self.actions[a].name
    }
    pub fn action_id(&self, name: &str) -> Option<ActionId> {
        self.actions.iter().position(|a| a.name == name)
    }
    /// Number of values the argument of action `a` takes (0: no argument).
    pub fn arg_choices(&self, a: ActionId) -> u32 {
        self.actions[a].arg_choices
    }
    /// The value of action `a` when it is continuous.
    pub fn continuous(&self, a: ActionId) -> Option<&ContinuousSpec> {
        self.actions[a].continuous.as_ref()
    }
    /// Components of action `a`'s value (0: not continuous).
    pub fn value_dim(&self, a: ActionId) -> usize {
        self.continuous(a).map_or(0, |c| c.dim)
    }
    /// Whether some action is continuous.
    pub fn has_continuous(&self) -> bool {
        self.actions.iter().any(|a| a.continuous.is_some())
    }
}

/// Each entry at least 1, the product within [`MAX_OBSERVATION_DIM`].
fn check_shape(shape: &[usize]) -> Result<(), FieldError> {
    if let Some(i) = shape.iter().position(|&d| d == 0) {
        return Err(FieldError::new(
            format!("/observation_shape/{i}"),
            "must be at least 1",
        ));
    }
    let product = shape.iter().try_fold(1usize, |p, &d| p.checked_mul(d));
    if product.is_none_or(|p| p > MAX_OBSERVATION_DIM) {
        return Err(FieldError::new(
            "/observation_shape",
            format!("must hold at most {MAX_OBSERVATION_DIM} values"),
        ));
    }
    Ok(())
}

impl TryFrom<SchemaSpec> for Schema {
    type Error = FieldError;
    fn try_from(s: SchemaSpec) -> Result<Self, FieldError> {
        let shape = match s.observation_shape {
            None => None,
            Some(v) => {
                let shape: ObservationShape = v.as_slice().try_into().map_err(|_| {
                    FieldError::new(
                        "/observation_shape",
                        format!(
                            "must be [channels, height, width] (3 sizes), not {} sizes",
                            v.len()
                        ),
                    )
                })?;
                check_shape(&shape)?;
                Some(shape)
            }
        };
        let dim = match (s.observation_dim, shape) {
            (Some(d), _) => d,
            (None, Some(shape)) => shape.iter().product(),
            (None, None) => {
                return Err(FieldError::new(
                    "/observation_dim",
                    "a schema needs observation_dim (or observation_shape)",
                ))
            }
        };
        let actions = s
            .actions
            .into_iter()
            .map(|a| match a {
                ActionInput::Name(name) => ActionSpec::named(name),
                ActionInput::Full(spec) => spec,
            })
            .collect();
        let schema = Schema::new(dim, actions, s.task_dim)?;
        let schema = match shape {
            Some(shape) => schema.with_observation_shape(shape)?,
            None => schema,
        };
        let schema = match s.goal {
            Some(goal) => schema.with_goal(goal)?,
            None => schema,
        };
        match s.ordinal {
            Some(ordinal) => schema.with_ordinal(ordinal),
            None => Ok(schema),
        }
    }
}

impl From<Schema> for SchemaSpec {
    fn from(s: Schema) -> Self {
        SchemaSpec {
            observation_dim: Some(s.observation_dim),
            observation_shape: s.observation_shape.map(Vec::from),
            actions: s
                .actions
                .into_iter()
                .map(|a| {
                    if a.arg_choices == 0 && a.continuous.is_none() {
                        ActionInput::Name(a.name)
                    } else {
                        ActionInput::Full(a)
                    }
                })
                .collect(),
            task_dim: s.task_dim,
            goal: s.goal,
            ordinal: s.ordinal,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_accepts_names_and_full_actions() {
        let s: Schema = serde_json::from_str(
            r#"{"observation_dim":3,"actions":["a",{"name":"b","arg_choices":4}],"task_dim":1}"#,
        )
        .unwrap();
        assert_eq!(s.num_actions(), 2);
        assert_eq!(s.arg_choices(1), 4);
        assert_eq!(s.action_id("b"), Some(1));
        let back = serde_json::to_value(&s).unwrap();
        assert_eq!(back["actions"][0], "a");
    }

    #[test]
    fn schema_rejects_duplicate_actions_naming_the_second() {
        let e =
            Schema::new(2, vec![ActionSpec::named("x"), ActionSpec::named("x")], 0).unwrap_err();
        assert_eq!(e.pointer, "/actions/1");
    }

    #[test]
    fn schema_rejects_zero_observation_dim() {
        let e = Schema::new(0, vec![ActionSpec::named("x")], 0).unwrap_err();
        assert_eq!(e.pointer, "/observation_dim");
    }

    fn parse(v: serde_json::Value) -> Result<Schema, FieldError> {
        let spec: SchemaSpec = serde_json::from_value(v).unwrap();
        Schema::try_from(spec)
    }

    #[test]
    fn an_image_schema_derives_its_observation_dim_from_its_shape() {
        let s =
            parse(serde_json::json!({"observation_shape": [3, 17, 17], "actions": ["n"]})).unwrap();
        assert_eq!(s.observation_dim(), 867);
        assert_eq!(s.observation_shape(), Some([3, 17, 17]));
        let back = serde_json::to_value(&s).unwrap();
        assert_eq!(back["observation_dim"], 867);
        assert_eq!(back["observation_shape"], serde_json::json!([3, 17, 17]));
        let again: Schema = serde_json::from_value(back).unwrap();
        assert_eq!(again, s);
        let both = parse(serde_json::json!({
            "observation_dim": 867, "observation_shape": [3, 17, 17], "actions": ["n"]
        }))
        .unwrap();
        assert_eq!(both, s);
    }

    #[test]
    fn a_schema_without_a_shape_serialises_as_before() {
        let s = Schema::new(2, vec![ActionSpec::named("a")], 1).unwrap();
        assert_eq!(
            serde_json::to_string(&s).unwrap(),
            r#"{"observation_dim":2,"actions":["a"],"task_dim":1}"#
        );
        assert_eq!(s.observation_shape(), None);
    }

    #[test]
    fn a_bad_observation_shape_is_refused_with_a_pointer() {
        let at = |v: serde_json::Value| parse(v).unwrap_err().pointer;
        let a = serde_json::json!(["n"]);
        assert_eq!(
            at(serde_json::json!({"observation_shape": [3, 0, 17], "actions": a})),
            "/observation_shape/1"
        );
        assert_eq!(
            at(serde_json::json!({"observation_shape": [17, 17], "actions": a})),
            "/observation_shape"
        );
        assert_eq!(
            at(
                serde_json::json!({"observation_dim": 868, "observation_shape": [3, 17, 17], "actions": a})
            ),
            "/observation_shape"
        );
        assert_eq!(
            at(serde_json::json!({"observation_shape": [1000, 1000, 1000], "actions": a})),
            "/observation_shape"
        );
        assert_eq!(
            at(serde_json::json!({"observation_shape": [usize::MAX, 2, 2], "actions": a})),
            "/observation_shape"
        );
        assert_eq!(at(serde_json::json!({"actions": a})), "/observation_dim");
    }

    #[test]
    fn an_ordinal_declaration_round_trips_and_bad_blocks_are_refused_with_a_pointer() {
        let spec = |ordinal: serde_json::Value| {
            parse(serde_json::json!({"observation_dim": 22, "actions": ["a"], "ordinal": ordinal}))
        };
        let s = spec(serde_json::json!({"size": 10, "blocks": [0, 11]})).unwrap();
        assert_eq!(
            s.ordinal(),
            Some(&OrdinalSpec {
                size: 10,
                blocks: vec![0, 11]
            })
        );
        assert_eq!(
            serde_json::from_value::<Schema>(serde_json::to_value(&s).unwrap()).unwrap(),
            s
        );
        for (ordinal, pointer, says) in [
            (
                serde_json::json!({"size": 1, "blocks": [0]}),
                "/ordinal/size",
                "no order",
            ),
            (
                serde_json::json!({"size": 10, "blocks": []}),
                "/ordinal/blocks",
                "between 1",
            ),
            (
                serde_json::json!({"size": 10, "blocks": [0, 13]}),
                "/ordinal/blocks/1",
                "ends past",
            ),
            (
                serde_json::json!({"size": 10, "blocks": [0, 9]}),
                "/ordinal/blocks/1",
                "dimension 9",
            ),
        ] {
            let e = spec(ordinal.clone()).unwrap_err();
            assert_eq!(e.pointer, pointer, "{ordinal}: {e:?}");
            assert!(e.message.contains(says), "{ordinal}: {e:?}");
        }
    }

    #[test]
    fn a_continuous_action_parses_and_round_trips() {
        let v = serde_json::json!({"observation_dim": 2, "actions": [
            "stop", {"name": "move", "continuous": {"dim": 2, "low": [-1.0, -1.0], "high": [1.0, 0.5]}},
            {"name": "push", "continuous": {"dim": 1}}]});
        let s = parse(v.clone()).unwrap();
        assert_eq!(s.value_dim(0), 0);
        assert_eq!(s.value_dim(1), 2);
        assert_eq!(s.continuous(1).unwrap().bounds(1), Some((-1.0, 0.5)));
        assert_eq!(s.continuous(2).unwrap().bounds(0), None);
        assert!(s.has_continuous());
        let back = serde_json::to_value(&s).unwrap();
        assert_eq!(back["actions"], v["actions"]);
    }

    #[test]
    fn a_bad_continuous_action_is_refused_with_a_pointer() {
        let at = |c: serde_json::Value| {
            let v = serde_json::json!({"observation_dim": 2, "actions": ["stop", c]});
            parse(v).unwrap_err().pointer
        };
        let cont = |c: serde_json::Value| serde_json::json!({"name": "move", "continuous": c});
        assert_eq!(
            at(cont(serde_json::json!({"dim": 0}))),
            "/actions/1/continuous/dim"
        );
        assert_eq!(
            at(cont(serde_json::json!({"dim": 257}))),
            "/actions/1/continuous/dim"
        );
        assert_eq!(
            at(cont(serde_json::json!({"dim": 2, "low": [0, 0]}))),
            "/actions/1/continuous/high"
        );
        assert_eq!(
            at(cont(
                serde_json::json!({"dim": 2, "low": [0], "high": [1, 1]})
            )),
            "/actions/1/continuous/low"
        );
        assert_eq!(
            at(cont(
                serde_json::json!({"dim": 2, "low": [0, 1e39], "high": [1, 1]})
            )),
            "/actions/1/continuous/low/1"
        );
        assert_eq!(
            at(cont(
                serde_json::json!({"dim": 2, "low": [0, 1], "high": [1, 1]})
            )),
            "/actions/1/continuous/high/1"
        );
        assert_eq!(
            at(serde_json::json!({"name": "move", "arg_choices": 3, "continuous": {"dim": 1}})),
            "/actions/1/continuous"
        );
    }
}
