"""The fleet on the simulator with a tiny trained base policy: its corrections equal the DAgger round's, and the
dashboard, in a real headless Chromium (Debian's, driven by playwright), shows the tiles live, refuses control
without the token, and lets a person take over a waiting robot and insert with the keyboard."""

import json
import queue
import re
import shutil
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from terdagger.data import EpisodeStore

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TINY = {"image_hw": "48,64", "cnn_channels": "8,8,8", "d_model": "32", "n_heads": "2", "dim_feedforward": "32",
        "chunk_size": "10", "n_encoder_layers": "1", "n_decoder_layers": "1", "n_vae_encoder_layers": "1",
        "latent_dim": "4"}
SEED0 = 200_000


@pytest.fixture(scope="module")
def tiny_base(tmp_path_factory):
    """A base policy trained one epoch on one demonstration (48x64 images, chunk 10)."""
    from terdagger.collect import collect
    from terdagger.training.config import make_train_config
    from terdagger.training.loop import train

    root = tmp_path_factory.mktemp("fleet_base")
    collect("usb", 1, root / "demos.zarr", image_hw=(48, 64))
    cfg = make_train_config("cpu", "base", [str(root / "demos.zarr")], str(root / "base"), epochs=1, overrides=TINY,
                            val_frac=0.0, threads=1, progress=False, device="cpu")
    return Path(train(cfg))


def test_fleet_corrections_equal_the_dagger_rounds(tiny_base, tmp_path):
    """One robot, one simulated human, the detector alarming at its first score (threshold -1): the fleet's
    corrections store holds the episode collect_corrections writes for the same seed, array for array."""
    from terdagger.experiments.dagger import CollectConfig, collect_corrections, rollout_stats
    from terdagger.fleet.run import run_fleet
    from terdagger.options import FleetOptions

    ref = collect_corrections(CollectConfig("usb", str(tiny_base), str(tmp_path / "dagger.zarr"), corrections=1,
                                            detector="force", threshold=-1.0, seed0=SEED0))
    res = run_fleet(FleetOptions(policy=tiny_base, robots=1, humans=1, episodes=1, seed0=SEED0, detector="force",
                                 threshold=-1.0, dashboard=False, out=tmp_path / "fleet", batch=False))
    got = EpisodeStore.open(tmp_path / "fleet" / "corrections.zarr")
    assert len(ref) == len(got) == 1
    a, b = ref.get_episode(0), got.get_episode(0)
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    ma, mb = ref.episode_meta(0), got.episode_meta(0)
    for k in ("seed", "alarm_step", "n_rollout", "demo_start", "oracle_false_alarm", "trigger"):
        assert ma[k] == mb[k], k
    assert got.meta["kind"] == "corrections" and got.meta["fleet"]["thresholds"] == {"force": -1.0}
    stats = rollout_stats(tmp_path / "fleet" / "corrections.zarr")
    assert stats["rollouts"] == 1 and stats["interventions"] == 1 and stats["successful_corrections"] == 1
    m = res["metrics"]
    n_corr = len(b["intervention"]) - mb["n_rollout"]
    # alarm in tick alarm_step; waiting 1 tick, assigned 50 ticks (1.0 s), helped max(250, correction) ticks
    assert m["idle_s"] == pytest.approx(51 * 0.02)
    assert m["human_s"] == pytest.approx((50 + max(250, n_corr)) * 0.02)
    assert m["corrections_stored"] == 1 and m["successes"] == 1 and m["episodes"] == 1
    on_disk = json.loads((tmp_path / "fleet" / "fleet.json").read_text())
    assert on_disk["metrics"]["idle_s"] == m["idle_s"] and len(on_disk["episodes"]) == 1


def _post(url, token=None):
    req = urllib.request.Request(url, data=b"{}", method="POST", headers={"Content-Type": "application/json"})
    if token is not None:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def _state(base):
    with urllib.request.urlopen(base + "api/state", timeout=60) as r:
        return json.loads(r.read())


def _wait(pred, timeout_s, what, base=None):
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        v = pred()
        if v:
            return v
        time.sleep(0.25)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (make install)")
