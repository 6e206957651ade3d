//! `hilt teacher ENV`: a built-in environment and its teacher speaking the teacher protocol
//! ([`super::protocol`]) on standard input and output — what `hilt dagger --teacher` runs to
//! teach with a built-in teacher, the reference a teacher in another language can be checked
//! against, and the teacher of the tests (no Python needed).

use std::io::{BufRead, Write};

use anyhow::Context;
use clap::Args;
use serde::Serialize;

use super::protocol::{
    Ack, Demonstration, Instance, LabelAnswer, Observed, Request, SegmentLabels, TeacherError,
    Verdict,
};
use crate::domain::{Hierarchy, Schema};
use crate::envs::{env_arg, Environment};
use crate::learn::feedback::choice_name;
use crate::learn::rollout::{DecisionRef, Episode, Expert, Rollout, Teaching};
use crate::policy::executor::Choice;

#[derive(Args, Debug)]
pub struct TeacherArgs {
    /// The environment whose teacher answers.
    #[arg(value_parser = env_arg())]
    pub env: &'static dyn Environment,
    /// Draws the instances: the stream `hilt experiment interactive` draws for its seed `s`
    /// is seed `20000 + s`, and `hilt gen --seed` demonstrates the same instances in order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Skip this many instances first (e.g. the initial demonstrations, already uploaded).
    #[arg(long, default_value_t = 0)]
    pub skip: usize,
}

/// The teacher's state between requests.
struct Teacher {
    schema: Schema,
    h: Hierarchy,
    teaching: Box<dyn Teaching>,
    instance: Option<(Box<dyn Episode>, Box<dyn Expert>)>,
    rollout: Option<Rollout>,
}

fn json<T: Serialize>(v: T) -> serde_json::Value {
    serde_json::to_value(v).expect("an answer serialises")
}

impl Teacher {
    fn expert(&self) -> Result<(&dyn Expert, &Rollout), String> {
        let (_, expert) = self
            .instance
            .as_ref()
            .ok_or("no instance: send reset first")?;
        let rollout = self
            .rollout
            .as_ref()
            .ok_or("no rollout: send rollout first")?;
        Ok((expert.as_ref(), rollout))
    }

    fn label(&self, at: DecisionRef) -> Result<LabelAnswer, String> {
        let (expert, rollout) = self.expert()?;
        let d = rollout.decision(at).ok_or_else(|| {
            format!(
                "the rollout has no decision {} at step {}",
                at.decision, at.step
            )
        })?;
        let choice = expert.label(rollout, at);
        Ok(LabelAnswer {
            choice: choice_name(&self.h, &d.frame, choice).map(str::to_string),
            arg: match choice {
                Choice::Call { arg, .. } => arg,
                Choice::Terminate => None,
            },
        })
    }

    fn answer(&mut self, request: Request) -> Result<serde_json::Value, String> {
        Ok(match request {
            Request::Reset => {
                let (episode, expert, horizon) = self.teaching.instance();
                let answer = Instance {
                    observation: episode.observation(),
                    task: episode.task(),
                    horizon: Some(horizon),
                };
                self.instance = Some((episode, expert));
                self.rollout = None;
                json(answer)
            }
            Request::Step { action, arg } => {
                let (episode, _) = self
                    .instance
                    .as_mut()
                    .ok_or("no instance: send reset first")?;
                let a = self
                    .schema
                    .action_id(&action)
                    .ok_or_else(|| format!("no action {action:?}"))?;
                episode.act(a, arg);
                json(Observed {
                    observation: episode.observation(),
                    done: false,
                })
            }
            Request::Rollout { trajectory } => {
                let t = *trajectory;
                let r = Rollout::from_view(t.task, &t.steps, t.terminated, &self.h)
                    .map_err(|e| format!("the trajectory's {}: {}", e.pointer, e.message))?;
                self.rollout = Some(r);
                json(Ack {})
            }
            Request::InspectEpisode => {
                let (expert, rollout) = self.expert()?;
                json(Verdict {
                    passed: expert.inspect_full(rollout),
                })
            }
            Request::Label { step, decision } => json(self.label(DecisionRef { step, decision })?),
            Request::InspectSegment { segment } => {
                let (expert, rollout) = self.expert()?;
                let seg = rollout.segments().into_iter().nth(segment).ok_or_else(|| {
                    format!("the rollout has {} segments", rollout.segments().len())
                })?;
                json(Verdict {
                    passed: expert.inspect_low(rollout, &seg),
                })
            }
            Request::LabelSegment { segment } => {
                let (_, rollout) = self.expert()?;
                let segments = rollout.segments();
                let seg = segments
                    .get(segment)
                    .ok_or_else(|| format!("the rollout has {} segments", segments.len()))?;
                let labels = seg
                    .decisions
                    .iter()
                    .map(|&at| self.label(at))
                    .collect::<Result<Vec<_>, _>>()?;
                json(SegmentLabels { labels })
            }
            Request::Demonstrate => json(Demonstration {
                trace: self.teaching.demonstrate().to_spec(&self.schema),
            }),
        })
    }
}

pub fn run(args: TeacherArgs) -> anyhow::Result<()> {
    let mut teacher = Teacher {
        schema: args.env.schema(),
        h: args.env.hierarchy(),
        teaching: args.env.teaching(args.seed),
        instance: None,
        rollout: None,
    };
    for _ in 0..args.skip {
        teacher.teaching.demonstrate();
    }
    let stdin = std::io::stdin().lock();
    let mut stdout = std::io::stdout().lock();
    for line in stdin.lines() {
        let line = line.context("reading a request")?;
        if line.trim().is_empty() {
            continue;
        }
        let answer = serde_json::from_str::<Request>(&line)
            .map_err(|e| format!("not a request: {e}"))
            .and_then(|r| teacher.answer(r))
            .unwrap_or_else(|error| json(TeacherError { error }));
        serde_json::to_writer(&mut stdout, &answer)?;
        stdout.write_all(b"\n")?;
        stdout.flush()?;
    }
    Ok(())
}
