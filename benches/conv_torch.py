#!/usr/bin/env python3
"""The convolutional policy network of `hilt bench train --env maze` in PyTorch, side by side.

Le et al.'s maze network as hilt builds it (src/learn/conv.rs): two 3x3 convolutions of 32 (the
first padded, the second not), a 2x2 max-pool, the same with 64, a dense layer of 256, ReLU after
each, then a dense softmax over the actions; Adam 5e-4, batch 32, random images and labels,
one CPU thread (intra-op; the backward runs on the calling thread). Prints samples per second
and per CPU-second (less moved by the load of a shared machine), in the format of hilt's line. `--profile` prints which kernels run (torch 2.15's CPU wheel:
oneDNN's `mkldnn_convolution` forward and backward, MKL's sgemm for the dense layers; it loads
no OpenBLAS, so the machine's OPENBLAS_* variables do not reach it).

    pip install torch   # the PyPI wheel
    python3 benches/conv_torch.py --image 3,17,17 --actions 4 --batch 32 --samples 6400
    bash benches/conv_vs_torch.sh   # hilt and this, back to back, twice, with the ratio
"""

import argparse
import time

import torch
from torch import nn


def network(c, h, w, actions):
    layers = []
    for out in (32, 64):
        layers += [nn.Conv2d(c, out, 3, padding=1), nn.ReLU()]
        # Unpadded where the input is large enough, as hilt's encoder.
        layers += [nn.Conv2d(out, out, 3, padding=(0 if h >= 3 else 1, 0 if w >= 3 else 1)), nn.ReLU()]
        h, w = (h - 2 if h >= 3 else h), (w - 2 if w >= 3 else w)
        wy, wx = min(2, h), min(2, w)
        layers += [nn.MaxPool2d((wy, wx))]
        h, w, c = h // wy, w // wx, out
    layers += [nn.Flatten(), nn.Linear(h * w * c, 256), nn.ReLU(), nn.Linear(256, actions)]
    return nn.Sequential(*layers)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--image", default="3,17,17", help="C,H,W")
    p.add_argument("--actions", type=int, default=4)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--samples", type=int, default=6400)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--profile", action="store_true", help="print the kernels that ran")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(1)
    c, h, w = (int(v) for v in a.image.split(","))
    net = network(c, h, w, a.actions)
    opt = torch.optim.Adam(net.parameters(), lr=5e-4)
    images = torch.rand(256, c, h, w) * 2 - 1
    labels = torch.randint(0, a.actions, (256,))
    loss_fn = nn.CrossEntropyLoss()

    def step():
        idx = torch.randint(0, 256, (a.batch,))
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(net(images[idx]), labels[idx])
        loss.backward()
        opt.step()
        return loss.item()

    for _ in range(3):
        step()
    if a.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(20):
                step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    steps = -(-a.samples // a.batch)
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(steps):
        last = step()
    secs = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    params = sum(p.numel() for p in net.parameters())
    print(
        f"pytorch {torch.__version__} conv policy network [{c}, {h}, {w}] → {a.actions} "
        f"({params} parameters): {steps * a.batch / secs:.0f} samples/s, "
        f"{steps * a.batch / cpu:.0f} per CPU-second "
        f"(batch {a.batch}, {torch.get_num_threads()} threads, {steps * a.batch} samples; loss {last:.3f})"
    )


if __name__ == "__main__":
    main()
