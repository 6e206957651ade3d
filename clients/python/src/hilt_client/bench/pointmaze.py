"""The PointMaze benchmark: success on fresh start/goal pairs against the number of
demonstrations, for HVIL (unannotated), h-BC (annotated), bc-mlp and bc-lstm.

For each seed ``s``:

1. The waypoint teacher (:mod:`hilt_client.envs.pointmaze`) demonstrates on the largest
   count of start/goal cell pairs drawn by seed ``s``, recorded by Minari's
   ``DataCollector`` (the teacher's option and whether it was called at each step in the
   infos) into a Minari dataset on disk, ``pointmaze/<maze>-teacher-s<s>-v0`` under
   ``--minari-dir`` (default ``$MINARI_DATASETS_PATH``, else Minari's ``~/.minari/datasets``).
2. That dataset is imported into hilt twice with :func:`hilt_client.minari.import_minari`
   (observation ``observation`` then ``desired_goal``: position, velocity, goal, 6 floats;
   one continuous action ``move`` of dimension 2 in [-1, 1]): plain, and annotated with the
   teacher's options (a dataset with the hierarchy, :func:`~hilt_client.envs.pointmaze.hierarchy`).
   ``--actions discrete``: the nine moves of :class:`~hilt_client.envs.pointmaze.DiscreteMoves`
   instead (the teacher's force quantized), nine named actions.
3. Each method trains on the first 10, 20, 50 demonstrations (``max_traces``), seed ``s``:
   ``hvil`` (the hierarchy, unannotated), ``h-bc`` (HVIL on the annotated traces),
   ``bc-mlp``, ``bc-lstm``; and, given in ``--methods``, goal-conditioned BC:
   ``bc-mlp-relabel``, ``bc-lstm-relabel``, the same baselines on the same plain
   demonstrations relabelled in hindsight by the server (``config.relabel``, default
   ``{"strategy": "future", "k": 4}``: each demonstration with the goal it ended at, and 4
   prefixes each with the position it reached; the datasets declare the goal, ``GOAL``).
4. Each policy is rolled out in Gymnasium from here over the step API (one session per
   episode, all episodes stepped together through ``POST /v1/sessions/batch``, the policy's
   mean action) on the held-out pairs: drawn by their own seed, none of them a pair any seed
   trained on. Success: the env's own (the ball within 0.45 of the goal) before its time
   limit; a policy that terminates first has failed.

Writes ``<out>.csv`` (one row per method, demonstration count and seed) and ``<out>.svg``.
``--smoke`` is the seconds-long version CI runs (UMaze, 2 demonstrations, 1 seed, a few
training traces, 2 pairs of 40 steps; the relabelled baselines too unless ``--methods`` is
given): it checks the pipeline, not the learning.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .. import Client
from ..envs import pointmaze as pm
from ..minari import import_minari

METHODS = ("hvil", "h-bc", "bc-mlp", "bc-lstm")
# Goal-conditioned BC: the flat baselines on the same plain demonstrations, relabelled in
# hindsight by the server (``config.relabel``, see ``RELABEL``).
RELABELLED = ("bc-mlp-relabel", "bc-lstm-relabel")
OBSERVATION_KEYS = ("observation", "desired_goal")
# The goal in the flattened observation: the ball's position (``achieved_goal`` is
# ``observation[:2]`` in PointMaze) and ``desired_goal``.
GOAL = {"achieved": [0, 1], "desired": [4, 5]}
# Each demonstration relabelled with its own end, and 4 of its prefixes each with the
# position it reached.
RELABEL = {"strategy": "future", "k": 4}


def observation(obs: Dict[str, np.ndarray]) -> List[float]:
    """The flat observation hilt sees (the import's layout: ``observation``, ``desired_goal``)."""
    return [float(x) for k in OBSERVATION_KEYS for x in np.asarray(obs[k]).reshape(-1)]


def record(
    maze: str,
    pairs: Sequence[Tuple[pm.Cell, pm.Cell]],
    dataset_id: str,
    seed: int,
    discrete: bool = False,
) -> Any:
    """The teacher's demonstrations on ``pairs``, recorded by Minari's DataCollector into the
    local Minari dataset ``dataset_id`` (under ``$MINARI_DATASETS_PATH``); returns it."""
    import gymnasium as gym
    from minari import DataCollector

    class TeacherInfo(gym.Wrapper):
        def __init__(self, env: Any) -> None:
            super().__init__(env)
            self.teacher = pm.WaypointTeacher(env)
            self.last: Optional[pm.Decision] = None

        def reset(self, **kw: Any) -> Any:
            obs, info = self.env.reset(**kw)
            self.teacher.reset(obs)
            self.obs = obs
            return obs, dict(info, option=-1, called=False)

        def decide(self) -> pm.Decision:
            self.last = self.teacher.act(self.obs)
            return self.last

        def step(self, action: Any) -> Any:
            obs, r, term, trunc, info = self.env.step(action)
            self.obs = obs
            assert self.last is not None
            return obs, r, term, trunc, dict(info, option=self.last.option, called=self.last.called)

    inner = TeacherInfo(pm.make_env(maze, discrete=discrete))
    env = DataCollector(inner, record_infos=True)
    for i, pair in enumerate(pairs):
        env.reset(seed=seed * 100_000 + i, options=pm.reset_options(pair))
        while True:
            a = inner.decide().action
            _, _, term, trunc, _ = env.step(pm.quantize(a) if discrete else a)
            if term or trunc:
                break
    ds = env.create_dataset(
        dataset_id,
        eval_env=pm.MAZES[maze],
        algorithm_name="hilt waypoint teacher (hilt_client.envs.pointmaze)",
        author="hilt",
        author_email="-",
        description=f"{len(pairs)} demonstrations of the waypoint teacher in PointMaze {maze}",
        ref_min_score=0.0,
        ref_max_score=1.0,
    )
    env.close()
    return ds


def annotate(episode: Any) -> List[List[Any]]:
    """The teacher's options of a recorded episode as hilt's annotation (the discrete
    variant's action names from its actions)."""
    options = [int(o) for o in np.asarray(episode.infos["option"])[1:]]
    called = [bool(c) for c in np.asarray(episode.infos["called"])[1:]]
    acts = np.asarray(episode.actions)
    names = None if acts.ndim > 1 else [pm.MOVE_NAMES[int(a)] for a in acts]
    return pm.annotation(options, called, names)


def held_out_pairs(env: Any, count: int, seed: int, exclude: set) -> List[Tuple[pm.Cell, pm.Cell]]:
    """``count`` pairs drawn by ``seed``, none of them in ``exclude``."""
    out: List[Tuple[pm.Cell, pm.Cell]] = []
    drawn = 0
    while len(out) < count:
        for p in pm.start_goal_pairs(env, 4 * count, seed + drawn):
            if p not in exclude and len(out) < count:
                out.append(p)
        drawn += 1
        if drawn > 100:
            raise ValueError(f"fewer than {count} pairs left outside the training pairs")
    return out


def rollouts(
    client: Client,
    policy_id: int,
    maze: str,
    pairs: Sequence[Tuple[pm.Cell, pm.Cell]],
    *,
    seed: int,
    max_steps: Optional[int] = None,
    discrete: bool = False,
) -> Dict[str, Any]:
    """Rolls the policy out on every pair at once (one env and session each, one batch step
    per tick); returns success rate, successes, and the steps of the successful episodes."""
    envs = [pm.make_env(maze, max_episode_steps=max_steps, discrete=discrete) for _ in pairs]
    obs = [
        e.reset(seed=seed + i, options=pm.reset_options(p))[0]
        for i, (e, p) in enumerate(zip(envs, pairs))
    ]
    sessions = [client.create_session(policy_id)["id"] for _ in pairs]
    live = list(range(len(pairs)))
    success = [False] * len(pairs)
    steps = [0] * len(pairs)
    try:
        while live:
            answers = client.batch_step([(sessions[i], observation(obs[i])) for i in live])
            still = []
            for i, ans in zip(live, answers):
                if not ans.get("ok"):
                    raise RuntimeError(f"step of episode {i} refused: {ans.get('error')}")
                res = ans["result"]
                if res.get("action") is None:  # the policy terminated before the goal
                    continue
                if discrete:
                    act: Any = pm.MOVE_NAMES.index(res["action"])
                else:
                    act = np.clip(np.asarray(res["value"], dtype=np.float64), -1.0, 1.0)
                obs[i], _, term, trunc, info = envs[i].step(act)
                steps[i] += 1
                if term or trunc:
                    success[i] = bool(info.get("success"))
                    continue
                still.append(i)
            live = still
    finally:
        for s in sessions:
            try:
                client.delete_session(s)
            except Exception:  # noqa: BLE001 - an expired session is gone already
                pass
        for e in envs:
            e.close()
    won = [steps[i] for i in range(len(pairs)) if success[i]]
    return {
        "success": sum(success) / len(pairs),
        "successes": sum(success),
        "episodes": len(pairs),
        "mean_steps_success": float(np.mean(won)) if won else None,
    }


def svg(
    rows: Sequence[Dict[str, Any]], methods: Sequence[str], demos: Sequence[int], title: str
) -> str:
    """A line chart by hand: mean success per method against demonstrations, each seed a dot."""
    w, h, left, right, top, bottom = 640, 400, 60, 150, 40, 50
    pw, ph = w - left - right, h - top - bottom
    colours = {
        "hvil": "#1f77b4",
        "h-bc": "#d62728",
        "bc-mlp": "#2ca02c",
        "bc-lstm": "#9467bd",
        "bc-mlp-relabel": "#98df8a",
        "bc-lstm-relabel": "#c5b0d5",
    }
    xs = {d: left + (pw * i / max(1, len(demos) - 1)) for i, d in enumerate(demos)}

    def y(v: float) -> float:
        return top + ph * (1.0 - v)

    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" '
        f'font-family="sans-serif" font-size="12">',
        f'<rect width="{w}" height="{h}" fill="white"/>',
        f'<text x="{left}" y="22" font-size="14">{title}</text>',
    ]
    for k in range(6):
        v = k / 5
        out.append(
            f'<line x1="{left}" x2="{left + pw}" y1="{y(v):.1f}" y2="{y(v):.1f}" stroke="#ddd"/>'
        )
        out.append(f'<text x="{left - 8}" y="{y(v) + 4:.1f}" text-anchor="end">{v:.1f}</text>')
    for d, x in xs.items():
        out.append(f'<text x="{x:.1f}" y="{top + ph + 18}" text-anchor="middle">{d}</text>')
    out.append(
        f'<text x="{left + pw / 2:.1f}" y="{h - 10}" text-anchor="middle">demonstrations</text>'
    )
    out.append(
        f'<text x="16" y="{top + ph / 2:.1f}" text-anchor="middle" '
        f'transform="rotate(-90 16 {top + ph / 2:.1f})">success on held-out pairs</text>'
    )
    out.append(f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>')
    for j, m in enumerate(methods):
        c = colours.get(m, "#333")
        pts = []
        for d in demos:
            vals = [r["success"] for r in rows if r["method"] == m and r["demos"] == d]
            if not vals:
                continue
            for v in vals:
                out.append(
                    f'<circle cx="{xs[d]:.1f}" cy="{y(v):.1f}" r="2.5" fill="{c}" opacity="0.5"/>'
                )
            pts.append(f"{xs[d]:.1f},{y(sum(vals) / len(vals)):.1f}")
        if pts:
            out.append(
                f'<polyline points="{" ".join(pts)}" fill="none" stroke="{c}" stroke-width="2"/>'
            )
        ly = top + 14 + 18 * j
        lx = left + pw + 14
        out.append(
            f'<line x1="{lx}" x2="{lx + 20}" y1="{ly}" y2="{ly}" stroke="{c}" stroke-width="2"/>'
        )
        out.append(f'<text x="{left + pw + 40}" y="{ly + 4}">{m}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def run(args: argparse.Namespace) -> List[Dict[str, Any]]:
    client = Client(args.server, args.token, timeout=600)
    demos = list(dict.fromkeys(args.demos))  # run in the order given (the plot sorts)
    seeds = list(range(args.seeds))
    if args.minari_dir:
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(args.minari_dir)
    probe = pm.make_env(args.maze)
    train_pairs = {s: pm.start_goal_pairs(probe, max(demos), seed=s) for s in seeds}
    seen = {p for ps in train_pairs.values() for p in ps}
    test = held_out_pairs(probe, args.test, 1_000_000, seen)
    probe.close()
    rows: List[Dict[str, Any]] = []
    model = json.loads(args.model) if args.model else {}
    discrete = args.actions == "discrete"
    hierarchy = pm.hierarchy(pm.MOVE_NAMES if discrete else (pm.ACTION,))
    kw: Dict[str, Any] = dict(observation_keys=list(OBSERVATION_KEYS), goal=GOAL)
    if discrete:
        kw["action_names"] = pm.MOVE_NAMES
    else:
        kw["action_name"] = pm.ACTION
    datasets: Dict[int, Tuple[int, int]] = {}  # seed -> (plain, annotated) hilt datasets
    for s in seeds:
        did = f"pointmaze/{args.maze}-{args.actions}-teacher-s{s}-v0"
        import minari

        if did in minari.list_local_datasets():
            minari.delete_dataset(did)
        t0 = time.monotonic()
        ds = record(args.maze, train_pairs[s], did, seed=s, discrete=discrete)
        took = time.monotonic() - t0
        log(f"seed {s}: {ds.total_episodes} demos, {ds.total_steps} steps recorded in {took:.1f} s")
        plain = import_minari(client, ds, name=f"{did}-plain", **kw)["dataset"]["id"]
        annotated = import_minari(
            client, ds, name=f"{did}-annotated", annotate=annotate, hierarchy=hierarchy, **kw
        )["dataset"]["id"]
        datasets[s] = (plain, annotated)
    # Demonstration counts outermost: a run cut short has every seed of its first counts.
    for n in demos:
        for s in seeds:
            plain, annotated = datasets[s]
            for m in args.methods:
                config: Dict[str, Any] = {
                    "steps": args.steps,
                    "seed": s,
                    "max_traces": n,
                    "batch_size": args.batch_size,
                }
                if m in model:
                    config["model"] = model[m]
                if m in RELABELLED:
                    config["relabel"] = json.loads(args.relabel)
                job: Dict[str, Any] = {"config": config}
                if m in ("hvil", "h-bc"):
                    job["hierarchy"] = hierarchy
                algorithm = {"h-bc": "hvil"}.get(m, m.removesuffix("-relabel"))
                t0 = time.monotonic()
                done = client.train(annotated if m == "h-bc" else plain, algorithm, **job)
                took = time.monotonic() - t0
                r = rollouts(
                    client,
                    done["policy_id"],
                    args.maze,
                    test,
                    seed=2_000_000,
                    max_steps=args.max_steps,
                    discrete=discrete,
                )
                row = {
                    "maze": args.maze,
                    "actions": args.actions,
                    "method": m,
                    "demos": n,
                    "seed": s,
                    **r,
                    "train_seconds": round(took, 1),
                    # How well it reproduces its own training demos (the job's training_fit:
                    # per-step accuracy, a value within tolerance of the teacher's counting).
                    "fit_per_step": (done.get("training_fit") or {}).get("per_step_accuracy"),
                    "policy_id": done["policy_id"],
                }
                rows.append(row)
                # After every row: a run cut short keeps what it measured.
                write_csv(args.out + ".csv", rows)
                log(
                    f"seed {s} {m:8} {n:3} demos: success {r['success']:.2f} "
                    f"({r['successes']}/{r['episodes']}), trained in {took:.0f} s"
                )
    with open(args.out + ".svg", "w") as f:
        title = f"PointMaze {args.maze} ({args.actions}): success on {args.test} held-out pairs"
        f.write(svg(rows, args.methods, sorted(demos), title))
    for m in args.methods:
        cells = []
        for n in sorted(demos):
            v = [r["success"] for r in rows if r["method"] == m and r["demos"] == n]
            cells.append(f"{n}: {np.mean(v):.2f}")
        log(f"{m:8} " + "  ".join(cells))
    return rows


def write_csv(path: str, rows: Sequence[Dict[str, Any]]) -> None:
    with open(path, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        wr.writeheader()
        wr.writerows(rows)


def svg_from_csv(path: str) -> str:
    """:func:`svg` of a CSV this module wrote (``python -m ... --plot --out OUT``)."""
    with open(path) as f:
        rows: List[Dict[str, Any]] = [
            dict(r, demos=int(r["demos"]), success=float(r["success"])) for r in csv.DictReader(f)
        ]
    methods = [m for m in METHODS + RELABELLED if any(r["method"] == m for r in rows)]
    demos = sorted({r["demos"] for r in rows})
    first = rows[0]
    title = (
        f"PointMaze {first['maze']} ({first.get('actions', 'continuous')}): success on "
        f"{first['episodes']} held-out pairs"
    )
    return svg(rows, methods, demos, title)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hilt_client.bench.pointmaze",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--server", default=None, help="default $HILT_SERVER")
    p.add_argument("--token", default=None, help="default $HILT_TOKEN")
    p.add_argument("--maze", default="medium", choices=sorted(pm.MAZES))
    p.add_argument(
        "--actions",
        default="continuous",
        choices=["continuous", "discrete"],
        help="the ball's force (one continuous action) or nine discrete moves",
    )
    p.add_argument("--demos", type=lambda s: [int(x) for x in s.split(",")], default=[10, 20, 50])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--methods", type=lambda s: s.split(","), default=list(METHODS))
    p.add_argument("--test", type=int, default=50, help="held-out start/goal pairs")
    p.add_argument("--steps", type=int, default=20_000, help="training traces per job")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument(
        "--max-steps", type=int, default=None, help="rollout horizon (default the env's)"
    )
    p.add_argument(
        "--model",
        default=None,
        help='JSON: model config per method, e.g. {"bc-mlp": {"hidden": 64}}',
    )
    p.add_argument(
        "--relabel",
        default=json.dumps(RELABEL),
        help="JSON: config.relabel of the -relabel methods (goal-conditioned BC)",
    )
    p.add_argument("--out", default="results/pointmaze", help="writes OUT.csv and OUT.svg")
    p.add_argument(
        "--minari-dir",
        default=None,
        help="where the Minari datasets go (default $MINARI_DATASETS_PATH, else Minari's own)",
    )
    p.add_argument("--smoke", action="store_true", help="the seconds-long pipeline check CI runs")
    p.add_argument(
        "--plot", action="store_true", help="only redraw OUT.svg from OUT.csv (a run cut short)"
    )
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parser().parse_args(argv)
    if args.plot:
        with open(args.out + ".svg", "w") as f:
            f.write(svg_from_csv(args.out + ".csv"))
        return 0
    if args.smoke:
        args.maze, args.demos, args.seeds, args.test = "umaze", [2], 1, 2
        args.steps, args.batch_size, args.max_steps = 8, 2, 40
        if args.methods == list(METHODS):  # the relabelled baselines too
            args.methods = list(METHODS + RELABELLED)
    for m in args.methods:
        if m not in METHODS + RELABELLED:
            known = ", ".join(METHODS + RELABELLED)
            raise SystemExit(f"unknown method {m!r} (known: {known})")
    rows = run(args)
    if args.smoke:
        assert len(rows) == len(args.methods), rows
        assert all(r["episodes"] == 2 for r in rows), rows
    return 0


if __name__ == "__main__":
    sys.exit(main())
