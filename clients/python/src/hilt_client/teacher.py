"""A client-side teacher as a program: the teacher protocol of ``hilt dagger``,
``hilt hg-dagger`` and ``hilt h-bc`` (JSON lines on standard input and output).

The CLI owns the server (sessions, feedback, training) and the strategy; this program owns
the environment and the teacher. It answers one request a line, in turn:

=========================================  ==================================================
request                                    answer
=========================================  ==================================================
``{"op":"reset"}``                         ``{"observation":[…],"task":[…],"horizon":N}``: a
                                           fresh instance (``horizon`` ``null``: none)
``{"op":"step","action":"a","arg":K}``     ``{"observation":[…],"done":false}``: the env
                                           stepped (``arg`` only for an action taking one)
``{"op":"rollout","trajectory":{…}}``      ``{}``: the learner's trajectory on the last
                                           instance (``GET /v1/sessions/{id}/trajectory``);
                                           the requests below are about it
``{"op":"inspect_episode"}``               ``{"passed":true}``
``{"op":"label","step":T,"decision":I}``   ``{"choice":"name"}`` (``null``: return;
                                           ``"arg"`` for a callee taking one)
``{"op":"inspect_segment","segment":K}``   ``{"passed":false}``
``{"op":"label_segment","segment":K}``     ``{"labels":[{"choice":…},…]}``: one per decision
                                           of ``trajectory.segments[K]``
``{"op":"demonstrate"}``                   ``{"trace":{…}}``: h-BC's annotated demonstration
=========================================  ==================================================

A request it cannot answer gets ``{"error":"why"}`` (the CLI stops with it). :func:`serve`
runs any :class:`~hilt_client.interactive.Teaching` this way; ``python3 -m
hilt_client.teacher bubblesort`` runs the BubbleSort port::

    hilt hg-dagger --dataset 1 --policy 1 \\
        --teacher 'python3 -m hilt_client.teacher bubblesort --seed 7'
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import IO, Any, Dict, Iterable, List, Optional, Sequence

from .interactive import Choice, DecisionRef, Instance, Teaching, Trajectory, _norm


def _choice_json(c: Choice) -> Dict[str, Any]:
    name, arg = _norm(c)
    out: Dict[str, Any] = {"choice": name}
    if arg is not None:
        out["arg"] = arg
    return out


class _Session:
    """The teacher's state between requests: the instance and the trajectory judged."""

    def __init__(self, teaching: Teaching, actions: Optional[Sequence[str]]) -> None:
        self.teaching = teaching
        self.index = None if actions is None else {a: i for i, a in enumerate(actions)}
        self.instance: Optional[Instance] = None
        self.trajectory: Optional[Trajectory] = None

    def _judged(self) -> Trajectory:
        if self.instance is None:
            raise ValueError("no instance: send reset first")
        if self.trajectory is None:
            raise ValueError("no rollout: send rollout first")
        return self.trajectory

    def _segment(self, k: Any) -> Any:
        t = self._judged()
        if not isinstance(k, int) or not 0 <= k < len(t.segments):
            raise ValueError(f"the rollout has {len(t.segments)} segments, not segment {k!r}")
        return t.segments[k]

    def answer(self, req: Dict[str, Any]) -> Dict[str, Any]:
        op = req.get("op")
        if op == "reset":
            inst = self.teaching.instance()
            self.instance, self.trajectory = inst, None
            return {
                "observation": [float(v) for v in inst.observation],
                "task": [float(v) for v in inst.task],
                "horizon": inst.horizon,
            }
        if op == "step":
            if self.instance is None:
                raise ValueError("no instance: send reset first")
            name = req["action"]
            action: Any = name if self.index is None else self.index[name]
            if req.get("arg") is not None:
                action = (action, int(req["arg"]))
            obs, _, terminated, truncated, _ = self.instance.env.step(action)
            return {"observation": [float(v) for v in obs], "done": bool(terminated or truncated)}
        if op == "rollout":
            if self.instance is None:
                raise ValueError("no instance: send reset first")
            self.trajectory = Trajectory.from_json(req["trajectory"])
            return {}
        if op == "inspect_episode":
            t = self._judged()
            return {"passed": bool(self.instance.teacher.inspect_episode(t))}  # type: ignore[union-attr]
        if op == "label":
            t = self._judged()
            at = DecisionRef(int(req["step"]), int(req["decision"]))
            if not (0 <= at.step < len(t.steps) and 0 <= at.decision < len(t.steps[at.step].decisions)):
                raise ValueError(f"the rollout has no decision {at.decision} at step {at.step}")
            return _choice_json(self.instance.teacher.label(t, at))  # type: ignore[union-attr]
        if op == "inspect_segment":
            seg = self._segment(req.get("segment"))
            teacher = self.instance.teacher  # type: ignore[union-attr]
            return {"passed": bool(teacher.inspect_segment(self._judged(), seg))}
        if op == "label_segment":
            seg = self._segment(req.get("segment"))
            t = self._judged()
            teacher = self.instance.teacher  # type: ignore[union-attr]
            if hasattr(teacher, "label_segment"):
                choices = list(teacher.label_segment(t, seg))
            else:
                choices = [teacher.label(t, at) for at in seg.decisions]
            return {"labels": [_choice_json(c) for c in choices]}
        if op == "demonstrate":
            return {"trace": dict(self.teaching.demonstrate())}
        raise ValueError(f"unknown op {op!r}")


