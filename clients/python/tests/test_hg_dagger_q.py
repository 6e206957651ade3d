"""hg-DAgger/Q from Python against a real `hilt serve` (see _server.py), the environment on
this side: the corridor (hilt_client.envs.corridor, the task tests/hg_dagger_q.rs drives from
Rust), annotated demonstrations, round 0 on their high-level labels, one round of
:func:`hilt_client.hg_dagger_q` (sessions exploring at ε = 1 that send each option's
pseudo-reward and the episode's end, the teacher's high-level labels on the failed episodes,
a warm hg-dagger-q job), then what the server stored and how the new policy acts; and what
the server or the client refuses."""

from __future__ import annotations

import os
import sqlite3
import sys
import unittest
from collections import defaultdict
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import hilt_client
from hilt_client import Client, Problem
from hilt_client.envs import corridor as cd
from hilt_client.types import StepAnswer

from ._server import data_dir, server

#: Flat observations (no crop), small networks, a target network copied often: the Rust
#: test's model.
MODEL = {
    "q": {"crop": None, "hidden": 32},
    "meta": {"hidden": 32},
    "learning": {"gamma": 0.9, "batch": 32, "target_sync": 25},
}
STARTS = list(range(cd.CELLS - 1))


def config(steps: int) -> Dict[str, Any]:
    return {"steps": steps, "batch_size": 4, "seed": 3, "learning_rate": 0.003, "model": MODEL}


