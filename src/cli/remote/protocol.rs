//! The teacher protocol: JSON lines between `hilt dagger | hg-dagger | h-bc` and a teacher
//! program, so that a teacher in any language (a simulator with its planner, a person at a
//! console) drives interactive rounds against a server.
//!
//! The CLI starts the teacher as a shell command (`sh -c`), writes one **request** a line on
//! its standard input and reads one **answer** a line from its standard output, strictly in
//! turn. The teacher's standard error is the terminal's (its log). The teacher owns the
//! environment and its knowledge of the instance; the CLI owns every call to the server
//! (sessions, feedback, training) and the strategy that decides what to ask (the same
//! [`crate::learn::feedback`] code the in-process drivers run).
//!
//! Requests are objects with an `"op"`; a teacher ignores keys it does not know.
//!
//! | request | answer | when |
//! |---|---|---|
//! | `{"op":"reset"}` | `{"observation":[…],"task":[…],"horizon":N}` | a rollout starts: a fresh instance (`horizon`: most steps, `null` for none) |
//! | `{"op":"step","action":"name","arg":K}` | `{"observation":[…],"done":false}` | the policy took an action (`arg` only for an action that takes one); `done: true` ends the episode |
//! | `{"op":"rollout","trajectory":{…}}` | `{}` | the rollout ended: the learner's trajectory on the instance of the last `reset`, as `GET /v1/sessions/{id}/trajectory` answers it; the requests below are about it |
//! | `{"op":"inspect_episode"}` | `{"passed":true}` | did the rollout achieve the task? (`Inspect_FULL`) |
//! | `{"op":"label","step":T,"decision":I}` | `{"choice":"name","arg":K}` | label a frame: the teacher's choice for the frame of that decision, in the state the learner was in (`choice` `null`: the procedure returns; `arg` only for a callee that takes one) |
//! | `{"op":"inspect_segment","segment":K}` | `{"passed":false}` | did the root's `K`-th call (`trajectory.segments[K]`) reach its subgoal? (`Inspect_LO`) |
//! | `{"op":"label_segment","segment":K}` | `{"labels":[{"choice":…},…]}` | label a segment: one choice (as `label` answers it) per decision of `segments[K].decisions`, in order |
//! | `{"op":"demonstrate"}` | `{"trace":{…}}` | h-BC only: an annotated demonstration on a fresh instance, a trace as the API takes it |
//!
//! The CLI asks `label` for the root's decisions and `label_segment` for the decisions below
//! the root (once per segment it needs); flat DAgger needs every decision, hg-DAgger asks as
//! Le et al.'s Algorithm 2 prescribes. **Cost** is counted as the server counts it: one unit
//! per label posted, one per inspection posted, never per request (every answer the CLI asks
//! for is posted).
//!
//! **Errors.** A teacher that cannot answer writes `{"error":"why"}`; the CLI stops with that
//! message, naming the request. An answer that is not a JSON object on one line, lacks a key,
//! names a choice the frame's procedure cannot take, or a teacher that exits, stops the CLI
//! the same way. The CLI closes the teacher's standard input when it is done (end of file:
//! the teacher exits).

use std::cell::RefCell;
use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize};

use crate::domain::{Hierarchy, TraceSpec};
use crate::learn::feedback::{check_choice, parse_choice};
use crate::learn::rollout::{DecisionRef, Expert, Rollout, Segment};
use crate::policy::executor::Choice;
use crate::wire::Trajectory;

/// A request to the teacher.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Request {
    Reset,
    Step {
        action: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        arg: Option<u32>,
    },
    Rollout {
        trajectory: Box<Trajectory>,
    },
    InspectEpisode,
    Label {
        step: usize,
        decision: usize,
    },
    InspectSegment {
        segment: usize,
    },
    LabelSegment {
        segment: usize,
    },
    Demonstrate,
}

