"""A complete client-side hg-DAgger round (the README's Python section runs exactly this).

    pip install ./clients/python
    HILT_SERVER=http://127.0.0.1:8080 HILT_TOKEN=$(cat hilt-data/admin-token) \
        python3 examples/python/hg_dagger_round.py
"""

import random

from hilt_client import Client, Cost, hg_dagger
from hilt_client.envs import bubblesort as bs

client = Client()  # $HILT_SERVER (default http://127.0.0.1:8080) and $HILT_TOKEN
rng = random.Random(0)

# h-BC on 10 annotated demonstrations of the teacher (ported from src/envs/bubblesort.rs).
ds = client.create_dataset("hg-dagger-round", preset="bubblesort")["id"]
client.upload_traces(ds, (bs.demonstrate(bs.random_values(rng)) for _ in range(10)))
job = client.train(ds, "hvil", preset="bubblesort", config={"steps": 6000, "seed": 0})
policy = job["policy_id"]

# The held-out check: 100 fresh teacher demonstrations, in a dataset of their own.
test = client.create_dataset("hg-dagger-test", preset="bubblesort")["id"]
client.upload_traces(test, (bs.demonstrate(bs.random_values(rng)) for _ in range(100)))
before = client.evaluate(policy, dataset_id=test)["exact_match"]

# One round: 10 rollouts over sessions; the teacher (any object with label, label_segment,
# inspect_segment and inspect_episode) judges each recorded trajectory on this side; the
# server stores the feedback with its cost and retrains from `policy`.
(result,) = hg_dagger(
    client,
    bs.BubbleSortTeaching(seed=1),  # its instances, each with a BubbleSortTeacher
    dataset_id=ds,
    policy_id=policy,
    episodes=10,
    preset="bubblesort",
    train={"steps": 2000, "seed": 1},
)
after = client.evaluate(result.policy_id, dataset_id=test)["exact_match"]
server = Cost.from_summary(client.dataset_feedback(ds)["cost"])
assert server == result.cost  # the server counts the expert cost as the client does
print(
    f"policy {policy} -> {result.policy_id}: exact match {before:.2f} -> {after:.2f}; "
    f"{result.passed}/{result.rollouts} rollouts passed; cost {result.cost.labels} labels "
    f"({result.cost.high_level_labels} high-level, {result.cost.low_level_labels} low-level), "
    f"{result.cost.inspections} inspections"
)
