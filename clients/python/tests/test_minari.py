"""hilt_client.minari against Minari datasets the tests write themselves: Minari's
DataCollector over real Gymnasium environments (CartPole, discrete; PointMaze, a Dict
observation and a Box action), read back through Minari's API, imported into a real
`hilt serve`, and the stored traces compared with the episodes.

Needs the package's ``minari`` and ``pointmaze`` extras (.ci/python-client.sh installs them,
pinned); without them the tests skip, unless ``HILT_REQUIRE_MINARI=1`` (CI) makes that a
failure."""

from __future__ import annotations

import os
import shutil
import tempfile
import unittest
from typing import Any, Dict, List, Tuple

from hilt_client import Client

from ._server import server

try:
    import gymnasium as gym
    import minari  # noqa: F401 - the tests need it installed
    import numpy as np

    HAVE_MINARI = True
except ImportError:  # pragma: no cover - CI installs them
    HAVE_MINARI = False

REQUIRED = os.environ.get("HILT_REQUIRE_MINARI") == "1"
_clients: Dict[str, Client] = {}
_root = tempfile.mkdtemp(prefix="hilt-minari-")
#: The metadata Minari asks every dataset for (it warns without them).
QUIET = dict(author="hilt tests", author_email="-", description="written by tests/test_minari.py")


def setUpModule() -> None:
    if not HAVE_MINARI:
        if REQUIRED:
            raise RuntimeError("HILT_REQUIRE_MINARI=1 but minari/gymnasium are not installed")
        raise unittest.SkipTest("needs the minari extra: pip install './clients/python[minari]'")
    # Minari writes and finds its local datasets here (read when a collector is made).
    os.environ["MINARI_DATASETS_PATH"] = _root


def tearDownModule() -> None:
    for c in _clients.values():
        c.close()
    shutil.rmtree(_root, ignore_errors=True)


class CountingClient(Client):
    """A client that counts the trace uploads it sends (one per NDJSON batch)."""

    uploads = 0

    def request(self, method: str, path: str, **kw: Any):  # type: ignore[override]
        if method == "POST" and path.endswith("/traces"):
            self.uploads += 1
        return super().request(method, path, **kw)


def client() -> CountingClient:
    if "c" not in _clients:
        url, token = server()
        _clients["c"] = CountingClient(url, token, timeout=120)
    return _clients["c"]  # type: ignore[return-value]


def cartpole_dataset(dataset_id: str, episodes: int) -> Tuple[Any, List[bool]]:
    """A CartPole dataset on disk: even episodes by a balancing controller (it lasts the 40
    steps: truncated), odd ones by a seeded random policy (mostly terminated: the pole fell)."""
    from minari import DataCollector

    env = DataCollector(gym.make("CartPole-v1", max_episode_steps=40))
    rng = np.random.default_rng(0)
    for e in range(episodes):
        obs, _ = env.reset(seed=100 + e)
        while True:
            if e % 2 == 0:
                a = int(obs[2] + 0.5 * obs[3] > 0)
            else:
                a = int(rng.integers(2))
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
    ds = env.create_dataset(dataset_id, ref_min_score=0.0, ref_max_score=40.0, **QUIET)
    env.close()
    ended = [bool(ep.terminations[-1]) for ep in ds.iterate_episodes()]
    return ds, ended


