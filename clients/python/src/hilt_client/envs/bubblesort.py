"""BubbleSort and its hierarchical teacher, ported from the server's ``bubblesort`` environment.

An array of ``n ~ U{2..9}`` digits and two pointers clamped to the array. The observation is
``onehot(a[p1]) + end(p1) + onehot(a[p2]) + end(p2)`` (22 floats), the task ``[n]``. The
teacher is the HVIL authors' 6-procedure program; :class:`BubbleSortTeacher` is the same
judge as hilt's built-in ``envs::bubblesort::Judge``: it labels any frame of the learner's
call stack (the program is reactive on ``(state, frame)``), passes an episode that the
learner terminated with the array sorted, and passes a ``bubble``/``resetptr`` segment that
ends in exactly the state the teacher's own subroutine reaches from the segment's start.
"""

from __future__ import annotations

import random
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple

from ..interactive import Choice, DecisionRef, Instance, Segment, TeacherBase, Trajectory

ACTIONS = ["ptr1left", "ptr1right", "ptr2left", "ptr2right", "swap"]
OBSERVATION_DIM = 22
MIN_LEN, MAX_LEN = 2, 9

#: The HVIL authors' skeleton: each procedure's callees (the server's "bubblesort" preset).
CALLS: Dict[str, List[str]] = {
    "bubblesort": ["bubble", "resetptr"],
    "bubble": ["ptr2right", "bstep"],
    "resetptr": ["lshift"],
    "bstep": ["swap", "rshift"],
    "lshift": ["ptr1left", "ptr2left"],
    "rshift": ["ptr1right", "ptr2right"],
}
PROCEDURES = set(CALLS)
ROOT = "bubblesort"

State = Tuple[Tuple[int, ...], int, int]


class BubbleSortEnv:
    """The environment, Gymnasium-style: ``reset(seed=, options=) -> (obs, info)`` with the
    task in ``info["task"]``; ``step(action) -> (obs, reward, terminated, truncated, info)``
    where ``action`` is an index into :data:`ACTIONS` (or its name), or ``None``: the agent
    says it is done (reward 1 if the array is sorted, and the episode terminates)."""

    def __init__(self, max_steps: Optional[int] = None) -> None:
        self.max_steps = max_steps
        self.values: List[int] = []
        self.p1 = self.p2 = self.steps = 0

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[Mapping[str, Any]] = None
    ) -> Tuple[List[float], Dict[str, Any]]:
        """A random instance drawn from ``seed``, or ``options={"values": [...]}``."""
        values = (options or {}).get("values")
        if values is None:
            values = random_values(random.Random(seed))
        if not values or any(not 0 <= v <= 9 for v in values):
            raise ValueError(f"values are 1 or more digits, not {values!r}")
        self.values, self.p1, self.p2, self.steps = list(values), 0, 0, 0
        return self.observation(), {"task": self.task()}

    def task(self) -> List[float]:
        return [float(len(self.values))]

    def _at_end(self, p: int) -> bool:
        return p == 0 or p + 1 == len(self.values)

    def both_at_ends(self) -> bool:
        return self._at_end(self.p1) and self._at_end(self.p2)

    def observation(self) -> List[float]:
        o = [0.0] * OBSERVATION_DIM
        o[self.values[self.p1]] = 1.0
        o[10] = 1.0 if self._at_end(self.p1) else 0.0
        o[11 + self.values[self.p2]] = 1.0
        o[21] = 1.0 if self._at_end(self.p2) else 0.0
        return o

    def act(self, action: int) -> None:
        """Applies action ``action`` (an index into :data:`ACTIONS`)."""
        last = len(self.values) - 1
        if action == 0:
            self.p1 = max(self.p1 - 1, 0)
        elif action == 1:
            self.p1 = min(self.p1 + 1, last)
        elif action == 2:
            self.p2 = max(self.p2 - 1, 0)
        elif action == 3:
            self.p2 = min(self.p2 + 1, last)
        elif action == 4:
            self.values[self.p1], self.values[self.p2] = self.values[self.p2], self.values[self.p1]
        else:
            raise ValueError(f"BubbleSort has 5 actions, not {action + 1}")

    def step(
        self, action: Any
    ) -> Tuple[List[float], float, bool, bool, Dict[str, Any]]:
        if action is None:
            ok = self.is_sorted()
            return self.observation(), float(ok), True, False, {"sorted": ok}
        self.act(ACTIONS.index(action) if isinstance(action, str) else int(action))
        self.steps += 1
        truncated = self.max_steps is not None and self.steps >= self.max_steps
        return self.observation(), 0.0, False, truncated, {}

    def is_sorted(self) -> bool:
        return all(a <= b for a, b in zip(self.values, self.values[1:]))

    def state(self) -> State:
        return (tuple(self.values), self.p1, self.p2)

    def copy(self) -> "BubbleSortEnv":
        e = BubbleSortEnv(self.max_steps)
        e.values, e.p1, e.p2, e.steps = list(self.values), self.p1, self.p2, self.steps
        return e