impl Request {
    /// The request's `op`.
    pub fn op(&self) -> &'static str {
        match self {
            Request::Reset => "reset",
            Request::Step { .. } => "step",
            Request::Rollout { .. } => "rollout",
            Request::InspectEpisode => "inspect_episode",
            Request::Label { .. } => "label",
            Request::InspectSegment { .. } => "inspect_segment",
            Request::LabelSegment { .. } => "label_segment",
            Request::Demonstrate => "demonstrate",
        }
    }
}

/// A present key whose value may be `null` (serde takes a missing `Option` for `None`).
fn nullable<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    Option::<T>::deserialize(d)
}

/// The answer to `reset`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    pub observation: Vec<f32>,
    #[serde(default)]
    pub task: Vec<f32>,
    #[serde(default)]
    pub horizon: Option<usize>,
}

/// The answer to `step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observed {
    pub observation: Vec<f32>,
    #[serde(default)]
    pub done: bool,
}

/// The answer to `rollout` (nothing to say).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Ack {}

/// The answer to `inspect_episode` and `inspect_segment`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    pub passed: bool,
}

/// The answer to `label` (and one item of `label_segment`'s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelAnswer {
    /// A callee's name, `null` to return (the key is required).
    #[serde(deserialize_with = "nullable")]
    pub choice: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arg: Option<u32>,
}

/// The answer to `label_segment`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentLabels {
    pub labels: Vec<LabelAnswer>,
}

/// The answer to `demonstrate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Demonstration {
    pub trace: TraceSpec,
}

/// The answer of a teacher that cannot answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TeacherError {
    pub error: String,
}

/// A teacher program, started by the CLI, answering requests in turn.
pub struct TeacherProcess {
    command: String,
    child: Child,
    stdin: Option<ChildStdin>,
    stdout: BufReader<ChildStdout>,
}

impl TeacherProcess {
    /// Starts `command` with `sh -c`, its standard input and output piped.
    pub fn spawn(command: &str) -> anyhow::Result<TeacherProcess> {
        let mut child = Command::new("sh")
            .arg("-c")
            .arg(command)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting the teacher {command:?}"))?;
        let stdin = child.stdin.take().expect("a piped stdin");
        let stdout = BufReader::new(child.stdout.take().expect("a piped stdout"));
        Ok(TeacherProcess {
            command: command.to_string(),
            child,
            stdin: Some(stdin),
            stdout,
        })
    }

    /// Sends `request` and reads its answer as a `T`.
    pub fn ask<T: DeserializeOwned>(&mut self, request: &Request) -> anyhow::Result<T> {
        let op = request.op();
        let mut line = serde_json::to_string(request).expect("a request serialises");
        line.push('\n');
        let stdin = self
            .stdin
            .as_mut()
            .expect("open until the teacher is dropped");
        if stdin
            .write_all(line.as_bytes())
            .and_then(|_| stdin.flush())
            .is_err()
        {
            bail!("{}", self.gone(op));
        }
        let mut answer = String::new();
        let read = self
            .stdout
            .read_line(&mut answer)
            .with_context(|| format!("reading the teacher's answer to {op}"))?;
        if read == 0 {
            bail!("{}", self.gone(op));
        }
        let value: serde_json::Value = serde_json::from_str(&answer).with_context(|| {
            format!(
                "the teacher's answer to {op} is not a JSON line: {:?}",
                truncate(answer.trim_end())
            )
        })?;
        if !value.is_object() {
            bail!("the teacher's answer to {op} is not a JSON object: {value}");
        }
        if let Ok(e) = TeacherError::deserialize(&value) {
            bail!("the teacher could not answer {op}: {}", e.error);
        }
        T::deserialize(&value).with_context(|| {
            format!(
                "the teacher's answer to {op} is not what it asks for: {}",
                truncate(&value.to_string())
            )
        })
    }

