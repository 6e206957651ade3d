//! Built-in environments with their teachers, found by preset name through one registry.
//!
//! An environment is one module under `envs/` implementing [`Environment`]: its schema, the
//! skeleton of its teacher's procedure hierarchy, a generator of annotated demonstrations, the
//! teacher and judge the interactive drivers and `hilt rollout` use, and optionally a drawing
//! module for the dashboard's rollout viewer. Adding one is that module plus one line in
//! [`REGISTRY`]; the HTTP layer, the jobs and the CLI only ever reach it through [`get`].

use crate::domain::{Hierarchy, HierarchySpec, Schema, Trace};
use crate::learn::rollout::{Episode, Expert, Teaching};
use crate::learn::Policy;

pub mod bubblesort;
pub mod demo;
pub mod maze;

/// Every built-in environment, in the order the CLI and error messages list them.
static REGISTRY: [&dyn Environment; 2] = [&bubblesort::BubbleSort, &maze::Maze];

/// A built-in domain: what a dataset of it holds, how its teacher acts, and how to judge a
/// learner on it.
pub trait Environment: Send + Sync + 'static {
    /// The preset name, as requests and the CLI write it (e.g. `"bubblesort"`).
    fn name(&self) -> &'static str;
    /// The name as prose writes it (e.g. `"BubbleSort"`), for reports and plots.
    fn title(&self) -> &'static str;
    /// What a report calls an episode that achieved the task (e.g. `"sorted"`).
    fn goal_reached(&self) -> &'static str {
        "solved"
    }
    fn schema(&self) -> Schema;
    /// The teacher's procedure skeleton, the `"preset"` hierarchy of a training job.
    fn hierarchy_spec(&self) -> HierarchySpec;
    /// [`hierarchy_spec`](Self::hierarchy_spec) checked against [`schema`](Self::schema).
    fn hierarchy(&self) -> Hierarchy {
        Hierarchy::new(self.hierarchy_spec(), &self.schema())
            .unwrap_or_else(|e| panic!("the {} hierarchy is invalid: {e:?}", self.name()))
    }
    /// `count` annotated teacher demonstrations on random instances, deterministic in `seed`;
    /// `noise` > 0 injects DART noise (the instances stay those of `noise` = 0).
    fn generate(&self, count: usize, seed: u64, noise: f64) -> Vec<Trace>;
    /// The most steps a rollout on an instance may take, given the teacher's demonstration on
    /// it: the episode limit. The default is the demonstration's length, for tasks such as
    /// BubbleSort where a longer rollout cannot be right; the maze has a fixed one.
    fn episode_limit(&self, demonstration: &Trace) -> usize {
        demonstration.len()
    }
    /// Whether `policy`, rolled out on `instance` up to the [episode
    /// limit](Self::episode_limit), achieves the task (the judge's full inspection).
    fn success(&self, policy: &Policy, instance: Instance) -> anyhow::Result<bool> {
        let Instance {
            mut episode,
            demonstration,
            judge,
        } = instance;
        let rollout = policy.rollout(&mut *episode, self.episode_limit(&demonstration))?;
        Ok(judge.inspect_full(&rollout))
    }
    /// Random instances with the teacher and its judge, for the interactive drivers.
    fn teaching(&self, seed: u64) -> Box<dyn Teaching>;
    /// The `count` instances [`generate`](Self::generate) demonstrates for `seed`, each with
    /// the teacher's demonstration from it and its judge: a policy rolled out on them
    /// elsewhere (`hilt rollout`, over the session API) is scored against the teacher.
    fn instances(&self, count: usize, seed: u64) -> Vec<Instance>;
    /// The instances of [`instances`](Self::instances) for `seed`, in the same order, as an
    /// endless stream of bare episodes that may cross threads: a load generator (`hilt bench
    /// serve`) holds one across the awaits of its requests and needs neither the teacher's
    /// demonstration nor a judge. The default draws them through `instances`, doubling the
    /// count it asks for whenever it runs out; an environment whose instances are cheap to
    /// draw one at a time overrides it.
    fn episodes(&self, seed: u64) -> Episodes<'_> {
        let mut drawn = 0;
        let mut pending = Vec::new().into_iter();
        Box::new(std::iter::from_fn(move || loop {
            if let Some(episode) = pending.next() {
                return Some(episode);
            }
            let count = (2 * drawn).max(16);
            let fresh = self.instances(count, seed);
            if fresh.len() <= drawn {
                return None;
            }
            pending = fresh
                .into_iter()
                .skip(drawn)
                .map(|i: Instance| i.episode)
                .collect::<Vec<_>>()
                .into_iter();
            drawn = count;
        }))
    }
    /// The environment with another hierarchy of the same task (`hilt gen ENV --hierarchy
    /// NAME`; the maze: `go`, one parametrized option), if it has one by that name.
    fn variant(&self, _name: &str) -> Option<&'static dyn Environment> {
        None
    }
    /// The dashboard's drawing module for this environment, if it has one (JavaScript,
    /// served at `/dashboard/envs/<name>.js`; the interface it implements is documented in
    /// `src/http/dashboard/app.js`, section "environment modules").
    fn dashboard_module(&self) -> Option<&'static str> {
        None
    }
}

