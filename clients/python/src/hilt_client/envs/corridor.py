"""The corridor of the README's hg-DAgger/Q example ("Over HTTP"; ``tests/hg_dagger_q.rs``
drives the same task from Rust): ``cells`` cells in a row, start anywhere but the right end;
walk to the right end (option ``there``), then back to the left end (option ``back``), where
the episode ends. Actions ``left``, ``right`` (clamped at the walls). Observation: the position
one-hot, then whether the right end was reached (``cells + 1`` floats). No task argument.

The hierarchy is root → options → actions, as hg-DAgger/Q needs: ``task{there, back}``,
``there{left, right}``, ``back{left, right}``. :func:`pseudo_reward` is Algorithm 3's
``pseudo(s; g)``: +1 on the move that reaches the option's subgoal, else 0.
"""

from __future__ import annotations

import random
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from ..interactive import Choice, DecisionRef, Instance, Segment, TeacherBase, Trajectory

CELLS = 5
ACTIONS = ["left", "right"]
ROOT = "task"
OPTIONS = ["there", "back"]
#: The dataset's hierarchy (``create_dataset(..., hierarchy=HIERARCHY)``).
HIERARCHY: Dict[str, Any] = {
    "root": ROOT,
    "procedures": [
        {"name": ROOT, "calls": list(OPTIONS)},
        {"name": "there", "calls": list(ACTIONS)},
        {"name": "back", "calls": list(ACTIONS)},
    ],
}


def position(observation: Sequence[float]) -> int:
    """The cell an observation shows the agent in."""
    return max(range(len(observation) - 1), key=lambda i: observation[i])


def turned(observation: Sequence[float]) -> bool:
    """Whether the right end had been reached when ``observation`` was seen."""
    return observation[-1] > 0.5


def subgoal(option: str) -> str:
    """The action that moves toward ``option``'s subgoal."""
    if option not in OPTIONS:
        raise ValueError(f"the corridor has options {OPTIONS}, not {option!r}")
    return "right" if option == "there" else "left"


class CorridorEnv:
    """The environment, Gymnasium-style: ``reset(seed=, options={"start": k}) -> (obs,
    info)`` (``info["task"]`` is ``[]``); ``step(action) -> (obs, reward, terminated,
    truncated, info)`` with ``action`` an index into :data:`ACTIONS` or its name, reward 1
    on the move that ends the episode at the left end after the turn, else 0."""

    def __init__(self, cells: int = CELLS, max_steps: Optional[int] = None) -> None:
        if cells < 2:
            raise ValueError(f"a corridor has 2 cells or more, not {cells}")
        self.cells = cells
        self.max_steps = max_steps
        self.pos = 0
        self.turned = False
        self.steps = 0

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[Mapping[str, Any]] = None
    ) -> Tuple[List[float], Dict[str, Any]]:
        start = (options or {}).get("start")
        if start is None:
            start = random.Random(seed).randrange(self.cells - 1)
        if not 0 <= int(start) < self.cells - 1:
            raise ValueError(f"a start is a cell left of the right end, not {start!r}")
        self.pos, self.turned, self.steps = int(start), False, 0
        return self.observation(), {"task": []}

    def observation(self) -> List[float]:
        o = [0.0] * (self.cells + 1)
        o[self.pos] = 1.0
        o[self.cells] = 1.0 if self.turned else 0.0
        return o

    def done(self) -> bool:
        return self.turned and self.pos == 0

    def step(self, action: Any) -> Tuple[List[float], float, bool, bool, Dict[str, Any]]:
        name = action if isinstance(action, str) else ACTIONS[int(action)]
        if name == "left":
            self.pos = max(self.pos - 1, 0)
        elif name == "right":
            self.pos = min(self.pos + 1, self.cells - 1)
        else:
            raise ValueError(f"the corridor has actions {ACTIONS}, not {action!r}")
        if self.pos == self.cells - 1:
            self.turned = True
        self.steps += 1
        done = self.done()
        truncated = not done and self.max_steps is not None and self.steps >= self.max_steps
        return self.observation(), float(done), done, truncated, {}


