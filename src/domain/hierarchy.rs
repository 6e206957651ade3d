use serde::{Deserialize, Serialize};

use super::schema::check_name;
use super::{ActionId, ContinuousSpec, FieldError, Schema};

/// Index of a procedure in a [`Hierarchy`].
pub type ProcId = usize;

/// Most procedures a hierarchy may have.
pub const MAX_PROCEDURES: usize = 256;
/// Most values a procedure's categorical argument may take.
pub const MAX_PROC_ARG: u32 = 256;

/// A procedure as written in JSON.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcedureSpec {
    pub name: String,
    /// Sub-procedures and elementary actions this procedure may call, by name.
    pub calls: Vec<String>,
    /// Whether the procedure sees its own step counter τ.
    #[serde(default)]
    pub clocked: bool,
    /// Whether the procedure sees which callee it called last (one-hot, with "none"): HVIL's
    /// own input, on by default. Off, the procedure decides on its argument, τ if clocked, and
    /// the observation alone, as Le et al.'s maze networks do; a policy that reads its own
    /// last action can learn to repeat it instead of reading the observation.
    #[serde(default = "yes", skip_serializing_if = "is_true")]
    pub sees_last_call: bool,
    /// Number of values of the categorical argument its caller hands it (0: none). The root
    /// takes the trace's task vector instead.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub arg_size: u32,
}

fn is_zero(v: &u32) -> bool {
    *v == 0
}

fn yes() -> bool {
    true
}

fn is_true(v: &bool) -> bool {
    *v
}

/// The program skeleton as written in JSON: `{"root": …, "procedures": […]}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HierarchySpec {
    pub root: String,
    pub procedures: Vec<ProcedureSpec>,
}

/// What a procedure may do besides terminating.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Callee {
    Proc(ProcId),
    Action(ActionId),
}

/// A validated procedure with its callees resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct Procedure {
    pub name: String,
    pub callees: Vec<Callee>,
    pub clocked: bool,
    /// Whether its network reads the one-hot of its last callee.
    pub sees_last_call: bool,
    /// Size of the argument vector the procedure reads: the task size for the root, the
    /// one-hot size of its categorical argument otherwise.
    pub arg_dim: usize,
    /// Elementary actions reachable through each callee, by callee index.
    reach: Vec<Vec<bool>>,
}

impl Procedure {
    /// Number of choices at a decision: termination plus one per callee.
    pub fn num_choices(&self) -> usize {
        1 + self.callees.len()
    }
    /// Whether choosing callee `c` can lead to taking action `a` in this step.
    pub fn callee_reaches(&self, c: usize, a: ActionId) -> bool {
        self.reach[c][a]
    }
}

/// A validated hierarchy: callees exist, no recursion, every action of the schema is reachable
/// from the root, every procedure is reachable from the root.
#[derive(Debug, Clone, PartialEq)]
pub struct Hierarchy {
    spec: HierarchySpec,
    procedures: Vec<Procedure>,
    root: ProcId,
    /// Longest chain of procedure frames from the root to an action (1 for a flat root).
    depth: usize,
    /// Categorical argument size of every action (from the schema).
    action_args: Vec<u32>,
    /// Name of every action (from the schema).
    action_names: Vec<String>,
    /// The value of every continuous action (from the schema; `None`: not continuous).
    action_values: Vec<Option<ContinuousSpec>>,
}

