"""Run-time wrappers: :func:`load_policy`, :class:`PolicyHandle`, and the two step-by-step runners.

Observations are dicts of numpy arrays (see docs/architecture.md)::

    obs = {"front": (H, W, 3) uint8, "wrist": (H, W, 3) uint8, "ee_pose": (7,), "ee_wrench": (6,)}

Images of another size than the policy's ``image_hw`` are resized inside the model. Inputs are never
modified. Every output is checked: NaN or inf raises :class:`PolicyOutputError` so the runtime can
stop the robot instead of sending a bad target.

Timing (50 Hz control): :class:`BasePolicyRunner` queries the chunk policy every ``n_exec`` = 50 steps
(1 Hz) and executes the first ``n_exec`` poses of each chunk; :class:`ResidualRunner` adds the residual
correction every step.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from terdagger.geometry import pose_interp
from terdagger.policies.checkpoint import PolicyModel, build_model, load_model
from terdagger.policies.config import ChunkPolicyConfig, PolicyConfig, ResidualConfig
from terdagger.policies.cvae import ChunkCVAE
from terdagger.policies.errors import ObservationError, PolicyOutputError
from terdagger.policies.residual import ResidualModel, clip_residual, compose_residual

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChunkPrediction:
    """A predicted chunk: ``poses (n, 7)`` absolute targets (unit quaternions) for steps t+1..t+n,
    ``wrenches (n, 6)`` the wrench expected after each of them (``None`` for act / filic)."""

    poses: np.ndarray
    wrenches: np.ndarray | None


def resolve_device(device: str | torch.device) -> torch.device:
    """``"auto"`` -> ``cuda`` when a GPU is present, else ``cpu``; anything else as given."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _as_array(obs: Mapping[str, Any], key: str, shape: tuple[int, ...], batched: bool) -> np.ndarray:
    if key not in obs:
        raise ObservationError(f"observation has no {key!r} (keys: {sorted(obs)})")
    arr = np.asarray(obs[key])
    want = ("B",) + shape if batched else shape
    if arr.shape[int(batched) :] != shape or arr.ndim != len(want):
        raise ObservationError(f"{key} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ObservationError(f"{key} contains NaN or inf: {arr!r}")
    return arr


def _images(obs: Mapping[str, Any], cameras: tuple[str, ...], batched: bool) -> torch.Tensor:
    imgs = []
    for cam in cameras:
        if cam not in obs:
            raise ObservationError(f"observation has no {cam!r} image (keys: {sorted(obs)})")
        img = np.asarray(obs[cam])
        if img.dtype != np.uint8 or img.ndim != 3 + int(batched) or img.shape[-1] != 3:
            want = "(B, H, W, 3)" if batched else "(H, W, 3)"
            raise ObservationError(f"{cam} must be a uint8 {want} image, got {img.dtype} {img.shape}")
        imgs.append(torch.tensor(img if batched else img[None]))  # a copy: (B, H, W, 3)
    if len({tuple(i.shape) for i in imgs}) != 1:
        raise ObservationError(f"camera images differ in size: {[tuple(i.shape) for i in imgs]}")
    return torch.stack(imgs, dim=1)  # (B, K, H, W, 3)


def _check_finite(name: str, x: torch.Tensor, policy_type: str) -> np.ndarray:
    arr = x.detach().to("cpu", torch.float64).numpy()
    if not np.all(np.isfinite(arr)):
        raise PolicyOutputError(
            f"the {policy_type} policy produced non-finite {name} "
            f"({int((~np.isfinite(arr)).sum())} of {arr.size} values are NaN/inf); "
            "refusing to return a target: stop the robot"
        )
    return arr


class PolicyHandle:
    """A model with its type, config and normaliser, speaking numpy observations.

    Chunk policies (act / filic / base): :meth:`predict_chunk`, :meth:`posterior`, :meth:`reconstruct`.
    Residual policy: :meth:`predict_residual`.
    """

    def __init__(
        self, model: PolicyModel, device: str | torch.device = "cpu", meta: dict[str, Any] | None = None
    ) -> None:
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.meta = dict(meta or {})
        self.clip_count = 0  # residual corrections clipped so far

    @property
    def type(self) -> str:
        return self.config.type

    @property
    def config(self) -> PolicyConfig:
        return self.model.config

    @property
    def normalizer(self):  # -> Normalizer
        return self.model.normalizer

    @property
    def chunk_size(self) -> int:
        return self._require_chunk("chunk_size").chunk_size

    def __repr__(self) -> str:
        return f"PolicyHandle(type={self.type!r}, device={str(self.device)!r}, config={self.config!r})"

    def _require_chunk(self, what: str) -> ChunkPolicyConfig:
        if not isinstance(self.config, ChunkPolicyConfig):
            raise TypeError(f"{what} needs a chunk policy (act, filic, base); this one is {self.type!r}")
        return self.config

    def _state(self, obs: Mapping[str, Any], batched: bool, need_wrench: bool):
        if not isinstance(obs, Mapping):
            raise ObservationError(f"observation must be a mapping of arrays, got {type(obs).__name__}")
        images = _images(obs, self.config.cameras, batched).to(self.device)
        pose = torch.tensor(_as_array(obs, "ee_pose", (7,), batched), dtype=torch.float32, device=self.device)
        if not batched:
            pose = pose[None]  # (1, 7)
        if torch.any(pose[:, 3:].norm(dim=-1) < 0.5):
            raise ObservationError(f"ee_pose quaternion is not unit length: {pose[:, 3:].tolist()}")
        wrench = None
        if need_wrench:
            wrench = torch.tensor(_as_array(obs, "ee_wrench", (6,), batched), dtype=torch.float32, device=self.device)
            wrench = wrench if batched else wrench[None]  # (B, 6)
        return images, pose, wrench

    # -- chunk policies ------------------------------------------------------------------------

    def latent_spread(self, obs: Mapping[str, Any], samples: int = 8, seed: int = 0) -> float:
        """The CVAE's own uncertainty at ``obs`` [m]: the chunk decoded with ``samples`` latents ``z ~ N(0, I)``
        (seeded; the prior its KL term pulls the posterior toward) instead of ``z = 0``; the std over samples of the
        chunk's positions, averaged over steps and x, y, z. Near 0 where the latent carries nothing (the
        demonstrations agree, or the decoder ignores it)."""
        cfg = self._require_chunk("latent_spread")
        if samples < 2:
            raise ValueError(f"latent_spread needs samples >= 2, got {samples}")
        model = cast(ChunkCVAE, self.model)
        images, pose, wrench = self._state(obs, batched=False, need_wrench=cfg.wrench_input)
        z = torch.randn(samples, cfg.latent_dim, generator=torch.Generator().manual_seed(seed)).to(self.device)

        def rep(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.expand(samples, *x.shape[1:])

        with torch.inference_mode():
            poses, _ = model.predict(cast(torch.Tensor, rep(images)), cast(torch.Tensor, rep(pose)), rep(wrench), z=z)
        positions = _check_finite("poses", poses, self.type)[..., :3]  # (samples, n, 3)
        return float(positions.std(axis=0).mean())

    def predict_chunks(self, obs: Mapping[str, Any]) -> ChunkPrediction:
        """Batched :meth:`predict_chunk`: arrays with a leading batch axis -> ``(B, n, 7)``, ``(B, n, 6)``."""
        return self._predict(obs, batched=True)

    def predict_chunk(self, obs: Mapping[str, Any]) -> ChunkPrediction:
        """Next ``n`` absolute poses ``(n, 7)`` and (base) wrenches ``(n, 6)`` from one observation."""
        return self._predict(obs, batched=False)

    def _predict(self, obs: Mapping[str, Any], batched: bool) -> ChunkPrediction:
        cfg = self._require_chunk("predict_chunk")
        model = cast(ChunkCVAE, self.model)  # a chunk config's model
        images, pose, wrench = self._state(obs, batched, need_wrench=cfg.wrench_input)
        with torch.inference_mode():
            poses, wrenches = model.predict(images, pose, wrench)  # (B, n, 7), (B, n, 6) | None
        p = _check_finite("poses", poses, self.type)
        w = _check_finite("wrenches", wrenches, self.type) if wrenches is not None else None
        return ChunkPrediction(p if batched else p[0], (w if batched or w is None else w[0]))

    def _chunks(self, action_chunk: Any, wrench_chunk: Any | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        cfg = self._require_chunk("posterior")
        n = cfg.chunk_size
        a = np.asarray(action_chunk, dtype=np.float64)
        if a.shape != (n, 7) or not np.all(np.isfinite(a)):
            raise ObservationError(f"action_chunk must be a finite ({n}, 7) array of poses, got {a.shape}")
        w_t = None
        if cfg.wrench_in_posterior:
            if wrench_chunk is None:
                raise ObservationError(f"the {self.type} policy's posterior needs wrench_chunk ({n}, 6)")
            w = np.asarray(wrench_chunk, dtype=np.float64)
            if w.shape != (n, 6) or not np.all(np.isfinite(w)):
                raise ObservationError(f"wrench_chunk must be a finite ({n}, 6) array, got {w.shape}")
            w_t = torch.tensor(w, dtype=torch.float32, device=self.device)[None]  # (1, n, 6)
        return torch.tensor(a, dtype=torch.float32, device=self.device)[None], w_t  # (1, n, 7)

    def posterior(
        self, obs: Mapping[str, Any], action_chunk: Any, wrench_chunk: Any | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """CVAE posterior ``(mu, logvar)``, each ``(latent_dim,)``, of a chunk that starts at ``obs``.

        ``action_chunk (n, 7)``: the targets A_t..A_{t+n-1} sent from this step on; ``wrench_chunk
        (n, 6)``: the wrench measured after each of them (base only; act / filic do not encode it and
        ignore it).
        """
        a, w = self._chunks(action_chunk, wrench_chunk)  # (checks the policy is a chunk policy)
        model = cast(ChunkCVAE, self.model)  # a chunk config's model
        _, pose, _ = self._state(obs, batched=False, need_wrench=False)
        with torch.inference_mode():
            mu, logvar = model.posterior(pose, a, torch.zeros(a.shape[:2], dtype=torch.bool, device=self.device), w)
        return _check_finite("mu", mu, self.type)[0], _check_finite("logvar", logvar, self.type)[0]

    def reconstruct(self, obs: Mapping[str, Any], action_chunk: Any, wrench_chunk: Any | None = None) -> np.ndarray:
        """Decode with ``z`` = posterior mean of (``action_chunk``, ``wrench_chunk``): poses ``(n, 7)``."""
        cfg = self._require_chunk("reconstruct")
        model = cast(ChunkCVAE, self.model)  # a chunk config's model
        mu, _ = self.posterior(obs, action_chunk, wrench_chunk)
        images, pose, wrench = self._state(obs, batched=False, need_wrench=cfg.wrench_input)
        with torch.inference_mode():
            z = torch.tensor(mu, dtype=torch.float32, device=self.device)[None]  # (1, L)
            poses, _ = model.predict(images, pose, wrench, z=z)
        return _check_finite("poses", poses, self.type)[0]

    # -- residual policy -----------------------------------------------------------------------

    def predict_residual(self, obs: Mapping[str, Any], next_base_action: Any) -> np.ndarray:
        """Bounded correction ``[dp (3) m, dr (3) rad]`` for the base target ``next_base_action (7,)``."""
        return self._bound(self.raw_residual(obs, next_base_action))

    def predict_residuals(self, obs: Mapping[str, Any], next_base_actions: Any) -> tuple[np.ndarray, np.ndarray]:
        """Batched :meth:`predict_residual`: observations with a leading batch axis and ``next_base_actions
        (B, 7)`` -> bounded corrections ``(B, 6)`` and whether each row was clipped ``(B,)`` bool."""
        raw = self.raw_residuals(obs, next_base_actions)  # (B, 6)
        rows, clipped = [], []
        for r in raw:
            before = self.clip_count
            rows.append(self._bound(r))
            clipped.append(self.clip_count > before)
        return np.stack(rows), np.array(clipped, dtype=bool)

    def raw_residual(self, obs: Mapping[str, Any], next_base_action: Any) -> np.ndarray:
        """The residual model's unbounded output ``(6,)`` (checked finite) for ``next_base_action (7,)``."""
        return self._raw(obs, next_base_action, batched=False)[0]

    def raw_residuals(self, obs: Mapping[str, Any], next_base_actions: Any) -> np.ndarray:
        """Batched :meth:`raw_residual`: ``(B, ...)`` observations, ``(B, 7)`` base targets -> ``(B, 6)``."""
        return self._raw(obs, next_base_actions, batched=True)

    def _raw(self, obs: Mapping[str, Any], next_base_action: Any, batched: bool) -> np.ndarray:
        cfg = self.config
        if not isinstance(cfg, ResidualConfig):
            raise TypeError(f"predict_residual needs a residual policy; this one is {self.type!r}")
        model = cast(ResidualModel, self.model)  # a residual config's model
        images, pose, _ = self._state(obs, batched=batched, need_wrench=False)
        base = np.asarray(next_base_action, dtype=np.float64)
        want = (pose.shape[0], 7) if batched else (7,)
        if base.shape != want or not np.all(np.isfinite(base)):
            raise ObservationError(f"next_base_action must be a finite {want} pose array, got {base!r}")
        base_t = torch.tensor(base if batched else base[None], dtype=torch.float32, device=self.device)  # (B, 7)
        with torch.inference_mode():
            r = model.predict(images, pose, base_t)  # (B, 6)
        return _check_finite("residual", r, self.type)

    def _bound(self, raw: np.ndarray) -> np.ndarray:
        """``raw`` clipped to the config's ``max_dp_m`` / ``max_dr_rad``; clips are counted and logged."""
        cfg = self.config
        if not isinstance(cfg, ResidualConfig):  # (its callers' raw residuals already checked it)
            raise TypeError(f"predict_residual needs a residual policy; this one is {self.type!r}")
        bounded, clipped = clip_residual(raw, cfg.max_dp_m, cfg.max_dr_rad)
        if clipped:
            self.clip_count += 1
            if self.clip_count == 1 or self.clip_count % 50 == 0:
                log.warning(
                    "residual clipped to |dp| <= %.4g m, |dr| <= %.4g rad (raw |dp| = %.4g m, "
                    "|dr| = %.4g rad; %d clips so far)",
                    cfg.max_dp_m,
                    cfg.max_dr_rad,
                    np.linalg.norm(raw[:3]),
                    np.linalg.norm(raw[3:]),
                    self.clip_count,
                )
        return bounded


class ResidualEnsemble(PolicyHandle):
    """Several residual policies as one: ``dA = clip(mean_m dA_m)`` (the members' unbounded outputs averaged,
    then bounded once with the first member's limits). Not in the paper: independently trained residuals
    disagree in closed loop far more than their losses do, and the mean is less seed-dependent than a member.
    """

    def __init__(self, members: Sequence[PolicyHandle]) -> None:
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 residual policies, got {len(members)}")
        first = members[0].config
        for i, m in enumerate(members):
            if not isinstance(m.config, ResidualConfig):
                raise TypeError(f"ensemble member {i} is a {m.type!r} policy, not a residual")
            if (tuple(m.config.cameras), tuple(m.config.image_hw)) != (tuple(first.cameras), tuple(first.image_hw)):
                raise ValueError(
                    f"ensemble member {i} reads cameras {m.config.cameras} at {m.config.image_hw}, "
                    f"member 0 {first.cameras} at {first.image_hw}"
                )
        super().__init__(members[0].model, members[0].device, meta={"ensemble": [m.meta for m in members]})
        self.members = members

    def __repr__(self) -> str:
        return f"ResidualEnsemble({len(self.members)} residual policies)"

    def raw_residual(self, obs: Mapping[str, Any], next_base_action: Any) -> np.ndarray:
        return np.mean([m.raw_residual(obs, next_base_action) for m in self.members], axis=0)

    def raw_residuals(self, obs: Mapping[str, Any], next_base_actions: Any) -> np.ndarray:
        return np.mean([m.raw_residuals(obs, next_base_actions) for m in self.members], axis=0)  # (B, 6)


def build_policy(config: PolicyConfig, device: str | torch.device = "cpu") -> PolicyHandle:
    """An untrained policy (random weights, identity normalisation) for ``config``."""
    return PolicyHandle(build_model(config), device)


def load_policy(
    path: str | Path,
    device: str | torch.device = "cpu",
    config: PolicyConfig | None = None,
    expect_type: str | None = None,
) -> PolicyHandle:
    """Load a checkpoint written by ``terdagger train``; ``config`` / ``expect_type`` must match it.

    Raises :class:`~terdagger.policies.errors.CheckpointError` (or its subclass
    ``CheckpointMismatchError``) with the reason when the file is foreign or mismatched.
    """
    dev = resolve_device(device)
    model, ckpt = load_model(path, dev, config=config, expect_type=expect_type)
    return PolicyHandle(model, dev, meta=ckpt.get("meta"))


def load_residual(paths: str | Path | Sequence[str | Path], device: str | torch.device = "cpu") -> PolicyHandle:
    """One residual checkpoint, or several as a :class:`ResidualEnsemble`."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    handles = [load_policy(p, device, expect_type="residual") for p in paths]
    if not handles:
        raise ValueError("no residual checkpoint given")
    return handles[0] if len(handles) == 1 else ResidualEnsemble(handles)


class BasePolicyRunner:
    """Receding-horizon execution of a chunk policy: query every ``n_exec`` steps, execute its first
    ``n_exec`` poses.

    ``step(obs) -> (action (7,), pred_wrench (6,) | None)``. ``pred_wrench`` is the wrench the policy
    predicted for the *current* step (to compare with ``obs["ee_wrench"]``): element ``k-1`` of the
    chunk queried ``k`` steps ago; at a re-query step it comes from the previous chunk. It is ``None``
    for act / filic and at the very first step after :meth:`reset` (nothing was predicted for it).

    ``seam_blend_steps`` (not in the paper; 0 = off, the paper's execution): a new chunk need not start where
    the old one was heading, and the target then jumps at the seam (the J^T impedance law turns a vertical
    jump into a sideways one, docs/history.md). With ``B > 0`` the first ``B``
    poses of each new chunk are blended with what the old chunk predicted for the same steps (its poses
    ``n_exec .. n_exec + B - 1``, which it has when ``n_exec + B <= chunk_size``)::

        A_i = (1 - w_i) A_old,i + w_i A_new,i,   w_i = (i + 1) / (B + 1),   i = 0 .. B - 1

    positions linearly, orientations along the geodesic (slerp). ``pred_wrench`` is not blended.
    """

    def __init__(self, policy: PolicyHandle, n_exec: int = 50, seam_blend_steps: int = 0) -> None:
        cfg = policy._require_chunk("BasePolicyRunner")
        if not isinstance(n_exec, int) or not 1 <= n_exec <= cfg.chunk_size:
            raise ValueError(f"n_exec must be an int in [1, chunk_size={cfg.chunk_size}], got {n_exec!r}")
        if not isinstance(seam_blend_steps, int) or not 0 <= seam_blend_steps <= cfg.chunk_size - n_exec:
            raise ValueError(
                f"seam_blend_steps must be an int in [0, chunk_size - n_exec = {cfg.chunk_size - n_exec}] "
                f"(the old chunk's poses past n_exec it blends with), got {seam_blend_steps!r}"
            )
        self.policy = policy
        self.n_exec = n_exec
        self.seam_blend_steps = seam_blend_steps
        self.reset()

    def reset(self) -> None:
        self.chunk: ChunkPrediction | None = None
        self.k = 0  # steps executed from the current chunk
        self.t = 0  # steps since reset
        self.queried = False  # whether the last step queried the policy
        self._old_tail: np.ndarray | None = None  # the old chunk's poses for the new chunk's first steps

    @property
    def needs_chunk(self) -> bool:
        """Whether the next :meth:`step` queries the policy (a re-plan step)."""
        return self.chunk is None or self.k >= self.n_exec

    def step(
        self, obs: Mapping[str, Any], chunk: ChunkPrediction | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """One 50 Hz step. ``chunk``: at a re-plan step (:attr:`needs_chunk`), the policy's prediction for
        ``obs`` computed by the caller (a batched query, ``terdagger.policies.batched``); None: query here."""
        pred_wrench = None
        if self.needs_chunk:
            old = self.chunk
            if old is not None and old.wrenches is not None:
                pred_wrench = old.wrenches[self.k - 1].copy()  # previous chunk's prediction for now
            self._old_tail = (
                old.poses[self.k : self.k + self.seam_blend_steps]
                if old is not None and self.seam_blend_steps
                else None
            )
            self.chunk = self.policy.predict_chunk(obs) if chunk is None else chunk
            self.k = 0
            self.queried = True
        else:
            self.queried = False
            assert self.chunk is not None  # (needs_chunk is False)
            if self.chunk.wrenches is not None:
                pred_wrench = self.chunk.wrenches[self.k - 1].copy()
        action = self.chunk.poses[self.k].copy()
        if self._old_tail is not None and self.k < len(self._old_tail):
            action = pose_interp(self._old_tail[self.k], action, (self.k + 1) / (len(self._old_tail) + 1))
        self.k += 1
        self.t += 1
        return action, pred_wrench


@dataclass(frozen=True)
class ResidualStep:
    action: np.ndarray  # (7,) executed target: base_action composed with residual
    base_action: np.ndarray  # (7,) A_hat_{t+1}
    residual: np.ndarray  # (6,) bounded [dp m, dr rad]; zeros without a residual policy
    pred_wrench: np.ndarray | None  # (6,) the base policy's prediction for the current step


class ResidualRunner:
    """Base runner plus a residual correction every step: ``A_exec = apply_residual(A_hat, dA)``.

    Without a residual policy (``residual=None``) it executes the base actions unchanged.
    """

    def __init__(self, base: BasePolicyRunner, residual: PolicyHandle | None = None) -> None:
        if residual is not None and not isinstance(residual.config, ResidualConfig):
            raise TypeError(f"residual must be a residual policy, got {residual.type!r}")
        if residual is not None and tuple(residual.config.cameras) != tuple(base.policy.config.cameras):
            log.info(
                "residual cameras %s differ from base cameras %s", residual.config.cameras, base.policy.config.cameras
            )
        self.base = base
        self.residual = residual

    def reset(self) -> None:
        self.base.reset()

    def step(self, obs: Mapping[str, Any]) -> ResidualStep:
        base_action, pred_wrench = self.base.step(obs)
        if self.residual is None:
            r = np.zeros(6)
        else:
            r = self.residual.predict_residual(obs, base_action)
        return ResidualStep(compose_residual(base_action, r), base_action, r, pred_wrench)
