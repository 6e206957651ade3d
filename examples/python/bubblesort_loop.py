#!/usr/bin/env python3
"""The whole hilt loop from Python, with the standard library only.

A Gymnasium-style BubbleSort environment and its hierarchical teacher (both ported from
src/envs/bubblesort.rs) make demonstrations; the script uploads them to a dataset, trains HVIL
on them, waits for the job, then rolls the policy out episode by episode over the session API
(`POST /v1/sessions/{id}/step`) and compares every episode with the teacher's.

    HILT_SERVER=http://127.0.0.1:8080 HILT_TOKEN=... python3 examples/python/bubblesort_loop.py

Exits non-zero when a request is refused or the job does not succeed.
"""

import argparse
import json
import os
import random
import sys
import time
import urllib.error
import urllib.request

ACTIONS = ["ptr1left", "ptr1right", "ptr2left", "ptr2right", "swap"]
OBSERVATION_DIM = 22
MIN_LEN, MAX_LEN = 2, 9

# The HVIL authors' 6-procedure skeleton (what the server's "bubblesort" preset holds).
CALLS = {
    "bubblesort": ["bubble", "resetptr"],
    "bubble": ["ptr2right", "bstep"],
    "resetptr": ["lshift"],
    "bstep": ["swap", "rshift"],
    "lshift": ["ptr1left", "ptr2left"],
    "rshift": ["ptr1right", "ptr2right"],
}


class BubbleSortEnv:
    """An array of n ~ U{2..9} digits and two pointers clamped to the array.

    The observation is onehot(a[p1]) + end(p1) + onehot(a[p2]) + end(p2) (22 floats); the
    task handed to the policy is [n]. Actions are indices into ACTIONS, or None: the agent
    says it is done. Reward 1 on stopping with the array sorted, 0 otherwise.
    """

    def __init__(self, max_steps=None):
        self.max_steps = max_steps
        self.values, self.p1, self.p2, self.steps = [], 0, 0, 0

    def reset(self, *, seed=None, options=None):
        """A random instance drawn from `seed`, or `options={"values": [...]}`."""
        values = (options or {}).get("values")
        if values is None:
            rng = random.Random(seed)
            n = rng.randint(MIN_LEN, MAX_LEN)
            values = [rng.randint(0, 9) for _ in range(n)]
        self.values, self.p1, self.p2, self.steps = list(values), 0, 0, 0
        return self.observation(), {"task": self.task()}

    def task(self):
        return [float(len(self.values))]

    def _at_end(self, p):
        return p == 0 or p + 1 == len(self.values)

    def both_at_ends(self):
        return self._at_end(self.p1) and self._at_end(self.p2)

    def observation(self):
        o = [0.0] * OBSERVATION_DIM
        o[self.values[self.p1]] = 1.0
        o[10] = 1.0 if self._at_end(self.p1) else 0.0
        o[11 + self.values[self.p2]] = 1.0
        o[21] = 1.0 if self._at_end(self.p2) else 0.0
        return o

    def step(self, action):
        """Returns (observation, reward, terminated, truncated, info)."""
        if action is None:
            sorted_ = self.is_sorted()
            return self.observation(), float(sorted_), True, False, {"sorted": sorted_}
        last = len(self.values) - 1
        if action == 0:
            self.p1 = max(self.p1 - 1, 0)
        elif action == 1:
            self.p1 = min(self.p1 + 1, last)
        elif action == 2:
            self.p2 = max(self.p2 - 1, 0)
        elif action == 3:
            self.p2 = min(self.p2 + 1, last)
        elif action == 4:
            self.values[self.p1], self.values[self.p2] = self.values[self.p2], self.values[self.p1]
        else:
            raise ValueError(f"BubbleSort has 5 actions, not {action + 1}")
        self.steps += 1
        truncated = self.max_steps is not None and self.steps >= self.max_steps
        return self.observation(), 0.0, False, truncated, {}

    def is_sorted(self):
        return all(a <= b for a, b in zip(self.values, self.values[1:]))


def teacher_decision(env, frame):
    """The teacher's program: the index of the callee `frame` calls next, or None to return."""
    name, tau, last = frame["name"], frame["tau"], frame["last"]
    n = len(env.values)
    if name == "bubblesort":  # bubble, resetptr alternately, 2n - 2 times
        return None if tau >= 2 * n - 2 else tau % 2
    if name == "bubble":  # ptr2right, then bstep until both pointers are at an end
        if tau == 0:
            return 0
        if tau >= 2 and env.both_at_ends():
            return None
        return 1
    if name == "resetptr":  # lshift until both pointers are at an end (at least once)
        return None if tau >= 1 and env.both_at_ends() else 0
    if name == "bstep":  # swap if out of order, then rshift, then return
        if last is None and env.values[env.p1] > env.values[env.p2]:
            return 0
        if last is None or last == 0:
            return 1
        return None
    if name in ("lshift", "rshift"):  # move p1, then p2, then return
        return tau if tau < 2 else None
    raise ValueError(f"no procedure {name!r}")


