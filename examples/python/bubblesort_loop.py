#!/usr/bin/env python3
"""The whole hilt loop from Python, on the hilt_client package (clients/python).

The package's Gymnasium-style BubbleSort environment and its hierarchical teacher (ported
from src/envs/bubblesort.rs) make demonstrations; the script streams them to a dataset,
trains HVIL on them following the job's live events, rolls the policy out episode by episode
in a Gymnasium loop (`Policy.run_episode`, over `POST /v1/sessions/{id}/step`) and compares
every episode with the teacher's; then runs one client-side hg-DAgger round (the teacher
inspects and labels the policy's own rollouts, the server stores the feedback with its cost
and retrains from the policy) and rolls the new policy out on the same episodes.

    pip install ./clients/python
    HILT_SERVER=http://127.0.0.1:8080 HILT_TOKEN=... python3 examples/python/bubblesort_loop.py

Exits non-zero when a request is refused, the job does not succeed, the trained policy
matches the teacher on fewer than --min-exact of the episodes, or the server's count of the
round's expert cost is not the client's.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from typing import Tuple

try:
    import hilt_client
except ImportError:  # run from a checkout without installing the package
    import os

    sys.path.insert(
        0, os.path.join(os.path.dirname(__file__), "..", "..", "clients", "python", "src")
    )
    import hilt_client

from hilt_client import Client, Cost
from hilt_client.envs import bubblesort as bs


def rollouts(client: Client, policy_id: int, episodes: int, seed: int) -> Tuple[int, int, int, int]:
    """Exact matches, sorted arrays, policy steps and teacher steps over `episodes` fresh
    instances, each rolled out in a Gymnasium loop."""
    exact = sorted_ = steps = teacher_steps = 0
    with client.policy(policy_id) as policy:
        for episode in range(episodes):
            env = bs.BubbleSortEnv()
            env.reset(seed=10_000 + seed * 1_000 + episode)
            teacher = [s["action"] for s in bs.demonstrate(env.values)["steps"]]
            env.max_steps = 2 * len(teacher) + 10  # a policy that never stops is cut off
            result = policy.run_episode(env, seed=10_000 + seed * 1_000 + episode)
            if result.terminated_by_policy:
                _, reward, _, _, _ = env.step(None)  # the agent says it is done
                sorted_ += int(reward == 1.0)
            exact += int(result.actions == teacher)
            steps += len(result.actions)
            teacher_steps += len(teacher)
    return exact, sorted_, steps, teacher_steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default=None, help="default: $HILT_SERVER or http://127.0.0.1:8080")
    ap.add_argument("--token", default=None, help="default: $HILT_TOKEN")
    ap.add_argument("--demos", type=int, default=80)
    ap.add_argument("--steps", type=int, default=20000, help="training traces to see")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--round-episodes", type=int, default=10, help="hg-DAgger rollouts")
    ap.add_argument("--round-steps", type=int, default=2000, help="the round's retrain")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--min-exact", type=float, default=0.8)
    args = ap.parse_args()
    client = Client(args.server, args.token)
    if not client.token:
        sys.exit("set HILT_TOKEN (or pass --token)")
    rng = random.Random(args.seed)
    started = time.time()

    # 1. Demonstrations from the teacher, streamed without its call stacks: HVIL infers them.
    def demos():
        for _ in range(args.demos):
            trace = bs.demonstrate(bs.random_values(rng))
            yield {"task": trace["task"], "steps": trace["steps"]}

    dataset = client.create_dataset("python-bubblesort", preset="bubblesort")
    up = client.upload_traces(dataset["id"], demos())
    print(f"dataset {dataset['id']}: uploaded {up['inserted']} demos ({up['steps']} steps)")

    # 2. Train HVIL with the paper's hierarchy skeleton, following the job's live events.
    job = client.create_job(
        dataset["id"], "hvil", preset="bubblesort", config={"steps": args.steps, "seed": args.seed}
    )
    print(f"job {job['id']} queued: hvil, {args.steps} training traces")
    last = [0.0]

    def show(event: hilt_client.types.Event) -> None:
        p = event["data"]
        if event["event"] == "progress" and p.get("kl") is not None and time.time() - last[0] >= 5:
            last[0] = time.time()
            print(
                f"  step {p['step']}/{p['total_steps']}: ELBO {-p['kl']:.2f}, "
                f"{p['traces_per_second']:.0f} traces/s, ETA {p['eta_seconds']:.0f} s"
            )

    job = client.wait_job(job["id"], on_event=show)
    policy = job["policy_id"]
    print(f"job {job['id']} succeeded: policy {policy}")

    # 3. Roll out in a Gymnasium loop on fresh instances and compare with the teacher.
    n = args.episodes
    exact, sorted_, steps, teacher_steps = rollouts(client, policy, n, args.seed)
    print(
        f"{n} episodes over /v1/sessions/{{id}}/step: exact match {exact}/{n} ({exact / n:.2f}), "
        f"sorted {sorted_}/{n} ({sorted_ / n:.2f}); {steps} steps (teacher {teacher_steps})"
    )

    # 4. One hg-DAgger round with the teacher on this side: it inspects each rollout, labels
    #    where the policy went wrong; the server stores the feedback and retrains from `policy`.
    (round_,) = hilt_client.hg_dagger(
        client,
        bs.BubbleSortTeaching(seed=args.seed + 100),
        dataset_id=dataset["id"],
        policy_id=policy,
        episodes=args.round_episodes,
        preset="bubblesort",
        train={"steps": args.round_steps, "seed": args.seed},
    )
    server = client.dataset_feedback(dataset["id"])
    c = round_.cost
    print(
        f"hg-DAgger round 1: {round_.rollouts} rollouts, {round_.passed} passed the full "
        f"inspection; cost {c.labels} labels ({c.high_level_labels} high-level, "
        f"{c.low_level_labels} low-level), {c.inspections} inspections; server: "
        f"{server['labels']} labels, {server['inspections']} inspections"
    )
    print(f"job {round_.job_id} succeeded: policy {round_.policy_id} (warm start from {policy})")
    exact2, sorted2, _, _ = rollouts(client, round_.policy_id, n, args.seed)
    print(f"policy {round_.policy_id} on the same {n} episodes: exact match {exact2}/{n}, sorted {sorted2}/{n}")
    print(f"done in {time.time() - started:.1f} s")

    if Cost.from_summary(server["cost"]) != c:
        sys.exit(f"the server counted {server['cost']}, the client {c}")
    if exact / n < args.min_exact:
        sys.exit(f"exact match {exact / n:.2f} is below --min-exact {args.min_exact}")


if __name__ == "__main__":
    try:
        main()
    except hilt_client.HiltError as e:
        sys.exit(f"error: {e}")