def random_values(rng: random.Random) -> List[int]:
    """An instance: ``n ~ U{2..9}`` digits ``U{0..9}``."""
    n = rng.randint(MIN_LEN, MAX_LEN)
    return [rng.randint(0, 9) for _ in range(n)]


def inversions(values: Sequence[int]) -> int:
    return sum(1 for i in range(len(values)) for j in range(i + 1, len(values)) if values[i] > values[j])


def trace_len(values: Sequence[int]) -> int:
    """The teacher's trace length, termination included: ``(n-1)(4n-3) + inversions + 1``."""
    n = len(values)
    return (n - 1) * (4 * n - 3) + inversions(values) + 1


def teacher_choice(env: BubbleSortEnv, name: str, tau: int, last: Optional[str]) -> Optional[int]:
    """The teacher's program: the index (into ``CALLS[name]``) of the callee the frame
    ``(name, tau, last)`` calls next in state ``env``, or ``None`` to return."""
    n = len(env.values)
    if name == "bubblesort":  # bubble, resetptr alternately, 2n - 2 times
        return None if tau >= 2 * n - 2 else tau % 2
    if name == "bubble":  # ptr2right, then bstep until both pointers are at an end
        if tau == 0:
            return 0
        if tau >= 2 and env.both_at_ends():
            return None
        return 1
    if name == "resetptr":  # lshift until both pointers are at an end (at least once)
        return None if tau >= 1 and env.both_at_ends() else 0
    if name == "bstep":  # swap if out of order, then rshift, then return
        if last is None and env.values[env.p1] > env.values[env.p2]:
            return 0
        if last is None or last == "swap":
            return 1
        return None
    if name in ("lshift", "rshift"):  # move p1, then p2, then return
        return tau if tau < 2 else None
    raise ValueError(f"the BubbleSort teacher has no procedure {name!r}")


def teacher_callee(env: BubbleSortEnv, name: str, tau: int, last: Optional[str]) -> Optional[str]:
    """As :func:`teacher_choice`, the callee's name."""
    c = teacher_choice(env, name, tau, last)
    return None if c is None else CALLS[name][c]


class _Frame:
    __slots__ = ("name", "tau", "last")

    def __init__(self, name: str) -> None:
        self.name: str = name
        self.tau: int = 0
        self.last: Optional[str] = None


def _call(stack: List[_Frame], callee: str) -> bool:
    """The top frame calls ``callee``; True when it is an action."""
    top = stack[-1]
    top.tau += 1
    top.last = callee
    if callee in PROCEDURES:
        stack.append(_Frame(callee))
        return False
    return True


def demonstrate(values: Sequence[int]) -> Dict[str, Any]:
    """The teacher's demonstration on ``values``: a trace as the API takes it, with the call
    stack decisions of every step as its annotation."""
    env = BubbleSortEnv()
    env.reset(options={"values": list(values)})
    stack = [_Frame(ROOT)]
    steps: List[Dict[str, Any]] = []
    annotation: List[List[Optional[str]]] = []
    while True:
        observation = env.observation()
        decisions: List[Optional[str]] = []
        action: Optional[str] = None
        while stack:  # decisions until the step's action (or the root's return)
            f = stack[-1]
            callee = teacher_callee(env, f.name, f.tau, f.last)
            decisions.append(callee)
            if callee is None:
                stack.pop()
                continue
            if _call(stack, callee):
                action = callee
                break
        annotation.append(decisions)
        steps.append({"observation": observation, "action": action})
        if action is None:
            break
        env.act(ACTIONS.index(action))
    assert env.is_sorted()
    return {"task": [float(len(values))], "steps": steps, "annotation": annotation}


