"""A real cpu training step split into data, forward, backward and optimiser, per policy type (base, residual),
the data path before and after its fix, channels_last, and two training processes on two cores.

    python benchmarks/bench_train.py                      # synthetic stores
    python benchmarks/bench_train.py --steps 20 --store data/usb_base.zarr

Models: the cpu profile's (real size, batch 8, 120x160). Stores: ``--store`` (base, e.g. a collected one),
else synthetic ones (8 episodes x 250 steps, their frames stored with ``--codec``: JPEG 90 by default, as
``terdagger collect`` stores them; ``--codec lossless`` for the older figures); the residual reads a synthetic
residual store. Measured in this process, interleaved per repetition:

* ``compute``: forward + backward + optimiser on one batch already in memory (the pure compute step);
* ``before``: the loop's step with the old data path (one item at a time, each camera read per item, no
  prefetch); ``batched``: batched reads, no prefetch; ``prefetch``: batched reads + the prefetching thread
  (``terdagger.training.loop.prefetch``); ``after``: the one of the two that ``train`` takes with these threads
  (``after_is``: it prefetches only with a core to spare);
* ``parts``: data (the old loader's wait per batch), forward, backward, optimiser medians;
* ``channels_last``: the compute step with the model's weights in channels_last, as a ratio to ``compute``;
* ``two_procs``: two processes running the compute step at once with 1 and 2 threads each, against one alone.

JSON keys ``base_step_ratio_vs_compute`` / ``residual_step_ratio_vs_compute`` (after / compute; target <= 1.3)
and their ``*_before`` values. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


class _OneByOne:
    """The dataset as the old loop read it: ``__getitem__`` only (the DataLoader then reads item by item)."""

    def __init__(self, ds) -> None:
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, item):
        return self.ds[item]


def _setup(kind: str, store: str | None, tmp: str, threads: int, codec: str | None = None):
    import numpy as np
    import torch

    from terdagger.data import EpisodeStore
    from terdagger.policies.checkpoint import build_model
    from terdagger.policies.normalization import fit_stats
    from terdagger.training.datasets import ChunkDataset, ResidualDataset, all_episodes
    from terdagger.training.profiles import policy_config
    from terdagger.training.synthetic import write_synthetic_store

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = policy_config("cpu", kind)
    if kind == "residual" or store is None:
        store = write_synthetic_store(
            f"{tmp}/{kind}.zarr", 8, 250, cfg.image_hw, seed=0, residual=kind == "residual", image_codec=codec
        )
    src = EpisodeStore.open(store)
    eps = all_episodes([src])
    if kind == "residual":
        ds = ResidualDataset([src], eps, cfg.cameras, cfg.image_hw)
    else:
        ds = ChunkDataset([src], eps, cfg.cameras, cfg.image_hw, cfg.chunk_size)
    model = build_model(cfg)
    model.normalizer.load_stats(fit_stats(ds.stat_arrays()))
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    plan = ds.plan("step", np.random.default_rng(0))
    return ds, model, opt, plan, str(store)


def _loader(ds, plan, batched: bool):
    from torch.utils.data import DataLoader

    return DataLoader(ds if batched else _OneByOne(ds), batch_size=8, sampler=plan, num_workers=0)


def _step(model, opt, batch, parts: dict | None = None) -> None:
    t0 = time.perf_counter()
    loss = model.compute_loss(batch)["loss"]
    t1 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    t2 = time.perf_counter()
    opt.step()
    t3 = time.perf_counter()
    if parts is not None:
        parts["forward"].append(t1 - t0)
        parts["backward"].append(t2 - t1)
        parts["optimiser"].append(t3 - t2)


def _loop_s(model, opt, batches, steps: int, parts: dict | None = None) -> float:
    """Median wall time per step of ``steps`` steps fed from the iterator ``batches``."""
    ts = []
    it = iter(batches)
    for _ in range(steps):
        t0 = time.perf_counter()
        batch = next(it)
        if parts is not None:
            parts["data"].append(time.perf_counter() - t0)
        _step(model, opt, batch, parts)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def measure(kind: str, store: str | None, steps: int, reps: int, threads: int, codec: str | None) -> dict:
    import torch

    from terdagger.training.loop import _spare_core, prefetch

    with tempfile.TemporaryDirectory() as tmp:
        ds, model, opt, plan, store = _setup(kind, store, tmp, threads, codec)
        training_path = "prefetch" if _spare_core() else "batched"  # what `train` does with these threads
        fixed = next(iter(_loader(ds, plan, True)))
        _step(model, opt, fixed)  # warm-up
        res: dict[str, list[float]] = {"compute": [], "before": [], "batched": [], "prefetch": [], "channels_last": []}
        parts = {"data": [], "forward": [], "backward": [], "optimiser": []}
        off = 8
        for _ in range(reps):  # interleaved, so load changes hit every variant alike
            res["compute"].append(_loop_s(model, opt, iter(lambda: fixed, None), steps))
            chunk = plan[off : off + 8 * (steps + 2)]
            off += 8 * (steps + 2)
            res["before"].append(_loop_s(model, opt, _loader(ds, chunk, False), steps, parts))
            chunk = plan[off : off + 8 * (steps + 2)]
            off += 8 * (steps + 2)
            res["batched"].append(_loop_s(model, opt, _loader(ds, chunk, True), steps))
            chunk = plan[off : off + 8 * (steps + 2)]
            off += 8 * (steps + 2)
            gen = prefetch(_loader(ds, chunk, True))
            res["prefetch"].append(_loop_s(model, opt, gen, steps))
            gen.close()
            model.to(memory_format=torch.channels_last)
            res["channels_last"].append(_loop_s(model, opt, iter(lambda: fixed, None), steps))
            model.to(memory_format=torch.contiguous_format)
    med = {k: statistics.median(v) for k, v in res.items()}
    med["after"] = med[training_path]
    return {
        "store": store,
        "image_codec": str(getattr(ds.sources[0], "image_codec", "?")),
        "after_is": training_path,
        "step_s": med,
        "parts_s": {k: statistics.median(v) for k, v in parts.items()},
        "step_ratio_vs_compute": med["after"] / med["compute"],
        "step_ratio_vs_compute_before": med["before"] / med["compute"],
        "step_ratio_vs_compute_batched": med["batched"] / med["compute"],
        "step_ratio_vs_compute_prefetch": med["prefetch"] / med["compute"],
        "channels_last_ratio_vs_compute": med["channels_last"] / med["compute"],
    }


def _child(kind: str, steps: int, threads: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        ds, model, opt, plan, _ = _setup(kind, None, tmp, threads)
        fixed = next(iter(_loader(ds, plan, True)))
        _step(model, opt, fixed)
        return _loop_s(model, opt, iter(lambda: fixed, None), steps)


def two_procs(kind: str, steps: int) -> dict:
    """Compute-step time of one process alone and of two at once, with 1 and 2 torch threads each."""
    out = {}
    cmd = [sys.executable, __file__, "--child", kind, "--steps", str(steps)]
    for threads in (1, 2):
        c = [*cmd, "--threads", str(threads)]
        alone = float(subprocess.run(c, capture_output=True, text=True, check=True).stdout.split()[-1])
        procs = [subprocess.Popen(c, stdout=subprocess.PIPE, text=True) for _ in range(2)]
        both = [float(p.communicate()[0].split()[-1]) for p in procs]
        out[f"threads{threads}"] = {"alone_s": alone, "two_at_once_s": both, "slowdown": statistics.mean(both) / alone}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", default=None)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--codec", default="jpeg", help="the synthetic stores' image codec (jpeg: collect's default)")
    ap.add_argument("--no-two-procs", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(_child(args.child, args.steps, args.threads))
        return
    store = args.store
    out: dict = {"threads": args.threads, "steps": args.steps, "reps": args.reps, "codec": args.codec}
    for kind in ("base", "residual"):
        m = measure(kind, store, args.steps, args.reps, args.threads, args.codec)
        out[kind] = m
        out[f"{kind}_step_ratio_vs_compute"] = m["step_ratio_vs_compute"]
        out[f"{kind}_step_ratio_vs_compute_before"] = m["step_ratio_vs_compute_before"]
    if not args.no_two_procs:
        out["two_procs_base"] = two_procs("base", args.steps)
    out["load_avg_1min"] = os.getloadavg()[0]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
