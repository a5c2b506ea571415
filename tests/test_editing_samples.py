"""correct_trajectory and residual_samples: region boundaries, hand-worked labels, properties, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from terdagger.editing import (
    PAPER_WEIGHTS,
    REGIONS,
    EditWeights,
    correct_trajectory,
    edit_segment,
    pose_residual,
    residual_samples,
)
from terdagger.geometry import quat_exp

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
PRE, TRANSITION, HUMAN, POST = range(4)


def pose(p, q=IDENTITY) -> np.ndarray:
    return np.concatenate([np.asarray(p, float), np.asarray(q, float)])


def descent(n: int, x_m: float = 0.0, z0_m: float = 0.5, dz_m: float = -0.01) -> np.ndarray:
    """A straight descent along -z at constant x, identity orientation: ``(n, 7)``."""
    return np.stack([pose([x_m, 0.0, z0_m + dz_m * i]) for i in range(n)])


def next_pose_actions(poses: np.ndarray) -> np.ndarray:
    """A stand-in base policy: the action at step t is the next pose (the last one repeats)."""
    return np.concatenate([poses[1:], poses[-1:]], axis=0)


def scenario(n_b=50, n_h=8, k=30, n_points=10):
    """Base descent z = 0.5 - 0.01 t; human starts 5 mm to the side of base[k] and keeps descending."""
    base = descent(n_b)
    human = descent(n_h, x_m=0.005, z0_m=base[k, 2])
    base_actions = next_pose_actions(base) + np.array([0.001, 0, 0, 0, 0, 0, 0])
    human_actions = next_pose_actions(human) + np.array([0.0, 0.002, 0, 0, 0, 0, 0])
    return base, base_actions, human, human_actions


def region_rows(samples, region):
    return np.nonzero(samples.region == region)[0]


# ------------------------------------------------------------------------------------------ corrected trajectory


def test_correct_trajectory_splices_prefix_segment_and_human():
    base, _, human, _ = scenario()
    out = correct_trajectory(base, human, n_points=10)
    assert (out.k_star, out.start) == (30, 20)
    assert out.poses.shape == (30 + 8, 7)  # k* + n_h rows
    np.testing.assert_array_equal(out.poses[:20], base[:20])
    np.testing.assert_array_equal(out.poses[20:31], out.segment)
    np.testing.assert_array_equal(out.poses[31:], human[1:])
    np.testing.assert_array_equal(out.segment, edit_segment(base, 30, human[0], n_points=10))
    np.testing.assert_array_equal(out.segment[-1], human[0])
    # the edit moves the segment towards the human side monotonically (x grows to 5 mm)
    assert np.all(np.diff(out.segment[:, 0]) > 0) and out.segment[0, 0] > 0


def test_correct_trajectory_boundaries():
    base = descent(30)
    # k* = 0: no prefix, a one-row segment (the human pose)
    out = correct_trajectory(base, descent(5, x_m=0.002, z0_m=0.6), n_points=20)
    assert (out.k_star, out.start, out.segment.shape, out.poses.shape) == (0, 0, (1, 7), (5, 7))
    # k* < N: s = 0
    out = correct_trajectory(base, descent(5, x_m=0.002, z0_m=0.45), n_points=20)
    assert (out.k_star, out.start, out.segment.shape) == (5, 0, (6, 7))
    # k* at the end, n_h = 1: the corrected trajectory ends at the human pose
    human = descent(1, x_m=0.002, z0_m=0.0)
    out = correct_trajectory(base, human, n_points=20)
    assert (out.k_star, out.start, out.poses.shape) == (29, 9, (30, 7))
    np.testing.assert_array_equal(out.poses[-1], human[0])


def test_correct_trajectory_result_is_frozen_and_inputs_untouched():
    base, _, human, _ = scenario()
    copies = base.copy(), human.copy()
    out = correct_trajectory(base, human, n_points=10)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.k_star = 3
    with pytest.raises(ValueError):
        out.poses[0, 0] = 1.0  # read-only array
    np.testing.assert_array_equal(base, copies[0])
    np.testing.assert_array_equal(human, copies[1])


def test_correct_trajectory_weights_are_passed_through():
    base, _, human, _ = scenario()
    soft = correct_trajectory(base, human, n_points=10, weights=EditWeights(hard_endpoint=False, lambda_e=1.0))
    np.testing.assert_array_equal(
        soft.segment, edit_segment(base, 30, human[0], n_points=10, hard_endpoint=False, lambda_e=1.0))
    assert not np.allclose(soft.segment[-1], human[0])
    with pytest.raises(TypeError):
        correct_trajectory(base, human, lambda_s=2.0)  # a weight outside EditWeights is rejected, not swallowed
    with pytest.raises(TypeError):
        EditWeights(lamda_s=2.0)  # misspelt weight is rejected, not swallowed


def test_edit_weights_are_validated_and_default_to_the_papers():
    assert PAPER_WEIGHTS == EditWeights(lambda_s=1.0, lambda_e=1000.0, lambda_q=(0.5, 0.5, 0.5), w_p=1.0, w_q=0.5)
    assert EditWeights(lambda_q=[1, 2, 3]).lambda_q == (1.0, 2.0, 3.0)  # normalised to a tuple of floats
    for bad, match in [
        (dict(lambda_s=-1.0), "lambda_s"),
        (dict(w_q=float("nan")), "w_q"),
        (dict(lambda_q=(0.5, 0.5)), "3-tuple"),
    ]:
        with pytest.raises(ValueError, match=match):
            EditWeights(**bad)


def test_residual_samples_pass_the_alignment_weights_to_k_star_and_the_post_labels():
    base, base_actions, human, human_actions = scenario()
    paper = residual_samples(base, base_actions, human, human_actions, n_points=10)
    assert paper.k_star == 30
    # without the position term every pose is at distance 0 (no rotation in the scenario): k* is the first
    blind = residual_samples(base, base_actions, human, human_actions, n_points=10, weights=EditWeights(w_p=0.0))
    assert blind.k_star == 0
    # a soft endpoint changes the transition labels (the edited segment), not the human ones
    soft = residual_samples(
        base, base_actions, human, human_actions, n_points=10, weights=EditWeights(hard_endpoint=False, lambda_e=1.0)
    )
    tr = paper.region == REGIONS.index("transition")
    hu = paper.region == REGIONS.index("human")
    assert not np.allclose(soft.residual[tr], paper.residual[tr])
    np.testing.assert_array_equal(soft.residual[hu], paper.residual[hu])


# ---------------------------------------------------------------------------------------------- samples


def test_regions_boundaries_and_labels_by_hand():
    base, base_actions, human, human_actions = scenario()
    out = residual_samples(base, base_actions, human, human_actions, n_points=10)
    assert (out.k_star, out.start) == (30, 20)
    seg = edit_segment(base, 30, human[0], n_points=10)
    # pre: t in [0, 19], zero residual
    pre = region_rows(out, PRE)
    np.testing.assert_array_equal(out.t[pre], np.arange(20))
    np.testing.assert_array_equal(out.residual[pre], 0.0)
    # transition: t in [20, 29], residual x~[t+1] - A_hat[t]
    tr = region_rows(out, TRANSITION)
    np.testing.assert_array_equal(out.t[tr], np.arange(20, 30))
    np.testing.assert_allclose(out.residual[tr], pose_residual(seg[1:], base_actions[20:30]), atol=1e-15)
    # human: t in [0, 6]; with these poses the label is (+0 x, -2 mm y, 0 z): x^h[t+1] - (x^h[t+1] + 2 mm y)
    hu = region_rows(out, HUMAN)
    np.testing.assert_array_equal(out.t[hu], np.arange(7))
    np.testing.assert_array_equal(out.source[hu], 1)
    np.testing.assert_allclose(out.residual[hu], np.tile([0, -0.002, 0, 0, 0, 0], (7, 1)), atol=1e-15)
    np.testing.assert_array_equal(out.state[hu], human[:7])
    # post: t in [30, 49]; A_hat[t] = (1 mm, 0, z_{t+1}); nearest human pose is the one at the same height
    # while the demo lasts (x^h at x = 5 mm -> residual +4 mm x), then its last pose (z = 0.23)
    po = region_rows(out, POST)
    np.testing.assert_array_equal(out.t[po], np.arange(30, 50))
    z_act = base_actions[30:50, 2]
    z_near = np.maximum(z_act, human[-1, 2])
    expected = np.zeros((20, 6))
    expected[:, 0] = 0.004
    expected[:, 2] = z_near - z_act
    np.testing.assert_allclose(out.residual[po], expected, atol=1e-12)
    # every base step appears exactly once across pre, transition and post; states and actions line up
    base_rows = np.nonzero(out.source == 0)[0]
    np.testing.assert_array_equal(np.sort(out.t[base_rows]), np.arange(50))
    np.testing.assert_array_equal(out.state[base_rows], base[out.t[base_rows]])
    np.testing.assert_array_equal(out.base_action[base_rows], base_actions[out.t[base_rows]])
    assert len(out) == 20 + 10 + 7 + 20
    np.testing.assert_array_equal(out.region, np.repeat([PRE, TRANSITION, HUMAN, POST], [20, 10, 7, 20]))


def test_human_targets_replace_the_measured_poses_in_the_human_and_post_labels():
    base, base_actions, human, human_actions = scenario()
    paper = residual_samples(base, base_actions, human, human_actions, n_points=10)
    # commands equal to the next measured pose (the last repeated) give the paper's labels exactly
    same = residual_samples(base, base_actions, human, human_actions, n_points=10,
                            human_targets=next_pose_actions(human))
    np.testing.assert_allclose(same.residual, paper.residual, atol=1e-15)
    # commands 3 mm below the measured poses (a hand pushing into contact): the human label carries the push,
    # the post label aims at the nearest command; states, alignment and pre / transition labels do not change
    cmd = human + np.array([0, 0, -0.003, 0, 0, 0, 0])
    out = residual_samples(base, base_actions, human, human_actions, n_points=10, human_targets=cmd)
    assert (out.k_star, out.start) == (paper.k_star, paper.start)
    np.testing.assert_array_equal(out.state, paper.state)
    hu, po = region_rows(out, HUMAN), region_rows(out, POST)
    np.testing.assert_allclose(out.residual[hu], pose_residual(cmd[:-1], human_actions[:-1]), atol=1e-15)
    z_act = base_actions[30:50, 2]
    # the commands lie on the measured grid shifted 3 mm down: the nearest one is 3 mm below A_hat while the
    # demonstration lasts, then its last command
    expected_z = np.where(z_act - 0.003 >= cmd[-1, 2] - 1e-12, -0.003, cmd[-1, 2] - z_act)
    np.testing.assert_allclose(out.residual[po, 2], expected_z, atol=1e-12)
    np.testing.assert_allclose(out.residual[po, 0], 0.004, atol=1e-12)
    keep = np.isin(out.region, [PRE, TRANSITION])
    np.testing.assert_array_equal(out.residual[keep], paper.residual[keep])
    with pytest.raises(ValueError, match="human_targets"):
        residual_samples(base, base_actions, human, human_actions, human_targets=cmd[:-1])


def test_post_label_with_orientation_uses_the_weighted_distance():
    # two human poses: h0 closer in position, h1 same position +2 cm but matching orientation.
    base = descent(3)
    q_act = quat_exp([0.0, 0.0, 1.2])
    base_actions = np.stack([pose([0.0, 0.0, z], q_act) for z in base[:, 2]])
    human = np.stack([pose([0.0, 0.0, 0.5]), pose([0.0, 0.0, 0.5], q_act)])
    human[1, 0] = 0.02  # D(h0) = dz + 0.5 (1 - cos 0.6) ~ dz + 0.087;  D(h1) = sqrt(dz^2 + 0.02^2)
    out = residual_samples(base, base_actions, human, human.copy(), n_points=5, regions=("post",))
    assert out.k_star == 0
    for row, t in enumerate(out.t):
        d = [np.linalg.norm(h[:3] - base_actions[t, :3]) + 0.5 * (1 - abs(h[3:] @ q_act)) for h in human]
        np.testing.assert_allclose(out.residual[row], pose_residual(human[int(np.argmin(d))], base_actions[t]))


@pytest.mark.parametrize(
    "n_b, n_h, k, counts",
    [
        (30, 8, 0, (0, 0, 7, 30)),  # k* = 0: no pre, no transition
        (30, 8, 5, (0, 5, 7, 25)),  # k* < N: no pre
        (30, 8, 29, (9, 20, 7, 1)),  # k* at the end: one post sample
        (30, 1, 12, (0, 12, 0, 18)),  # n_h = 1: no human samples
        (30, 2, 25, (5, 20, 1, 5)),  # n_h = 2: one human sample
        (1, 1, 0, (0, 0, 0, 1)),  # one base step, one human pose
    ],
)
def test_region_counts_at_the_boundaries(n_b, n_h, k, counts):
    base = descent(n_b)
    human = descent(n_h, x_m=0.003, z0_m=base[k, 2])
    out = residual_samples(base, next_pose_actions(base), human, next_pose_actions(human), n_points=20)
    assert out.k_star == k
    assert tuple(np.bincount(out.region, minlength=4)) == counts
    assert out.state.shape == (sum(counts), 7) and out.residual.shape == (sum(counts), 6)
    np.testing.assert_array_equal(np.sort(out.t[out.source == 0]), np.arange(n_b))


@pytest.mark.parametrize("regions", [("pre",), ("transition",), ("human",), ("post",), ("post", "pre"),
                                     ("human", "post"), ()])
def test_region_selection(regions):
    base, base_actions, human, human_actions = scenario()
    full = residual_samples(base, base_actions, human, human_actions, n_points=10)
    out = residual_samples(base, base_actions, human, human_actions, n_points=10, regions=regions)
    keep = np.isin(full.region, [REGIONS.index(r) for r in regions])
    for field in ("source", "t", "region", "state", "base_action", "residual"):
        np.testing.assert_array_equal(getattr(out, field), getattr(full, field)[keep])
    assert out.state.shape == (keep.sum(), 7)


@pytest.mark.parametrize("regions, match", [
    (("pre", "edit"), r"unknown region\(s\) \['edit'\]; valid regions are \('pre', 'transition', 'human', 'post'\)"),
    ("pre", "string"),
    (("pre", "pre"), "duplicates"),
    (3, "sequence"),
])
def test_bad_regions(regions, match):
    base, base_actions, human, human_actions = scenario()
    with pytest.raises(ValueError, match=match):
        residual_samples(base, base_actions, human, human_actions, regions=regions)


def test_samples_are_frozen():
    base, base_actions, human, human_actions = scenario()
    out = residual_samples(base, base_actions, human, human_actions)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.start = 0
    with pytest.raises(ValueError):
        out.residual[0, 0] = 1.0


@pytest.mark.parametrize("which, value, match", [
    (0, np.zeros((0, 7)), "empty"),
    (1, np.zeros((49, 7)) + pose([0, 0, 0]), "one action per state"),
    (2, np.zeros((8, 6)), r"\(N, 7\)"),
    (3, np.zeros((7, 7)) + pose([0, 0, 0]), "one action per state"),
    (0, "nan", "NaN"),
    (2, "non-unit", "unit"),
])
def test_bad_input(which, value, match):
    args = list(scenario())
    if isinstance(value, str):
        bad = args[which].copy()
        bad[1, 3 if value == "non-unit" else 0] = np.nan if value == "nan" else 2.0
        value = bad
    args[which] = value
    with pytest.raises(ValueError, match=match):
        residual_samples(*args)
    with pytest.raises(ValueError, match=">= 1"):
        residual_samples(*scenario(), n_points=0)


# ---------------------------------------------------------------------------------------------- properties


def wobbly(rng, n, x_m=0.0, z0_m=0.5):
    p = np.stack([x_m + 0.003 * rng.standard_normal(n), 0.003 * rng.standard_normal(n), z0_m - 0.005 * np.arange(n)], -1)
    q = quat_exp(0.05 * rng.standard_normal((n, 3)))
    return np.concatenate([p, q], -1)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 40), st.integers(1, 15), st.integers(1, 25))
def test_property_sign_flips_change_no_label(seed, n_b, n_h, n_points):
    rng = np.random.default_rng(seed)
    base = wobbly(rng, n_b)
    human = wobbly(rng, n_h, x_m=0.01, z0_m=0.5 - 0.005 * rng.integers(0, n_b))
    base_actions = next_pose_actions(base) + np.concatenate([0.002 * rng.standard_normal((n_b, 3)), np.zeros((n_b, 4))], -1)
    human_actions = wobbly(rng, n_h)
    out = residual_samples(base, base_actions, human, human_actions, n_points=n_points)
    # regions partition the base rollout; human region has n_h - 1 rows; pre labels are zero
    np.testing.assert_array_equal(np.sort(out.t[out.source == 0]), np.arange(n_b))
    assert np.sum(out.region == HUMAN) == n_h - 1
    np.testing.assert_array_equal(out.residual[out.region == PRE], 0.0)
    # the transition labels drive the base actions onto the edited segment
    seg = edit_segment(base, out.k_star, human[0], n_points=n_points)
    tr = out.region == TRANSITION
    np.testing.assert_allclose(pose_residual(seg[out.t[tr] + 1 - out.start], out.base_action[tr]), out.residual[tr])

    def flip(x):
        y = x.copy()
        y[:, 3:] *= rng.choice([-1.0, 1.0], (len(x), 1))
        return y

    out_f = residual_samples(flip(base), flip(base_actions), flip(human), flip(human_actions), n_points=n_points)
    assert (out_f.k_star, out_f.start) == (out.k_star, out.start)
    for field in ("source", "t", "region"):
        np.testing.assert_array_equal(getattr(out_f, field), getattr(out, field))
    np.testing.assert_allclose(out_f.residual, out.residual, atol=1e-9)
    for field in ("state", "base_action"):
        a, b = getattr(out_f, field), getattr(out, field)
        np.testing.assert_allclose(a[:, :3], b[:, :3], atol=0)
        np.testing.assert_allclose(np.abs(np.sum(a[:, 3:] * b[:, 3:], -1)), 1.0, atol=1e-12)
