"""The PointMaze waypoint teacher in Gymnasium-Robotics' real MuJoCo PointMaze, without a
server: it reaches fresh goals, its options follow a shortest cell path, and its annotation
has hilt's shape. Skips without the pointmaze extra unless ``HILT_REQUIRE_MINARI=1``."""

from __future__ import annotations

import os
import unittest

try:
    import gymnasium_robotics  # noqa: F401
    import numpy as np

    from hilt_client.envs import pointmaze as pm

    HAVE = True
except ImportError:  # pragma: no cover - CI installs them
    HAVE = False


def setUpModule() -> None:
    if not HAVE:
        if os.environ.get("HILT_REQUIRE_MINARI") == "1":
            raise RuntimeError("HILT_REQUIRE_MINARI=1 but gymnasium-robotics is not installed")
        raise unittest.SkipTest(
            "needs the pointmaze extra: pip install './clients/python[pointmaze]'"
        )


class Teacher(unittest.TestCase):
    def test_cell_distances_are_breadth_first_over_open_cells(self):
        from gymnasium_robotics.envs.maze.maps import U_MAZE

        d = pm.distances(U_MAZE, (1, 1))
        # The U: (1,1) (1,2) (1,3) down (2,3) to (3,3) (3,2) (3,1).
        self.assertEqual(
            d, {(1, 1): 0, (1, 2): 1, (1, 3): 2, (2, 3): 3, (3, 3): 4, (3, 2): 5, (3, 1): 6}
        )

    def test_the_teacher_reaches_every_fresh_goal_of_the_medium_maze_one_cell_call_at_a_time(self):
        env = pm.make_env("medium")
        teacher = pm.WaypointTeacher(env)
        for i, pair in enumerate(pm.start_goal_pairs(env, 20, seed=5)):
            obs, _ = env.reset(seed=i, options=pm.reset_options(pair))
            teacher.reset(obs)
            options, called, cells = [], [], []
            while True:
                d = teacher.act(obs)
                self.assertTrue(np.all(np.abs(d.action) <= 1.0))
                options.append(d.option)
                called.append(d.called)
                if d.called:
                    cells.append(teacher.cell(obs["observation"][:2]))
                obs, _, term, trunc, info = env.step(d.action)
                if term or trunc:
                    break
            self.assertTrue(term and info["success"], (pair, len(options)))
            # Each call is made in a new cell, one per cell of the path at least (the goal's
            # own may be skipped: success is within 0.45 of the goal, maybe across a border).
            dist = pm.distances(env.unwrapped.maze.maze_map, pair[1])
            self.assertGreaterEqual(sum(called), dist[pair[0]])
            self.assertTrue(all(a != b for a, b in zip(cells, cells[1:])))
            reach = pm.OPTIONS.index("reach")
            self.assertEqual(
                [c == pair[1] for c in cells], [o == reach for o, c in zip(options, called) if c]
            )
            ann = pm.annotation(options, called)
            self.assertEqual(len(ann), len(options) + 1)
            self.assertEqual(ann[0], [pm.OPTIONS[options[0]], "move"])
            self.assertEqual(ann[-1], [None, None])
            self.assertEqual(
                sum(1 for a in ann if a[:1] == [None] and len(a) == 3), sum(called) - 1
            )
        env.close()


if __name__ == "__main__":
    unittest.main()
