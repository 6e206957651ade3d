"""Interactive imitation with a client-side teacher: flat DAgger, hg-DAgger and hg-DAgger/Q
rounds.

A round rolls the current policy out over sessions on the teacher's instances, reads each
session's recorded trajectory, asks the **teacher** (any object with the four methods of
:class:`Teacher`) for feedback as the method prescribes, posts that feedback to the server
(stored in the dataset with its cost) and retrains the policy from its predecessor's weights
on the dataset's traces plus every labelled rollout.

The protocol mirrors hilt's in-process drivers (the Rust ``learn::feedback`` module and the
CLI's interactive driver), and cost is counted as the server counts it: one unit per label, one
per inspection (each posted piece's ``cost`` is checked against the server's).

- **flat DAgger** (:func:`dagger`): the teacher labels every decision of every rollout
  (``full_labels``).
- **hg-DAgger** (:func:`hg_dagger`, Le et al. 2018, Algorithm 2): a full inspection of each
  rollout; on a failure the high-level labels (the root's decisions), then segment by segment
  while the learner's subgoal agrees with the teacher's, a low-level inspection, and the
  low-level labels of the first segment that fails it.
- **hg-DAgger/Q** (:func:`hg_dagger_q`, Algorithm 3): the rollouts explore (``epsilon``) and
  send the environment's reward (or the option's pseudo-reward) and termination with each
  observation; the teacher inspects each episode and labels the high-level decisions of a
  failed one only; an ``hg-dagger-q`` job trains the meta-controller on those labels and the
  options by Q-learning on the sessions' experience (the server's hierarchical guidance keeps
  a labelled session's experience up to its first corrected subgoal).
- **h-BC** (:func:`h_bc`), for comparison: more annotated demonstrations each round.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import (
    TYPE_CHECKING,
    Any,
    Callable,
    Dict,
    Iterator,
    List,
    Mapping,
    Optional,
    Protocol,
    Sequence,
    Set,
    Tuple,
    Union,
)

from .errors import Problem

if TYPE_CHECKING:
    from .client import Client

#: A teacher's choice for a frame: a callee's name, ``(name, arg)`` for a callee that takes an
#: argument, or ``None``: the frame's procedure returns.
Choice = Union[None, str, Tuple[str, int]]


def _norm(c: Choice) -> Tuple[Optional[str], Optional[int]]:
    if c is None or isinstance(c, str):
        return (c, None)
    name, arg = c
    return (name, None if arg is None else int(arg))


@dataclass(frozen=True)
class DecisionRef:
    """A decision of a trajectory: step ``step``, its ``decision``-th call-stack decision."""

    step: int
    decision: int


@dataclass(frozen=True)
class Decision:
    """One call-stack decision of the learner, with the frame it was taken in.

    ``depth`` 0 is the root; ``procedure`` the frame's procedure, ``tau`` its decisions so
    far, ``last`` the callee it called last (``None``: none yet), ``arg`` its argument;
    ``choice`` what the learner chose (a callee's name, ``None``: return)."""

    depth: int
    procedure: str
    tau: int
    last: Optional[str]
    choice: Optional[str]
    arg: Tuple[float, ...] = ()
    choice_arg: Optional[int] = None

    @property
    def chosen(self) -> Choice:
        return self.choice if self.choice_arg is None else (str(self.choice), self.choice_arg)


@dataclass(frozen=True)
class Step:
    """One step of a rollout: the observation seen, the action taken (``None``: the policy
    terminated), the call stack it acted in and the step's decisions (the action's last)."""

    observation: Tuple[float, ...]
    action: Optional[str]
    stack: Tuple[str, ...]
    decisions: Tuple[Decision, ...]


@dataclass(frozen=True)
class Segment:
    """What the root delegated once: the root decision that called ``subgoal``, every
    decision below it until control came back, and the step at which it did (``None``: the
    episode ended inside)."""

    index: int
    subgoal: Optional[str]
    root: DecisionRef
    decisions: Tuple[DecisionRef, ...]
    returned_at: Optional[int]


@dataclass(frozen=True)
class Trajectory:
    """A session's recorded rollout (``GET /v1/sessions/{id}/trajectory``)."""

    session_id: str
    policy_id: int
    task: Tuple[float, ...]
    done: bool
    terminated: bool
    truncated: bool
    steps: Tuple[Step, ...]
    high_level: Tuple[DecisionRef, ...]
    segments: Tuple[Segment, ...]

    @staticmethod
    def from_json(j: Mapping[str, Any]) -> "Trajectory":
        def ref(r: Mapping[str, Any]) -> DecisionRef:
            return DecisionRef(int(r["step"]), int(r["decision"]))

        return Trajectory(
            session_id=str(j["session_id"]),
            policy_id=int(j["policy_id"]),
            task=tuple(j.get("task") or ()),
            done=bool(j["done"]),
            terminated=bool(j["terminated"]),
            truncated=bool(j.get("truncated", False)),
            steps=tuple(
                Step(
                    observation=tuple(s["observation"]),
                    action=s.get("action"),
                    stack=tuple(s.get("stack") or ()),
                    decisions=tuple(
                        Decision(
                            depth=int(d["depth"]),
                            procedure=d["procedure"],
                            tau=int(d["tau"]),
                            last=d.get("last"),
                            choice=d.get("choice"),
                            arg=tuple(d.get("arg") or ()),
                            choice_arg=d.get("choice_arg"),
                        )
                        for d in s.get("decisions") or ()
                    ),
                )
                for s in j["steps"]
            ),
            high_level=tuple(ref(r) for r in j.get("high_level") or ()),
            segments=tuple(
                Segment(
                    index=int(s["index"]),
                    subgoal=s.get("subgoal"),
                    root=ref(s["root"]),
                    decisions=tuple(ref(r) for r in s.get("decisions") or ()),
                    returned_at=s.get("returned_at"),
                )
                for s in j.get("segments") or ()
            ),
        )

    def decision(self, at: DecisionRef) -> Decision:
        return self.steps[at.step].decisions[at.decision]

    def decisions(self) -> Iterator[Tuple[DecisionRef, Decision]]:
        """Every decision, in execution order."""
        for t, s in enumerate(self.steps):
            for i, d in enumerate(s.decisions):
                yield DecisionRef(t, i), d

    def actions(self) -> List[Optional[str]]:
        return [s.action for s in self.steps]


class Teacher(Protocol):
    """What a driver asks of a teacher, about a learner's rollout on the teacher's instance.

    A teacher sees the :class:`Trajectory` (observations, actions, and every decision with
    its frame) and answers from its own knowledge of the instance (a simulator's state, a
    person at a console, a planner). Subclass :class:`TeacherBase` to get ``label_segment``
    and ``label_episode`` from ``label``.
    """

    def label(self, trajectory: Trajectory, at: DecisionRef) -> Choice:
        """Label a frame: the teacher's choice for the frame of decision ``at``, in the state
        the learner was in then."""
        ...

    def label_segment(self, trajectory: Trajectory, segment: Segment) -> List[Choice]:
        """Label a segment: the teacher's choice at each of ``segment.decisions``."""
        ...

    def inspect_segment(self, trajectory: Trajectory, segment: Segment) -> bool:
        """Inspect a segment: did it reach its subgoal?"""
        ...

    def inspect_episode(self, trajectory: Trajectory) -> bool:
        """Inspect the episode: did the rollout achieve the task?"""
        ...


class TeacherBase:
    """A teacher from :meth:`label` and the two inspections; labels segments and whole
    episodes decision by decision."""

    def label(self, trajectory: Trajectory, at: DecisionRef) -> Choice:
        raise NotImplementedError

    def label_segment(self, trajectory: Trajectory, segment: Segment) -> List[Choice]:
        return [self.label(trajectory, at) for at in segment.decisions]

    def label_episode(self, trajectory: Trajectory) -> List[Choice]:
        return [self.label(trajectory, at) for at, _ in trajectory.decisions()]

    def inspect_segment(self, trajectory: Trajectory, segment: Segment) -> bool:
        raise NotImplementedError

    def inspect_episode(self, trajectory: Trajectory) -> bool:
        raise NotImplementedError


@dataclass
class Feedback:
    """One piece of feedback on one rollout, as the API takes it."""

    kind: str
    passed: Optional[bool] = None
    segment: Optional[int] = None
    labels: List[Tuple[DecisionRef, Choice]] = field(default_factory=list)

    @property
    def cost(self) -> int:
        """Expert cost: one per label, one per inspection (as the server counts it)."""
        return 1 if self.kind in INSPECTIONS else len(self.labels)

    def request(self) -> Dict[str, Any]:
        """The keyword arguments of :meth:`hilt_client.Client.post_feedback`."""
        out: Dict[str, Any] = {"kind": self.kind}
        if self.kind in INSPECTIONS:
            out["passed"] = bool(self.passed)
        else:
            out["labels"] = [_label_json(at, c) for at, c in self.labels]
        if self.kind in ("low_level_labels", "low_level_inspection"):
            out["segment"] = self.segment
        return out


INSPECTIONS = ("full_inspection", "low_level_inspection")


def _label_json(at: DecisionRef, c: Choice) -> Dict[str, Any]:
    name, arg = _norm(c)
    out: Dict[str, Any] = {"step": at.step, "decision": at.decision, "choice": name}
    if arg is not None:
        out["arg"] = arg
    return out


@dataclass
class Cost:
    """Expert cost by kind, as ``learn::feedback::Cost`` counts it."""

    full_inspections: int = 0
    full_labels: int = 0
    high_level_labels: int = 0
    low_level_labels: int = 0
    low_level_inspections: int = 0

    _SLOTS = {
        "full_inspection": "full_inspections",
        "full_labels": "full_labels",
        "high_level_labels": "high_level_labels",
        "low_level_labels": "low_level_labels",
        "low_level_inspection": "low_level_inspections",
    }

    def add(self, kind: str, units: int) -> None:
        slot = self._SLOTS[kind]
        setattr(self, slot, getattr(self, slot) + units)

    def add_feedback(self, f: Feedback) -> None:
        self.add(f.kind, f.cost)

    def __iadd__(self, other: "Cost") -> "Cost":
        for slot in self._SLOTS.values():
            setattr(self, slot, getattr(self, slot) + getattr(other, slot))
        return self

    @property
    def labels(self) -> int:
        """Labels of every kind: the expert-cost axis."""
        return self.full_labels + self.high_level_labels + self.low_level_labels

    @property
    def inspections(self) -> int:
        return self.full_inspections + self.low_level_inspections

    @staticmethod
    def from_summary(cost_by_kind: Mapping[str, int]) -> "Cost":
        """From the ``cost`` of ``GET /v1/datasets/{id}/feedback``."""
        c = Cost()
        for kind, units in cost_by_kind.items():
            if kind in Cost._SLOTS:
                c.add(kind, int(units))
        return c


def dagger_feedback(teacher: Any, trajectory: Trajectory) -> List[Feedback]:
    """Flat DAgger's feedback: the teacher's label at every decision (``full_labels``),
    whatever the rollout's outcome; nothing for a rollout without decisions."""
    refs = [at for at, _ in trajectory.decisions()]
    if not refs:
        return []
    if hasattr(teacher, "label_episode"):
        choices = list(teacher.label_episode(trajectory))
    else:
        choices = [teacher.label(trajectory, at) for at in refs]
    return [Feedback("full_labels", labels=list(zip(refs, choices)))]


def hg_dagger_feedback(
    teacher: Teacher, trajectory: Trajectory, *, low_level: bool = True
) -> List[Feedback]:
    """hg-DAgger's feedback on one rollout (Algorithm 2, lines 13-19): only a full
    inspection if the episode succeeded; else the high-level labels, then, segment by segment
    while the learner's subgoal agrees with the teacher's, a low-level inspection, and the
    low-level labels of the first segment that fails it. Without ``low_level``, the
    inspection and the high-level labels only (:func:`hg_dagger_q_feedback`)."""
    passed = bool(teacher.inspect_episode(trajectory))
    out = [Feedback("full_inspection", passed=passed)]
    if passed:
        return out
    high = [(at, teacher.label(trajectory, at)) for at in trajectory.high_level]
    by_root = {s.root: s for s in trajectory.segments}
    low: List[Feedback] = []
    for at, choice in high if low_level else ():
        if _norm(trajectory.decision(at).chosen) != _norm(choice):
            break
        seg = by_root.get(at)
        if seg is None:
            break  # the root returned as the teacher would: nothing below it to check
        ok = bool(teacher.inspect_segment(trajectory, seg))
        low.append(Feedback("low_level_inspection", passed=ok, segment=seg.index))
        if not ok:
            if seg.decisions:
                labels = list(teacher.label_segment(trajectory, seg))
                low.append(
                    Feedback(
                        "low_level_labels",
                        segment=seg.index,
                        labels=list(zip(seg.decisions, labels)),
                    )
                )
            break
    if high:
        out.append(Feedback("high_level_labels", labels=high))
    out.extend(low)
    return out


def hg_dagger_q_feedback(teacher: Any, trajectory: Trajectory) -> List[Feedback]:
    """hg-DAgger/Q's feedback on one rollout (Algorithm 3, lines 16-18): a full inspection,
    and on a failure the teacher's labels at the root's decisions (``D*``). Nothing below the
    root: the options learn from the rewards. The teacher needs only ``inspect_episode`` and
    ``label``."""
    return hg_dagger_feedback(teacher, trajectory, low_level=False)


#: Algorithm 3's ``pseudo(s; g)``: the reward to send for one move under option ``option``
#: (the root's callee in force, the step answer's ``stack[1]``) from ``observation`` to
#: ``next_observation``, given the environment's own ``reward`` for it.
PseudoReward = Callable[[str, Sequence[float], Sequence[float], float], float]


@dataclass
class Instance:
    """One episode to roll out: a Gymnasium-style ``env`` already reset (its first
    ``observation`` and the ``task`` handed to the policy), the ``teacher`` that judges a
    rollout on it, and the ``horizon`` (most steps; ``None``: until the policy stops)."""

    env: Any
    observation: Sequence[float]
    task: Sequence[float]
    teacher: Any
    horizon: Optional[int] = None


class Teaching(Protocol):
    """Where instances (and, for h-BC, demonstrations) come from."""

    def instance(self) -> Instance:
        ...

    def demonstrate(self) -> Mapping[str, Any]:
        """An annotated teacher demonstration on a fresh instance (a trace as the API takes
        it, with ``annotation``)."""
        ...


def roll_out(
    client: "Client",
    policy_id: int,
    instance: Instance,
    *,
    actions: Optional[Sequence[str]] = None,
    epsilon: Optional[float] = None,
    rewards: bool = False,
    pseudo_reward: Optional[PseudoReward] = None,
) -> Trajectory:
    """Rolls ``policy_id`` out on ``instance`` over a session and returns its trajectory,
    finished (stored by the server, ready for feedback; the session stays open until
    deleted). Stops when the policy terminates, the env ends the episode, the horizon is
    reached (the rollout is then finished where it stands: cut, not terminated) or the server
    answers a step 409 (the policy cannot go on, e.g. its step limit: the in-process rollout
    stops there too). Any other refusal (a bad observation: 422) is raised.

    For hg-DAgger/Q: ``epsilon`` opens an exploring session (an ``hg-dagger-q`` policy
    only). With ``rewards`` (or a ``pseudo_reward``) each step after the first sends the
    reward of the previous action: the environment's, or ``pseudo_reward(option,
    observation, next_observation, reward)`` for the option the answer's stack named; when
    the environment terminates the episode, its last observation goes with that reward and
    ``terminated``, which finishes the session (its experience then holds every action). A
    truncated or cut-off episode is finished where it stands; its last action's reward is
    not sent (the server keeps no transition without its next observation)."""
    if actions is None:
        cfg = client.policy_config(policy_id)
        actions = [a if isinstance(a, str) else a["name"] for a in cfg["schema"]["actions"]]
    index = {a: i for i, a in enumerate(actions)}
    sid = client.create_session(policy_id, list(instance.task), epsilon=epsilon)["id"]
    send = rewards or pseudo_reward is not None
    obs = instance.observation
    reward: Optional[float] = None
    steps = 0
    while instance.horizon is None or steps < instance.horizon:
        try:
            answer = client.step(sid, obs, reward=reward)
        except Problem as p:
            if p.status == 409:
                break
            raise
        steps += 1
        action = answer.get("action")
        if action is None:
            break
        if answer.get("done"):
            break
        nxt, r, terminated, truncated, _ = instance.env.step(index[action])
        if send:
            stack = answer.get("stack") or ()
            option = stack[1] if len(stack) > 1 else None
            if pseudo_reward is not None:
                if option is None:
                    raise ValueError(f"no option in force for a pseudo-reward: stack {stack!r}")
                r = pseudo_reward(option, obs, nxt, float(r))
            reward = float(r)
            if terminated:
                client.step(sid, nxt, reward=reward, terminated=True)
        obs = nxt
        if terminated or truncated:
            break
    return Trajectory.from_json(client.finish_session(sid))


@dataclass
class RoundResult:
    """What one round did: the policy it rolled out and the one its retrain made, the job,
    the rollouts (``passed``: those that passed the full inspection, for hg-DAgger and
    hg-DAgger/Q; those the teacher's labels found nothing to correct, for flat DAgger), the
    round's cost, and the feedback ids the server stored."""

    method: str
    round: int
    rolled_out: int
    policy_id: int
    job_id: int
    rollouts: int
    passed: int
    cost: Cost
    feedback_ids: List[int] = field(default_factory=list)
    #: Rollouts that got at least one label (each is training data from now on).
    labelled: int = 0
    #: Demonstrations added (h-BC).
    demos: int = 0
    #: The alias moved to ``policy_id`` after the round (``None``: none was given).
    alias: Optional[str] = None


FeedbackFn = Callable[[Any, Trajectory], List[Feedback]]


def _interactive_rounds(
    method: str,
    feedback_fn: FeedbackFn,
    client: "Client",
    teaching: Teaching,
    *,
    dataset_id: int,
    policy_id: int,
    rounds: int,
    episodes: int,
    train: Optional[Mapping[str, Any]],
    preset: Optional[str],
    hierarchy: Optional[Mapping[str, Any]],
    first_round: int,
    on_round: Optional[Callable[[RoundResult], None]],
    seed_for_round: Optional[Callable[[int], int]],
    alias: Optional[str],
    algorithm: str = "hvil",
    explore: Optional[Callable[[int], Mapping[str, Any]]] = None,
) -> List[RoundResult]:
    cfg = client.policy_config(policy_id)
    actions = [a if isinstance(a, str) else a["name"] for a in cfg["schema"]["actions"]]
    if preset is None and hierarchy is None:
        hierarchy = cfg.get("hierarchy")
    results = []
    for r in range(first_round, first_round + rounds):
        cost = Cost()
        passed = labelled = 0
        ids: List[int] = []
        how = explore(r) if explore is not None else {}
        for _ in range(episodes):
            inst = teaching.instance()
            traj = roll_out(client, policy_id, inst, actions=actions, **how)
            fb = feedback_fn(inst.teacher, traj)
            for f in fb:
                created = client.post_feedback(
                    traj.session_id, dataset_id=dataset_id, round=r, **f.request()
                )
                if created["cost"] != f.cost:
                    raise AssertionError(
                        f"the server counted {created['cost']} for {f.kind}, the client {f.cost}"
                    )
                ids.append(created["id"])
                cost.add_feedback(f)
            if method in ("hg-dagger", "hg-dagger-q"):
                clean = bool(fb) and fb[0].kind == "full_inspection" and bool(fb[0].passed)
            else:
                clean = all(
                    _norm(traj.decision(at).chosen) == _norm(c) for f in fb for at, c in f.labels
                )
            passed += int(clean)
            labelled += int(any(f.labels for f in fb))
            client.delete_session(traj.session_id)
        job = _retrain(
            client, dataset_id, policy_id, train, preset, hierarchy, r, seed_for_round, algorithm
        )
        result = RoundResult(
            method, r, policy_id, job["policy_id"], job["id"], episodes, passed, cost, ids,
            labelled=labelled, alias=alias,
        )
        policy_id = int(job["policy_id"])
        if alias is not None:
            client.move_alias(dataset_id, alias, policy_id)
        results.append(result)
        if on_round is not None:
            on_round(result)
    return results


#: The defaults of the round keywords of :func:`dagger` and :func:`hg_dagger`, for
#: :func:`hg_dagger_q`, which takes them as ``**options``.
_ROUND_DEFAULTS: Dict[str, Any] = {
    "rounds": 1, "episodes": 5, "train": None, "preset": None, "hierarchy": None,
    "first_round": 1, "on_round": None, "seed_for_round": None, "alias": None,
}


def _retrain(
    client: "Client",
    dataset_id: int,
    policy_id: int,
    train: Optional[Mapping[str, Any]],
    preset: Optional[str],
    hierarchy: Optional[Mapping[str, Any]],
    round_: int,
    seed_for_round: Optional[Callable[[int], int]],
    algorithm: str = "hvil",
) -> Dict[str, Any]:
    config = dict(train or {"steps": 2000})
    if seed_for_round is not None:
        config["seed"] = seed_for_round(round_)
    return dict(
        client.train(
            dataset_id,
            algorithm,
            preset=preset,
            hierarchy=None if preset is not None else hierarchy,
            config=config,
            warm_start=policy_id,
        )
    )


def dagger(
    client: "Client",
    teaching: Teaching,
    *,
    dataset_id: int,
    policy_id: int,
    rounds: int = 1,
    episodes: int = 5,
    train: Optional[Mapping[str, Any]] = None,
    preset: Optional[str] = None,
    hierarchy: Optional[Mapping[str, Any]] = None,
    first_round: int = 1,
    on_round: Optional[Callable[[RoundResult], None]] = None,
    seed_for_round: Optional[Callable[[int], int]] = None,
    alias: Optional[str] = None,
) -> List[RoundResult]:
    """Flat DAgger rounds with a client-side teacher.

    Each round: ``episodes`` rollouts of the current policy on ``teaching.instance()``s, the
    teacher's label at every decision of each (``full_labels``, posted to ``dataset_id``
    with the round number), then a warm retrain (``train``: the TrainConfig, default 2,000
    items; ``seed_for_round(round)`` sets its seed) of an ``hvil`` job from the current
    policy, whose policy the next round rolls out. ``preset`` or ``hierarchy`` names the
    job's hierarchy (default: the policy's own). ``alias`` (e.g. ``"production"``): moved to
    each round's new policy once it is trained, so deployed clients that roll out through the
    alias get it without a change of configuration. Returns one :class:`RoundResult` a round.
    """
    return _interactive_rounds(
        "dagger",
        dagger_feedback,
        client,
        teaching,
        dataset_id=dataset_id,
        policy_id=policy_id,
        rounds=rounds,
        episodes=episodes,
        train=train,
        preset=preset,
        hierarchy=hierarchy,
        first_round=first_round,
        on_round=on_round,
        seed_for_round=seed_for_round,
        alias=alias,
    )


def hg_dagger(
    client: "Client",
    teaching: Teaching,
    *,
    dataset_id: int,
    policy_id: int,
    rounds: int = 1,
    episodes: int = 5,
    train: Optional[Mapping[str, Any]] = None,
    preset: Optional[str] = None,
    hierarchy: Optional[Mapping[str, Any]] = None,
    first_round: int = 1,
    on_round: Optional[Callable[[RoundResult], None]] = None,
    seed_for_round: Optional[Callable[[int], int]] = None,
    alias: Optional[str] = None,
) -> List[RoundResult]:
    """Hierarchically guided DAgger rounds (Le et al. 2018, Algorithm 2) with a client-side
    teacher: as :func:`dagger`, with :func:`hg_dagger_feedback` instead of labelling every
    decision."""
    return _interactive_rounds(
        "hg-dagger",
        hg_dagger_feedback,
        client,
        teaching,
        dataset_id=dataset_id,
        policy_id=policy_id,
        rounds=rounds,
        episodes=episodes,
        train=train,
        preset=preset,
        hierarchy=hierarchy,
        first_round=first_round,
        on_round=on_round,
        seed_for_round=seed_for_round,
        alias=alias,
    )


def hg_dagger_q(
    client: "Client",
    teaching: Teaching,
    *,
    dataset_id: int,
    policy_id: int,
    epsilon: Union[float, Callable[[int], float]] = 1.0,
    pseudo_reward: Optional[PseudoReward] = None,
    **options: Any,
) -> List[RoundResult]:
    """hg-DAgger/Q rounds (Le et al. 2018, Algorithm 3) with the environment on the
    client's side; ``policy_id`` is an ``hg-dagger-q`` policy of ``dataset_id`` (round 0:
    a job on the dataset's annotated demonstrations, whose high-level labels train the
    meta-controller).

    Each round: ``episodes`` rollouts on ``teaching.instance()``s in sessions that explore
    with ``epsilon`` (a number, or a function of the round: an annealing schedule), each
    step sending the reward of the previous action (``pseudo_reward``: Algorithm 3's
    ``pseudo(s; g)`` for the option in force; ``None``: the environment's own reward) and
    the environment's termination (:func:`roll_out`); the teacher's full inspection of each
    episode and, for a failed one, its labels at the root's decisions
    (:func:`hg_dagger_q_feedback`, posted to ``dataset_id`` with the round number); then an
    ``hg-dagger-q`` job warm-started from the current policy (``train``: its TrainConfig,
    ``model`` included, e.g. ``{"q": {"crop": None}}`` for flat observations), which trains
    the meta-controller on every high-level label and the options by Double DQN on every
    rewarded session of the dataset's policies. The next round rolls out its policy.
    The other keywords are :func:`dagger`'s (``rounds``, ``episodes``, ``train``,
    ``hierarchy``, ``first_round``, ``on_round``, ``seed_for_round``, ``alias``). Returns one
    :class:`RoundResult` a round (``passed``: episodes that passed the inspection)."""

    def explore(r: int) -> Dict[str, Any]:
        e = epsilon(r) if callable(epsilon) else epsilon
        return {"epsilon": e, "rewards": True, "pseudo_reward": pseudo_reward}

    return _interactive_rounds(
        "hg-dagger-q", hg_dagger_q_feedback, client, teaching, dataset_id=dataset_id,
        policy_id=policy_id, algorithm="hg-dagger-q", explore=explore,
        **{**_ROUND_DEFAULTS, **options},
    )


def demonstration_cost(trace: Mapping[str, Any], procedures: Set[str]) -> Cost:
    """The cost of an annotated demonstration, counted as labels: decisions taken with only
    the root on the stack are high-level labels, the others low-level (``HierDemo``)."""
    cost = Cost()
    depth = 1
    for decisions in trace.get("annotation") or ():
        for d in decisions:
            if depth == 1:
                cost.high_level_labels += 1
            else:
                cost.low_level_labels += 1
            if d is None:
                depth -= 1
            else:
                name = d if isinstance(d, str) else d[0]
                if name in procedures:
                    depth += 1
    return cost


def h_bc(
    client: "Client",
    teaching: Teaching,
    *,
    dataset_id: int,
    policy_id: int,
    procedures: Set[str],
    rounds: int = 1,
    episodes: int = 5,
    train: Optional[Mapping[str, Any]] = None,
    preset: Optional[str] = None,
    hierarchy: Optional[Mapping[str, Any]] = None,
    first_round: int = 1,
    on_round: Optional[Callable[[RoundResult], None]] = None,
    seed_for_round: Optional[Callable[[int], int]] = None,
    alias: Optional[str] = None,
) -> List[RoundResult]:
    """Hierarchical behaviour cloning rounds, the baseline: ``episodes`` more annotated
    demonstrations uploaded each round (their decisions counted as labels; ``procedures``:
    the hierarchy's procedure names), then the same warm retrain as :func:`dagger`."""
    cfg = client.policy_config(policy_id)
    if preset is None and hierarchy is None:
        hierarchy = cfg.get("hierarchy")
    results = []
    for r in range(first_round, first_round + rounds):
        demos = [teaching.demonstrate() for _ in range(episodes)]
        cost = Cost()
        for d in demos:
            cost += demonstration_cost(d, procedures)
        if demos:
            client.upload_traces(dataset_id, demos)
        job = _retrain(client, dataset_id, policy_id, train, preset, hierarchy, r, seed_for_round)
        result = RoundResult(
            "h-bc", r, policy_id, job["policy_id"], job["id"], 0, 0, cost, demos=len(demos),
            alias=alias,
        )
        policy_id = int(job["policy_id"])
        if alias is not None:
            client.move_alias(dataset_id, alias, policy_id)
        results.append(result)
        if on_round is not None:
            on_round(result)
    return results
