"""A trained policy acting from observations, for Gymnasium-style loops.

::

    policy = client.policy(7)                 # a session per episode (or mode="act")
    obs, info = env.reset(seed=1)
    policy.reset(task=info["task"])
    while True:
        action = policy.act(obs)              # an Action: name, index, arg, done, stack
        if action.terminate:                  # the policy says the episode is over
            break
        obs, reward, terminated, truncated, info = env.step(action.index)
        if terminated or truncated:
            break
    policy.close()

or, the same loop: ``policy.run_episode(env, seed=1)``.

A hilt policy is recurrent (HVIL's call stack, bc-lstm's LSTM state). ``mode="session"`` keeps
that state on the server in a session per episode (whose trajectory the teacher can then
inspect and label); ``mode="act"`` keeps it on the client: each step sends back the signed
state the previous step returned (``POST /v1/policies/{id}/act``), and the server holds
nothing between steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Protocol, Sequence


class PolicyClient(Protocol):
    """What a :class:`Policy` asks of its client: the routes it rolls out through. A
    :class:`~hilt_client.Client` has them; the wrapper names only this, so the client module
    and this one do not import each other."""

    def policy_config(self, *args: Any, **kwargs: Any) -> Any: ...
    def create_session(self, *args: Any, **kwargs: Any) -> Any: ...
    def delete_session(self, *args: Any, **kwargs: Any) -> Any: ...
    def step(self, *args: Any, **kwargs: Any) -> Any: ...
    def act(self, *args: Any, **kwargs: Any) -> Any: ...


@dataclass(frozen=True)
class Action:
    """The policy's answer to one observation.

    ``name`` is the action's name, or ``None`` when the policy terminates the episode;
    ``index`` its index in the schema's actions (``None`` for termination); ``arg`` its
    argument, if the action takes one; ``value`` its argument vector, if it is a continuous
    action; ``done``: the policy's episode is over; ``stack``: the call stack (procedure
    names, root first) it acted in.
    """

    name: Optional[str]
    index: Optional[int]
    arg: Optional[int]
    done: bool
    stack: List[str] = field(default_factory=list)
    value: Optional[List[float]] = None

    @property
    def terminate(self) -> bool:
        """The policy ended the episode (no action to take)."""
        return self.name is None


@dataclass
class EpisodeResult:
    """What :meth:`Policy.run_episode` saw: the actions taken (``None`` last if the policy
    terminated), the summed reward, and how the episode ended."""

    actions: List[Optional[str]]
    reward: float
    terminated_by_policy: bool
    terminated: bool
    truncated: bool
    session_id: Optional[str]
    info: Dict[str, Any]


class Policy:
    """A policy of a hilt server, acting one observation at a time.

    Args:
        client: the :class:`~hilt_client.Client`.
        policy_id: the policy.
        mode: ``"session"`` (state on the server, a session per episode, its trajectory
            kept for feedback) or ``"act"`` (state handed back by the client at each step).
        sample: continuous actions drawn from the policy's Gaussian instead of its mean
            (session mode).
    """

    def __init__(
        self, client: PolicyClient, policy_id: int, *, mode: str = "session", sample: bool = False
    ) -> None:
        if mode not in ("session", "act"):
            raise ValueError(f"mode is 'session' or 'act', not {mode!r}")
        self.client = client
        self.id = int(policy_id)
        self.mode = mode
        self.sample = sample
        config = client.policy_config(self.id)
        actions = (config.get("schema") or {}).get("actions") or []
        #: The schema's action names, in index order.
        self.actions: List[str] = [a if isinstance(a, str) else a["name"] for a in actions]
        self._index = {name: i for i, name in enumerate(self.actions)}
        self.session_id: Optional[str] = None
        self.state: Optional[str] = None
        self._task: List[float] = []
        self._started = False

    def reset(self, task: Optional[Sequence[float]] = None) -> None:
        """Starts a new episode on ``task`` (the schema's task vector; empty if none). In
        session mode the previous session is deleted and a new one opened."""
        self.close()
        self._task = [float(x) for x in (task or [])]
        self.state = None
        self._started = True
        if self.mode == "session":
            kw = {"sample": True} if self.sample else {}
            self.session_id = self.client.create_session(self.id, self._task, **kw)["id"]

    def act(self, observation: Sequence[float]) -> Action:
        """The policy's action for ``observation`` (call :meth:`reset` first)."""
        if not self._started:
            raise RuntimeError("call reset(task=...) before act()")
        if self.mode == "session":
            assert self.session_id is not None
            answer: Dict[str, Any] = dict(self.client.step(self.session_id, observation))
        else:
            answer = dict(
                self.client.act(
                    self.id,
                    observation,
                    task=self._task if self.state is None else None,
                    state=self.state,
                )
            )
            self.state = answer.get("state")
        name = answer.get("action")
        return Action(
            name=name,
            index=None if name is None else self._index.get(name),
            arg=answer.get("arg"),
            done=bool(answer.get("done")),
            stack=list(answer.get("stack") or []),
            value=answer.get("value"),
        )

    __call__ = act

    def close(self, *, keep_session: bool = False) -> None:
        """Ends the episode. The session is deleted unless ``keep_session`` (e.g. to give
        feedback on its trajectory afterwards)."""
        if self.session_id is not None and not keep_session:
            from .errors import Problem

            try:
                self.client.delete_session(self.session_id)
            except Problem as p:
                if p.status != 404:  # already expired: nothing to end
                    raise
        self.session_id = None
        self._started = False

    def __enter__(self) -> "Policy":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run_episode(
        self,
        env: Any,
        *,
        seed: Optional[int] = None,
        options: Optional[Dict[str, Any]] = None,
        max_steps: Optional[int] = None,
        keep_session: bool = False,
    ) -> EpisodeResult:
        """One episode of a Gymnasium-style ``env`` (``reset(seed=, options=) -> (obs,
        info)``, ``step(action) -> (obs, reward, terminated, truncated, info)``) driven by
        the policy; the task is ``info["task"]`` (empty if absent). The env receives action
        indices, or a continuous action's value (a list of floats). Stops when the policy terminates, the env terminates or truncates, or after
        ``max_steps`` actions."""
        obs, info = env.reset(seed=seed, options=options)
        self.reset(task=(info or {}).get("task", []))
        actions: List[Optional[str]] = []
        reward = 0.0
        terminated = truncated = by_policy = False
        session = self.session_id
        try:
            while max_steps is None or len(actions) < max_steps:
                a = self.act(obs)
                actions.append(a.name)
                if a.terminate:
                    by_policy = True
                    break
                obs, r, terminated, truncated, info = env.step(
                    a.index if a.value is None else a.value
                )
                reward += float(r)
                if terminated or truncated:
                    break
        finally:
            self.close(keep_session=keep_session)
        return EpisodeResult(actions, reward, by_policy, terminated, truncated, session, info or {})