def values_from_trace(trace: Mapping[str, Any]) -> List[int]:
    """The instance a teacher demonstration (e.g. one of ``hilt gen bubblesort``) was made on:
    the pointers' values in its observations, followed through the teacher's swaps."""
    n = int(trace["task"][0])
    perm = list(range(n))  # position -> index of the value in the initial array
    known: Dict[int, int] = {}
    p1 = p2 = 0
    for s in trace["steps"]:
        o = s["observation"]
        known[perm[p1]] = max(range(10), key=lambda i: o[i])
        known[perm[p2]] = max(range(10), key=lambda i: o[11 + i])
        a = s["action"]
        if a == "ptr1left":
            p1 = max(p1 - 1, 0)
        elif a == "ptr1right":
            p1 = min(p1 + 1, n - 1)
        elif a == "ptr2left":
            p2 = max(p2 - 1, 0)
        elif a == "ptr2right":
            p2 = min(p2 + 1, n - 1)
        elif a == "swap":
            perm[p1], perm[p2] = perm[p2], perm[p1]
    if len(known) != n:
        raise ValueError("the trace does not show every value of its array")
    return [known[i] for i in range(n)]


class BubbleSortTeacher(TeacherBase):
    """The built-in teacher as a judge of a learner's rollout on the instance ``values``
    (a port of ``envs::bubblesort::Judge``)."""

    def __init__(self, values: Sequence[int]) -> None:
        self.values = list(values)
        self._states: Optional[Tuple[Trajectory, List[BubbleSortEnv]]] = None

    def states(self, trajectory: Trajectory) -> List[BubbleSortEnv]:
        """The state before each step, and after the last."""
        if self._states is not None and self._states[0] is trajectory:
            return self._states[1]
        env = BubbleSortEnv()
        env.reset(options={"values": self.values})
        out = [env.copy()]
        for s in trajectory.steps:
            if s.action is not None:
                env.act(ACTIONS.index(s.action))
            out.append(env.copy())
        self._states = (trajectory, out)
        return out

    def label(self, trajectory: Trajectory, at: DecisionRef) -> Choice:
        env = self.states(trajectory)[at.step]
        d = trajectory.decision(at)
        return teacher_callee(env, d.procedure, d.tau, d.last)

    def inspect_episode(self, trajectory: Trajectory) -> bool:
        return trajectory.terminated and self.states(trajectory)[-1].is_sorted()

    def inspect_segment(self, trajectory: Trajectory, segment: Segment) -> bool:
        if segment.returned_at is None or segment.subgoal is None:
            return False
        states = self.states(trajectory)
        reached = subgoal_end(states[segment.root.step].copy(), segment.subgoal)
        return reached is not None and reached.state() == states[segment.returned_at].state()


def subgoal_end(env: BubbleSortEnv, subgoal: str) -> Optional[BubbleSortEnv]:
    """Where the teacher's own run of root callee ``subgoal`` from ``env`` ends."""
    stack = [_Frame(ROOT)]
    _call(stack, subgoal)
    for _ in range(10_000):  # generous: a pass over 9 values takes 34 steps
        if len(stack) == 1:
            return env
        f = stack[-1]
        callee = teacher_callee(env, f.name, f.tau, f.last)
        if callee is None:
            stack.pop()
        elif _call(stack, callee):
            env.act(ACTIONS.index(callee))
    return None


class BubbleSortTeaching:
    """A stream of BubbleSort instances with the teacher: random ones drawn from ``seed``
    (Python's own generator), or the given arrays in order (:meth:`from_values`, e.g. the
    instances of ``hilt gen bubblesort --seed S`` read back with :func:`values_from_trace`,
    which are the in-process experiment's). A rollout is cut at the teacher's own length for
    its instance: a longer one cannot be right."""

    def __init__(self, seed: Optional[int] = None, values: Optional[Iterable[Sequence[int]]] = None) -> None:
        self._rng = random.Random(seed)
        self._given: Optional[Iterator[Sequence[int]]] = iter(values) if values is not None else None

    @staticmethod
    def from_values(values: Iterable[Sequence[int]]) -> "BubbleSortTeaching":
        return BubbleSortTeaching(values=values)

    def next_values(self) -> List[int]:
        if self._given is not None:
            try:
                return list(next(self._given))
            except StopIteration:
                raise RuntimeError("the given instances are used up") from None
        return random_values(self._rng)

    def instance(self) -> Instance:
        values = self.next_values()
        env = BubbleSortEnv()
        obs, info = env.reset(options={"values": values})
        return Instance(env, obs, info["task"], BubbleSortTeacher(values), trace_len(values))

    def demonstrate(self) -> Dict[str, Any]:
        return demonstrate(self.next_values())
