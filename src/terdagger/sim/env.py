"""Gymnasium environment: one insertion task on the simulated FR3.

Action: the absolute target TCP pose ``[x, y, z, qw, qx, qy, qz]`` at 50 Hz; each step runs the impedance
controller for 20 physics steps of 1 ms. Observation (a dict): ``front``, ``wrist`` RGB images (uint8, HxWx3),
``ee_pose`` (7), ``ee_wrench`` (6, the estimate ``pinv(J^T) tau_ext``), ``joint_pos``, ``joint_vel``,
``joint_torque`` (7). Privileged state for experts and evaluation only is in ``info``.

Termination (``info["termination"]``): ``"success"`` (plug tip deeper than the task's success depth, within
``success_lateral_m`` of the socket axis: the plug is in the holes, not down beside the socket block),
``"jam"`` (the estimated force above ``jam_force_n`` for ``jam_hold_steps`` steps), ``"fault"`` (the controller
stopped on a fault, or the robot refused the action: non-finite, or more than 5 cm outside the workspace box, the
rule of the real robot, ``terdagger.robots.safety``) — all ``terminated``; ``"timeout"`` after ``max_steps`` —
``truncated``.
"""

from __future__ import annotations

from functools import lru_cache

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.utils import seeding

from terdagger.control import ImpedanceGains, SafetyLimits
from terdagger.env_contract import EpisodeClock
from terdagger.geometry import quat_conj, quat_exp, quat_mul, quat_rotate, quat_to_mat
from terdagger.robots.safety import TargetRefused
from terdagger.seeds import SOCKET_BINS, socket_bin
from terdagger.sim.render import CameraRenderer
from terdagger.sim.robot import SimRobot, solve_ik
from terdagger.sim.scene import build_model
from terdagger.sim.sensors import ImageNoise, JointTorqueSensor
from terdagger.sim.tasks import Realism, TaskSpec, get_task

POLICY_DT_S = 0.02  # 50 Hz
CONTROL_STEPS_PER_ACTION = 20  # 1 kHz
Q_NOMINAL = np.array([0.0, 1.0, 0.0, 0.0])  # TCP orientation: z down, x along world x (180 deg about x)
HOME_Q = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853])
CAMERAS = ("front", "wrist")


@lru_cache(maxsize=16)
def _start_q(task: TaskSpec) -> tuple[float, ...]:
    model = build_model(task)
    pose = np.array([task.socket_x_m, 0.0, task.socket_height_m + task.start_height_m, *Q_NOMINAL])
    return tuple(solve_ik(model, pose, HOME_Q))


def draw_socket_y(rng: np.random.Generator, task: TaskSpec, bin_: int | None = None) -> float:
    """The paper's variation, the socket's y in the task's range [m]: uniform in bin ``bin_`` of
    ``seeds.SOCKET_BINS`` equal bins (stratified by the seed, ``seeds.socket_bin``), or over the whole range
    when ``bin_`` is None. An episode's first draw: one uniform number either way."""
    lo, hi = task.socket_y_range_m
    u = float(rng.uniform())
    if bin_ is None:
        return lo + (hi - lo) * u
    return lo + (hi - lo) * (bin_ + u) / SOCKET_BINS


def socket_y_for_seed(task: TaskSpec, seed: int) -> float:
    """Where ``InsertionEnv.reset(seed=seed)`` puts the socket along y [m], without building the scene (so a
    finished evaluation's seeds say where each trial's socket was)."""
    return draw_socket_y(seeding.np_random(seed)[0], task, socket_bin(seed))


def workspace_limits(task: TaskSpec) -> SafetyLimits:
    """Workspace box around the cell: the target never goes below the hole floors or far from the socket."""
    lo = np.array(
        [task.socket_x_m - 0.2, task.socket_y_range_m[0] - 0.15, task.socket_height_m - task.hole_depth_m - 0.003]
    )
    hi = np.array([task.socket_x_m + 0.2, task.socket_y_range_m[1] + 0.15, task.socket_height_m + 0.45])
    return SafetyLimits(workspace_lo_m=lo, workspace_hi_m=hi)


