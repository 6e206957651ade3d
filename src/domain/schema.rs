use serde::{Deserialize, Serialize};

use super::FieldError;

/// Index of an elementary action in a [`Schema`].
pub type ActionId = usize;

/// An elementary action: a name and, optionally, a categorical argument with `arg_choices`
/// values (`0` means the action takes no argument).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActionSpec {
    pub name: String,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub arg_choices: u32,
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
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchemaSpec {
    pub observation_dim: usize,
    pub actions: Vec<ActionInput>,
    #[serde(default)]
    pub task_dim: usize,
}

/// What every trace of a dataset shares: observation size, elementary actions, task size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SchemaSpec", into = "SchemaSpec")]
pub struct Schema {
    observation_dim: usize,
    actions: Vec<ActionSpec>,
    task_dim: usize,
}

/// Upper bounds that keep a schema (and so every model built on it) a sane size.
pub const MAX_OBSERVATION_DIM: usize = 65_536;
pub const MAX_ACTIONS: usize = 1_024;
pub const MAX_TASK_DIM: usize = 4_096;
pub const MAX_ARG_CHOICES: u32 = 1_024;
pub const MAX_NAME_LEN: usize = 64;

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
            if actions[..i].iter().any(|b| b.name == a.name) {
                return Err(FieldError::new(
                    format!("/actions/{i}"),
                    format!("action {:?} is listed twice", a.name),
                ));
            }
        }
        Ok(Self {
            observation_dim,
            actions,
            task_dim,
        })
    }

    pub fn observation_dim(&self) -> usize {
        self.observation_dim
    }
    pub fn task_dim(&self) -> usize {
        self.task_dim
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
}

impl TryFrom<SchemaSpec> for Schema {
    type Error = FieldError;
    fn try_from(s: SchemaSpec) -> Result<Self, FieldError> {
        let actions = s
            .actions
            .into_iter()
            .map(|a| match a {
                ActionInput::Name(name) => ActionSpec {
                    name,
                    arg_choices: 0,
                },
                ActionInput::Full(spec) => spec,
            })
            .collect();
        Schema::new(s.observation_dim, actions, s.task_dim)
    }
}

impl From<Schema> for SchemaSpec {
    fn from(s: Schema) -> Self {
        SchemaSpec {
            observation_dim: s.observation_dim,
            actions: s
                .actions
                .into_iter()
                .map(|a| {
                    if a.arg_choices == 0 {
                        ActionInput::Name(a.name)
                    } else {
                        ActionInput::Full(a)
                    }
                })
                .collect(),
            task_dim: s.task_dim,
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
        let e = Schema::new(
            2,
            vec![
                ActionSpec {
                    name: "x".into(),
                    arg_choices: 0,
                },
                ActionSpec {
                    name: "x".into(),
                    arg_choices: 0,
                },
            ],
            0,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/actions/1");
    }

    #[test]
    fn schema_rejects_zero_observation_dim() {
        let e = Schema::new(
            0,
            vec![ActionSpec {
                name: "x".into(),
                arg_choices: 0,
            }],
            0,
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/observation_dim");
    }
}
