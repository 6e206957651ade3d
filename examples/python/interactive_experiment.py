#!/usr/bin/env python3
"""`hilt experiment interactive`, with the teacher on the client: the same experiment run over
the API by the hilt_client package's drivers (dagger, hg_dagger, h_bc) and the Python port of
the BubbleSort teacher, for comparison with the in-process figures.

Per seed s: 10 annotated teacher demos, an initial h-BC policy (HVIL, --initial-steps training
traces, seed s), then per method --rounds rounds of --episodes rollouts (or demos, h-BC), the
teacher's feedback posted to the server, and a warm retrain (--round-steps, seed s*1000+round).
After each round: exact match and per-step accuracy on the 100 held-out teacher traces
(`POST /v1/policies/{id}/evaluate`), and the fraction of their instances the policy's own
rollout sorts (sessions stepped together through `POST /v1/sessions/batch`).

`--instances hilt-gen` (the default) takes the teacher's instances from `hilt gen bubblesort`
(seed 20000+s, and the held-out set from seed 1000003): they are the in-process experiment's
own, so the two runs differ only in where the teacher runs. `--instances python` draws them
from Python's generator instead.

    HILT_SERVER=... HILT_TOKEN=... python3 examples/python/interactive_experiment.py \
        --seeds 3 --rounds 6 --episodes 5 --initial-steps 6000 --round-steps 2000
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Dict, List, Sequence

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "clients", "python", "src"))

import hilt_client  # noqa: E402
from hilt_client import Client, Cost  # noqa: E402
from hilt_client.envs import bubblesort as bs  # noqa: E402

TEST_SEED = 1_000_003


def teaching_seed(seed: int) -> int:
    return 20_000 + seed


def gen_values(binary: str, count: int, seed: int) -> List[List[int]]:
    out = subprocess.run(
        [binary, "gen", "bubblesort", "--traces", str(count), "--seed", str(seed)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return [bs.values_from_trace(json.loads(line)) for line in out.splitlines() if line.strip()]


def python_values(count: int, seed: int) -> List[List[int]]:
    rng = random.Random(seed)
    return [bs.random_values(rng) for _ in range(count)]


def success(client: Client, policy_id: int, instances: Sequence[Sequence[int]]) -> float:
    """The fraction of instances the policy's own rollout sorts (terminating by itself within
    the teacher's length), all stepped together through the batch route."""
    envs, sids, horizons = [], [], []
    for v in instances:
        env = bs.BubbleSortEnv()
        env.reset(options={"values": list(v)})
        envs.append(env)
        sids.append(client.create_session(policy_id, env.task())["id"])
        horizons.append(bs.trace_len(v))
    live = list(range(len(envs)))
    steps = [0] * len(envs)
    solved = 0
    while live:
        answers = client.batch_step([(sids[i], envs[i].observation()) for i in live])
        still = []
        for i, a in zip(live, answers):
            steps[i] += 1
            if not a["ok"]:
                continue
            action = a["result"]["action"]
            if action is None:
                solved += int(envs[i].is_sorted())
                continue
            envs[i].act(bs.ACTIONS.index(action))
            if steps[i] < horizons[i]:
                still.append(i)
        live = still
    for s in sids:
        client.delete_session(s)
    return solved / max(1, len(instances))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default=os.environ.get("HILT_SERVER", "http://127.0.0.1:8080"))
    ap.add_argument("--token", default=os.environ.get("HILT_TOKEN"))
    ap.add_argument("--hilt", default=os.environ.get("HILT_BIN", "target/release/hilt"))
    ap.add_argument("--instances", choices=["hilt-gen", "python"], default="hilt-gen")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--initial-demos", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--initial-steps", type=int, default=4000)
    ap.add_argument("--round-steps", type=int, default=1500)
    ap.add_argument("--methods", default="h-bc,dagger,hg-dagger")
    ap.add_argument("--test", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=2, help="seeds and methods run at once")
    ap.add_argument("--out", default="interactive-client.csv")
    args = ap.parse_args()
    if not args.token:
        sys.exit("set HILT_TOKEN (or pass --token)")
    methods = args.methods.split(",")
    client = Client(args.server, args.token, timeout=600)
    started = time.time()
    lock = threading.Lock()
    rows: List[Dict[str, Any]] = []

    def values(count: int, seed: int) -> List[List[int]]:
        if args.instances == "hilt-gen":
            return gen_values(args.hilt, count, seed)
        return python_values(count, seed)

    # The held-out test traces: the teacher's demonstrations on the test instances.
    test_values = values(args.test, TEST_SEED)
    test_ds = client.create_dataset("interactive-test", preset="bubblesort")["id"]
    client.upload_traces(test_ds, (bs.demonstrate(v) for v in test_values))

    def evaluate(policy_id: int) -> Dict[str, float]:
        e = client.evaluate(policy_id, dataset_id=test_ds)
        return {
            "exact_match": e["exact_match"],
            "per_step_accuracy": e["per_step_accuracy"],
            "success": success(client, policy_id, test_values),
        }

    stream_len = args.initial_demos + args.rounds * args.episodes

    def initial(seed: int) -> Dict[str, Any]:
        stream = values(stream_len, teaching_seed(seed))
        demos = [bs.demonstrate(v) for v in stream[: args.initial_demos]]
        ds = client.create_dataset(f"interactive-s{seed}-initial", preset="bubblesort")["id"]
        client.upload_traces(ds, demos)
        job = client.train(
            ds, "hvil", preset="bubblesort", config={"steps": args.initial_steps, "seed": seed}
        )
        cost = Cost()
        for d in demos:
            cost += hilt_client.interactive.demonstration_cost(d, bs.PROCEDURES)
        ev = evaluate(job["policy_id"])
        print(f"seed {seed}: initial h-BC: exact match {ev['exact_match']:.2f}", file=sys.stderr)
        return {"stream": stream, "demos": demos, "policy": job["policy_id"], "cost": cost, "eval": ev}

    with ThreadPoolExecutor(args.jobs) as pool:
        starts = list(pool.map(initial, range(args.seeds)))

    def run(task: Any) -> None:
        seed, method = task
        s = starts[seed]
        t0 = time.time()
        ds = client.create_dataset(f"interactive-s{seed}-{method}", preset="bubblesort")["id"]
        client.upload_traces(ds, s["demos"])
        teaching = bs.BubbleSortTeaching.from_values(s["stream"][args.initial_demos :])
        cost = Cost()
        cost += s["cost"]
        policy = s["policy"]
        demos = len(s["demos"])
        labelled = 0

        def row(round_: int, ev: Dict[str, float], passed: int) -> None:
            with lock:
                rows.append(
                    {
                        "method": method, "seed": seed, "round": round_,
                        "labels": cost.labels,
                        "high_level_labels": cost.high_level_labels,
                        "low_level_labels": cost.low_level_labels,
                        "full_labels": cost.full_labels,
                        "full_inspections": cost.full_inspections,
                        "low_level_inspections": cost.low_level_inspections,
                        "demos": demos, "labelled_rollouts": labelled, "rollouts_passed": passed,
                        "exact_match": round(ev["exact_match"], 4),
                        "per_step_accuracy": round(ev["per_step_accuracy"], 4),
                        "success": round(ev["success"], 4),
                        "seconds": round(time.time() - t0, 1),
                    }
                )
                save()

        row(0, s["eval"], 0)
        common = dict(
            dataset_id=ds, rounds=1, episodes=args.episodes, preset="bubblesort",
            train={"steps": args.round_steps}, seed_for_round=lambda r: seed * 1000 + r,
        )
        feedback = Cost()  # what the rounds' feedback cost, as the server stores it
        for r in range(1, args.rounds + 1):
            if method == "h-bc":
                (res,) = hilt_client.h_bc(
                    client, teaching, policy_id=policy, procedures=bs.PROCEDURES,
                    first_round=r, **common,
                )
                demos += res.demos
            else:
                driver = hilt_client.dagger if method == "dagger" else hilt_client.hg_dagger
                (res,) = driver(client, teaching, policy_id=policy, first_round=r, **common)
                labelled += res.labelled
                feedback += res.cost
                # The server's own count of this dataset's feedback is the client's.
                server = Cost.from_summary(client.dataset_feedback(ds)["cost"])
                assert server == feedback, (server, feedback)
            cost += res.cost
            policy = res.policy_id
            ev = evaluate(policy)
            print(
                f"{method} seed {seed} round {r}: {cost.labels} labels, {cost.inspections} "
                f"inspections -> exact match {ev['exact_match']:.2f}",
                file=sys.stderr,
            )
            row(r, ev, res.passed)

    def save() -> None:
        ordered = sorted(rows, key=lambda x: (x["method"], x["seed"], x["round"]))
        with open(args.out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(ordered[0]))
            w.writeheader()
            w.writerows(ordered)

    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(run, [(s, m) for s in range(args.seeds) for m in methods]))

    print("| method | round | labels (mean) | inspections (mean) | exact match (mean [min, max]) | sorted (mean) |")
    print("|---|---:|---:|---:|---|---:|")
    for m in methods:
        for r in range(args.rounds + 1):
            rs = [x for x in rows if x["method"] == m and x["round"] == r]
            if not rs:
                continue
            n = len(rs)
            em = [x["exact_match"] for x in rs]
            print(
                f"| {m} | {r} | {sum(x['labels'] for x in rs) / n:.0f} | "
                f"{sum(x['full_inspections'] + x['low_level_inspections'] for x in rs) / n:.0f} | "
                f"{sum(em) / n:.3f} [{min(em):.2f}, {max(em):.2f}] | "
                f"{sum(x['success'] for x in rs) / n:.3f} |"
            )
    print(f"wrote {args.out} in {time.time() - started:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    try:
        main()
    except hilt_client.Problem as e:
        sys.exit(f"error: {e}")
