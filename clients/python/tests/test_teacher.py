"""The teacher program (``python3 -m hilt_client.teacher``): it answers the teacher protocol
request for request as hilt's built-in ``hilt teacher bubblesort`` does, and keeps talking
after a request it cannot answer."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path
from typing import Any, Dict, List

import hilt_client
from hilt_client.envs import bubblesort as bs
from hilt_client.teacher import serve

from ._server import REPO, server
from .test_bubblesort import rollout_json
from .test_client import client, demos, trained_hvil

HILT_BIN = os.environ.get("HILT_BIN", str(REPO / "target" / "release" / "hilt"))


class Conversation:
    """A teacher program, asked one request at a time."""

    def __init__(self, argv: List[str]) -> None:
        self.p = subprocess.Popen(
            argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1
        )

    def ask(self, req: Dict[str, Any]) -> Dict[str, Any]:
        assert self.p.stdin is not None and self.p.stdout is not None
        self.p.stdin.write(json.dumps(req) + "\n")
        self.p.stdin.flush()
        return json.loads(self.p.stdout.readline())

    def close(self) -> int:
        assert self.p.stdin is not None and self.p.stdout is not None
        self.p.stdin.close()
        code = self.p.wait(timeout=10)
        self.p.stdout.close()
        return code


class TeacherProtocol(unittest.TestCase):
    @unittest.skipUnless(Path(HILT_BIN).exists(), "needs the hilt binary ($HILT_BIN)")
    def test_the_python_teacher_answers_every_request_as_hilts_built_in_teacher(self):
        seed, skip, episodes = 20_003, 2, 4
        with tempfile.TemporaryDirectory() as d:
            demos = Path(d) / "instances.ndjson"
            subprocess.run(
                [HILT_BIN, "gen", "bubblesort", "--seed", str(seed), "--traces",
                 str(skip + episodes), "--output", str(demos)],
                check=True,
            )
            values = [bs.values_from_trace(json.loads(l)) for l in demos.read_text().splitlines()]
            py = Conversation([sys.executable, "-m", "hilt_client.teacher", "bubblesort",
                               "--instances", str(demos), "--skip", str(skip)])
            rs = Conversation([HILT_BIN, "teacher", "bubblesort", "--seed", str(seed),
                               "--skip", str(skip)])
            asked = 0
            for e in range(episodes):
                both = lambda req: (py.ask(req), rs.ask(req))  # noqa: E731
                a, b = both({"op": "reset"})
                self.assertEqual(a, b)
                self.assertEqual(a["horizon"], bs.trace_len(values[skip + e]))
                # A learner whose bstep never swaps on odd episodes: failures to judge too.
                t = rollout_json(values[skip + e], never_swap=e % 2 == 1)
                for s in t["steps"][:-1]:
                    a, b = both({"op": "step", "action": s["action"]})
                    self.assertEqual(a, b)
                a, b = both({"op": "label", "step": 0, "decision": 0})
                self.assertIn("error", a)
                self.assertIn("error", b)
                self.assertEqual(both({"op": "rollout", "trajectory": t}), ({}, {}))
                questions: List[Dict[str, Any]] = [{"op": "inspect_episode"}]
                questions += [{"op": "label", **r} for r in t["high_level"]]
                for k, seg in enumerate(t["segments"]):
                    questions += [{"op": "inspect_segment", "segment": k},
                                  {"op": "label_segment", "segment": k}]
                    questions += [{"op": "label", **r} for r in seg["decisions"][:3]]
                for q in questions:
                    a, b = both(q)
                    self.assertNotIn("error", a, q)
                    self.assertEqual(a, b, q)
                    asked += 1
            self.assertGreater(asked, 100)
            self.assertEqual((py.close(), rs.close()), (0, 0))

    @unittest.skipUnless(Path(HILT_BIN).exists(), "needs the hilt binary ($HILT_BIN)")
    def test_hilt_hg_dagger_with_the_python_teacher_asks_what_the_python_driver_asks(self):
        c = client()
        shared = trained_hvil()
        url, token = server()
        by: Dict[str, Dict[str, int]] = {}
        for how in ("cli", "driver"):
            ds = c.create_dataset(f"py-teacher-{how}", preset="bubblesort")["id"]
            c.upload_traces(ds, demos(5, seed=3))
            if how == "driver":
                (r,) = hilt_client.hg_dagger(
                    c, bs.BubbleSortTeaching(seed=41), dataset_id=ds, policy_id=shared["policy"],
                    rounds=1, episodes=3, train={"steps": 60, "seed": 1}, preset="bubblesort",
                )
                by[how] = {k: getattr(r.cost, k) for k in by["cli"]}
            else:
                with tempfile.TemporaryDirectory() as d:
                    out = Path(d) / "rounds.jsonl"
                    teacher = f"{sys.executable} -m hilt_client.teacher bubblesort --seed 41"
                    run = subprocess.run(
                        [HILT_BIN, "hg-dagger", "--server", url, "--dataset", str(ds),
                         "--policy", str(shared["policy"]), "--episodes", "3",
                         "--round-steps", "60", "--out", str(out), "--teacher", teacher],
                        env={**os.environ, "HILT_TOKEN": token}, capture_output=True, text=True,
                    )
                    self.assertEqual(run.returncode, 0, run.stderr)
                    start, row = [json.loads(l) for l in out.read_text().splitlines()]
                self.assertEqual(start["policy_id"], shared["policy"])
                self.assertEqual(row["round_cost"], row["server_round_cost"])
                self.assertEqual(row["rollouts"], 3)
                self.assertEqual(c.get_job(row["job_id"])["warm_start"],
                                 {"policy_id": shared["policy"]})
                by[how] = row["round_cost"]
            server_cost = hilt_client.Cost.from_summary(c.dataset_feedback(ds)["cost"])
            self.assertEqual({k: getattr(server_cost, k) for k in by[how]}, by[how])
        self.assertEqual(by["cli"], by["driver"])
        self.assertEqual(by["cli"]["full_inspections"], 3)

    def test_a_request_it_cannot_answer_gets_an_error_and_the_conversation_goes_on(self):
        requests = [
            "not json",
            json.dumps({"op": "inspect_episode"}),
            json.dumps({"op": "fly"}),
            json.dumps({"op": "reset"}),
            json.dumps({"op": "step", "action": "ptr2right"}),
            json.dumps({"op": "label_segment", "segment": 0}),
        ]
        out = io.StringIO()
        serve(bs.BubbleSortTeaching.from_values([[3, 1, 2]]), io.StringIO("\n".join(requests)),
              out, actions=bs.ACTIONS)
        answers = [json.loads(l) for l in out.getvalue().splitlines()]
        self.assertEqual(len(answers), len(requests))
        self.assertIn("error", answers[0])
        self.assertIn("send reset first", answers[1]["error"])
        self.assertIn("unknown op 'fly'", answers[2]["error"])
        self.assertEqual(answers[3], {"observation": bs.BubbleSortEnv().reset(
            options={"values": [3, 1, 2]})[0], "task": [3.0], "horizon": bs.trace_len([3, 1, 2])})
        self.assertEqual(answers[4]["done"], False)
        self.assertEqual(answers[4]["observation"][11 + 1], 1.0)  # p2 moved onto the 1
        self.assertIn("send rollout first", answers[5]["error"])


if __name__ == "__main__":
    unittest.main()
