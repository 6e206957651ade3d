"""Gymnasium-Robotics' PointMaze (MuJoCo) with a hierarchical waypoint teacher.

- **High level**: the maze's open cells form a grid graph; at each cell the teacher calls the
  direction (``north``, ``south``, ``west``, ``east``) of the next cell on a shortest path to
  the goal's cell, or ``reach`` in the goal's cell. A call lasts until the ball leaves the
  cell it was made in (normally into the cell it aimed at), so each cell crossed is one call.
- **Low level**: a PD controller on the ball's position towards the aimed cell's centre (the
  goal itself under ``reach``), ``clip(kp · (target − xy) − kd · velocity, −1, 1)``: the
  one continuous action ``move`` of dimension 2.

As a hilt hierarchy (:data:`HIERARCHY`), the root ``navigate`` calls the five options and each
option calls ``move``; :func:`annotation` writes a recorded episode's options as hilt's
annotation (README "The annotation format").

A discrete variant (:class:`DiscreteMoves`, :func:`quantize`) gives the ball nine actions,
each force component in {-1, 0, 1} (:data:`MOVES`, named :data:`MOVE_NAMES`); the teacher's
force is quantized (a component beyond ±1/3 becomes ±1); :func:`hierarchy` names them.

Needs the ``pointmaze`` extra (gymnasium-robotics, mujoco).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import gymnasium as gym
import numpy as np

#: The options, in index order: a direction of the cell grid (row −1, +1, column −1, +1),
#: then ``reach`` (the goal's cell).
OPTIONS = ("north", "south", "west", "east", "reach")
_STEP = {0: (-1, 0), 1: (1, 0), 2: (0, -1), 3: (0, 1)}
ROOT = "navigate"
ACTION = "move"
#: The discrete variant's actions, ``(x, y)`` force (x east, y north), and their names.
MOVES = [(dx, dy) for dy in (1, 0, -1) for dx in (-1, 0, 1)]
MOVE_NAMES = ["nw", "n", "ne", "w", "still", "e", "sw", "s", "se"]


def hierarchy(actions: Sequence[str] = (ACTION,)) -> Dict[str, Any]:
    """The root calls the options, each option the ``actions``."""
    return {
        "root": ROOT,
        "procedures": [{"name": ROOT, "calls": list(OPTIONS)}]
        + [{"name": o, "calls": list(actions)} for o in OPTIONS],
    }


HIERARCHY: Dict[str, Any] = hierarchy()
#: Gymnasium ids of the mazes, by short name.
MAZES = {
    "umaze": "PointMaze_UMaze-v3",
    "medium": "PointMaze_Medium-v3",
    "large": "PointMaze_Large-v3",
}

Cell = Tuple[int, int]


def open_cells(maze_map: Sequence[Sequence[Any]]) -> List[Cell]:
    """The cells that are not walls (``1``), row by row."""
    return [(r, c) for r, row in enumerate(maze_map) for c, v in enumerate(row) if v != 1]


def distances(maze_map: Sequence[Sequence[Any]], goal: Cell) -> Dict[Cell, int]:
    """Breadth-first cell distances to ``goal`` over the open cells (4-connected)."""
    free = set(open_cells(maze_map))
    dist = {goal: 0}
    queue = deque([goal])
    while queue:
        r, c = queue.popleft()
        for dr, dc in _STEP.values():
            n = (r + dr, c + dc)
            if n in free and n not in dist:
                dist[n] = dist[(r, c)] + 1
                queue.append(n)
    return dist


@dataclass
class Decision:
    """What the teacher did at one step: the action, the option in force, whether that option
    was called at this step (a new cell)."""

    action: np.ndarray
    option: int
    called: bool


class WaypointTeacher:
    """The hierarchical waypoint teacher of one PointMaze environment (its ``unwrapped``).

    Call :meth:`reset` after each ``env.reset`` (it reads the goal), then :meth:`act` with each
    observation dict. Ties between equally short next cells go to the first of north, south,
    west, east.
    """

    def __init__(self, env: Any, *, kp: float = 10.0, kd: float = 1.0) -> None:
        self.maze = env.unwrapped.maze
        self.kp, self.kd = kp, kd
        self.goal_xy = np.zeros(2)
        self.dist: Dict[Cell, int] = {}
        self.goal_cell: Cell = (0, 0)
        self.origin: Optional[Cell] = None
        self.option = -1
        self.target = np.zeros(2)

    def cell(self, xy: np.ndarray) -> Cell:
        r, c = self.maze.cell_xy_to_rowcol(np.asarray(xy))
        return int(r), int(c)

    def reset(self, obs: Dict[str, np.ndarray]) -> None:
        self.goal_xy = np.asarray(obs["desired_goal"], dtype=np.float64)
        self.goal_cell = self.cell(self.goal_xy)
        self.dist = distances(self.maze.maze_map, self.goal_cell)
        self.origin = None
        self.option = -1

    def plan(self, here: Cell) -> Tuple[int, np.ndarray]:
        """The option at cell ``here`` and its target point."""
        if here == self.goal_cell:
            return 4, self.goal_xy
        best: Optional[Tuple[int, int]] = None
        for o, (dr, dc) in _STEP.items():
            d = self.dist.get((here[0] + dr, here[1] + dc))
            if d is not None and (best is None or d < best[1]):
                best = (o, d)
        if (
            best is None
        ):  # off the graph (inside a wall's cell after a collision): head for the goal
            return 4, self.goal_xy
        dr, dc = _STEP[best[0]]
        return best[0], self.maze.cell_rowcol_to_xy(np.array([here[0] + dr, here[1] + dc]))

    def act(self, obs: Dict[str, np.ndarray]) -> Decision:
        state = np.asarray(obs["observation"], dtype=np.float64)
        xy, vel = state[:2], state[2:4]
        here = self.cell(xy)
        called = here != self.origin
        if called:
            self.origin = here
            self.option, self.target = self.plan(here)
        a = np.clip(self.kp * (self.target - xy) - self.kd * vel, -1.0, 1.0)
        return Decision(a.astype(np.float32), self.option, called)


def annotation(
    options: Sequence[int], called: Sequence[bool], actions: Optional[Sequence[str]] = None
) -> List[List[Any]]:
    """hilt's annotation of an episode of ``T`` actions whose action ``t`` (``actions[t]``,
    default ``move``) was taken under option ``options[t]``, called at that step when
    ``called[t]``: ``T + 1`` lists, the last one returning from the option and the root."""
    out: List[List[Any]] = []
    for t, (o, c) in enumerate(zip(options, called)):
        a = ACTION if actions is None else actions[t]
        if t == 0:
            out.append([OPTIONS[o], a])
        elif c:
            out.append([None, OPTIONS[o], a])
        else:
            out.append([a])
    out.append([None, None])
    return out


def quantize(action: Sequence[float], threshold: float = 1 / 3) -> int:
    """The index in :data:`MOVES` of a force: each component beyond ``±threshold`` as ±1."""
    dx, dy = (int(np.sign(v)) if abs(v) > threshold else 0 for v in action)
    return MOVES.index((dx, dy))


def make_env(
    maze: str = "umaze", *, max_episode_steps: Optional[int] = None, discrete: bool = False
) -> Any:
    """A PointMaze environment that ends when the goal is reached (``continuing_task=False``);
    ``discrete``: with the nine actions of :class:`DiscreteMoves`."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    kw: Dict[str, Any] = {"continuing_task": False}
    if max_episode_steps is not None:
        kw["max_episode_steps"] = max_episode_steps
    env = gym.make(MAZES.get(maze, maze), **kw)
    return DiscreteMoves(env) if discrete else env


class DiscreteMoves(gym.ActionWrapper):
    """PointMaze with ``Discrete(9)`` actions: :data:`MOVES`, by index."""

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.action_space = gym.spaces.Discrete(len(MOVES))

    def action(self, action: Any) -> np.ndarray:
        return np.array(MOVES[int(action)], dtype=np.float64)


def start_goal_pairs(env: Any, count: int, seed: int) -> List[Tuple[Cell, Cell]]:
    """``count`` (start cell, goal cell) pairs, distinct cells drawn uniformly from the open
    ones by a generator of ``seed``."""
    cells = open_cells(env.unwrapped.maze.maze_map)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        i, j = rng.choice(len(cells), size=2, replace=False)
        out.append((cells[int(i)], cells[int(j)]))
    return out


def reset_options(pair: Tuple[Cell, Cell]) -> Dict[str, Any]:
    start, goal = pair
    return {"reset_cell": np.array(start), "goal_cell": np.array(goal)}