def demonstrate(values):
    """The teacher's demonstration on `values`: a trace as the API takes it, with the call
    stack decisions of every step as its annotation."""
    env = BubbleSortEnv()
    env.reset(options={"values": values})
    stack = [{"name": "bubblesort", "tau": 0, "last": None}]
    steps, annotation = [], []
    while True:
        observation = env.observation()
        decisions = []
        while True:  # decisions until the step's action (or the root's return)
            frame = stack[-1]
            choice = teacher_decision(env, frame)
            if choice is None:
                decisions.append(None)
                stack.pop()
                if not stack:
                    break
                continue
            callee = CALLS[frame["name"]][choice]
            decisions.append(callee)
            frame["tau"] += 1
            frame["last"] = choice
            if callee in ACTIONS:
                break
            stack.append({"name": callee, "tau": 0, "last": None})
        annotation.append(decisions)
        if not stack:
            steps.append({"observation": observation, "action": None})
            break
        steps.append({"observation": observation, "action": callee})
        env.step(ACTIONS.index(callee))
    assert env.is_sorted()
    return {"task": [float(len(values))], "steps": steps, "annotation": annotation}


class Problem(Exception):
    """A problem+json answer."""

    def __init__(self, status, body):
        self.status, self.body = status, body
        where = f" (at {body['pointer']})" if body.get("pointer") else ""
        super().__init__(f"{status} {body.get('title', '')}: {body.get('detail', '')}{where}")


class Hilt:
    def __init__(self, server, token):
        self.server, self.token = server.rstrip("/"), token

    def call(self, method, path, body=None, content_type="application/json"):
        data = None
        if body is not None:
            data = body if isinstance(body, bytes) else json.dumps(body).encode()
        req = urllib.request.Request(self.server + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {self.token}")
        if data is not None:
            req.add_header("Content-Type", content_type)
        try:
            with urllib.request.urlopen(req, timeout=60) as res:
                raw = res.read()
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                problem = json.loads(raw)
            except ValueError:
                problem = {"detail": raw.decode(errors="replace")}
            raise Problem(e.code, problem) from None
        return json.loads(raw) if raw else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default=os.environ.get("HILT_SERVER", "http://127.0.0.1:8080"))
    ap.add_argument("--token", default=os.environ.get("HILT_TOKEN"))
    ap.add_argument("--demos", type=int, default=80)
    ap.add_argument("--steps", type=int, default=20000, help="training traces to see")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if not args.token:
        sys.exit("set HILT_TOKEN (or pass --token)")
    api = Hilt(args.server, args.token)
    rng = random.Random(args.seed)
    started = time.time()

    # 1. Demonstrations from the teacher, uploaded without its call stacks: HVIL infers them.
    demos = []
    for _ in range(args.demos):
        n = rng.randint(MIN_LEN, MAX_LEN)
        demos.append(demonstrate([rng.randint(0, 9) for _ in range(n)]))
    dataset = api.call("POST", "/v1/datasets", {"name": "python-bubblesort", "preset": "bubblesort"})
    ndjson = "".join(
        json.dumps({"task": d["task"], "steps": d["steps"]}) + "\n" for d in demos
    ).encode()
    up = api.call("POST", f"/v1/datasets/{dataset['id']}/traces", ndjson, "application/x-ndjson")
    print(f"dataset {dataset['id']}: uploaded {up['inserted']} demos ({up['steps']} steps)")

    # 2. Train HVIL with the paper's hierarchy skeleton and wait for it.
    job = api.call(
        "POST",
        "/v1/jobs",
        {
            "dataset_id": dataset["id"],
            "algorithm": "hvil",
            "preset": "bubblesort",
            "config": {"steps": args.steps, "seed": args.seed},
        },
    )
    print(f"job {job['id']} queued: hvil, {args.steps} training traces")
    last_report = 0.0
    while job["status"] in ("queued", "running"):
        time.sleep(0.5)
        job = api.call("GET", f"/v1/jobs/{job['id']}")
        p = job["progress"]
        if job["status"] == "running" and p["kl"] is not None and time.time() - last_report >= 5:
            last_report = time.time()
            print(
                f"  step {p['step']}/{p['total_steps']}: ELBO {-p['kl']:.2f}, "
                f"{p['traces_per_second']:.0f} traces/s, ETA {p['eta_seconds']:.0f} s"
            )
    if job["status"] != "succeeded":
        sys.exit(f"job {job['id']} {job['status']}: {job.get('error')}")
    policy = job["policy_id"]
    print(f"job {job['id']} succeeded: policy {policy}")

    # 3. Roll out over the step API on fresh instances and compare with the teacher.
    exact = sorted_ = steps = teacher_steps = 0
    for episode in range(args.episodes):
        env = BubbleSortEnv()
        obs, info = env.reset(seed=10_000 + args.seed * 1_000 + episode)
        teacher = [s["action"] for s in demonstrate(env.values)["steps"]]
        env.max_steps = 2 * len(teacher) + 10  # a policy that never stops is cut off
        session = api.call("POST", f"/v1/policies/{policy}/sessions", {"task": info["task"]})
        taken = []
        while True:
            answer = api.call("POST", f"/v1/sessions/{session['id']}/step", {"observation": obs})
            taken.append(answer["action"])
            action = None if answer["action"] is None else ACTIONS.index(answer["action"])
            obs, reward, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        api.call("DELETE", f"/v1/sessions/{session['id']}")
        exact += taken == teacher
        sorted_ += reward == 1.0
        steps += len(taken)
        teacher_steps += len(teacher)
    n = args.episodes
    print(
        f"{n} episodes over /v1/sessions/{{id}}/step: exact match {exact}/{n} ({exact / n:.2f}), "
        f"sorted {sorted_}/{n} ({sorted_ / n:.2f}); {steps} steps (teacher {teacher_steps})"
    )
    print(f"done in {time.time() - started:.1f} s")


if __name__ == "__main__":
    try:
        main()
    except Problem as e:
        sys.exit(f"error: {e}")
