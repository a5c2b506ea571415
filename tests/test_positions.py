"""Success by socket position: a finished evaluation's seeds say where its sockets were."""

from __future__ import annotations

import numpy as np
import pytest

from terdagger.data import EpisodeStore
from terdagger.experiments.positions import (
    demos_by_socket_y,
    markdown_table,
    plot_success_by_socket_y,
    success_by_socket_y,
)
from terdagger.sim import InsertionEnv, get_task, socket_y_for_seed


@pytest.fixture(scope="module")
def usb_env():
    env = InsertionEnv("usb", image_hw=(24, 32))
    yield env
    env.close()


def test_the_socket_of_a_seed_is_where_reset_puts_it(usb_env):
    spec = get_task("usb")
    for seed in (0, 1, 100000, 100049, 2**31 - 1):
        usb_env.reset(seed=seed)
        assert socket_y_for_seed(spec, seed) == usb_env.socket_pose[1]
    usb_env.reset(seed=7, options={"socket_y_m": 0.01})  # an option overrides the socket, not the seed's later draws
    assert usb_env.socket_pose[1] == 0.01


def test_trials_are_binned_by_their_socket_y(usb_env):
    seeds = list(range(100000, 100030))
    rng = np.random.default_rng(0)
    success = [bool(b) for b in rng.random(len(seeds)) < 0.5]
    lateral = [0.05 if ok else float(x) for ok, x in zip(success, rng.choice([1.5, 37.0], len(seeds)))]
    evaluation = {"seeds": seeds, "success": success, "final_lateral_mm": lateral}
    got = success_by_socket_y("usb", evaluation, n_bins=4)
    assert got["edges_mm"] == [-50.0, -25.0, 0.0, 25.0, 50.0]
    trials, wins, far = [0] * 4, [0] * 4, [0] * 4  # brute force: each trial's socket from the environment itself
    for seed, ok, lat in zip(seeds, success, lateral):
        usb_env.reset(seed=seed)
        y_mm = 1e3 * usb_env.socket_pose[1]
        b = next(i for i in range(4) if -50 + 25 * i <= y_mm < -25 + 25 * i)
        trials[b] += 1
        wins[b] += ok
        far[b] += (not ok) and lat > 10
    assert (got["trials"], got["successes"], got["far_off"]) == (trials, wins, far)
    assert sum(got["far_off"]) > 0 and sum(got["successes"]) == sum(success)


def test_an_evaluation_without_final_states_has_no_far_off_failures():
    got = success_by_socket_y("two_pin", {"seeds": [1, 2, 3], "success": [False, True, False]})
    assert got["far_off"] == [0] * 5 and sum(got["trials"]) == 3 and sum(got["successes"]) == 1


def test_the_demonstrations_are_binned_by_the_seeds_in_their_metas(tmp_path, usb_env):
    from terdagger.training.synthetic import synthetic_episode

    store, seeds, rng = tmp_path / "d.zarr", [0, 3, 11, 12, 40, 41, 97], np.random.default_rng(0)
    with EpisodeStore.create(store, meta={"task": "usb", "fps": 50}, image_hw=(8, 8)) as s:
        for seed in seeds:
            s.add_episode(synthetic_episode(rng, 4, (8, 8)), episode_meta={"seed": seed})
    expected = [0] * 5
    for seed in seeds:
        usb_env.reset(seed=seed)
        expected[int((1e3 * usb_env.socket_pose[1] + 50) // 20)] += 1
    got = demos_by_socket_y("usb", store)
    assert got == {"edges_mm": [-50.0, -30.0, -10.0, 10.0, 30.0, 50.0], "episodes": expected} and max(expected) < 7
    assert demos_by_socket_y("usb", tmp_path / "gone.zarr") is None and demos_by_socket_y("usb", None) is None


def test_the_table_and_the_figure(tmp_path):
    by_method = {"Base": {"edges_mm": [-50.0, 0.0, 50.0], "trials": [3, 2], "successes": [1, 2], "far_off": [2, 0]},
                 "ACT": {"edges_mm": [-50.0, 0.0, 50.0], "trials": [3, 2], "successes": [0, 1]}}
    assert markdown_table(by_method) == ["| method | -50 to +0 | +0 to +50 |", "|---|---|---|",
                                         "| Base | 1 / 3 (2 far off) | 2 / 2 |", "| ACT | 0 / 3 | 1 / 2 |"]
    demos = {"edges_mm": [-50.0, 0.0, 50.0], "episodes": [4, 6]}
    assert markdown_table(by_method, demos)[2] == "| *demonstrations (training)* | 4 | 6 |"
    path = plot_success_by_socket_y({"usb": by_method, "two_pin": {}}, tmp_path / "f.png")
    assert path.stat().st_size > 1000
    assert plot_success_by_socket_y({"usb": {}}, tmp_path / "g.png") is None and not (tmp_path / "g.png").exists()
