"""One smoke test over every registered task, plus the environment's bad-input contract."""

import gymnasium as gym
import numpy as np
import pytest

import terdagger.sim  # noqa: F401  (registers the gymnasium ids)
from terdagger.sim import InsertionEnv, get_task, task_names

KEYS = ("front", "wrist", "ee_pose", "ee_wrench", "joint_pos", "joint_vel", "joint_torque")


@pytest.mark.parametrize("task", task_names())
def test_smoke_every_task(task):
    env = gym.make(f"terdagger/Insertion-{task}-v0")
    obs, info = env.reset(seed=0)
    assert set(obs) == set(KEYS)
    assert env.observation_space.contains(obs)
    assert obs["front"].shape == (120, 160, 3) and obs["front"].dtype == np.uint8
    assert obs["wrist"].std() > 5 and obs["front"].std() > 5  # the cameras see a scene, not a blank image
    for key in ("ee_pose", "ee_wrench", "joint_pos", "joint_vel", "joint_torque"):
        assert np.all(np.isfinite(obs[key]))
    spec = get_task(task)
    np.testing.assert_allclose(obs["ee_pose"][2], spec.socket_height_m + spec.start_height_m, atol=1e-4)
    assert spec.socket_y_range_m[0] <= info["socket_pose"][1] <= spec.socket_y_range_m[1]
    assert set(info) >= {"success", "termination", "insertion_depth_m", "lateral_error_m", "contact_wrench",
                         "socket_pose", "target_pose"}
    action = info["target_pose"].copy()
    action[2] += 0.1
    before = action.copy()
    obs, reward, term, trunc, info = env.step(action)
    np.testing.assert_array_equal(action, before)  # the action is not mutated
    assert env.observation_space.contains(obs)
    assert not term and not trunc and info["termination"] is None
    env.close()


def test_the_pins_collider_is_libccd_unless_native_ccd_is_asked_for():
    import mujoco

    bit = int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
    assert InsertionEnv("two_pin", cameras=()).model.opt.disableflags & bit
    assert not InsertionEnv("two_pin", cameras=(), native_ccd=True).model.opt.disableflags & bit


def test_unknown_task_lists_valid_ones():
    with pytest.raises(ValueError, match="two_pin"):
        InsertionEnv("hdmi")


@pytest.fixture(scope="module")
def env():
    e = InsertionEnv("usb", cameras=())
    yield e
    e.close()


def test_an_action_of_the_wrong_shape_is_rejected(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.array([0.5, 0, 0.3]))


@pytest.mark.parametrize("bad", [
    [0.5, 0, 0.3, np.nan, 1, 0, 0],  # NaN
    [0.5, 0, 0.3, 0.2, 0.2, 0, 0],  # not a unit quaternion
    "far",  # 6 cm below the workspace box
])  # fmt: skip
def test_a_refused_action_ends_the_episode_as_a_fault(env, bad):
    """The real robot's rule (``robots.safety.check_target``): the robot refuses the target, latches a fault and
    holds; the episode ends as ``"fault"``, as the sim's other faults do, and the next reset clears it."""
    obs, _ = env.reset(seed=0)
    if bad == "far":
        bad = obs["ee_pose"].copy()
        bad[2] = env.robot.controller.limits.workspace_lo_m[2] - 0.06
    refused = env.robot.n_refused_targets
    obs, _, terminated, truncated, info = env.step(np.array(bad))
    assert terminated and not truncated and info["termination"] == "fault" and not info["success"]
    assert env.robot.fault.startswith("refused target") and env.robot.n_refused_targets == refused + 1
    assert np.all(np.isfinite(obs["ee_pose"]))
    env.reset(seed=0)
    assert env.robot.fault is None


def test_negated_quaternion_is_the_same_action(env):
    finals = []
    for sign in (1, -1):
        obs, info = env.reset(seed=4)
        a = info["target_pose"].copy()
        a[2] += 0.1
        a[3:] *= sign
        for _ in range(10):
            obs, *_ = env.step(a)
        finals.append(obs["ee_pose"])
    np.testing.assert_allclose(finals[0], finals[1], atol=1e-9)