impl Hierarchy {
    /// Validates `spec` against `schema`. Pointers are relative to the hierarchy object.
    pub fn new(spec: HierarchySpec, schema: &Schema) -> Result<Self, FieldError> {
        let n = spec.procedures.len();
        if n == 0 || n > MAX_PROCEDURES {
            return Err(FieldError::new(
                "/procedures",
                format!("must list between 1 and {MAX_PROCEDURES} procedures"),
            ));
        }
        for (i, p) in spec.procedures.iter().enumerate() {
            let ptr = format!("/procedures/{i}");
            check_name(&p.name, &format!("{ptr}/name"))?;
            if spec.procedures[..i].iter().any(|q| q.name == p.name) {
                return Err(FieldError::new(
                    format!("{ptr}/name"),
                    format!("procedure {:?} is defined twice", p.name),
                ));
            }
            if schema.action_id(&p.name).is_some() {
                return Err(FieldError::new(
                    format!("{ptr}/name"),
                    format!("{:?} is already the name of an action", p.name),
                ));
            }
            if p.arg_size > MAX_PROC_ARG {
                return Err(FieldError::new(
                    format!("{ptr}/arg_size"),
                    format!("must be at most {MAX_PROC_ARG}"),
                ));
            }
            if p.calls.is_empty() {
                return Err(FieldError::new(
                    format!("{ptr}/calls"),
                    "a procedure must call at least one procedure or action",
                ));
            }
        }
        let proc_id = |name: &str| spec.procedures.iter().position(|p| p.name == name);
        let root = proc_id(&spec.root).ok_or_else(|| {
            FieldError::new("/root", format!("no procedure is named {:?}", spec.root))
        })?;
        if spec.procedures[root].arg_size != 0 {
            return Err(FieldError::new(
                format!("/procedures/{root}/arg_size"),
                "the root takes the task vector as its argument; its arg_size must be 0",
            ));
        }
        let mut callees = Vec::with_capacity(n);
        for (i, p) in spec.procedures.iter().enumerate() {
            let mut cs = Vec::with_capacity(p.calls.len());
            for (j, name) in p.calls.iter().enumerate() {
                let ptr = format!("/procedures/{i}/calls/{j}");
                let c = match (proc_id(name), schema.action_id(name)) {
                    (Some(q), _) => Callee::Proc(q),
                    (None, Some(a)) => Callee::Action(a),
                    (None, None) => {
                        return Err(FieldError::new(
                            ptr,
                            format!("{name:?} is neither a procedure nor an action"),
                        ))
                    }
                };
                if c == Callee::Proc(root) {
                    return Err(FieldError::new(ptr, "the root procedure cannot be called"));
                }
                if cs.contains(&c) {
                    return Err(FieldError::new(ptr, format!("{name:?} is listed twice")));
                }
                cs.push(c);
            }
            callees.push(cs);
        }
        // Depth-first search from every procedure: finds recursion and computes, per
        // procedure, its depth and the actions it can reach.
        #[derive(Clone, Copy, PartialEq)]
        enum Mark {
            New,
            Open,
            Done,
        }
        let na = schema.num_actions();
        let mut mark = vec![Mark::New; n];
        let mut reach = vec![vec![false; na]; n];
        let mut depth = vec![0usize; n];
        fn visit(
            p: ProcId,
            callees: &[Vec<Callee>],
            mark: &mut [Mark],
            reach: &mut [Vec<bool>],
            depth: &mut [usize],
            names: &HierarchySpec,
        ) -> Result<(), FieldError> {
            match mark[p] {
                Mark::Done => return Ok(()),
                Mark::Open => {
                    return Err(FieldError::new(
                        format!("/procedures/{p}/calls"),
                        format!(
                            "procedure {:?} calls itself through its callees (recursion is not supported)",
                            names.procedures[p].name
                        ),
                    ))
                }
                Mark::New => {}
            }
            mark[p] = Mark::Open;
            let mut d = 1;
            for c in &callees[p] {
                match *c {
                    Callee::Action(a) => reach[p][a] = true,
                    Callee::Proc(q) => {
                        visit(q, callees, mark, reach, depth, names)?;
                        d = d.max(1 + depth[q]);
                        let sub = reach[q].clone();
                        for (r, s) in reach[p].iter_mut().zip(sub) {
                            *r |= s;
                        }
                    }
                }
            }
            depth[p] = d;
            mark[p] = Mark::Done;
            Ok(())
        }
        for p in 0..n {
            visit(p, &callees, &mut mark, &mut reach, &mut depth, &spec)?;
        }
        if let Some(a) = (0..na).find(|&a| !reach[root][a]) {
            return Err(FieldError::new(
                "/procedures",
                format!(
                    "action {:?} cannot be reached from the root {:?}",
                    schema.action_name(a),
                    spec.root
                ),
            ));
        }
        // Every procedure must be reachable from the root, or it is dead weight in the model.
        let mut seen = vec![false; n];
        let mut todo = vec![root];
        while let Some(p) = todo.pop() {
            if !std::mem::replace(&mut seen[p], true) {
                todo.extend(callees[p].iter().filter_map(|c| match c {
                    Callee::Proc(q) => Some(*q),
                    Callee::Action(_) => None,
                }));
            }
        }
        if let Some(p) = (0..n).find(|&p| !seen[p]) {
            return Err(FieldError::new(
                format!("/procedures/{p}"),
                format!(
                    "procedure {:?} is never called from the root",
                    spec.procedures[p].name
                ),
            ));
        }
        let procedures = spec
            .procedures
            .iter()
            .zip(callees)
            .enumerate()
            .map(|(i, (p, cs))| {
                let callee_reach = cs
                    .iter()
                    .map(|c| match *c {
                        Callee::Action(a) => (0..na).map(|b| b == a).collect(),
                        Callee::Proc(q) => reach[q].clone(),
                    })
                    .collect();
                Procedure {
                    name: p.name.clone(),
                    callees: cs,
                    clocked: p.clocked,
                    sees_last_call: p.sees_last_call,
                    arg_dim: if i == root {
                        schema.task_dim()
                    } else {
                        p.arg_size as usize
                    },
                    reach: callee_reach,
                }
            })
            .collect();
        Ok(Hierarchy {
            depth: depth[root],
            spec,
            procedures,
            root,
            action_args: (0..na).map(|a| schema.arg_choices(a)).collect(),
            action_names: (0..na).map(|a| schema.action_name(a).to_string()).collect(),
            action_values: (0..na).map(|a| schema.continuous(a).cloned()).collect(),
        })
    }

