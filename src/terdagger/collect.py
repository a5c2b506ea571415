"""Recording scripted demonstrations into an episode store (resumable, one committed episode at a time).

* ``kind="base"``: the paper's 100 rule-based demonstrations per task (initial pose -> approach -> insert).
* ``kind="corrective"``: the paper's 50 corrective demonstrations per task. Each starts from a failure: the
  scripted descent aimed ``1.5-4 mm`` beyond the chamfer's capture range jams on the rim; the expert then
  takes over (``intervention`` on, ``source = CORRECTION``), lifts, moves to 8 cm above the correct target
  (phase ``reposition``) and inserts. The paper's corrective demonstration is the part from the approach pose
  on (phases settle + insert); the whole takeover is stored, tagged, so either can be used.

Re-running the same command continues where it stopped: episode ``i`` always uses seed ``seed + attempt``,
recorded in the episode metadata, and only successful demonstrations are kept.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from terdagger.data import EpisodeStore, Source
from terdagger.data.image_codec import DEFAULT_LOSSY, ImageCodec
from terdagger.experts import ScriptedExpert, run_scripted_episode

KINDS = ("base", "corrective")
OBS_KEYS = ("front", "wrist", "ee_pose", "ee_wrench", "joint_pos", "joint_vel", "joint_torque")


class _Recorder:
    def __init__(self) -> None:
        self.rows: dict[str, list] = {k: [] for k in (*OBS_KEYS, "action", "intervention", "phase", "source")}

    def add(self, obs, action, phase: int, intervention: bool, source: int) -> None:
        for k in OBS_KEYS:
            self.rows[k].append(obs[k])
        self.rows["action"].append(np.asarray(action, dtype=np.float64))
        self.rows["intervention"].append(intervention)
        self.rows["phase"].append(phase)
        self.rows["source"].append(source)

    def __len__(self) -> int:
        return len(self.rows["action"])

    def steps(self) -> dict[str, np.ndarray]:
        out = {k: np.stack(v) if k in (*OBS_KEYS, "action") else np.asarray(v) for k, v in self.rows.items()}
        out["intervention"] = out["intervention"].astype(bool)
        out["phase"] = out["phase"].astype(np.int8)
        out["source"] = out["source"].astype(np.int8)
        return out


def record_base_demo(env, seed: int, expert: ScriptedExpert) -> tuple[dict, dict]:
    rec = _Recorder()
    out = run_scripted_episode(env, seed, expert, on_step=lambda o, a, i, p: rec.add(o, a, p, False, Source.POLICY))
    return rec.steps(), out


def record_corrective_demo(env, seed: int, expert: ScriptedExpert, max_fail_steps: int = 400) -> tuple[dict, dict]:
    """A failed scripted attempt (not recorded as demonstration but kept, tagged) and the expert's correction."""
    rng = np.random.default_rng([seed, 7])
    rec = _Recorder()
    obs, info = env.reset(seed=seed)
    task = env.task
    angle = rng.uniform(0, 2 * np.pi)
    miss = task.capture_range_m + rng.uniform(1.5e-3, 4e-3)
    off = miss * np.array([np.cos(angle), np.sin(angle), 0.0])
    target = info["target_pose"].copy()
    final = env.target_tcp_pose(expert.final_depth_m(task))
    target[:3] += off
    final[:3] += off
    poses, phases = expert.base_demo(obs["ee_pose"], target, final)
    for action, phase in zip(poses[:max_fail_steps], phases):
        rec.add(obs, action, int(phase), False, Source.POLICY)
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    failure = info["termination"]
    if info["success"]:
        return rec.steps(), {"success": False, "termination": "no failure to correct"}
    # takeover: the expert corrects from the current pose (a jam terminated the env's episode; physics goes on)
    corr, cphases = expert.corrective_demo(
        obs["ee_pose"], info["target_pose"], env.target_tcp_pose(expert.final_depth_m(task)), rng
    )
    env.begin_intervention()  # the correction gets its own time budget and jam counter
    for action, phase in zip(corr, cphases):
        rec.add(obs, action, int(phase), True, Source.CORRECTION)
        obs, _, term, trunc, info = env.step(action)
        if info["termination"] in ("success", "fault"):
            break
    info = dict(info)
    info["failure"] = failure
    return rec.steps(), info


def collect(
    task: str,
    episodes: int,
    out: Path,
    kind: str = "base",
    image_hw=(120, 160),
    quality: str = "fast",
    seed: int = 0,
    max_attempts_factor: int = 3,
    console=None,
    image_codec: ImageCodec | str = DEFAULT_LOSSY,
) -> EpisodeStore:
    """Fill the store at ``out`` up to ``episodes`` successful demonstrations (resuming if it exists).

    ``image_codec`` applies to a new store (default JPEG 90; ``"lossless"`` keeps every pixel); a store being
    resumed keeps the codec it has."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from terdagger.sim import InsertionEnv

    if kind not in KINDS:
        raise ValueError(f"unknown demonstration kind {kind!r}; valid: {', '.join(KINDS)}")
    console = console or Console()
    env = InsertionEnv(task, image_hw=image_hw, render_quality=quality)
    expert = ScriptedExpert()
    meta = {
        "task": task,
        "fps": 50,
        "kind": kind,
        "seed": int(seed),
        "render_quality": quality,
        "controller": {"stiffness": env.gains.stiffness.tolist(), "damping": env.gains.damping.tolist()},
        "realism": asdict(env.realism),
        "expert": asdict(expert),
    }
    store = EpisodeStore.open_or_create(out, meta=meta, image_hw=image_hw, image_codec=image_codec)
    done = len(store)
    attempt = 1 + max((store.episode_meta(i).get("attempt", -1) for i in range(done)), default=-1)
    record = record_base_demo if kind == "base" else record_corrective_demo
    columns = (TextColumn(f"{task} {kind}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console) as prog:
        bar = prog.add_task("collect", total=episodes, completed=done)
        while len(store) < episodes:
            if attempt >= max_attempts_factor * episodes:
                raise RuntimeError(
                    f"only {len(store)} of {episodes} successful demonstrations after {attempt} attempts"
                )
            steps, info = record(env, seed + attempt, expert)
            if info["success"]:
                store.add_episode(
                    steps,
                    {
                        "seed": seed + attempt,
                        "attempt": attempt,
                        "success": True,
                        "termination": info["termination"],
                        "failure": info.get("failure"),
                        "insertion_depth_m": float(info["insertion_depth_m"]),
                    },
                )
                prog.advance(bar)
            attempt += 1
    env.close()
    n = len(store)
    if n:
        console.print(
            f"{out}: {n} episodes, {store.num_steps} steps, {store.nbytes_on_disk() / 1e6:.1f} MB on disk, "
            f"{store.bytes_per_episode() / 1e6:.2f} MB per episode"
        )
    return store