def test_target_outside_workspace_is_clipped_and_reported(env):
    obs, info = env.reset(seed=0)
    a = obs["ee_pose"].copy()
    lo = env.robot.controller.limits.workspace_lo_m
    a[2] = lo[2] - 0.04  # into the table, within the 5 cm that are clipped (beyond: refused)
    clipped = env.robot.n_clipped_targets
    obs, _, terminated, _, info = env.step(a)
    assert info["target_clipped"] and not terminated and env.robot.n_clipped_targets == clipped + 1
    assert np.all(env.robot.controller.target[:3] >= lo - 1e-12)
    assert env.robot.controller.target[2] == pytest.approx(lo[2])
    a[2] = 0.3
    _, _, _, _, info = env.step(a)
    assert not info["target_clipped"]


def test_timeout_is_truncation():
    e = InsertionEnv("usb", cameras=(), max_steps=3)
    obs, _ = e.reset(seed=0)
    for i in range(3):
        obs, _, term, trunc, info = e.step(obs["ee_pose"])
    assert trunc and not term and info["termination"] == "timeout"


def test_reset_rejects_unknown_options(env):
    with pytest.raises(ValueError, match="socket_y_m"):
        env.reset(seed=0, options={"socket_x": 0.1})


def test_paper_image_size_selectable():
    e = InsertionEnv("usb", image_hw=(480, 640), cameras=("front",))
    obs, _ = e.reset(seed=0)
    assert obs["front"].shape == (480, 640, 3)
    e.close()


def test_image_noise_matches_a_rolled_numpy_reference():
    """The one-pass kernel equals clip(img + roll(bank[k], (dy, dx))) with the same random draws."""
    from terdagger.sim.sensors import ImageNoise

    shape = (12, 16, 3)
    img = np.random.default_rng(0).integers(0, 256, shape).astype(np.uint8)
    img[0, 0] = 0
    img[1, 1] = 255  # saturation at both ends
    noise = ImageNoise(np.random.default_rng(5), 20.0, shape, bank=4)
    ref_rng = np.random.default_rng(5)
    bank = np.rint(ref_rng.normal(0.0, 20.0, (4, *shape))).astype(np.int16)
    for _ in range(5):
        k, dy, dx = ref_rng.integers(4), ref_rng.integers(shape[0]), ref_rng.integers(shape[1])
        want = np.clip(img.astype(np.int16) + np.roll(bank[k], (dy, dx), axis=(0, 1)), 0, 255).astype(np.uint8)
        got = noise(img)
        assert got.dtype == np.uint8 and np.array_equal(got, want)
    assert ImageNoise(np.random.default_rng(0), 0.0, shape)(img) is img
    with pytest.raises(ValueError, match="shape"):
        noise(img[:, :8])


def test_freeing_one_env_leaves_another_envs_images_intact():
    """Regression: a renderer freed after another was created deleted the other's framebuffer (mjr_freeContext
    works in the current GL context), so the surviving env's images went dark."""
    import gc

    a = InsertionEnv("two_pin", image_hw=(48, 64))
    obs_a, _ = a.reset(seed=5)
    b = InsertionEnv("two_pin", image_hw=(48, 64))
    del a
    gc.collect()
    obs_b, _ = b.reset(seed=5)
    for cam in ("front", "wrist"):
        np.testing.assert_array_equal(obs_b[cam], obs_a[cam])


def test_usb_is_bit_identical_under_either_collider():
    """The usb plug and socket are boxes (MuJoCo's dedicated box-box collider), so the CCD flag cannot change
    them: a demonstration that slides into the socket along its walls (1 mm off, inside the chamfer) and one
    that jams on its rim (1.5 mm off) give the same states to the last bit. This is what lets a libccd reproduction reuse usb stages
    run before the flag (``reproduce --resume-from``)."""
    from terdagger.experts.scripted import run_scripted_episode

    for offset, ending in (((0.001, 0.0), "success"), ((0.0015, 0.0), "jam")):
        traces = []
        for native in (False, True):
            env = InsertionEnv("usb", cameras=(), native_ccd=native)
            qpos = []
            info = run_scripted_episode(env, seed=3, approach_offset_m=offset,
                                        on_step=lambda *a, e=env: qpos.append(e.robot.data.qpos.copy()))
            traces.append((np.array(qpos), info["termination"]))
            env.close()
        np.testing.assert_array_equal(traces[0][0], traces[1][0])
        assert traces[0][1] == traces[1][1] == ending