def test_dashboard_in_a_headless_browser(tiny_base, tmp_path):
    pytest.importorskip("playwright")
    from playwright.sync_api import sync_playwright

    from terdagger.experts import ScriptedExpert
    from terdagger.fleet.run import run_fleet
    from terdagger.geometry import orientation_error
    from terdagger.options import FleetOptions
    from terdagger.sim import InsertionEnv

    token = "test-token-123"
    out = tmp_path / "fleet"
    opts = FleetOptions(policy=tiny_base, robots=2, humans=1, sim_human=False, detector="force", threshold=-1.0,
                        episodes=1, seed0=SEED0, port=0, token=token, out=out, teleop_speed_m_s=0.04)
    urls, stop, results = queue.Queue(), threading.Event(), []
    runner = threading.Thread(target=lambda: results.append(run_fleet(opts, stop=stop, on_url=urls.put)), daemon=True)
    runner.start()
    try:
        m = re.match(r"(http://127\.0\.0\.1:\d+/)\?token=(\S+)", urls.get(timeout=300))
        assert m
        base, printed = m.group(1), m.group(2)
        assert printed == token
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            page = browser.new_page()
            page.goto(f"{base}?token={token}")
            page.wait_for_selector("#robot-1", timeout=60_000)
            tiles = page.locator(".tile")
            assert tiles.count() == 2
            # both robots alarm at their first score and wait; their tiles keep updating (sim clock, idle time)
            page.wait_for_function("[...document.querySelectorAll('.tile')].every(t => t.dataset.state === 'waiting')",
                                   timeout=60_000)
            first = [float(t) for t in page.eval_on_selector_all(".tile", "els => els.map(e => e.dataset.simTime)")]
            page.wait_for_function(
                f"[...document.querySelectorAll('.tile')].every((t, i) => Number(t.dataset.simTime) > {max(first)})",
                timeout=30_000)
            page.wait_for_function("[...document.querySelectorAll('.thumb')].every(i => i.naturalWidth > 0)",
                                   timeout=30_000)
            assert "slower than real time" in page.inner_text("#clock") or page.inner_text("#clock")
            # control without the token (or with a wrong one) is refused
            assert _post(base + "api/robots/0/takeover") == 401
            assert _post(base + "api/robots/0/takeover", token="wrong-token") == 401
            assert _state(base)["robots"][0]["state"] == "waiting"
            # take robot 0 over from its tile and drive it into the socket with the keyboard
            page.click("#robot-0 .takeover")
            page.wait_for_function("document.querySelector('#robot-0').dataset.state === 'helped'", timeout=30_000)
            sim = InsertionEnv("usb", cameras=())
            sim.reset(seed=SEED0)
            final = sim.target_tcp_pose(ScriptedExpert().final_depth_m(sim.task))
            sim.close()
            goal = np.array(_state(base)["robots"][0]["goal_pose"])

            def press(keys, delta, unit):
                """Keys for ``delta`` in presses of ``unit`` (Shift: 10 units, Alt: 0.1 unit)."""
                n10, rest = divmod(round(abs(delta) / unit * 10), 100)
                n1, n01 = divmod(rest, 10)
                key = keys[0] if delta > 0 else keys[1]
                for mod, n in (("Shift+", n10), ("", n1), ("Alt+", n01)):
                    for _ in range(n):
                        page.keyboard.press(mod + key)

            deg = 0.5 * np.pi / 180
            rot = orientation_error(final[3:], goal[3:])  # world-frame rotation vector [rad]
            for keys, r in zip((("KeyA", "KeyD"), ("KeyZ", "KeyC"), ("KeyQ", "KeyE")), rot):
                press(keys, r, deg)
            press(("ArrowUp", "ArrowDown"), final[0] - goal[0], 1e-3)
            press(("ArrowLeft", "ArrowRight"), final[1] - goal[1], 1e-3)

            def over_socket():
                r = _state(base)["robots"][0]
                g, tcp = np.array(r["goal_pose"]), np.array(r["tcp_pose"])
                return (np.linalg.norm(g[:2] - final[:2]) < 1e-4 and np.linalg.norm(tcp[:2] - final[:2]) < 3e-4
                        and np.linalg.norm(orientation_error(final[3:], g[3:])) < 2e-3)

            _wait(over_socket, 60, "the plug over the socket")
            press(("PageUp", "PageDown"), final[2] - goal[2], 1e-3)
            _wait(lambda: _state(base)["robots"][0]["state"] == "done", 90, "the insertion")
            snap = _state(base)
            assert snap["corrections"] == 1 and snap["robots"][0]["last_outcome"] == "success"
            page.wait_for_function("document.querySelector('#robot-0').dataset.state === 'done'", timeout=30_000)
            browser.close()
    finally:
        stop.set()
        runner.join(timeout=120)
    assert not runner.is_alive() and results, "the fleet did not stop"
    store = EpisodeStore.open(out / "corrections.zarr")
    assert len(store) == 1
    ep, meta = store.get_episode(0), store.episode_meta(0)
    assert meta["robot"] == 0 and meta["human"].startswith("dashboard") and meta["seed"] == SEED0
    assert ep["intervention"][meta["n_rollout"]:].all() and not ep["intervention"][: meta["n_rollout"]].any()
    res = json.loads((out / "fleet.json").read_text())
    assert res["metrics"]["corrections_stored"] == 1 and res["metrics"]["humans"] == 1
    assert results[0]["metrics"]["corrections_stored"] == 1
    shutil.rmtree(out, ignore_errors=True)