def pseudo_reward(
    option: str, observation: Sequence[float], next_observation: Sequence[float], reward: float
) -> float:
    """+1 when the move from ``observation`` to ``next_observation`` reaches ``option``'s
    subgoal (``there``: the right end, not reached before; ``back``: the left end after the
    turn), else 0; the environment's own ``reward`` is not used."""
    right_end = len(next_observation) - 2
    if option == "there":
        return float(not turned(observation) and position(next_observation) == right_end)
    if option == "back":
        return float(turned(observation) and position(next_observation) == 0)
    raise ValueError(f"the corridor has options {OPTIONS}, not {option!r}")


def demonstrate(start: int, cells: int = CELLS, annotated: bool = True) -> Dict[str, Any]:
    """The teacher's demonstration from cell ``start``: a trace as the API takes it, with its
    call stack as the annotation (``there`` called at the start, ``back`` at the right end,
    both return where their subgoal is reached); ``annotated=False`` leaves it out."""
    env = CorridorEnv(cells)
    obs, _ = env.reset(options={"start": start})
    steps: List[Dict[str, Any]] = []
    annotation: List[List[Optional[str]]] = []
    option: Optional[str] = None
    while not env.done():
        wanted = "back" if env.turned else "there"
        decisions: List[Optional[str]] = []
        if option != wanted:
            decisions += ([None] if option is not None else []) + [wanted]
            option = wanted
        action = subgoal(wanted)
        decisions.append(action)
        steps.append({"observation": obs, "action": action})
        annotation.append(decisions)
        obs, *_ = env.step(action)
    steps.append({"observation": obs, "action": None})
    annotation.append([None, None])
    trace: Dict[str, Any] = {"steps": steps}
    if annotated:
        trace["annotation"] = annotation
    return trace


class CorridorTeacher(TeacherBase):
    """The teacher as a judge of a rollout: it reads the state off each step's observation.
    At the root it names the option the state calls for (``there`` until the turn, then
    ``back``); in an option it moves toward the subgoal, returning once it is reached; an
    episode passes when the rollout ended at the left end after the turn (the client sent
    ``terminated``); a segment when its option's subgoal was reached within it."""

    def label(self, trajectory: Trajectory, at: DecisionRef) -> Choice:
        obs = trajectory.steps[at.step].observation
        d = trajectory.decision(at)
        wanted = "back" if turned(obs) else "there"
        if d.depth == 0:
            return wanted
        if d.procedure != wanted:
            return None  # the option's subgoal is behind it: hand control back
        return subgoal(wanted)

    def inspect_episode(self, trajectory: Trajectory) -> bool:
        last = trajectory.steps[-1].observation if trajectory.steps else ()
        return trajectory.terminated and bool(last) and turned(last) and position(last) == 0

    def inspect_segment(self, trajectory: Trajectory, segment: Segment) -> bool:
        end = segment.returned_at
        if end is None:
            end = len(trajectory.steps) - 1
        steps = trajectory.steps
        return any(
            pseudo_reward(str(segment.subgoal), steps[t].observation, steps[t + 1].observation, 0.0)
            > 0
            for t in range(segment.root.step, min(end, len(steps) - 1))
        )


class CorridorTeaching:
    """A stream of corridor episodes with their teacher: starts drawn from ``seed`` (or the
    given ``starts`` in turn), cut at ``horizon`` steps."""

    def __init__(
        self,
        seed: Optional[int] = None,
        *,
        cells: int = CELLS,
        horizon: int = 60,
        starts: Optional[Sequence[int]] = None,
    ) -> None:
        self._rng = random.Random(seed)
        self.cells = cells
        self.horizon = horizon
        self._starts = list(starts) if starts is not None else None
        self._next = 0

    def next_start(self) -> int:
        if self._starts is not None:
            start = self._starts[self._next % len(self._starts)]
            self._next += 1
            return start
        return self._rng.randrange(self.cells - 1)

    def instance(self) -> Instance:
        env = CorridorEnv(self.cells)
        obs, info = env.reset(options={"start": self.next_start()})
        return Instance(env, obs, info["task"], CorridorTeacher(), self.horizon)

    def demonstrate(self) -> Dict[str, Any]:
        return demonstrate(self.next_start(), self.cells)
