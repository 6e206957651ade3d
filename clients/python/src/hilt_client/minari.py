"""Import a Minari dataset into hilt, read through Minari's own API.

::

    from hilt_client import Client
    from hilt_client.minari import import_minari

    out = import_minari(Client(), "D4RL/pointmaze/umaze-v2",          # an id, a path, or a
                        observation_keys=["observation", "desired_goal"])  # MinariDataset
    out["dataset"]["id"], out["trace_ids"], out["skipped"]

Needs ``pip install "./clients/python[minari]"`` (Minari with its HDF5 storage, Gymnasium).
The rules, each of them checked on every episode before anything is created on the server:

- **Observations** become one flat float vector per step. A ``Dict`` space is read key by key
  in sorted order (or in the order of ``observation_keys``, which also chooses the keys), a
  nested ``Dict`` in sorted order of its own keys, a ``Tuple`` in its order; each leaf is
  flattened row-major: a ``Box`` as its values, a ``Discrete(n)`` as a one-hot of ``n``, a
  ``MultiBinary`` as 0/1 floats. The returned ``observation_layout`` says which slice each
  leaf fills (``("observation", 0, 4)``, ``("desired_goal", 4, 6)``).
- **Task**: the keys of ``task_keys`` (flattened the same way) form the trace's ``task``;
  their value must stay the same through an episode (a hilt task is one vector per trace).
- **Actions**: a ``Box`` action space becomes one continuous action named ``action_name``
  (``dim`` = the product of its shape, ``low``/``high`` its bounds where finite); a
  ``Discrete(n)`` space becomes ``n`` named actions (``action_names``, default the values as
  strings, ``"0"`` … ``"n-1"``). Other action spaces are refused.
- **Episodes**: Minari stores ``T + 1`` observations and ``T`` actions; the trace is
  ``o_0, a_0, …, o_{T-1}, a_{T-1}, o_T, null``: the observation after the last action, with
  the termination a hilt trace ends on. A **terminated** episode is imported so. A
  **truncated** one (cut off by a time limit, not ended by its demonstrator) is left out by
  default (``truncated="drop"``: its ids are returned in ``skipped``), because a hilt trace
  says the demonstrator chose to stop where it ends; ``truncated="terminate"`` imports it all
  the same, ending on the same termination step.
- **Annotation**: ``annotate(episode) -> list`` may give each episode's call-stack annotation
  (README "The annotation format"; one list per step of the trace, ``T + 1`` of them), e.g.
  from the teacher's options recorded in the episode's infos.

Traces go up in bounded NDJSON batches (:meth:`~hilt_client.Client.upload_traces`), each all
or nothing on the server.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import (
    TYPE_CHECKING,
    Any,
    Callable,
    Dict,
    Iterator,
    List,
    Optional,
    Sequence,
    Tuple,
    TypedDict,
    Union,
)

from .types import Dataset

if TYPE_CHECKING:
    from .client import Client

__all__ = [
    "MinariImport",
    "flatten_space",
    "import_minari",
    "minari_traces",
    "open_dataset",
    "schema_actions",
]

#: ``(leaf path, start, end)``: the slice ``[start, end)`` of the flat observation a leaf fills.
Layout = List[Tuple[str, int, int]]


class MinariImport(TypedDict):
    """What :func:`import_minari` created."""

    #: The hilt dataset (as ``GET /v1/datasets/{id}`` answers it after the upload).
    dataset: Dataset
    #: The Minari episode ids imported, in order, and the hilt trace id of each.
    episode_ids: List[int]
    trace_ids: List[int]
    #: Truncated episodes left out (``truncated="drop"``).
    skipped: List[int]
    steps: int
    observation_layout: Layout
    task_layout: Layout
    actions: List[Any]


@dataclass(frozen=True)
class _Leaf:
    path: Tuple[str, ...]
    kind: str  # "box", "discrete", "multibinary"
    width: int
    start: int = 0  # Discrete's first value


def flatten_space(space: Any, keys: Optional[Sequence[str]] = None) -> Layout:
    """The layout of ``space``'s flat vector (see the module's rules): ``(path, start, end)``
    per leaf, paths joined with ``/``. ``keys`` chooses and orders a ``Dict``'s top-level keys."""
    out: Layout = []
    pos = 0
    for leaf in _leaves(space, keys):
        out.append(("/".join(leaf.path), pos, pos + leaf.width))
        pos += leaf.width
    return out