    /// A one-level hierarchy: the root calls every action directly.
    pub fn flat(schema: &Schema) -> Self {
        let spec = HierarchySpec {
            root: "root".into(),
            procedures: vec![ProcedureSpec {
                name: "root".into(),
                calls: schema.actions().iter().map(|a| a.name.clone()).collect(),
                clocked: true,
                sees_last_call: true,
                arg_size: 0,
            }],
        };
        Hierarchy::new(spec, schema).expect("a flat hierarchy over a valid schema is valid")
    }

    pub fn spec(&self) -> &HierarchySpec {
        &self.spec
    }
    /// The same hierarchy, its procedures blind to their last calls (`sees_last_call` off).
    pub fn blind_to_last_calls(mut self) -> Self {
        for p in &mut self.spec.procedures {
            p.sees_last_call = false;
        }
        for p in &mut self.procedures {
            p.sees_last_call = false;
        }
        self
    }
    pub fn procedures(&self) -> &[Procedure] {
        &self.procedures
    }
    pub fn procedure(&self, p: ProcId) -> &Procedure {
        &self.procedures[p]
    }
    pub fn root(&self) -> ProcId {
        self.root
    }
    pub fn depth(&self) -> usize {
        self.depth
    }
    pub fn num_actions(&self) -> usize {
        self.action_args.len()
    }
    /// Number of values of the argument a callee takes (0: none).
    pub fn callee_arg_size(&self, c: Callee) -> u32 {
        match c {
            Callee::Action(a) => self.action_args[a],
            Callee::Proc(q) => self.spec.procedures[q].arg_size,
        }
    }
    pub fn action_name(&self, a: ActionId) -> &str {
        &self.action_names[a]
    }
    /// The value of action `a` when it is continuous.
    pub fn action_value(&self, a: ActionId) -> Option<&ContinuousSpec> {
        self.action_values[a].as_ref()
    }
    /// The value a callee takes when it is a continuous action.
    pub fn callee_value(&self, c: Callee) -> Option<&ContinuousSpec> {
        match c {
            Callee::Action(a) => self.action_value(a),
            Callee::Proc(_) => None,
        }
    }
    /// The name of a callee: a procedure's or an action's.
    pub fn callee_name(&self, c: Callee) -> &str {
        match c {
            Callee::Proc(q) => &self.procedures[q].name,
            Callee::Action(a) => &self.action_names[a],
        }
    }
    pub fn proc_id(&self, name: &str) -> Option<ProcId> {
        self.procedures.iter().position(|p| p.name == name)
    }
    /// The most decisions one step can take: returns up to the root, then calls down to an action.
    pub fn max_decisions_per_step(&self) -> usize {
        2 * self.depth + 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::ActionSpec;

    fn schema() -> Schema {
        let a = ActionSpec::named;
        Schema::new(1, vec![a("l"), a("r")], 0).unwrap()
    }

    fn spec(json: &str) -> HierarchySpec {
        serde_json::from_str(json).unwrap()
    }

    #[test]
    fn a_two_level_hierarchy_resolves_callees_and_reach() {
        let h = Hierarchy::new(
            spec(
                r#"{"root":"top","procedures":[{"name":"top","calls":["left","r"],"clocked":true},
                {"name":"left","calls":["l"]}]}"#,
            ),
            &schema(),
        )
        .unwrap();
        assert_eq!(h.depth(), 2);
        let top = h.procedure(h.root());
        assert_eq!(top.callees, vec![Callee::Proc(1), Callee::Action(1)]);
        assert!(top.callee_reaches(0, 0));
        assert!(!top.callee_reaches(0, 1));
        assert_eq!(h.max_decisions_per_step(), 5);
    }

    #[test]
    fn recursion_is_rejected() {
        let e = Hierarchy::new(
            spec(
                r#"{"root":"top","procedures":[{"name":"top","calls":["a"]},
                {"name":"a","calls":["b","l","r"]},{"name":"b","calls":["a"]}]}"#,
            ),
            &schema(),
        )
        .unwrap_err();
        assert!(e.message.contains("recursion"), "{e}");
    }

    #[test]
    fn unknown_callees_and_unreachable_actions_are_rejected() {
        let e = Hierarchy::new(
            spec(r#"{"root":"top","procedures":[{"name":"top","calls":["l","jump"]}]}"#),
            &schema(),
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/procedures/0/calls/1");
        let e = Hierarchy::new(
            spec(r#"{"root":"top","procedures":[{"name":"top","calls":["l"]}]}"#),
            &schema(),
        )
        .unwrap_err();
        assert!(e.message.contains("\"r\""), "{e}");
    }

    #[test]
    fn a_procedure_the_root_never_calls_is_rejected() {
        let e = Hierarchy::new(
            spec(r#"{"root":"top","procedures":[{"name":"top","calls":["l","r"]},{"name":"x","calls":["l"]}]}"#),
            &schema(),
        )
        .unwrap_err();
        assert_eq!(e.pointer, "/procedures/1");
    }

    #[test]
    fn the_flat_hierarchy_has_depth_one() {
        let h = Hierarchy::flat(&schema());
        assert_eq!(h.depth(), 1);
        assert_eq!(h.procedure(0).num_choices(), 3);
    }
}