def test_loading_a_policy_after_making_an_environment_does_not_crash():
    """Regression: Triton (imported by torchvision through torch._dynamo) segfaulted when it came after the
    first EGL context (its LLVM symbols bound to Mesa's llvmpipe LLVM): a fresh process makes an environment,
    renders, then imports torchvision and the policies."""
    import subprocess
    import sys

    code = ("from terdagger.sim import InsertionEnv\n"
            "env = InsertionEnv('usb', image_hw=(24, 32))\n"
            "obs, _ = env.reset(seed=0)\n"
            "assert obs['front'].std() > 0\n"
            "import torchvision, terdagger.policies\n"
            "print('imported after rendering')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "imported after rendering" in r.stdout, (r.returncode, r.stderr[-2000:])


@pytest.mark.parametrize("field", ["qpos", "qvel"])
def test_nan_in_the_state_ends_the_episode_as_a_fault(field):
    """A NaN in the joint state (as a broken sensor reading would give) latches the controller's fault: the step
    terminates with ``"fault"``, no reward, and the torque sent is a finite stop command. MuJoCo's auto-reset is
    off here: with it, MuJoCo replaces a NaN state by the model's reference pose before the controller sees it."""
    import mujoco

    e = InsertionEnv("usb", cameras=())
    e.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    obs, _ = e.reset(seed=0)
    hold = obs["ee_pose"].copy()
    for _ in range(3):
        obs, _, term, trunc, info = e.step(hold)
        assert not term and not trunc and info["termination"] is None and e.robot.fault is None
    getattr(e.robot.data, field)[1] = np.nan
    obs, reward, term, trunc, info = e.step(hold)
    assert term and not trunc and info["termination"] == "fault" and reward == 0.0 and not info["success"]
    assert e.robot.fault == "non-finite robot state"
    assert np.all(np.isfinite(e.robot.data.ctrl[:7]))  # the stop command, never a NaN torque


def test_a_mujoco_auto_reset_ends_the_episode_as_a_fault():
    """With MuJoCo's auto-reset on (the default), a NaN velocity makes MuJoCo warn and put the arm back at the
    model's reference pose; the episode must not go on from there."""
    e = InsertionEnv("usb", cameras=())
    obs, _ = e.reset(seed=0)
    hold = obs["ee_pose"].copy()
    obs, _, term, _, info = e.step(hold)
    assert not term and e.robot.fault is None
    e.robot.data.qvel[0] = np.nan
    obs, reward, term, trunc, info = e.step(hold)
    assert term and info["termination"] == "fault" and reward == 0.0
    assert e.robot.fault == "unstable simulation: MuJoCo reset the state (bad qvel)"
    e.reset(seed=0)  # a new episode starts clean
    assert e.robot.fault is None
    assert not e.step(hold)[2]


def test_steps_and_insertion_error_are_the_infos_and_an_intervention_restarts_the_budget():
    """The public accessors a real cell implements too: ``steps`` counts the step budget that ``max_steps``
    ends, ``insertion_error()`` is the info's depth and lateral error, ``begin_intervention()`` restarts the
    budget (an episode past its budget times out again only ``max_steps`` steps later)."""
    e = InsertionEnv("usb", cameras=(), max_steps=4)
    obs, info = e.reset(seed=3)
    assert e.steps == 0 and e.insertion_error() == (info["insertion_depth_m"], info["lateral_error_m"])
    for k in range(1, 4):
        obs, _, _, trunc, info = e.step(obs["ee_pose"])
        assert e.steps == k == info["step"] and not trunc
        assert e.insertion_error() == (info["insertion_depth_m"], info["lateral_error_m"])
    e.begin_intervention()
    assert e.steps == 0
    for k in range(1, 5):
        obs, _, _, trunc, info = e.step(obs["ee_pose"])
        assert trunc == (k == 4) and e.steps == k
    assert info["termination"] == "timeout"
    p = info["tip_in_socket_m"]
    np.testing.assert_allclose(e.insertion_error(), (-p[2], np.hypot(p[0], p[1])), rtol=0, atol=1e-15)


def test_joint_friction_opposes_the_joint_velocity_with_the_fr3_frictionloss():
    """``joint_friction=True`` keeps the FR3 model's identified frictionloss (read here from franky-sim's fr3.xml
    itself): while a joint slides, its friction torque is -frictionloss * sign(qdot), exactly; the wrench estimate
    stays the contacts' only (zero in free air), though the constraint forces carry the friction."""
    import importlib.resources

    import mujoco

    from terdagger.sim import Realism

    fr3 = mujoco.MjSpec.from_file(str(importlib.resources.files("franky_sim") / "assets" / "fr3.xml"))
    friction_nm = np.array([fr3.joint(f"fr3_joint{i}").frictionloss for i in range(1, 8)]).ravel()
    assert np.all(friction_nm > 0.2) and friction_nm[0] == pytest.approx(1.137)
    assert not InsertionEnv("usb", cameras=()).model.dof_frictionloss[:7].any()  # off by default
    e = InsertionEnv("usb", cameras=(), realism=Realism.clean(), joint_friction=True)
    np.testing.assert_array_equal(e.model.dof_frictionloss[:7], friction_nm)
    obs, _ = e.reset(seed=0)
    target = obs["ee_pose"].copy()
    target[1:3] += (0.05, -0.05)  # a move of 7 cm: every joint slides for a while
    d, m = e.robot.data, e.model
    sliding = set()
    for _ in range(8):
        obs, *_ = e.step(target)
        rows = np.flatnonzero(d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
        J = d.efc_J[: d.nefc * m.nv].reshape(d.nefc, m.nv)[rows]
        dof = np.argmax(np.abs(J), axis=1)
        np.testing.assert_array_equal(J[np.arange(len(rows)), dof], 1.0)  # one row per dof, unit Jacobian
        tau_friction = np.zeros(m.nv)
        tau_friction[dof] = d.efc_force[rows]
        fast = np.abs(d.qvel[:7]) > 0.02  # [rad/s]: past the friction's smooth zone around zero velocity
        np.testing.assert_allclose(tau_friction[:7][fast], -friction_nm[fast] * np.sign(d.qvel[:7][fast]), atol=1e-9)
        sliding |= set(np.flatnonzero(fast))
        assert d.ncon == 0 and np.abs(d.qfrc_constraint[:7]).max() > 0.2  # the constraints carry the friction ...
        np.testing.assert_allclose(e.robot.contact_joint_torques()[:7], 0.0, atol=1e-12)  # ... the sensor not
        np.testing.assert_allclose(obs["ee_wrench"], 0.0, atol=1e-9)
    assert sliding == set(range(7))


def test_frames_are_the_same_whatever_llvmpipes_thread_count():
    """The renderer sets LP_NUM_THREADS=0 (faster on small frames); the pixels equal those of llvmpipe's own threads."""
    import os
    import subprocess
    import sys

    code = (
        "import hashlib, numpy as np; from terdagger.sim import InsertionEnv; h = hashlib.sha256()\n"
        "for task, hw in (('two_pin', (120, 160)), ('usb', (480, 640))):\n"
        "    env = InsertionEnv(task, image_hw=hw, cameras=('front', 'wrist')); obs, _ = env.reset(seed=5)\n"
        "    for _ in range(5): obs, *_ = env.step(env.target_tcp_pose(-0.01))\n"
        "    [h.update(np.ascontiguousarray(obs[k]).tobytes()) for k in ('front', 'wrist')]; env.close()\n"
        "print(os.environ['LP_NUM_THREADS'], h.hexdigest())"
    ).replace("print(", "import os; print(")
    out = {}
    for n in (None, "2"):
        env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"} | ({} if n is None else {"LP_NUM_THREADS": n})
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        threads, digest = res.stdout.split()[-2:]
        out[threads] = digest
    assert sorted(out) == ["0", "2"] and out["0"] == out["2"]