def _leaves(
    space: Any, keys: Optional[Sequence[str]] = None, path: Tuple[str, ...] = ()
) -> List[_Leaf]:
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        names = list(space.spaces.keys())
        if keys is None:
            chosen = sorted(names)
        else:
            missing = [k for k in keys if k not in space.spaces]
            if missing:
                raise ValueError(
                    f"observation keys {missing} are not in the space's keys {sorted(names)}"
                )
            chosen = list(keys)
        out: List[_Leaf] = []
        for k in chosen:
            out.extend(_leaves(space.spaces[k], None, path + (str(k),)))
        return out
    if keys is not None:
        raise ValueError(
            f"observation keys {list(keys)} given, but the space is not a Dict: {space}"
        )
    if isinstance(space, spaces.Tuple):
        out = []
        for i, s in enumerate(space.spaces):
            out.extend(_leaves(s, None, path + (str(i),)))
        return out
    if isinstance(space, spaces.Box):
        return [_Leaf(path, "box", int(math.prod(space.shape)))]
    if isinstance(space, spaces.Discrete):
        return [_Leaf(path, "discrete", int(space.n), int(space.start))]
    if isinstance(space, spaces.MultiBinary):
        return [_Leaf(path, "multibinary", int(math.prod(space.shape)))]
    raise ValueError(
        f"observation space {space} at {'/'.join(path) or 'the root'} cannot be flattened"
    )


def _select(observations: Any, path: Tuple[str, ...]) -> Any:
    for p in path:
        observations = observations[int(p)] if isinstance(observations, tuple) else observations[p]
    return observations


def _flatten(observations: Any, leaves: Sequence[_Leaf], rows: int) -> Any:
    """``(rows, width)`` float64 array of an episode's observations (Minari's per-leaf arrays)."""
    import numpy as np

    parts = []
    for leaf in leaves:
        v = np.asarray(_select(observations, leaf.path))
        if leaf.kind == "discrete":
            hot = np.zeros((rows, leaf.width))
            hot[np.arange(rows), v.reshape(rows).astype(np.int64) - leaf.start] = 1.0
            parts.append(hot)
        else:
            parts.append(v.reshape(rows, leaf.width).astype(np.float64))
    return np.concatenate(parts, axis=1) if parts else np.zeros((rows, 0))