@unittest.skipUnless(HAVE_MINARI, "needs minari")
class DiscreteImport(unittest.TestCase):
    def test_a_cartpole_dataset_imports_episode_for_episode_in_bounded_batches(self):
        from hilt_client.minari import import_minari

        ds, ended = cartpole_dataset("cartpole/mixed-v0", 9)
        self.assertIn(True, ended)
        self.assertIn(False, ended)
        c = client()
        before = c.uploads
        # By id, through minari.load_dataset, as a user of a local dataset would.
        out = import_minari(c, "cartpole/mixed-v0", action_names=["left", "right"], batch_traces=2)
        kept = [i for i, t in enumerate(ended) if t]
        self.assertEqual(out["episode_ids"], kept)
        self.assertEqual(out["skipped"], [i for i, t in enumerate(ended) if not t])
        self.assertEqual(c.uploads - before, (len(kept) + 1) // 2)  # batches of at most 2
        made = out["dataset"]
        self.assertEqual(made["name"], "cartpole/mixed-v0")
        self.assertEqual((made["observation_dim"], made["actions"]), (4, ["left", "right"]))
        self.assertEqual(made["trace_count"], len(kept))
        self.assertEqual(out["observation_layout"], [("", 0, 4)])
        stored = list(c.download_traces(made["id"]))
        episodes = list(ds.iterate_episodes(kept))
        self.assertEqual(out["steps"], sum(len(ep.rewards) + 1 for ep in episodes))
        for trace, ep in zip(stored, episodes):
            steps = trace["steps"]
            self.assertEqual(len(steps), len(ep.rewards) + 1)
            self.assertEqual(
                [s["action"] for s in steps],
                [["left", "right"][int(a)] for a in ep.actions] + [None],
            )
            got = np.array([s["observation"] for s in steps], dtype=np.float32)
            np.testing.assert_array_equal(got, ep.observations.astype(np.float32))

    def test_truncated_episodes_are_kept_on_request_and_end_on_the_last_observation(self):
        from hilt_client.minari import import_minari

        ds, ended = cartpole_dataset("cartpole/terminate-v0", 4)
        # By path: the dataset's directory on disk.
        path = os.path.join(_root, "cartpole", "terminate-v0")
        out = import_minari(client(), path, name="cartpole-all", truncated="terminate")
        self.assertEqual((out["episode_ids"], out["skipped"]), ([0, 1, 2, 3], []))
        self.assertEqual(out["dataset"]["actions"], ["0", "1"])
        first = next(client().download_traces(out["dataset"]["id"]))
        ep = next(ds.iterate_episodes([0]))
        self.assertFalse(ended[0])  # the controller balanced until the time limit
        self.assertEqual(len(first["steps"]), 41)
        self.assertIsNone(first["steps"][-1]["action"])
        np.testing.assert_array_equal(
            np.float32(first["steps"][-1]["observation"]), ep.observations[-1].astype(np.float32)
        )

    def test_a_dataset_that_cannot_be_imported_creates_nothing(self):
        from hilt_client.minari import import_minari

        c = client()
        ds, _ = cartpole_dataset("cartpole/refused-v0", 2)
        count = len(list(c.iter_datasets()))
        with self.assertRaises(ValueError) as e:  # a Box observation has no keys
            import_minari(c, ds, observation_keys=["observation"])
        self.assertIn("not a Dict", str(e.exception))
        with self.assertRaises(ValueError):
            import_minari(c, ds, truncated="keep")
        with self.assertRaises(ValueError):  # three names for Discrete(2)
            import_minari(c, ds, action_names=["a", "b", "c"], truncated="terminate")
        self.assertEqual(len(list(c.iter_datasets())), count)


def pointmaze_dataset(dataset_id: str, episodes: int) -> Any:
    """A PointMaze UMaze dataset on disk, of a seeded random policy with a short time limit
    (every episode truncated)."""
    import gymnasium_robotics
    from minari import DataCollector

    gym.register_envs(gymnasium_robotics)
    env = DataCollector(gym.make("PointMaze_UMaze-v3", max_episode_steps=15))
    env.action_space.seed(3)
    for e in range(episodes):
        env.reset(seed=e)
        while True:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                break
    ds = env.create_dataset(dataset_id, ref_min_score=0.0, ref_max_score=1.0, **QUIET)
    env.close()
    return ds


@unittest.skipUnless(HAVE_MINARI, "needs minari")
class ContinuousConversion(unittest.TestCase):
    def test_dict_observations_flatten_by_the_chosen_keys_and_a_box_action_is_one_continuous_action(
        self,
    ):
        from hilt_client.minari import flatten_space, minari_traces, schema_actions

        ds = pointmaze_dataset("pointmaze/convert-v0", 2)
        # Sorted keys by default; the layout names each key's slice.
        self.assertEqual(
            flatten_space(ds.observation_space),
            [("achieved_goal", 0, 2), ("desired_goal", 2, 4), ("observation", 4, 8)],
        )
        self.assertEqual(
            schema_actions(ds.action_space, action_name="move"),
            [{"name": "move", "continuous": {"dim": 2, "low": [-1.0, -1.0], "high": [1.0, 1.0]}}],
        )
        self.assertEqual(list(minari_traces(ds)), [])  # all truncated: dropped by default
        traces = list(
            minari_traces(
                ds,
                observation_keys=["observation"],
                task_keys=["desired_goal"],
                action_name="move",
                truncated="terminate",
            )
        )
        self.assertEqual([e for e, _ in traces], [0, 1])
        ep = next(ds.iterate_episodes([1]))
        t = traces[1][1]
        self.assertEqual(len(t["steps"]), 16)
        np.testing.assert_array_equal(
            np.float32([s["observation"] for s in t["steps"]]),
            ep.observations["observation"].astype(np.float32),
        )
        np.testing.assert_array_equal(
            np.float32(t["task"]), ep.observations["desired_goal"][0].astype(np.float32)
        )
        np.testing.assert_array_equal(
            np.float32([s["value"] for s in t["steps"][:-1]]), ep.actions.astype(np.float32)
        )
        self.assertEqual({s["action"] for s in t["steps"][:-1]}, {"move"})
        self.assertEqual(
            t["steps"][-1], {"observation": t["steps"][-1]["observation"], "action": None}
        )


@unittest.skipUnless(HAVE_MINARI, "needs minari")
class ContinuousImport(unittest.TestCase):
    def test_a_pointmaze_dataset_imports_with_its_continuous_action_value_for_value(self):
        from hilt_client.minari import import_minari

        ds = pointmaze_dataset("pointmaze/import-v0", 3)
        out = import_minari(
            client(),
            ds,
            name="pointmaze-import",
            observation_keys=["observation"],
            task_keys=["desired_goal"],
            action_name="move",
            truncated="terminate",
        )
        made = out["dataset"]
        self.assertEqual((made["observation_dim"], made["task_dim"]), (4, 2))
        self.assertEqual(
            made["actions"],
            [{"name": "move", "continuous": {"dim": 2, "low": [-1.0, -1.0], "high": [1.0, 1.0]}}],
        )
        stored = list(client().download_traces(made["id"]))
        self.assertEqual(len(stored), 3)
        for trace, ep in zip(stored, ds.iterate_episodes()):
            steps = trace["steps"]
            np.testing.assert_array_equal(
                np.float32([s["value"] for s in steps[:-1]]), ep.actions.astype(np.float32)
            )
            np.testing.assert_array_equal(
                np.float32([s["observation"] for s in steps]),
                ep.observations["observation"].astype(np.float32),
            )
            np.testing.assert_array_equal(
                np.float32(trace["task"]), ep.observations["desired_goal"][0].astype(np.float32)
            )
            self.assertEqual([s["action"] for s in steps], ["move"] * (len(steps) - 1) + [None])


if __name__ == "__main__":
    unittest.main()
