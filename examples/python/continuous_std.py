"""State-independent against state-dependent standard deviations of continuous actions.

The reach task of ``tests/continuous.rs`` (observation ``[x, g]``; the root calls ``go``, which
moves with velocity ``tanh(3(g - x) + noise)`` until ``|g - x| < 0.1``, then ``stop``), once
noiseless and once with noise whose spread grows with the distance to the goal (sd
``0.5·|g - x|``, heteroscedastic: what a state-dependent sd can model and a global one cannot).
Trains each algorithm with ``config.model.value_std`` ``global`` and ``state`` over seeds, and
prints held-out value MSE, exact match, and the final training loss per trace (the negative
log-likelihood for bc-mlp; HVIL's KL, which holds the values' negative log-likelihood).

    HILT_SERVER=... HILT_TOKEN=... PYTHONPATH=clients/python/src \\
        python3 examples/python/continuous_std.py --seeds 3 --steps 3000
"""

import argparse
import math
import random
import statistics

from hilt_client import Client

SCHEMA = dict(
    observation_dim=2,
    task_dim=0,
    actions=[{"name": "move", "continuous": {"dim": 1, "low": [-1.0], "high": [1.0]}}, "stop"],
)
HIERARCHY = {
    "root": "reach",
    "procedures": [
        {"name": "reach", "calls": ["go", "stop"], "clocked": True},
        {"name": "go", "calls": ["move"]},
    ],
}


def demo(rng: random.Random, noisy: bool) -> dict:
    g = rng.uniform(-1, 1)
    while True:
        x = rng.uniform(-1, 1)
        if abs(x - g) >= 0.3:
            break
    steps = []
    while abs(g - x) >= 0.1 and len(steps) < 40:
        d = g - x
        u = 3 * d + (rng.gauss(0, 0.5 * abs(d)) if noisy else 0.0)
        v = math.tanh(u)
        steps.append({"observation": [x, g], "action": "move", "value": [v]})
        x += v / 2
    steps.append({"observation": [x, g], "action": "stop"})
    steps.append({"observation": [x, g], "action": None})
    return {"steps": steps}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--demos", type=int, default=60)
    args = ap.parse_args()
    client = Client()
    rows = []
    for noisy in (False, True):
        for seed in range(args.seeds):
            rng = random.Random(1000 * seed + noisy)
            train = client.create_dataset(f"reach-{noisy}-{seed}", **SCHEMA)["id"]
            test = client.create_dataset(f"reach-test-{noisy}-{seed}", **SCHEMA)["id"]
            client.upload_traces(train, [demo(rng, noisy) for _ in range(args.demos)])
            client.upload_traces(test, [demo(rng, noisy) for _ in range(100)])
            for algorithm in ("bc-mlp", "hvil"):
                for std in ("global", "state"):
                    config = {"steps": args.steps, "seed": seed, "batch_size": 8,
                              "model": {"value_std": std}}
                    job = client.train(
                        train, algorithm, config=config,
                        hierarchy=HIERARCHY if algorithm == "hvil" else None,
                    )
                    policy = client.get_policy(job["policy_id"])
                    e = client.evaluate(job["policy_id"], dataset_id=test)
                    loss = policy["metrics"]["final_loss"]
                    rows.append((noisy, algorithm, std, e["value_mse"], e["exact_match"], loss))
                    print(f"noisy={noisy} seed={seed} {algorithm} {std}: value_mse "
                          f"{e['value_mse']:.5f} exact {e['exact_match']:.2f} loss {loss:.3f}",
                          flush=True)
    print("\n| demos | algorithm | value_std | value MSE (mean) | exact match (mean) | final loss (mean) |")
    print("|---|---|---|---:|---:|---:|")
    for noisy in (False, True):
        for algorithm in ("bc-mlp", "hvil"):
            for std in ("global", "state"):
                sel = [r for r in rows if r[:3] == (noisy, algorithm, std)]
                print(f"| {'noisy' if noisy else 'noiseless'} | {algorithm} | {std} | "
                      f"{statistics.mean(r[3] for r in sel):.5f} | "
                      f"{statistics.mean(r[4] for r in sel):.3f} | "
                      f"{statistics.mean(r[5] for r in sel):.3f} |")


if __name__ == "__main__":
    main()