def schema_actions(
    action_space: Any, *, action_name: str = "action", action_names: Optional[Sequence[str]] = None
) -> List[Any]:
    """The hilt schema's ``actions`` for a Minari action space (see the module's rules)."""
    from gymnasium import spaces
    import numpy as np

    if isinstance(action_space, spaces.Box):
        cont: Dict[str, Any] = {"dim": int(math.prod(action_space.shape))}
        low = np.asarray(action_space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(action_space.high, dtype=np.float64).reshape(-1)
        if np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
            cont["low"] = [float(x) for x in low]
            cont["high"] = [float(x) for x in high]
        elif np.any(np.isfinite(low)) or np.any(np.isfinite(high)):
            raise ValueError(
                f"action space {action_space} is bounded in some dimensions only; hilt's "
                "bounds are all or none"
            )
        return [{"name": action_name, "continuous": cont}]
    if isinstance(action_space, spaces.Discrete):
        n = int(action_space.n)
        names = (
            list(action_names)
            if action_names is not None
            else [str(int(action_space.start) + i) for i in range(n)]
        )
        if len(names) != n:
            raise ValueError(f"{len(names)} action names for Discrete({n})")
        return names
    raise ValueError(
        f"action space {action_space}: only Box (one continuous action) and Discrete (named "
        "actions) can be imported"
    )


def _observation_keys(
    space: Any, observation_keys: Optional[Sequence[str]], task_keys: Sequence[str]
) -> Optional[Sequence[str]]:
    """The observation's keys: those given, else with task keys every other key, sorted."""
    if not task_keys or observation_keys is not None:
        return observation_keys
    from gymnasium import spaces

    if not isinstance(space, spaces.Dict):
        raise ValueError("task_keys need a Dict observation space")
    return sorted(k for k in space.spaces if k not in task_keys)


def open_dataset(dataset: Any) -> Any:
    """A ``MinariDataset`` from one, from a path on disk (the dataset's directory or its
    ``data`` directory), or from an id (``minari.load_dataset``, local datasets only)."""
    import minari

    if hasattr(dataset, "iterate_episodes"):
        return dataset
    if isinstance(dataset, (str, os.PathLike)) and os.path.isdir(dataset):
        data = os.path.join(dataset, "data")
        return minari.MinariDataset(data if os.path.isdir(data) else os.fspath(dataset))
    return minari.load_dataset(str(dataset))


def minari_traces(
    dataset: Any,
    *,
    observation_keys: Optional[Sequence[str]] = None,
    task_keys: Sequence[str] = (),
    action_name: str = "action",
    action_names: Optional[Sequence[str]] = None,
    truncated: str = "drop",
    annotate: Optional[Callable[[Any], Optional[List[Any]]]] = None,
    episode_indices: Optional[Sequence[int]] = None,
    skipped: Optional[List[int]] = None,
) -> Iterator[Tuple[int, Dict[str, Any]]]:
    """``(episode id, hilt trace)`` for each episode imported, lazily, one episode in memory
    at a time; truncated episodes left out are appended to ``skipped``. Raises ``ValueError``
    naming the episode and step of anything hilt would refuse."""
    import numpy as np
    from gymnasium import spaces

    if truncated not in ("drop", "terminate"):
        raise ValueError(f"truncated is 'drop' or 'terminate', not {truncated!r}")
    ds = open_dataset(dataset)
    obs_space, act_space = ds.observation_space, ds.action_space
    observation_keys = _observation_keys(obs_space, observation_keys, task_keys)
    obs_leaves = _leaves(obs_space, observation_keys)
    task_leaves = _leaves(obs_space, list(task_keys)) if task_keys else []
    actions = schema_actions(act_space, action_name=action_name, action_names=action_names)
    continuous = isinstance(act_space, spaces.Box)
    if continuous:
        low = np.asarray(act_space.low, dtype=np.float32).reshape(-1)
        high = np.asarray(act_space.high, dtype=np.float32).reshape(-1)
    indices = None if episode_indices is None else list(episode_indices)
    for ep in ds.iterate_episodes(indices):
        n = len(ep.rewards)
        where = f"episode {ep.id}"
        if n == 0:
            raise ValueError(f"{where} has no step")
        if not bool(ep.terminations[-1]):
            if truncated == "drop":
                if skipped is not None:
                    skipped.append(int(ep.id))
                continue
        obs = _flatten(ep.observations, obs_leaves, n + 1)
        bad = np.argwhere(~np.isfinite(obs.astype(np.float32)))
        if len(bad):
            raise ValueError(f"{where}, step {bad[0][0]}: a non-finite observation value")
        steps: List[Dict[str, Any]] = []
        acts = np.asarray(ep.actions)
        for t in range(n):
            step: Dict[str, Any] = {"observation": obs[t].tolist()}
            if continuous:
                v = acts[t].astype(np.float32).reshape(-1)
                if not np.all(np.isfinite(v)):
                    raise ValueError(f"{where}, step {t}: a non-finite action value")
                if not (np.all(v >= low) and np.all(v <= high)):
                    raise ValueError(
                        f"{where}, step {t}: action {v.tolist()} is outside the action "
                        f"space's bounds {low.tolist()}..{high.tolist()}"
                    )
                step["action"] = action_name
                step["value"] = [float(x) for x in v]
            else:
                step["action"] = actions[int(acts[t]) - int(act_space.start)]
            steps.append(step)
        steps.append({"observation": obs[n].tolist(), "action": None})
        trace: Dict[str, Any] = {"steps": steps}
        if task_leaves:
            task = _flatten(ep.observations, task_leaves, n + 1)
            if not np.all(task == task[0]):
                raise ValueError(
                    f"{where}: the task keys {list(task_keys)} change within the episode "
                    "(a hilt task is one vector per trace)"
                )
            trace["task"] = task[0].tolist()
        if annotate is not None:
            ann = annotate(ep)
            if ann is not None:
                if len(ann) != n + 1:
                    raise ValueError(
                        f"{where}: annotation of {len(ann)} steps, the trace has {n + 1}"
                    )
                trace["annotation"] = ann
        yield int(ep.id), trace


def import_minari(
    client: "Client",
    dataset: Any,
    *,
    name: Optional[str] = None,
    hierarchy: Union[None, str, Dict[str, Any]] = None,
    goal: Optional[Dict[str, List[int]]] = None,
    batch_traces: int = 200,
    batch_bytes: int = 8 << 20,
    **rules: Any,
) -> MinariImport:
    """Imports a Minari dataset (an id, a path, or a ``MinariDataset``) into a new hilt
    dataset named ``name`` (default: the Minari dataset's id) by the module's rules; returns
    what was created.

    ``rules`` are :func:`minari_traces`'s: ``observation_keys``, ``task_keys``,
    ``action_name``, ``action_names``, ``truncated`` (``"drop"`` or ``"terminate"``),
    ``annotate``, ``episode_indices``. Every episode is converted and checked first (a
    ``ValueError`` names the episode and step), then the dataset is created and the traces
    uploaded in NDJSON batches of at most ``batch_traces`` traces and about ``batch_bytes``
    bytes. ``hierarchy`` is handed to :meth:`~hilt_client.Client.create_dataset` (annotated
    uploads are replayed through it), and so is ``goal`` (the goal's observation dimensions
    in the flattened layout, ``{"achieved": [...], "desired": [...]}``).
    """
    if "skipped" in rules:
        raise TypeError("skipped is returned, not given")
    ds = open_dataset(dataset)
    skipped: List[int] = []
    count = 0
    for _ in minari_traces(ds, skipped=skipped, **rules):  # the check, before anything is made
        count += 1
    if count == 0:
        raise ValueError(f"no episode to import ({len(skipped)} truncated ones left out)")
    task_keys = list(rules.get("task_keys") or [])
    obs_keys = _observation_keys(ds.observation_space, rules.get("observation_keys"), task_keys)
    layout = flatten_space(ds.observation_space, obs_keys)
    task_layout = flatten_space(ds.observation_space, task_keys) if task_keys else []
    actions = schema_actions(
        ds.action_space,
        action_name=rules.get("action_name", "action"),
        action_names=rules.get("action_names"),
    )
    if name is None:
        name = str(ds.storage.metadata.get("dataset_id") or "minari")
    made = client.create_dataset(
        name,
        observation_dim=layout[-1][2] if layout else 0,
        actions=actions,
        task_dim=task_layout[-1][2] if task_layout else 0,
        hierarchy=hierarchy,
        goal=goal,
    )
    episode_ids: List[int] = []

    def traces() -> Iterator[Dict[str, Any]]:
        for eid, trace in minari_traces(ds, **rules):
            episode_ids.append(eid)
            yield trace

    up = client.upload_traces(
        made["id"], traces(), batch_traces=batch_traces, batch_bytes=batch_bytes
    )
    return {
        "dataset": client.get_dataset(made["id"]),
        "episode_ids": episode_ids,
        "trace_ids": list(up["trace_ids"]),
        "skipped": skipped,
        "steps": int(up["steps"]),
        "observation_layout": layout,
        "task_layout": task_layout,
        "actions": actions,
    }