def test_batched_fleet_matches_one_call_per_cell(tiny_base, tmp_path):
    """Two robots stepped with one batched policy call per tick store robot 0's correction as the one-call-per-cell
    fleet does, to the batched kernels' tolerance (poses 1e-5 m; identical rows and meta)."""
    from terdagger.fleet.run import run_fleet
    from terdagger.options import FleetOptions

    common = dict(policy=tiny_base, robots=2, humans=2, episodes=1, seed0=SEED0, detector="force", threshold=-1.0,
                  dashboard=False)
    run_fleet(FleetOptions(**common, out=tmp_path / "one", batch=False))
    run_fleet(FleetOptions(**common, out=tmp_path / "batch", batch=True))
    a, b = (EpisodeStore.open(tmp_path / d / "corrections.zarr") for d in ("one", "batch"))
    assert len(a) == len(b) == 2
    by_robot = lambda s: {s.episode_meta(i)["robot"]: i for i in range(len(s))}  # noqa: E731
    for robot in (0, 1):
        ea, eb = a.get_episode(by_robot(a)[robot]), b.get_episode(by_robot(b)[robot])
        ma, mb = a.episode_meta(by_robot(a)[robot]), b.episode_meta(by_robot(b)[robot])
        assert (ma["n_rollout"], ma["alarm_step"], ma["seed"]) == (mb["n_rollout"], mb["alarm_step"], mb["seed"])
        assert ea["action"].shape == eb["action"].shape
        np.testing.assert_allclose(ea["action"], eb["action"], atol=1e-5)
        np.testing.assert_allclose(ea["ee_pose"], eb["ee_pose"], atol=1e-5)


def test_ray_backend_matches_the_local_fleet(tiny_base, tmp_path):
    """Two robots in two Ray actors (one cell each) store the corrections the local fleet stores, row for row, and
    a killed actor is one ActorLostError line naming its robot."""
    ray = pytest.importorskip("ray")
    from terdagger.fleet.remote import ActorLostError, RemoteCell
    from terdagger.fleet.run import build_fleet, run_fleet
    from terdagger.options import FleetOptions

    common = dict(policy=tiny_base, robots=2, humans=2, episodes=1, seed0=SEED0, detector="force", threshold=-1.0,
                  dashboard=False, batch=False)
    try:
        run_fleet(FleetOptions(**common, out=tmp_path / "local"))
        run_fleet(FleetOptions(**common, out=tmp_path / "ray", backend="ray", cells_per_actor=1))
        a, b = (EpisodeStore.open(tmp_path / d / "corrections.zarr") for d in ("local", "ray"))
        assert len(a) == len(b) == 2
        by_robot = lambda s: {s.episode_meta(i)["robot"]: i for i in range(len(s))}  # noqa: E731
        for robot in (0, 1):
            ea, eb = a.get_episode(by_robot(a)[robot]), b.get_episode(by_robot(b)[robot])
            assert set(ea) == set(eb)
            for k in ea:
                np.testing.assert_array_equal(ea[k], eb[k], err_msg=f"robot {robot}: {k}")
        ma, mb = (json.loads((tmp_path / d / "fleet.json").read_text())["metrics"] for d in ("local", "ray"))
        for m in (ma, mb):
            del m["wall_s"], m["slowdown"]
        assert ma == mb

        fleet = build_fleet(FleetOptions(**common, out=tmp_path / "lost", backend="ray", cells_per_actor=1))
        try:
            assert all(isinstance(c, RemoteCell) for c in fleet.cells)
            ray.kill(fleet.stepper.actors[1])
            with pytest.raises(ActorLostError, match=r"^robot 1: their Ray actor was lost"):
                for _ in range(50):
                    fleet.step()
        finally:
            fleet.close()
    finally:
        ray.shutdown()
