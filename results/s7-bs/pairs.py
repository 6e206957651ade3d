"""Which (a[p1], a[p2]) comparisons a pool of BubbleSort demos shows bstep, and what fraction
of the test traces need only comparisons the pool shows (a ceiling for a policy that cannot
generalise the comparison to unseen digit pairs)."""
import json, sys

def comparisons(trace):
    steps = trace["steps"]
    out = []
    prev = None
    for s in steps:
        a = s["action"]
        o = s["observation"]
        v1 = o[0:10].index(1.0) if 1.0 in o[0:10] else None
        v2 = o[11:21].index(1.0) if 1.0 in o[11:21] else None
        if a == "swap":
            out.append((v1, v2, True))
        elif a == "ptr1right" and prev != "swap":
            out.append((v1, v2, False))
        prev = a
    return out

def load(path):
    return [json.loads(l) for l in open(path) if l.strip()]

test = load(sys.argv[1])
for path in sys.argv[2:]:
    pool = load(path)
    for k in (10, 20, 40):
        seen = set()
        for t in pool[:k]:
            seen.update(comparisons(t))
        ok = sum(all(c in seen for c in comparisons(t)) for t in test)
        pairs = {(a, b) for a, b, _ in seen}
        print(f"{path} demos={k}: {len(pairs)} of 100 pairs seen; test traces needing only seen pairs {ok}/{len(test)}")