class InsertionEnv(EpisodeClock, gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: str | TaskSpec = "usb",
        image_hw: tuple[int, int] = (120, 160),
        render_quality: str = "fast",
        cameras: tuple[str, ...] = CAMERAS,
        realism: Realism | None = None,
        gains: ImpedanceGains | None = None,
        joint_friction: bool = False,
        native_ccd: bool = False,
        max_steps: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.task = get_task(task) if isinstance(task, str) else task
        self.realism = self.task.realism if realism is None else realism
        for cam in cameras:
            if cam not in CAMERAS:
                raise ValueError(f"unknown camera {cam!r}; valid: {', '.join(CAMERAS)}")
        self.cameras = tuple(cameras)
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.max_steps = self.task.max_steps if max_steps is None else int(max_steps)
        self.gains = gains or ImpedanceGains.isotropic()
        self.render_mode = render_mode
        self.model = build_model(self.task, joint_friction=joint_friction, native_ccd=native_ccd)
        self.q_start = np.array(_start_q(self.task))
        self.robot = SimRobot(
            self.model,
            self.gains,
            workspace_limits(self.task),
            filter_hz=self.realism.torque_filter_hz,
            q_nullspace=self.q_start,
            quat_ref=Q_NOMINAL,
        )
        self.renderer = (
            CameraRenderer(self.model, *self.image_hw, quality=render_quality, cameras=self.cameras or CAMERAS)
            if (cameras or render_mode)
            else None
        )
        m = self.model
        self._plug_body = m.body("plug").id
        self._socket_mocap = m.body_mocapid[m.body("socket").id]
        self._socket_body = m.body("socket").id
        self._tip_site = m.site("plug_tip").id
        self._plug_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == self._plug_body}
        self._nominal = {
            "plug_pos": m.body_pos[self._plug_body].copy(),
            "plug_quat": m.body_quat[self._plug_body].copy(),
            "cam_pos": m.cam_pos.copy(),
            "cam_quat": m.cam_quat.copy(),
            "light_dir": m.light_dir.copy(),
            "light_diffuse": m.light_diffuse.copy(),
            "mat_rgba": m.mat_rgba.copy(),
        }
        H, W = self.image_hw
        spaces: dict[str, gym.spaces.Space] = {cam: gym.spaces.Box(0, 255, (H, W, 3), np.uint8) for cam in self.cameras}
        f64 = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)  # noqa: E731
        spaces.update(ee_pose=f64(7), ee_wrench=f64(6), joint_pos=f64(7), joint_vel=f64(7), joint_torque=f64(7))
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(
            np.array([*self.robot.controller.limits.workspace_lo_m, -1, -1, -1, -1]),
            np.array([*self.robot.controller.limits.workspace_hi_m, 1, 1, 1, 1]),
            dtype=np.float64,
        )
        self._steps = 0
        self._jam_count = 0
        self._max_pen = 0.0
        self._noise_rng = np.random.default_rng(0)
        self._image_noise = ImageNoise(self._noise_rng, 0.0, (*self.image_hw, 3))
        self.socket_pose = np.zeros(7)

    # --- episode set-up -----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"socket_y_m", "socket_yaw_rad"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: socket_y_m, socket_yaw_rad")
        rng, R, m, nom = self.np_random, self.realism, self.model, self._nominal
        y = draw_socket_y(
            rng, self.task, socket_bin(seed)
        )  # drawn even when an option sets it: the later draws stay the seed's
        y = float(options.get("socket_y_m", y))
        yaw = float(
            options.get("socket_yaw_rad", rng.uniform(-R.socket_yaw_rad, R.socket_yaw_rad) if R.socket_yaw_rad else 0.0)
        )
        q_sock = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        self.socket_pose = np.array([self.task.socket_x_m, y, self.task.socket_height_m, *q_sock])
        m.body_pos[self._plug_body] = nom["plug_pos"]
        m.body_quat[self._plug_body] = nom["plug_quat"]
        if R.plug_offset_m:
            m.body_pos[self._plug_body][:2] += rng.uniform(-R.plug_offset_m, R.plug_offset_m, 2)
        m.cam_pos[:] = nom["cam_pos"]
        m.cam_quat[:] = nom["cam_quat"]
        front = m.camera("front").id
        if R.camera_jitter_m:
            m.cam_pos[front] += rng.uniform(-R.camera_jitter_m, R.camera_jitter_m, 3)
        if R.camera_jitter_rad:
            m.cam_quat[front] = quat_mul(
                nom["cam_quat"][front], quat_exp(rng.uniform(-R.camera_jitter_rad, R.camera_jitter_rad, 3))
            )
        m.light_dir[:] = nom["light_dir"]
        m.light_diffuse[:] = nom["light_diffuse"]
        if R.lighting:
            d = nom["light_dir"] + rng.uniform(-0.4, 0.4, nom["light_dir"].shape)
            m.light_dir[:] = d / np.linalg.norm(d, axis=1, keepdims=True)
            m.light_diffuse[:] = nom["light_diffuse"] * rng.uniform(0.6, 1.4, (len(d), 1))
        m.mat_rgba[:] = nom["mat_rgba"]
        if R.texture:
            m.mat_rgba[:, :3] = np.clip(nom["mat_rgba"][:, :3] + rng.uniform(-0.15, 0.15, (m.nmat, 3)), 0, 1)
        self._noise_rng = np.random.default_rng(rng.integers(2**63))
        self._image_noise = ImageNoise(self._noise_rng, R.image_noise_std, (*self.image_hw, 3))
        self.robot.sensor = (
            JointTorqueSensor(self._noise_rng, R.torque_noise_std_nm, R.torque_bias_drift_nm, R.torque_bias_max_nm)
            if (R.torque_noise_std_nm or R.torque_bias_drift_nm)
            else None
        )
        self.robot.set_gains(self.gains)
        self.robot.data.mocap_pos[self._socket_mocap] = self.socket_pose[:3]
        self.robot.data.mocap_quat[self._socket_mocap] = q_sock
        self.robot.reset_joints(self.q_start)
        self.robot.data.mocap_pos[self._socket_mocap] = self.socket_pose[:3]
        self.robot.data.mocap_quat[self._socket_mocap] = q_sock
        mujoco.mj_forward(self.model, self.robot.data)
        self._target_pose = self.target_tcp_pose()  # rigid plug: constant over the episode
        self._steps = 0
        self._jam_count = 0
        self._max_pen = 0.0
        return self._observation(), self._info(termination=None, clipped=False)

    # --- stepping -----------------------------------------------------------------------------------------
    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,):
            raise ValueError(f"action must have shape (7,) [x, y, z, qw, qx, qy, qz], got {action.shape}")
        try:
            clipped = self.robot.set_target(action).clipped
        except TargetRefused:  # the robot latched a fault: this step ends the episode as "fault"
            clipped = False
        for _ in range(CONTROL_STEPS_PER_ACTION):
            self.robot.control_step()
            if self.robot.data.ncon:
                self._max_pen = max(self._max_pen, self._penetration())
        self.robot.check_auto_reset()
        self._steps += 1
        obs = self._observation()
        p_socket_tip = self._tip_in_socket()
        depth, lateral = self._depth_lateral(p_socket_tip)
        jammed = self._jammed(obs["ee_wrench"], self.task)
        termination = None
        if self.robot.fault is not None:
            termination = "fault"
        elif depth >= self.task.success_depth_m and lateral <= self.task.success_lateral_m:
            termination = "success"
        elif jammed:
            termination = "jam"
        elif self._steps >= self.max_steps:
            termination = "timeout"
        info = self._info(termination, clipped, p_socket_tip)
        reward = 1.0 if termination == "success" else 0.0
        terminated = termination in ("success", "jam", "fault")
        truncated = termination == "timeout"
        return obs, reward, terminated, truncated, info

    # --- observation and privileged state -----------------------------------------------------------------
    def _observation(self) -> dict:
        s = self.robot.read_state()
        obs = {}
        if self.cameras:
            if self.renderer is None:
                raise RuntimeError("InsertionEnv is closed: its camera renderer is gone")
            images = self.renderer.render_all(self.robot.data)
            for cam in self.cameras:
                obs[cam] = self._image_noise(images[cam])
        obs.update(ee_pose=s.ee_pose, ee_wrench=s.ee_wrench, joint_pos=s.q, joint_vel=s.dq, joint_torque=s.tau_j_nm)
        return obs

    def plug_tip_pose(self) -> np.ndarray:
        d = self.robot.data
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, d.site_xmat[self._tip_site])
        return np.concatenate([d.site_xpos[self._tip_site], q])

    def _tip_in_socket(self) -> np.ndarray:
        """p_socket_tip [m]: the plug tip in the socket frame (z up from the top face)."""
        # p_socket_tip = R_world_socket^T (p_world_tip - p_world_socket); the socket is a mocap body, so its
        # rotation matrix is MuJoCo's (mj_forward at reset), no quaternion maths per step
        d = self.robot.data
        R_world_socket = d.xmat[self._socket_body].reshape(3, 3)
        return R_world_socket.T @ (d.site_xpos[self._tip_site] - self.socket_pose[:3])

    @staticmethod
    def _depth_lateral(p_socket_tip: np.ndarray) -> tuple[float, float]:
        return float(-p_socket_tip[2]), float(np.hypot(p_socket_tip[0], p_socket_tip[1]))

    def insertion_error(self) -> tuple[float, float]:
        """Privileged: (depth of the plug tip below the socket top [m], lateral error in the socket plane [m]),
        the same numbers as ``info["insertion_depth_m"]`` and ``info["lateral_error_m"]``, now."""
        return self._depth_lateral(self._tip_in_socket())

    def target_tcp_pose(self, depth_m: float = 0.0) -> np.ndarray:
        """Privileged: the TCP pose that puts the real plug tip ``depth_m`` below the socket top, aligned."""
        d = self.robot.data
        tcp = self.robot.tcp_site
        R_tcp = d.site_xmat[tcp].reshape(3, 3)
        tip = self.plug_tip_pose()
        q_tcp = self.robot.tcp_pose()[3:]
        # T_tcp_tip (rigid): p = R_tcp^T (p_tip - p_tcp), q = conj(q_tcp) q_tip
        p_rel = R_tcp.T @ (tip[:3] - d.site_xpos[tcp])
        q_rel = quat_mul(quat_conj(q_tcp), tip[3:])
        q_tip_des = quat_mul(self.socket_pose[3:], Q_NOMINAL)
        p_tip_des = self.socket_pose[:3] + quat_rotate(self.socket_pose[3:], [0.0, 0.0, -depth_m])
        q_tcp_des = quat_mul(q_tip_des, quat_conj(q_rel))
        p_tcp_des = p_tip_des - quat_to_mat(q_tcp_des) @ p_rel
        if q_tcp_des @ Q_NOMINAL < 0:
            q_tcp_des = -q_tcp_des
        return np.concatenate([p_tcp_des, q_tcp_des])

    def contact_wrench(self) -> np.ndarray:
        """Ground truth: the wrench all contacts apply on the plug, about the TCP, in the world frame (6,)."""
        m, d = self.model, self.robot.data
        p_tcp = d.site_xpos[self.robot.tcp_site]
        w = np.zeros(6)
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            on1, on2 = c.geom1 in self._plug_geoms, c.geom2 in self._plug_geoms
            if on1 == on2:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            f_world = c.frame.reshape(3, 3).T @ f6[:3]  # force of geom1 on geom2
            if on1:
                f_world = -f_world
            w[:3] += f_world
            w[3:] += np.cross(c.pos - p_tcp, f_world)
        return w

    def _penetration(self) -> float:
        d = self.robot.data
        return max(0.0, -float(d.contact.dist.min())) if d.ncon else 0.0

    def _info(self, termination: str | None, clipped: bool, p_socket_tip: np.ndarray | None = None) -> dict:
        p_socket_tip = self._tip_in_socket() if p_socket_tip is None else p_socket_tip
        depth, lateral = self._depth_lateral(p_socket_tip)
        return {
            "success": termination == "success",
            "termination": termination,
            "insertion_depth_m": depth,
            "lateral_error_m": lateral,
            "tip_in_socket_m": p_socket_tip,
            "contact_wrench": self.contact_wrench(),
            "socket_pose": self.socket_pose.copy(),
            "target_pose": self._target_pose.copy(),
            "plug_tip_pose": self.plug_tip_pose(),
            "target_clipped": clipped,
            "max_penetration_m": self._max_pen,
            "step": self._steps,
        }

    def render(self):
        if self.renderer is None:
            return None
        images = self.renderer.render_all(self.robot.data)
        return np.concatenate([images[c] for c in self.renderer.cameras], axis=1)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def make_env(task: str = "usb", **kwargs) -> InsertionEnv:
    return InsertionEnv(task, **kwargs)