impl std::fmt::Debug for dyn Environment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An endless stream of fresh episodes ([`Environment::episodes`]).
pub type Episodes<'a> = Box<dyn Iterator<Item = Box<dyn Episode + Send>> + Send + 'a>;

/// One instance for a rollout outside the interactive drivers.
pub struct Instance {
    /// The environment in its initial state (`Send`, so that a rollout can hold it across
    /// the awaits of a multi-threaded runtime).
    pub episode: Box<dyn Episode + Send>,
    /// The teacher's annotated demonstration from that state.
    pub demonstration: Trace,
    /// The teacher as a judge of rollouts from that state.
    pub judge: Box<dyn Expert>,
}

/// The environment whose preset name is `name`.
pub fn get(name: &str) -> Option<&'static dyn Environment> {
    REGISTRY.iter().copied().find(|e| e.name() == name)
}

/// Every built-in environment.
pub fn all() -> &'static [&'static dyn Environment] {
    &REGISTRY
}

/// The preset names, in registry order.
pub fn names() -> Vec<&'static str> {
    REGISTRY.iter().map(|e| e.name()).collect()
}

/// `"a", "b"`: the preset names quoted, for messages that list them.
pub fn quoted_names() -> String {
    names()
        .iter()
        .map(|n| format!("{n:?}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The environment whose schema `schema` is, if any (the first in registry order); the
/// invariance a schema declares does not count (a BubbleSort dataset made before its schema
/// declared one is still BubbleSort's).
pub fn with_schema(schema: &Schema) -> Option<&'static dyn Environment> {
    let schema = schema.without_ordinal();
    REGISTRY
        .iter()
        .copied()
        .find(|e| e.schema().without_ordinal() == schema)
}

/// The registry as a command-line argument: parses an environment by its preset name, and
/// `--help` lists the registry's names as the possible values (every `--env` flag uses it).
pub fn env_arg() -> impl clap::builder::TypedValueParser<Value = &'static dyn Environment> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(names())
        .map(|name| get(&name).expect("a possible value is a registry name"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_environment_is_found_by_its_name_and_its_hierarchy_fits_its_schema() {
        assert!(!all().is_empty());
        for env in all() {
            let found = get(env.name()).unwrap();
            assert_eq!(found.name(), env.name());
            assert_eq!(with_schema(&env.schema()).unwrap().name(), env.name());
            env.hierarchy();
            let traces = env.generate(3, 5, 0.0);
            assert_eq!(traces.len(), 3);
            for t in &traces {
                crate::policy::replay_annotation(&env.hierarchy(), t).unwrap();
            }
        }
        assert_eq!(names().len(), all().len());
        assert!(get("no such environment").is_none());
    }

    #[test]
    fn instances_are_the_ones_generate_demonstrates() {
        for env in all() {
            let instances = env.instances(4, 9);
            let generated = env.generate(4, 9, 0.0);
            for (i, g) in instances.iter().zip(&generated) {
                assert_eq!(&i.demonstration, g);
                assert_eq!(i.episode.observation(), g.observation(0).to_vec());
                assert_eq!(i.episode.task(), g.task().to_vec());
            }
        }
    }

    /// An environment that keeps the default [`Environment::episodes`].
    struct Defaulted(&'static dyn Environment);
    impl Environment for Defaulted {
        fn name(&self) -> &'static str {
            self.0.name()
        }
        fn title(&self) -> &'static str {
            self.0.title()
        }
        fn schema(&self) -> Schema {
            self.0.schema()
        }
        fn hierarchy_spec(&self) -> HierarchySpec {
            self.0.hierarchy_spec()
        }
        fn generate(&self, count: usize, seed: u64, noise: f64) -> Vec<Trace> {
            self.0.generate(count, seed, noise)
        }
        fn teaching(&self, seed: u64) -> Box<dyn Teaching> {
            self.0.teaching(seed)
        }
        fn instances(&self, count: usize, seed: u64) -> Vec<Instance> {
            self.0.instances(count, seed)
        }
    }

    #[test]
    fn episodes_are_the_instances_in_order_overridden_or_not() {
        for &env in all() {
            let instances = env.instances(40, 4);
            let defaulted = Defaulted(env);
            for episodes in [env.episodes(4), defaulted.episodes(4)] {
                let episodes: Vec<_> = episodes.take(40).collect();
                assert_eq!(episodes.len(), 40);
                for (e, i) in episodes.iter().zip(&instances) {
                    assert_eq!(e.task(), i.episode.task());
                    assert_eq!(e.observation(), i.episode.observation());
                }
            }
        }
    }
}