    /// Why the teacher no longer answers.
    fn gone(&mut self, op: &str) -> String {
        let status = match self.child.try_wait() {
            Ok(Some(s)) => format!(" ({s})"),
            _ => String::new(),
        };
        format!(
            "the teacher {:?} exited{status} before answering {op}",
            self.command
        )
    }
}

impl Drop for TeacherProcess {
    /// End of file on its standard input; a teacher still running 5 s later is killed.
    fn drop(&mut self) {
        drop(self.stdin.take());
        let started = Instant::now();
        while started.elapsed() < Duration::from_secs(5) {
            if !matches!(self.child.try_wait(), Ok(None)) {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn truncate(s: &str) -> String {
    if s.chars().count() <= 200 {
        s.to_string()
    } else {
        format!("{}…", s.chars().take(200).collect::<String>())
    }
}

/// The teacher process as an [`Expert`] of one rollout, so the strategies of
/// [`crate::learn::feedback`] ask it what they ask the built-in teachers. `label` below the
/// root is answered from one `label_segment` per segment. An [`Expert`] cannot fail: the
/// first error is kept (later questions get placeholder answers, never posted) and
/// [`RemoteExpert::finish`] returns it.
pub struct RemoteExpert<'t> {
    teacher: RefCell<&'t mut TeacherProcess>,
    h: &'t Hierarchy,
    segments: Vec<Segment>,
    below_root: RefCell<HashMap<DecisionRef, Choice>>,
    error: RefCell<Option<anyhow::Error>>,
}

impl<'t> RemoteExpert<'t> {
    /// Hands the teacher the trajectory (`rollout` is it, read back) the questions are about.
    pub fn new(
        teacher: &'t mut TeacherProcess,
        h: &'t Hierarchy,
        trajectory: &Trajectory,
        rollout: &Rollout,
    ) -> anyhow::Result<RemoteExpert<'t>> {
        teacher.ask::<Ack>(&Request::Rollout {
            trajectory: Box::new(trajectory.clone()),
        })?;
        Ok(RemoteExpert {
            teacher: RefCell::new(teacher),
            h,
            segments: rollout.segments(),
            below_root: RefCell::new(HashMap::new()),
            error: RefCell::new(None),
        })
    }

    /// The first error the teacher gave, if any.
    pub fn finish(self) -> anyhow::Result<()> {
        match self.error.into_inner() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn failed(&self) -> bool {
        self.error.borrow().is_some()
    }

    fn keep<T>(&self, r: anyhow::Result<T>, placeholder: T) -> T {
        r.unwrap_or_else(|e| {
            let mut kept = self.error.borrow_mut();
            if kept.is_none() {
                *kept = Some(e);
            }
            placeholder
        })
    }

    fn choice(
        &self,
        rollout: &Rollout,
        at: DecisionRef,
        a: &LabelAnswer,
    ) -> anyhow::Result<Choice> {
        let frame = &rollout.decision(at).context("a recorded decision")?.frame;
        let c = parse_choice(self.h, frame, a.choice.as_deref(), a.arg)
            .and_then(|c| check_choice(self.h, frame, c).map(|_| c))
            .map_err(|m| {
                anyhow::anyhow!(
                    "the teacher's label at step {} decision {}: {m}",
                    at.step,
                    at.decision
                )
            })?;
        Ok(c)
    }

    fn label_root(&self, rollout: &Rollout, at: DecisionRef) -> anyhow::Result<Choice> {
        let a: LabelAnswer = self.teacher.borrow_mut().ask(&Request::Label {
            step: at.step,
            decision: at.decision,
        })?;
        self.choice(rollout, at, &a)
    }

    fn label_below(&self, rollout: &Rollout, at: DecisionRef) -> anyhow::Result<Choice> {
        if let Some(&c) = self.below_root.borrow().get(&at) {
            return Ok(c);
        }
        let (k, seg) = self
            .segments
            .iter()
            .enumerate()
            .find(|(_, s)| s.decisions.contains(&at))
            .context("a decision below the root belongs to a segment")?;
        let answer: SegmentLabels = self
            .teacher
            .borrow_mut()
            .ask(&Request::LabelSegment { segment: k })?;
        if answer.labels.len() != seg.decisions.len() {
            bail!(
                "the teacher gave {} labels for segment {k}, which has {} decisions",
                answer.labels.len(),
                seg.decisions.len()
            );
        }
        let mut cache = self.below_root.borrow_mut();
        for (&d, a) in seg.decisions.iter().zip(&answer.labels) {
            cache.insert(d, self.choice(rollout, d, a)?);
        }
        Ok(cache[&at])
    }

    fn verdict(&self, request: Request) -> anyhow::Result<bool> {
        let v: Verdict = self.teacher.borrow_mut().ask(&request)?;
        Ok(v.passed)
    }
}

impl Expert for RemoteExpert<'_> {
    fn label(&self, rollout: &Rollout, at: DecisionRef) -> Choice {
        if self.failed() {
            return Choice::Terminate;
        }
        let root = rollout.decision(at).is_some_and(|d| d.depth == 0);
        let r = if root {
            self.label_root(rollout, at)
        } else {
            self.label_below(rollout, at)
        };
        self.keep(r, Choice::Terminate)
    }

    fn inspect_full(&self, _: &Rollout) -> bool {
        if self.failed() {
            return false;
        }
        self.keep(self.verdict(Request::InspectEpisode), false)
    }

    fn inspect_low(&self, _: &Rollout, segment: &Segment) -> bool {
        if self.failed() {
            return false;
        }
        let r = self
            .segments
            .iter()
            .position(|s| s.root == segment.root)
            .context("a segment of the rollout")
            .and_then(|k| self.verdict(Request::InspectSegment { segment: k }));
        self.keep(r, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_are_one_object_with_an_op_and_read_back() {
        let r = Request::Step {
            action: "swap".into(),
            arg: None,
        };
        assert_eq!(
            serde_json::to_string(&r).unwrap(),
            r#"{"op":"step","action":"swap"}"#
        );
        for r in [
            Request::Reset,
            Request::Label {
                step: 3,
                decision: 1,
            },
            Request::LabelSegment { segment: 2 },
            Request::InspectEpisode,
        ] {
            let text = serde_json::to_string(&r).unwrap();
            assert!(text.contains(&format!(r#""op":"{}""#, r.op())), "{text}");
            assert_eq!(serde_json::from_str::<Request>(&text).unwrap(), r);
        }
    }

    #[test]
    fn a_label_must_name_its_choice_even_when_it_is_a_return() {
        let ret: LabelAnswer = serde_json::from_str(r#"{"choice":null}"#).unwrap();
        assert_eq!(ret.choice, None);
        assert!(serde_json::from_str::<LabelAnswer>("{}").is_err());
        let call: LabelAnswer = serde_json::from_str(r#"{"choice":"go","arg":2}"#).unwrap();
        assert_eq!((call.choice.as_deref(), call.arg), (Some("go"), Some(2)));
    }

    #[test]
    fn a_teachers_error_and_its_exit_stop_the_conversation_with_the_request_named() {
        let mut t = TeacherProcess::spawn(
            r#"read line; echo '{"error":"no instance yet"}'; read line; echo '{"observation":[1]}'"#,
        )
        .unwrap();
        let e = t.ask::<Observed>(&Request::Reset).unwrap_err().to_string();
        assert!(e.contains("could not answer reset: no instance yet"), "{e}");
        let o: Observed = t
            .ask(&Request::Step {
                action: "a".into(),
                arg: None,
            })
            .unwrap();
        assert_eq!((o.observation, o.done), (vec![1.0], false));
        let e = t
            .ask::<Ack>(&Request::InspectEpisode)
            .unwrap_err()
            .to_string();
        assert!(e.contains("exited") && e.contains("inspect_episode"), "{e}");
    }
}
