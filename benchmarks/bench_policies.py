"""Policy speed and memory: training samples/s, inference latency, peak memory, per policy and profile.

    python benchmarks/bench_policies.py                 # cpu profile at 120x160 (a few minutes)
    python benchmarks/bench_policies.py --paper         # + cpu profile on 480x640 inputs, + paper profile
    python benchmarks/bench_policies.py --threads 1     # torch threads (default: torch's choice)

Each (profile, policy, image size) runs in a fresh subprocess so that its peak memory (max RSS; and
peak CUDA memory on a GPU) is its own. Timings are the median over repetitions after a warm-up
(``min`` and the process CPU time are reported too: on a shared machine they show what the model
costs without contention, while the wall-clock median includes waiting for a core).
The last line printed is one JSON object; its headline keys (cpu profile, 120x160, batch 1 for
inference, batch 8 for training) are ``residual_infer_ms`` (target <= 20 ms: 50 Hz),
``base_infer_ms`` (<= 200 ms: 1 Hz) and ``base_train_s_per_batch8`` (<= 0.5 s).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

TARGETS = {"residual_infer_ms": 20.0, "base_infer_ms": 200.0, "base_train_s_per_batch8": 0.5}
POLICIES = ("act", "filic", "base", "residual")


def _timed(fn, reps: int, warmup: int) -> dict[str, float]:
    """Wall-clock median / min and the median CPU time of this process (all its threads)."""
    for _ in range(warmup):
        fn()
    ts, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"median": statistics.median(ts), "min": min(ts), "cpu": statistics.median(cpu)}


def measure_loader(hw: tuple[int, int], batches: int) -> dict:
    """Reading + collating batches of 8 chunk samples from a synthetic episode store (zarr, blosc)."""
    import tempfile

    import numpy as np
    from torch.utils.data import DataLoader

    from terdagger.data import EpisodeStore
    from terdagger.training.datasets import ChunkDataset, all_episodes
    from terdagger.training.synthetic import write_synthetic_store

    with tempfile.TemporaryDirectory() as tmp:
        store = EpisodeStore.open(write_synthetic_store(f"{tmp}/s.zarr", 8, 60, hw, seed=0))
        ds = ChunkDataset([store], all_episodes([store]), ("front", "wrist"), hw, chunk_size=100)
        plan = ds.plan("step", np.random.default_rng(0))[: 8 * batches]
        it = iter(DataLoader(ds, batch_size=8, sampler=plan))
        t = _timed(lambda: next(it), batches - 1, warmup=1)
    return {"loader_ms_per_batch8": t["median"] * 1e3, "loader_cpu_ms_per_batch8": t["cpu"] * 1e3}


def measure_one(profile: str, policy_type: str, hw: tuple[int, int], train_reps: int, infer_reps: int,
                device: str, threads: int, warmup: int = 1) -> dict:
    import dataclasses

    import numpy as np
    import torch

    from terdagger.policies import build_policy, resolve_device
    from terdagger.training.profiles import policy_config

    if threads:
        torch.set_num_threads(threads)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # torch and terdagger imported
    dev = resolve_device(device)
    torch.manual_seed(0)
    cfg = dataclasses.replace(policy_config(profile, policy_type), image_hw=hw)
    pol = build_policy(cfg, dev)
    model = pol.model
    rng = np.random.default_rng(0)
    b, k = 8, len(cfg.cameras)
    pose = torch.tensor([0.5, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0])
    batch = {"images": torch.randint(0, 256, (b, k, *hw, 3), dtype=torch.uint8), "ee_pose": pose.repeat(b, 1),
             "ee_wrench": torch.randn(b, 6)}
    if policy_type == "residual":
        batch |= {"base_action": pose.repeat(b, 1), "residual": torch.randn(b, 6) * 1e-3}
    else:
        n = cfg.chunk_size
        batch |= {"action": pose.repeat(b, n, 1), "action_pad": torch.zeros(b, n, dtype=torch.bool),
                  "wrench_chunk": torch.randn(b, n, 6), "wrench_pad": torch.zeros(b, n, dtype=torch.bool)}
    batch = {key: v.to(dev) for key, v in batch.items()}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5, weight_decay=1e-4)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    def train_step():
        loss = model.compute_loss(batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()

    model.train()
    train_t = _timed(train_step, train_reps, warmup=warmup)
    model.eval()
    obs = {"front": rng.integers(0, 256, (*hw, 3), dtype=np.uint8), "wrist": rng.integers(0, 256, (*hw, 3), dtype=np.uint8),
           "ee_pose": pose.numpy().astype(np.float64), "ee_wrench": np.zeros(6)}
    if policy_type == "residual":
        def infer():
            pol.predict_residual(obs, obs["ee_pose"])
    else:
        def infer():
            pol.predict_chunk(obs)
    infer_t = _timed(infer, infer_reps, warmup=max(1, min(2, warmup + 1)))
    big_t = None
    if tuple(hw) != (480, 640):  # camera frames at the paper's 480x640, resized by the policy
        small = dict(obs)
        obs.update(front=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
                   wrist=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
        big_t = _timed(infer, infer_reps, warmup=1)
        obs.update(small)
    out = {
        "profile": profile, "policy": policy_type, "image_hw": list(hw), "device": str(dev),
        "threads": torch.get_num_threads(), "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "train_s_per_batch8": train_t["median"], "train_s_per_batch8_min": train_t["min"],
        "train_cpu_s_per_batch8": train_t["cpu"], "train_samples_per_s": b / train_t["median"],
        "infer_ms": infer_t["median"] * 1e3, "infer_ms_min": infer_t["min"] * 1e3,
        "infer_cpu_ms": infer_t["cpu"] * 1e3,
        "infer_ms_from_480x640_frames": big_t["median"] * 1e3 if big_t else None,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_after_imports_mb": rss_before,
    }
    if dev.type == "cuda":
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def _subprocess(args: list[str]) -> dict:
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"rc {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paper", action="store_true", help="also 480x640 inputs (cpu profile) and the paper profile")
    p.add_argument("--reps", type=int, default=5, help="training repetitions per config (default 5)")
    p.add_argument("--infer-reps", type=int, default=20, help="inference repetitions (default 20)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or auto")
    p.add_argument("--policies", default=",".join(POLICIES), help="comma-separated subset")
    p.add_argument("--paper-policies", default="base,residual",
                   help="policies measured with the paper profile under --paper (default base,residual: each "
                        "chunk policy takes minutes per training step on a CPU)")
    p.add_argument("--warmup", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--one", nargs=3, metavar=("PROFILE", "POLICY", "HxW"), help=argparse.SUPPRESS)
    p.add_argument("--loader", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.loader:
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        print(json.dumps(measure_loader((120, 160), 6)))
        return
    if args.one:
        profile, policy, hw = args.one
        h, w = (int(x) for x in hw.split("x"))
        print(json.dumps(measure_one(profile, policy, (h, w), args.reps, args.infer_reps, args.device, args.threads,
                                     args.warmup)))
        return

    policies = [x for x in args.policies.split(",") if x]
    runs = [("cpu", pol, "120x160", args.reps, args.infer_reps, 1) for pol in policies]
    if args.paper:  # slow on a CPU: fewer repetitions; the paper profile one training step, no warm-up
        runs += [("cpu", pol, "480x640", max(2, args.reps // 2), max(3, args.infer_reps // 4), 1) for pol in policies]
        runs += [("paper", pol, "480x640", 1, 2, 0) for pol in args.paper_policies.split(",") if pol]
    results: dict[str, dict] = {}
    for profile, pol, hw, reps, ireps, warmup in runs:
        key = f"{profile}_{hw}"
        common = ["--reps", str(reps), "--infer-reps", str(ireps), "--threads", str(args.threads),
                  "--device", args.device, "--warmup", str(warmup)]
        r = _subprocess(["--one", profile, pol, hw, *common])
        results.setdefault(key, {})[pol] = r
        print(f"{key:16s} {pol:8s} " + (
            f"train {r['train_s_per_batch8']:.3f} s/batch8 ({r['train_samples_per_s']:.1f} samples/s, "
            f"min {r['train_s_per_batch8_min']:.3f}, cpu {r['train_cpu_s_per_batch8']:.3f})  infer {r['infer_ms']:.1f} ms "
            f"(min {r['infer_ms_min']:.1f}, cpu {r['infer_cpu_ms']:.1f})  "
            f"peak {r['peak_rss_mb']:.0f} MB (imports {r['rss_after_imports_mb']:.0f})  {r['params_m']:.1f} M params" if "error" not in r else f"ERROR {r['error']}"),
            file=sys.stderr, flush=True)

    cpu = results.get("cpu_120x160", {})
    loader = _subprocess(["--loader", "--threads", str(args.threads)])
    summary: dict = {
        "machine": {"cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]},
        "threads": args.threads or "torch default",
        "residual_infer_ms": cpu.get("residual", {}).get("infer_ms"),
        "base_infer_ms": cpu.get("base", {}).get("infer_ms"),
        "base_train_s_per_batch8": cpu.get("base", {}).get("train_s_per_batch8"),
        "base_train_cpu_s_per_batch8": cpu.get("base", {}).get("train_cpu_s_per_batch8"),
        "residual_infer_cpu_ms": cpu.get("residual", {}).get("infer_cpu_ms"),
        "base_infer_cpu_ms": cpu.get("base", {}).get("infer_cpu_ms"),
        "residual_infer_ms_from_480x640_frames": cpu.get("residual", {}).get("infer_ms_from_480x640_frames"),
        "base_infer_ms_from_480x640_frames": cpu.get("base", {}).get("infer_ms_from_480x640_frames"),
        **loader,
        "train_samples_per_s": {k: {pol: r.get("train_samples_per_s") for pol, r in v.items()} for k, v in results.items()},
        "peak_rss_mb": {k: {pol: r.get("peak_rss_mb") for pol, r in v.items()} for k, v in results.items()},
        "targets": TARGETS,
    }
    summary["meets_targets"] = all(summary[k] is not None and summary[k] <= v for k, v in TARGETS.items())
    if args.paper:
        for key in ("cpu_480x640", "paper_480x640"):
            res = results.get(key, {})
            summary[f"{key}_residual_infer_ms"] = res.get("residual", {}).get("infer_ms")
            summary[f"{key}_base_infer_ms"] = res.get("base", {}).get("infer_ms")
            summary[f"{key}_base_train_s_per_batch8"] = res.get("base", {}).get("train_s_per_batch8")
    summary["runs"] = results
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
