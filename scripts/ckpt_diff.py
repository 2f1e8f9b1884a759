"""Largest differences between two TeamHOI checkpoints, tensor by tensor.

    python scripts/ckpt_diff.py REF.pt NEW.pt [--top 5]

Prints how many tensors differ, the largest absolute difference overall and the tensors
with the largest ones (a rounding-level change shows differences near float32 epsilon
times the values). Exit 1 when the key sets or shapes differ."""

from __future__ import annotations

import argparse
import sys

import torch


def tensors(x, path=""):
    if isinstance(x, dict):
        for k in sorted(x, key=str):
            yield from tensors(x[k], f"{path}/{k}")
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            yield from tensors(v, f"{path}[{i}]")
    elif isinstance(x, torch.Tensor):
        yield path, x


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ref")
    p.add_argument("new")
    p.add_argument("--top", type=int, default=5)
    args = p.parse_args()
    a = dict(tensors(torch.load(args.ref, weights_only=False, map_location="cpu")))
    b = dict(tensors(torch.load(args.new, weights_only=False, map_location="cpu")))
    if set(a) != set(b):
        print(f"key sets differ: only in ref {sorted(set(a) - set(b))[:5]}, only in new {sorted(set(b) - set(a))[:5]}")
        return 1
    diffs = {}
    for k in a:
        if a[k].shape != b[k].shape:
            print(f"shape differs: {k} {tuple(a[k].shape)} vs {tuple(b[k].shape)}")
            return 1
        if a[k].numel() and (a[k].is_floating_point() or b[k].is_floating_point()):
            d = (a[k].double() - b[k].double()).abs()
            diffs[k] = (float(d.max()), float(a[k].double().abs().max()))
        elif not torch.equal(a[k], b[k]):
            diffs[k] = (float("inf"), 0.0)
    nonzero = {k: v for k, v in diffs.items() if v[0] > 0}
    worst = sorted(nonzero.items(), key=lambda kv: -kv[1][0])
    print(f"tensors {len(a)}, differ {len(nonzero)}, max abs diff {worst[0][1][0] if worst else 0.0:.3e}")
    for k, (d, scale) in worst[: args.top]:
        print(f"  {d:.3e} (max |ref| {scale:.3e})  {k}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
