"""The BubbleSort port and the feedback strategies, without a server: the ports of the Rust
tests of src/envs/bubblesort.rs, on trajectories built the way the server records them."""

from __future__ import annotations

import random
import unittest
from typing import Any, Dict, List, Optional

from hilt_client.envs import bubblesort as bs
from hilt_client.interactive import (
    Trajectory,
    dagger_feedback,
    demonstration_cost,
    hg_dagger_feedback,
)


def rollout_of(values: List[int], never_swap: bool) -> Trajectory:
    """A learner's trajectory (as GET /v1/sessions/{id}/trajectory shows it) with the teacher,
    or a teacher whose bstep never swaps, as the learner."""
    return Trajectory.from_json(rollout_json(values, never_swap))


def rollout_json(values: List[int], never_swap: bool) -> Dict[str, Any]:
    """:func:`rollout_of` as the server answers it (JSON)."""
    env = bs.BubbleSortEnv()
    env.reset(options={"values": values})
    stack: List[Dict[str, Any]] = [{"name": bs.ROOT, "tau": 0, "last": None}]
    steps: List[Dict[str, Any]] = []
    while True:
        obs = env.observation()
        decisions = []
        action: Optional[str] = None
        while stack:
            f = stack[-1]
            c = bs.teacher_callee(env, f["name"], f["tau"], f["last"])
            if never_swap and f["name"] == "bstep" and c == "swap":
                c = "rshift"
            decisions.append(
                {"depth": len(stack) - 1, "procedure": f["name"], "arg": [], "tau": f["tau"],
                 "last": f["last"], "choice": c}
            )
            if c is None:
                stack.pop()
                continue
            f["tau"] += 1
            f["last"] = c
            if c in bs.PROCEDURES:
                stack.append({"name": c, "tau": 0, "last": None})
                continue
            action = c
            break
        steps.append({"observation": obs, "action": action, "stack": [], "decisions": decisions})
        if action is None:
            break
        env.act(bs.ACTIONS.index(action))
    # high_level and segments, as learn::rollout computes them.
    high, segments, open_ = [], [], False
    for t, s in enumerate(steps):
        for i, d in enumerate(s["decisions"]):
            ref = {"step": t, "decision": i}
            if d["depth"] == 0:
                high.append(ref)
                if open_:
                    segments[-1]["returned_at"] = t
                open_ = False
                if d["choice"] is not None:
                    segments.append({"index": len(segments), "subgoal": d["choice"], "root": ref,
                                     "decisions": [], "returned_at": None})
                    open_ = True
            elif open_:
                segments[-1]["decisions"].append(ref)
    return {
        "session_id": "s", "policy_id": 1, "task": [float(len(values))], "done": True,
        "terminated": True, "truncated": False, "steps": steps, "high_level": high,
        "segments": segments,
    }


class BubbleSortPort(unittest.TestCase):
    def test_teacher_traces_have_the_papers_length_end_sorted_and_give_back_their_array(self):
        rng = random.Random(7)
        for _ in range(300):
            values = bs.random_values(rng)
            trace = bs.demonstrate(values)
            self.assertEqual(len(trace["steps"]), bs.trace_len(values), values)
            self.assertEqual(bs.values_from_trace(trace), values)
            self.assertIsNone(trace["steps"][-1]["action"])
        self.assertEqual(bs.trace_len([0] * 9), 265)
        self.assertEqual(len(bs.demonstrate([9, 8, 7, 6, 5, 4, 3, 2, 1])["steps"]), 301)

    def test_observations_show_values_and_end_flags(self):
        env = bs.BubbleSortEnv()
        o, info = env.reset(options={"values": [3, 1, 2]})
        self.assertEqual(info["task"], [3.0])
        self.assertEqual((o[3], o[10], o[14], o[21]), (1.0, 1.0, 1.0, 1.0))
        o, *_ = env.step(3)
        self.assertEqual((o[11 + 1], o[21]), (1.0, 0.0))
        _, reward, terminated, _, _ = env.step(None)
        self.assertEqual((reward, terminated), (0.0, True))

    def test_the_teachers_own_rollout_passes_every_inspection_and_every_label_agrees(self):
        values = [4, 2, 7, 1]
        t = rollout_of(values, never_swap=False)
        teacher = bs.BubbleSortTeacher(values)
        fb = hg_dagger_feedback(teacher, t)
        self.assertEqual([(f.kind, f.passed) for f in fb], [("full_inspection", True)])
        self.assertEqual(len(t.segments), 2 * len(values) - 2)
        self.assertTrue(all(teacher.inspect_segment(t, s) for s in t.segments))
        (full,) = dagger_feedback(teacher, t)
        self.assertEqual(full.cost, sum(len(s.decisions) for s in t.steps))
        self.assertTrue(all(t.decision(at).choice == c for at, c in full.labels))

    def test_a_bstep_that_never_swaps_fails_its_first_pass_and_gets_low_level_labels_there(self):
        values = [3, 1, 2]
        t = rollout_of(values, never_swap=True)
        fb = hg_dagger_feedback(bs.BubbleSortTeacher(values), t)
        self.assertEqual((fb[0].kind, fb[0].passed), ("full_inspection", False))
        # The root only counts passes: every high-level label agrees with the learner...
        self.assertEqual(fb[1].kind, "high_level_labels")
        self.assertEqual(len(fb[1].labels), 2 * len(values) - 1)
        self.assertTrue(all(t.decision(at).choice == c for at, c in fb[1].labels))
        # ...and the first bubble pass, which should have swapped 3 and 1, fails inspection.
        self.assertEqual((fb[2].kind, fb[2].segment, fb[2].passed), ("low_level_inspection", 0, False))
        self.assertEqual((fb[3].kind, fb[3].segment), ("low_level_labels", 0))
        corrections = [c for at, c in fb[3].labels if t.decision(at).choice != c]
        self.assertEqual(corrections, ["swap"])
        self.assertEqual(len(fb), 4, "labelling stops at the first failed segment")
        self.assertEqual(sum(f.cost for f in fb), 1 + 5 + 1 + len(fb[3].labels))
        self.assertEqual(fb[2].request(), {"kind": "low_level_inspection", "passed": False, "segment": 0})

    def test_a_demonstrations_root_decisions_cost_high_level_labels_and_the_rest_low_level(self):
        values = [2, 1]
        trace = bs.demonstrate(values)
        c = demonstration_cost(trace, bs.PROCEDURES)
        # The root: bubble, resetptr, return (2n - 2 = 2 calls, then its return).
        self.assertEqual(c.high_level_labels, 3)
        self.assertEqual(c.labels, sum(len(d) for d in trace["annotation"]))


if __name__ == "__main__":
    unittest.main()