class RecordingClient(Client):
    """A client that keeps, per session, what each step sent (reward, terminated) and what
    the server answered."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.sent: Dict[str, List[Tuple[Optional[float], bool, Dict[str, Any]]]] = defaultdict(
            list
        )

    def step(self, session_id: str, observation: Sequence[float], **env: Any) -> StepAnswer:
        answer = super().step(session_id, observation, **env)
        self.sent[session_id].append(
            (env.get("reward"), bool(env.get("terminated")), dict(answer))
        )
        return answer


def corridor_dataset(c: Client, annotated: bool = True) -> int:
    ds = c.create_dataset(
        "py-corridor", observation_dim=cd.CELLS + 1, actions=cd.ACTIONS, task_dim=0,
        hierarchy=cd.HIERARCHY,
    )["id"]
    c.upload_traces(ds, [cd.demonstrate(s, annotated=annotated) for s in STARTS])
    return ds


def greedy(c: Client, policy_id: int) -> List[bool]:
    """One greedy episode of ``policy_id`` from each start, sending the pseudo-rewards and
    the end; whether the teacher passes each."""
    teaching = cd.CorridorTeaching(starts=STARTS, horizon=3 * cd.CELLS)
    out = []
    for _ in STARTS:
        inst = teaching.instance()
        traj = hilt_client.roll_out(c, policy_id, inst, pseudo_reward=cd.pseudo_reward)
        out.append(inst.teacher.inspect_episode(traj))
        c.delete_session(traj.session_id)
    return out


class CorridorCase(unittest.TestCase):
    """A client of the server, a corridor dataset with its annotated demonstrations, and
    round 0: an hg-dagger-q job of ``round0_steps`` items on their high-level labels alone
    (the meta-controller learns; the options are untrained), made once per class."""

    round0_steps = 40
    c: Client
    ds: int
    p0: int

    @classmethod
    def setUpClass(cls) -> None:
        url, token = server()
        cls.c = RecordingClient(url, token, timeout=120)
        cls.ds = corridor_dataset(cls.c)
        cls.p0 = cls.c.train(cls.ds, "hg-dagger-q", config=config(cls.round0_steps))["policy_id"]

    @classmethod
    def tearDownClass(cls) -> None:
        cls.c.close()


class OneRound(CorridorCase):
    """One full hg-DAgger/Q round from Python, made once for the checks below."""

    round0_steps = 400
    c: RecordingClient
    solved0: List[bool]
    round: hilt_client.RoundResult
    solved1: List[bool]

    @classmethod
    def setUpClass(cls) -> None:
        super().setUpClass()
        c = cls.c
        cls.solved0 = greedy(c, cls.p0)
        (cls.round,) = hilt_client.hg_dagger_q(
            c, cd.CorridorTeaching(seed=11, horizon=60), dataset_id=cls.ds, policy_id=cls.p0,
            episodes=12, epsilon=1.0, pseudo_reward=cd.pseudo_reward, train=config(2400),
        )
        cls.solved1 = greedy(c, cls.round.policy_id)
        r = cls.round
        print(
            f"hg-dagger-q from Python: round 0 solves {sum(cls.solved0)} of {len(STARTS)} starts"
            f" greedily; {r.passed} of {r.rollouts} episodes at epsilon 1 passed, "
            f"{r.cost.high_level_labels} high-level labels on the others; round 1 solves "
            f"{sum(cls.solved1)} of {len(STARTS)}",
            file=sys.stderr,
        )

    def test_round_zero_on_high_level_labels_alone_does_not_solve_every_start(self):
        # Its options are untrained: the meta-controller alone does not walk there and back.
        self.assertLess(sum(self.solved0), len(STARTS), self.solved0)

    def test_the_round_trains_an_hg_dagger_q_job_warm_from_the_policy_it_rolled_out(self):
        r = self.round
        self.assertEqual(
            (r.method, r.round, r.rolled_out, r.rollouts), ("hg-dagger-q", 1, self.p0, 12)
        )
        job = self.c.get_job(r.job_id)
        self.assertEqual(job["algorithm"], "hg-dagger-q")
        self.assertEqual(job["warm_start"], {"policy_id": self.p0})
        self.assertEqual(job["config"]["steps"], 2400)
        self.assertEqual(job["policy_id"], r.policy_id)
        self.assertEqual(self.c.get_policy(r.policy_id)["algorithm"], "hg-dagger-q")

    def test_the_new_policy_walks_there_and_back_from_every_start_greedily(self):
        self.assertEqual(self.solved1, [True] * len(STARTS))
        p1 = self.round.policy_id
        first = self.c.act(p1, cd.CorridorEnv().reset(options={"start": 0})[0])
        self.assertEqual((first["action"], first["stack"]), ("right", ["task", "there"]))
        env = cd.CorridorEnv()
        env.reset(options={"start": cd.CELLS - 2})
        obs, *_ = env.step("right")  # at the right end, turned
        sid = self.c.create_session(p1)["id"]
        (item,) = self.c.batch_step([(sid, obs)])
        self.assertEqual(item["result"]["action"], "left", item)
        self.assertEqual(item["result"]["stack"], ["task", "back"], item)
        obs, *_ = env.step("left")
        (item,) = self.c.batch_step([(sid, obs, 0.0)])  # a reward through the batch step
        self.assertTrue(item["ok"], item)
        self.c.delete_session(sid)

    def test_every_reward_and_end_the_client_sent_is_stored_as_one_experience_row(self):
        directory = data_dir()
        if directory is None:
            self.skipTest("the server's data directory is not known (HILT_DATA_DIR)")
        path = os.path.join(directory, "hilt.sqlite")
        self.assertTrue(os.path.exists(path), f"{path}: the server's SQLite database")
        # What the client sent: step k's reward is for action k - 1, taken under the option
        # its answer's stack named; `terminated` marks the episode's last transition.
        expected: Dict[str, List[Tuple[int, int, int, float, int]]] = {}
        for sid, steps in self.c.sent.items():
            rows = []
            for k in range(1, len(steps)):
                reward, terminated, _ = steps[k]
                if reward is None:
                    continue
                before = steps[k - 1][2]
                rows.append((
                    k - 1, cd.OPTIONS.index(before["stack"][1]),
                    cd.ACTIONS.index(before["action"]), reward, int(terminated),
                ))
            expected[sid] = rows
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            stored: Dict[str, List[Tuple[int, int, int, float, int]]] = {s: [] for s in expected}
            marks = ",".join("?" * len(expected))
            for sid, *row in db.execute(
                "SELECT session_id, step, option_index, action, reward, terminal FROM experience"
                f" WHERE session_id IN ({marks}) ORDER BY session_id, step",
                list(expected),
            ):
                stored[sid].append(tuple(row))  # type: ignore[arg-type]
        finally:
            db.close()
        self.assertEqual(stored, expected)
        transitions = sum(len(rows) for rows in expected.values())
        rewarded = [r for rows in expected.values() for r in rows if r[3] > 0]
        # 4 + 12 + 4 sessions of the corridor, each row one transition the client reported.
        self.assertEqual(len(expected), 2 * len(STARTS) + 12)
        self.assertGreater(len(rewarded), 0, "random play reached a subgoal at least once")
        print(f"experience: {transitions} rows ({len(rewarded)} rewarded)", file=sys.stderr)
        ended = [rows[-1][4] for rows in expected.values() if rows]
        self.assertEqual(ended.count(1), sum(self.solved0) + self.round.passed + sum(self.solved1))

    def test_the_teacher_labels_the_high_level_decisions_of_failed_episodes_only(self):
        r = self.round
        summary = self.c.dataset_feedback(self.ds)
        self.assertEqual(hilt_client.Cost.from_summary(summary["cost"]), r.cost)
        self.assertEqual(r.cost.full_inspections, 12)
        self.assertEqual((r.cost.low_level_labels, r.cost.low_level_inspections), (0, 0))
        self.assertEqual(summary["count"]["full_inspection"], 12)
        # Every episode starts with a root decision, so each failed one got labels.
        self.assertEqual(summary["count"].get("high_level_labels", 0), 12 - r.passed)
        self.assertEqual(r.labelled, 12 - r.passed)
        self.assertEqual([x["round"] for x in summary["rounds"]], [1])


class Refusals(CorridorCase):
    """What the server refuses, naming the field, and what the client refuses before
    sending; nothing refused is recorded."""

    obs = cd.CorridorEnv().reset(options={"start": 0})[0]

    def refused(self, pointer: str, call: Callable[..., Any], *args: Any, **kwargs: Any) -> Problem:
        with self.assertRaises(Problem) as e:
            call(*args, **kwargs)
        p = e.exception
        self.assertEqual((p.status, p.pointer), (422, pointer), repr(p))
        self.assertIn(pointer, str(p))
        return p

    def test_epsilon_outside_zero_to_one_or_on_another_algorithm_is_refused_at_epsilon(self):
        c = self.c
        self.refused("/epsilon", c.create_session, self.p0, epsilon=1.5)
        self.refused("/epsilon", c.create_session, self.p0, epsilon=-0.1)
        flat = c.train(self.ds, "bc-mlp", config={"steps": 8})["policy_id"]
        p = self.refused("/epsilon", c.create_session, flat, epsilon=0.1)
        self.assertIn("bc-mlp", p.detail)

    def test_a_bad_reward_or_end_is_refused_naming_its_field_and_the_session_steps_on(self):
        c, o = self.c, self.obs
        sid = c.create_session(self.p0, epsilon=0.5)["id"]
        p = self.refused("/reward", c.step, sid, o, reward=1.0)
        self.assertIn("first step", p.detail)
        self.refused("/terminated", c.step, sid, o, terminated=True)
        self.assertIn(c.step(sid, o)["action"], cd.ACTIONS)
        self.refused("/reward", c.step, sid, o, reward=2e9)
        self.refused("/reward", c.step, sid, o, terminated=True)
        self.refused("/observation", c.step, sid, [0.0], reward=0.0, terminated=True)
        # JSON has no NaN: the client refuses it before sending anything.
        with self.assertRaises(ValueError) as e:
            c.step(sid, o, reward=float("nan"))
        self.assertIn("reward", str(e.exception))
        # A batch item's own bad field refuses the whole batch, before any session steps.
        self.refused("/steps/1/reward", c.batch_step, [(sid, o, 0.0), ("nosuch", o, 1e12)])
        self.assertEqual(c.get_session(sid)["steps"], 1, "nothing refused was recorded")
        end = c.step(sid, o, reward=0.0, terminated=True)
        self.assertEqual((end["action"], end["done"]), (None, True))
        with self.assertRaises(Problem) as e:
            c.step(sid, o)
        self.assertEqual(e.exception.status, 409, "a finished session takes no more steps")
        traj = hilt_client.Trajectory.from_json(c.trajectory(sid))
        self.assertTrue(traj.terminated)
        self.assertEqual([s.action is None for s in traj.steps], [False, True])

    def test_a_round_with_a_bad_epsilon_raises_the_problem_before_anything_is_stored(self):
        c = self.c
        jobs = len(list(c.iter_jobs(dataset_id=self.ds)))
        with self.assertRaises(Problem) as e:
            hilt_client.hg_dagger_q(
                c, cd.CorridorTeaching(seed=1), dataset_id=self.ds, policy_id=self.p0,
                episodes=2, epsilon=2.0, pseudo_reward=cd.pseudo_reward, train=config(40),
            )
        self.assertEqual((e.exception.status, e.exception.pointer), (422, "/epsilon"))
        self.assertEqual(c.dataset_feedback(self.ds)["labels"], 0)
        self.assertEqual(len(list(c.iter_jobs(dataset_id=self.ds))), jobs)

    def test_demonstrations_without_call_stacks_give_the_job_no_labels_and_are_refused(self):
        plain = corridor_dataset(self.c, annotated=False)
        with self.assertRaises(Problem) as e:
            self.c.create_job(plain, "hg-dagger-q", config=config(10))
        self.assertEqual((e.exception.status, e.exception.pointer), (422, "/dataset_id"))
        self.assertIn("high-level labels", e.exception.detail)


class CorridorPort(unittest.TestCase):
    def test_the_teachers_demonstration_walks_there_and_back_under_its_two_options(self):
        t = cd.demonstrate(1)
        self.assertEqual([s["action"] for s in t["steps"]], ["right"] * 3 + ["left"] * 4 + [None])
        self.assertEqual(t["annotation"][0], ["there", "right"])
        self.assertEqual(t["annotation"][3], [None, "back", "left"])
        self.assertEqual(t["annotation"][-1], [None, None])
        last = t["steps"][-1]["observation"]
        self.assertEqual((cd.position(last), cd.turned(last)), (0, True))

    def test_the_pseudo_reward_pays_the_move_onto_the_options_subgoal_only(self):
        env = cd.CorridorEnv()
        o, _ = env.reset(options={"start": cd.CELLS - 2})
        at_end, reward, terminated, _, _ = env.step("right")
        self.assertEqual((reward, terminated), (0.0, False))
        self.assertEqual(cd.pseudo_reward("there", o, at_end, reward), 1.0)
        self.assertEqual(cd.pseudo_reward("back", o, at_end, reward), 0.0)
        again, *_ = env.step("right")  # the right end again, already turned
        self.assertEqual(cd.pseudo_reward("there", at_end, again, 0.0), 0.0)
