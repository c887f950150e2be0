#!/usr/bin/env python
"""Benchmark the window loader: windows/s, batched vs per-item, with and without augmentation.

Prints one JSON object. Throughputs are medians over ``--repeats`` timed passes of
``--batches`` random batches each; ``speedup_batched_vs_item`` is measured side by side in
the same run (the machine is shared: compare ratios, not absolute numbers across runs).

    python tools/bench_windows.py                    # simulates a small data set first
    python tools/bench_windows.py --data DIR --split train
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader


def _throughput(fn, n_windows: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return n_windows / statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="canonical data set folder (default: simulate one)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--batches", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers for the torch measurement")
    args = ap.parse_args()

    from lio.data.windows import Augmentation, WindowDataset

    tmp = None
    data = args.data
    if data is None:
        from lio.data.simulator import simulate_dataset

        tmp = tempfile.TemporaryDirectory()
        data = Path(tmp.name) / "sim"
        simulate_dataset(data, n_sequences=10, duration_s=120.0, seed=0, progress=False)
    t0 = time.perf_counter()
    plain = WindowDataset.from_split(data, args.split)
    first_open_s = time.perf_counter() - t0
    aug = WindowDataset.from_split(data, args.split, augment=Augmentation())
    rng = np.random.default_rng(0)
    batches = [rng.integers(0, len(plain), args.batch) for _ in range(args.batches)]
    n = args.batch * args.batches

    def batched(ds):
        return lambda: [ds.__getitems__(b) for b in batches]

    def per_item():
        for b in batches[:2]:
            items = [plain[int(i)] for i in b]
            np.stack([it["imu"] for it in items])

    res = {
        "windows": len(plain),
        "batch": args.batch,
        "first_open_with_cache_build_s": round(first_open_s, 3),
        "windows_per_s_batched": round(_throughput(batched(plain), n, args.repeats)),
        "windows_per_s_batched_augmented": round(_throughput(batched(aug), n, args.repeats)),
        "windows_per_s_per_item": round(_throughput(per_item, 2 * args.batch, args.repeats)),
    }
    res["speedup_batched_vs_item"] = round(res["windows_per_s_batched"] / res["windows_per_s_per_item"], 1)
    dl = DataLoader(
        aug,
        batch_size=args.batch,
        shuffle=True,
        num_workers=args.workers,
        collate_fn=lambda b: {k: torch.from_numpy(np.asarray(v)) for k, v in b.items()},
        persistent_workers=args.workers > 0,
    )

    def loader():
        for i, _ in enumerate(dl):
            if i + 1 >= args.batches:
                break

    loader()  # warm the workers
    res[f"windows_per_s_dataloader_{args.workers}_workers_augmented"] = round(_throughput(loader, n, args.repeats))
    print(json.dumps(res, indent=2))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
