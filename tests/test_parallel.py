"""Process-parallel rollouts after the parent has rendered (the EGL fork deadlock), and workers=2 == workers=1."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from terdagger.experiments.parallel import file_fingerprint, parallel_map

# A rendering job importable by the workers: the parent renders first, then maps it over two workers.
JOB = textwrap.dedent('''
    import numpy as np
    from terdagger.sim import InsertionEnv

    _ENV = {}

    def frame_sums(seed):
        """Reset with cameras (renders) and step twice; the images' sums and the final pose."""
        env = _ENV.get("usb") or _ENV.setdefault("usb", InsertionEnv("usb", image_hw=(24, 32)))
        obs, _ = env.reset(seed=seed)
        for _ in range(2):
            obs, *_ = env.step(obs["ee_pose"])
        return [int(obs["front"].sum()), int(obs["wrist"].sum()), [float(v) for v in obs["ee_pose"]]]
''')

DRIVER = textwrap.dedent('''
    import json, sys
    from parallel_job import frame_sums
    from terdagger.experiments.parallel import parallel_map
    parent = [frame_sums(s) for s in (7, 8)]          # the parent holds a GL context and llvmpipe threads now
    workers = list(parallel_map(frame_sums, [7, 8, 9, 10], workers=2))
    again = list(parallel_map(frame_sums, [9, 10], workers=2))   # the kept pool serves a second call
    one = list(parallel_map(frame_sums, [7, 8, 9, 10], workers=1))  # in this process, one env for all four
    print(json.dumps({"parent": parent, "workers": workers, "again": again, "one": one}))
''')


def test_workers_after_parent_rendered_finish_and_match(tmp_path):
    (tmp_path / "parallel_job.py").write_text(JOB)
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    try:
        out = subprocess.run([sys.executable, "-c", DRIVER], cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("parallel_map with workers=2 after rendering in the parent hung (fork after EGL)")
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    # the workers render exactly what the parent renders for the same seeds, and workers=2 == workers=1 (bit for
    # bit: each worker's env serves other seeds before these, so no state may leak from one job into the next)
    assert res["workers"][:2] == res["parent"]
    assert res["workers"] == res["one"]
    assert res["again"] == res["workers"][2:]
    assert all(r[0] > 0 and r[1] > 0 for r in res["workers"])  # real images, not black frames


def _square(x: int) -> int:
    return x * x


def test_parallel_map_keeps_order_and_reports_unknown_backend():
    assert list(parallel_map(_square, range(7), workers=2)) == [x * x for x in range(7)]
    with pytest.raises(ValueError, match="valid: process, ray"):
        list(parallel_map(_square, [1], backend="threads"))


def test_file_fingerprint_changes_when_rewritten(tmp_path):
    p = tmp_path / "ckpt.pt"
    p.write_bytes(b"a")
    a = file_fingerprint(p)
    p.write_bytes(b"bb")
    assert file_fingerprint(p) != a


def test_sigusr1_prints_every_threads_stack_and_the_process_goes_on():
    """``stacks_on_signal`` (the CLI and every worker register it): ``kill -USR1`` shows where a process waits."""
    import signal
    import subprocess
    import sys

    code = (
        "import time; from terdagger.experiments.parallel import stacks_on_signal; stacks_on_signal();"
        "print('ready', flush=True); time.sleep(2); print('alive', flush=True)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGUSR1)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0 and out.strip() == "alive"
    assert "Current thread" in err and '<string>", line 1' in err


def test_a_spawned_worker_that_kept_a_rollout_pool_exits(tmp_path):
    """A ``reproduce --jobs 2 --workers 2`` stage worker keeps its rollout pool. Once that pool's workers had
    rendered, the stage worker's exit waited for them forever (multiprocessing joins its children at exit; the pool's
    closed queues did not end them), so the stage pool never shut down. A finalizer now shuts the kept pools down
    first. Without it this run stops at the shutdown (seen: `kill -USR1` on the stage worker, docs/reproduce.md)."""
    import os
    import subprocess
    import sys

    (tmp_path / "stagework.py").write_text(
        "_ENV = {}\n"
        "def render(i):\n"
        "    from terdagger.sim import InsertionEnv\n"
        "    env = _ENV.get('e') or _ENV.setdefault('e', InsertionEnv('usb', image_hw=(48, 64)))\n"
        "    obs, _ = env.reset(seed=i)\n"
        "    return int(obs['front'].sum() > 0)\n"
        "def stage(_):\n"
        "    from terdagger.experiments.parallel import parallel_map\n"
        "    return list(parallel_map(render, [0, 1, 2], workers=2))\n"
    )
    (tmp_path / "main.py").write_text(
        "import multiprocessing as mp\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "import stagework\n"
        "if __name__ == '__main__':\n"
        "    pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context('spawn'))\n"
        "    print(pool.submit(stagework.stage, 0).result(), flush=True)\n"
        "    pool.shutdown(wait=True)\n"
        "    print('shut down', flush=True)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    try:
        res = subprocess.run([sys.executable, str(tmp_path / "main.py")], capture_output=True, text=True, env=env,
                             timeout=120)  # fmt: skip
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"the stage pool did not shut down: {exc.stdout!r}") from None
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.split("\n")[:2] == ["[1, 1, 1]", "shut down"]