def serve(
    teaching: Teaching,
    stdin: Optional[IO[str]] = None,
    stdout: Optional[IO[str]] = None,
    *,
    actions: Optional[Sequence[str]] = None,
) -> None:
    """Answers teacher-protocol requests from ``stdin`` on ``stdout`` until end of file.

    ``teaching`` gives the instances (:meth:`~Teaching.instance`: a reset env, its teacher
    and horizon) and, for h-BC, demonstrations. ``actions``: the schema's action names, when
    the env's ``step`` takes an index (``step("name")`` otherwise); an action with an
    argument is stepped as ``(action, arg)``. An exception answering a request becomes
    ``{"error": ...}`` and the conversation goes on."""
    stdin = sys.stdin if stdin is None else stdin
    stdout = sys.stdout if stdout is None else stdout
    session = _Session(teaching, actions)
    for line in stdin:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            if not isinstance(req, dict):
                raise ValueError("a request is a JSON object")
            answer = session.answer(req)
        except Exception as e:  # noqa: BLE001 - every failure is the teacher's answer
            answer = {"error": f"{type(e).__name__}: {e}"}
        stdout.write(json.dumps(answer) + "\n")
        stdout.flush()


def _bubblesort(args: argparse.Namespace) -> Teaching:
    from .envs import bubblesort as bs

    if args.instances is not None:
        with open(args.instances, encoding="utf-8") as f:
            values: List[List[int]] = [
                bs.values_from_trace(json.loads(line)) for line in f if line.strip()
            ]
        teaching = bs.BubbleSortTeaching.from_values(values)
    else:
        teaching = bs.BubbleSortTeaching(seed=args.seed)
    for _ in range(args.skip):
        teaching.next_values()
    return teaching


def main(argv: Optional[Iterable[str]] = None) -> None:
    p = argparse.ArgumentParser(
        prog="python3 -m hilt_client.teacher",
        description="A teacher answering hilt's teacher protocol (JSON lines) on stdin/stdout.",
    )
    sub = p.add_subparsers(dest="env", required=True)
    b = sub.add_parser("bubblesort", help="the BubbleSort port (hilt_client.envs.bubblesort)")
    b.add_argument("--seed", type=int, default=0, help="draws random instances (Python's generator)")
    b.add_argument(
        "--instances",
        help="NDJSON traces (e.g. `hilt gen bubblesort --seed S`): their arrays, in order, "
        "are the instances (hilt's own stream for that seed)",
    )
    b.add_argument("--skip", type=int, default=0, help="skip this many instances first")
    args = p.parse_args(None if argv is None else list(argv))
    from .envs.bubblesort import ACTIONS

    serve(_bubblesort(args), actions=ACTIONS)


if __name__ == "__main__":
    main()
