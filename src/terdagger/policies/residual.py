"""Residual policy: a small transformer encoder that outputs a bounded pose correction.

    tokens = [CLS, Linear(x_t), Linear(A_hat_{t+1}), image tokens (one shared backbone)]   # (B, 3+Si, D)
    out    = encoder(tokens + pos)  (2 layers, D = 256, 8 heads)                            # (B, 3+Si, D)
    dA     = Linear(out[:, 0]) * residual_scale  = [dp (3) m, dr (3) rad]                   # (B, 6)
             (``head_hidden > 0``: Linear -> GELU -> Linear instead of the one Linear; not in the paper)

The output layer is zero-initialised, so an untrained residual returns exactly ``dA = 0``.
With ``aux_offset_weight > 0`` (not in the paper) a second head on the same ``out[:, 0]`` predicts the
lateral offset ``p^h_end,xy - A_hat_xy`` of the correction's end pose, scaled like ``dp_xy``; its L1 loss,
times the weight, is added to the residual's. The executed residual never reads it, unless ``gated_offset`` (not in the paper):

    dA_xy = head_xy + g * aux_xy,   g = sigmoid(Linear(out[:, 0]))  in [0, 1]                  # (B, 2), (B, 1)

with ``g`` also supervised by the sample's region (pre 0, human / post 1; binary cross entropy), or with
``gated_offset_mode="replace"``

    dA_xy = (1 - g) * head_xy + g * aux_xy                                                     # (B, 2)

where the residual L1 trains the head alone (``g`` and ``aux`` detached in it; they keep their own losses).
With ``aux_offset_anchor="current"`` the auxiliary head predicts the offset from the current pose instead,
``e = p^h_end,xy - x_t,xy`` (which only the images show: the proprioceptive inputs give no shortcut to it), and
the gated term adds the rest of the offset from A_hat exactly, ``aux_xy = (x_t,xy - A_hat_xy) + e_hat``.
With ``base_action_noise_m > 0`` (not in the paper) training perturbs the base action of every non-pre
sample, ``A_hat' = A_hat + delta``, ``dA' = dA - delta`` with ``delta ~ N(0, sigma^2 I_3)`` [m]
(:func:`perturb_base_action`): the same commanded pose, reached from another base action.
With ``position_anchor="current"`` (not in the paper) the head's position is relative to the current pose,
``dp' = (A_hat_p + dp) - x_t,p`` (:func:`anchor_residual`), and :meth:`ResidualModel.predict` turns it back
into ``dp`` (:func:`unanchor_residual`), so the runtime, the bound and ensembles see the usual residual;
an untrained one then holds the current position (``dA_p = x_t,p - A_hat_p``).
Composition (world frame): ``p = p_base + dp``, ``q = exp(dr) * q_base`` (:func:`compose_residual`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from terdagger import geometry
from terdagger.policies.backbones import ImageTokenizer
from terdagger.policies.config import ResidualConfig
from terdagger.policies.cvae import _encoder
from terdagger.policies.normalization import Normalizer


class ResidualModel(nn.Module):
    def __init__(self, config: ResidualConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        d = c.d_model
        self.normalizer = Normalizer()
        self.images = ImageTokenizer(c.backbone, c.cnn_channels, len(c.cameras), d, c.image_hw, shared=True)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pose_proj = nn.Linear(7, d)
        self.action_proj = nn.Linear(7, d)
        self.state_pos = nn.Parameter(torch.randn(3, d) * 0.02)  # (3, D)
        self.encoder = _encoder(d, c.n_heads, c.dim_feedforward, c.dropout, c.n_layers)
        out = nn.Linear(d if c.head_hidden == 0 else c.head_hidden, 6)
        nn.init.zeros_(out.weight)
        nn.init.zeros_(out.bias)
        self.head = out if c.head_hidden == 0 else nn.Sequential(nn.Linear(d, c.head_hidden), nn.GELU(), out)
        self.aux_head = nn.Linear(d, 2) if c.aux_offset_weight > 0 else None
        self.gate_head = nn.Linear(d, 1) if c.gated_offset else None

    def _encode(self, images: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor) -> torch.Tensor:
        """Raw inputs ``(B, K, ...), (B, 7), (B, 7)`` -> the CLS token's output ``(B, D)``."""
        nz = self.normalizer
        b = ee_pose.shape[0]
        state = torch.stack([self.pose_proj(nz.normalize("ee_pose", ee_pose)),
                             self.action_proj(nz.normalize("action", base_action))], dim=1)  # (B, 2, D)
        state = torch.cat([self.cls_token.expand(b, -1, -1), state], dim=1) + self.state_pos[None]  # (B, 3, D)
        img_tokens, img_pos = self.images(images)  # (B, Si, D), (Si, D)
        out = self.encoder(torch.cat([state, img_tokens + img_pos[None]], dim=1))  # (B, 3+Si, D)
        return out[:, 0]

    def forward_normalized(self, images: torch.Tensor, ee_pose: torch.Tensor,
                           base_action: torch.Tensor) -> torch.Tensor:
        """Raw inputs ``(B, K, ...), (B, 7), (B, 7)`` -> normalised residual ``(B, 6)``."""
        return self._heads(self._encode(images, ee_pose, base_action), ee_pose, base_action)[0]  # (B, 6)

    def _heads(self, cls: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor,
               detach_gated: bool = False) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The CLS output ``(B, D)`` -> normalised residual ``(B, 6)``, the auxiliary offset ``p^h_end,xy - A_hat_xy``
        ``(B, 2)`` (scaled like ``dp_xy``) and the gate logit ``(B, 1)`` (None where the model has no such head).
        ``detach_gated`` (training, "replace" mode): the residual's gate and offset carry no gradient."""
        out = self.head(cls)  # (B, 6)
        aux = None if self.aux_head is None else self.aux_head(cls)  # (B, 2)
        if aux is not None and self.config.aux_offset_anchor == "current":  # the head gives e_hat = p_end - x_t
            aux = aux + (ee_pose[:, :2] - base_action[:, :2]) / self.normalizer.residual_scale[:2]
        if self.gate_head is None:
            return out, aux, None
        logit = self.gate_head(cls)  # (B, 1)
        g = torch.sigmoid(logit)
        if self.config.gated_offset_mode == "replace":
            g, aux_in = (g.detach(), aux.detach()) if detach_gated else (g, aux)  # aux itself keeps its loss
            xy = (1.0 - g) * out[:, :2] + g * aux_in  # dp_xy = (1 - g) head_xy + g aux_xy
        else:
            xy = out[:, :2] + g * aux  # dp_xy = head_xy + g * aux_xy (normalised alike)
        return torch.cat([xy, out[:, 2:]], dim=1), aux, logit

    def predict(self, images: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor) -> torch.Tensor:
        """Unbounded residual ``[dp m, dr rad]`` ``(B, 6)`` relative to ``base_action`` (whatever the anchor)."""
        return self._residual(self.forward_normalized(images, ee_pose, base_action), ee_pose, base_action)

    def _residual(self, head_out: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor) -> torch.Tensor:
        """The head's normalised output ``(B, 6)`` -> the residual relative to ``base_action`` [m, rad]."""
        out = self.normalizer.unnormalize_residual(head_out)
        return unanchor_residual(out, ee_pose, base_action, self.config.position_anchor)

    def predict_with_aux_offset(self, images: torch.Tensor, ee_pose: torch.Tensor,
                                base_action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`predict` ``(B, 6)`` and, from the same encoding, the auxiliary head's lateral offset
        ``p^h_end,xy - A_hat_xy`` ``(B, 2)`` [m] (None without an auxiliary head)."""
        out, aux, _ = self._heads(self._encode(images, ee_pose, base_action), ee_pose, base_action)
        residual = self._residual(out, ee_pose, base_action)
        return residual, (None if aux is None else aux * self.normalizer.residual_scale[:2])

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """L1 between normalised predicted and labelled residuals (+ the weighted auxiliary offset L1, and with
        ``gated_offset`` the weighted gate cross entropy on the pre / human / post samples)."""
        if self.training and self.config.base_action_noise_m > 0:
            batch = perturb_base_action(batch, self.config.base_action_noise_m)
        cls = self._encode(batch["images"], batch["ee_pose"], batch["base_action"])  # (B, D)
        pred, aux, logit = self._heads(cls, batch["ee_pose"], batch["base_action"],
                                       detach_gated=True)  # (B, 6), (B, 2) | None, (B, 1) | None
        label = anchor_residual(batch["residual"], batch["ee_pose"], batch["base_action"], self.config.position_anchor)
        target = self.normalizer.normalize_residual(label)  # (B, 6)
        l1 = (pred - target).abs().mean()
        if aux is None:
            return {"loss": l1, "residual_l1": l1}
        if "aux_offset" not in batch:
            raise KeyError("aux_offset_weight > 0 needs batches with 'aux_offset' (ResidualDataset(aux_offset=True))")
        aux_target = batch["aux_offset"] / self.normalizer.residual_scale[:2]  # (B, 2), scaled like dp_xy
        aux_l1 = (aux - aux_target).abs().mean()
        w = self.config.aux_offset_weight
        losses = {"loss": l1 + w * aux_l1, "residual_l1": l1, "aux_offset_l1": aux_l1}
        if logit is None:
            return losses
        if "region" not in batch:
            raise KeyError("gated_offset needs batches with 'region' (ResidualDataset(region=True))")
        gate_bce = gate_loss(logit[:, 0], batch["region"])
        losses["loss"] = losses["loss"] + w * gate_bce
        losses["gate_bce"] = gate_bce
        return losses


PRE_REGION = 0  # terdagger.editing.REGIONS.index("pre")
TRANSITION_REGION = 1  # terdagger.editing.REGIONS.index("transition")


def gate_loss(logit: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """Mean binary cross entropy of the offset gate ``sigmoid(logit) (B,)`` against the region: 0 in pre rows
    (keep the base action), 1 in human and post rows (the socket offset); transition rows, which blend the two,
    are left out. 0 when a batch has no pre / human / post row."""
    keep = region != TRANSITION_REGION  # (B,)
    if not bool(keep.any()):
        return logit.sum() * 0.0
    target = (region[keep] != PRE_REGION).to(logit.dtype)
    return nn.functional.binary_cross_entropy_with_logits(logit[keep], target)


def anchor_residual(residual, ee_pose, base_action, anchor: str):
    """A residual relative to ``base_action`` ``(..., 6)`` -> the head's target for ``anchor``.

    "base": unchanged. "current": ``dp' = A_hat_p + dp - x_t,p`` (the commanded position from the current
    one; ``dr`` unchanged). Torch tensors or numpy arrays; the inverse is :func:`unanchor_residual`.
    """
    shift = _anchor_shift(ee_pose, base_action, anchor)
    return residual if shift is None else _shift_position(residual, shift)


def unanchor_residual(residual, ee_pose, base_action, anchor: str):
    """The head's output for ``anchor`` -> a residual relative to ``base_action`` (``dp = x_t,p + dp' - A_hat_p``)."""
    shift = _anchor_shift(ee_pose, base_action, anchor)
    return residual if shift is None else _shift_position(residual, -shift)


def _anchor_shift(ee_pose, base_action, anchor: str):
    """``A_hat_p - x_t,p`` ``(..., 3)`` for "current", None for "base" (the paper's: nothing to shift)."""
    if anchor == "base":
        return None
    if anchor != "current":
        raise ValueError(f"unknown position anchor {anchor!r}")
    return base_action[..., :3] - ee_pose[..., :3]


def _shift_position(residual, shift):
    if isinstance(residual, torch.Tensor):
        return torch.cat([residual[..., :3] + shift.to(residual.dtype), residual[..., 3:]], dim=-1)
    residual = np.asarray(residual)
    return np.concatenate([residual[..., :3] + shift, residual[..., 3:]], axis=-1)


def residual_stat_arrays(arrays: dict[str, np.ndarray], anchor: str) -> dict[str, np.ndarray]:
    """A residual dataset's ``stat_arrays()`` (``action`` = A_hat) with the labels the head is trained on,
    so that ``residual_scale`` is the scale of what it outputs."""
    if anchor == "base" or "residual" not in arrays:
        return arrays
    return {**arrays, "residual": anchor_residual(arrays["residual"], arrays["ee_pose"], arrays["action"], anchor)}


def perturb_base_action(batch: dict[str, torch.Tensor], sigma_m: float,
                        generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """A copy of a residual batch with ``A_hat'_p = A_hat_p + delta``, ``dA'_p = dA_p - delta`` in its non-pre rows.

    ``delta ~ N(0, sigma_m^2 I_3)`` [m] per row, 0 in pre rows (``batch["region"] == 0``: there the base action
    is the nominal one and the label says to keep it). The commanded position ``A_hat_p + dA_p`` is unchanged,
    and so is an auxiliary target ``p^h_end,xy - A_hat_xy`` if the batch has one (it becomes the perturbed one).
    """
    if "region" not in batch:
        raise KeyError("base_action_noise_m > 0 needs batches with 'region' (ResidualDataset(region=True))")
    base, res = batch["base_action"], batch["residual"]
    delta = torch.randn(base.shape[0], 3, generator=generator, dtype=base.dtype, device=base.device) * sigma_m
    delta = delta * (batch["region"] != PRE_REGION).to(base.dtype)[:, None]  # (B, 3)
    out = dict(batch)
    out["base_action"] = torch.cat([base[:, :3] + delta, base[:, 3:]], dim=1)
    out["residual"] = torch.cat([res[:, :3] - delta, res[:, 3:]], dim=1)
    if "aux_offset" in batch:
        out["aux_offset"] = batch["aux_offset"] - delta[:, :2]
    return out


def clip_residual(residual: np.ndarray, max_dp_m: float, max_dr_rad: float) -> tuple[np.ndarray, bool]:
    """Scale ``dp`` and ``dr`` of ``residual (6,)`` down to the norms ``max_dp_m`` / ``max_dr_rad``.

    Returns the bounded copy and whether anything was clipped (the direction is kept).
    """
    out = np.array(residual, dtype=np.float64, copy=True)
    clipped = False
    for sl, bound in ((slice(0, 3), max_dp_m), (slice(3, 6), max_dr_rad)):
        norm = float(np.linalg.norm(out[sl]))
        if norm > bound:
            out[sl] *= bound / norm
            clipped = True
    return out, clipped


def compose_residual(base_action: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """``A_exec = [p_base + dp, exp(dr) * q_base]`` (world frame) for ``(..., 7)`` and ``(..., 6)``.

    Uses ``terdagger.editing.apply_residual`` when that module provides it, so that the editing code
    (which makes the labels) and the policy (which applies them) share one definition.
    """
    if not np.any(residual):  # exactly the base action (no float round-off from re-normalising q)
        return np.array(base_action, dtype=np.float64, copy=True)
    try:
        from terdagger.editing import apply_residual  # type: ignore[attr-defined]
    except ImportError:
        apply_residual = None
    if apply_residual is not None:
        return np.asarray(apply_residual(base_action, residual), dtype=np.float64)
    base = np.asarray(base_action, dtype=np.float64)
    r = np.asarray(residual, dtype=np.float64)
    q = geometry.quat_mul(geometry.quat_exp(r[..., 3:]), base[..., 3:])
    return np.concatenate([base[..., :3] + r[..., :3], q], axis=-1)
