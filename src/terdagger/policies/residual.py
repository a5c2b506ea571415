"""Residual policy: a small transformer encoder that outputs a bounded pose correction.

    tokens = [CLS, Linear(x_t), Linear(A_hat_{t+1}), image tokens (one shared backbone)]   # (B, 3+Si, D)
    out    = encoder(tokens + pos)  (2 layers, D = 256, 8 heads)                            # (B, 3+Si, D)
    dA     = head(out[:, 0]) * residual_scale  = [dp (3) m, dr (3) rad]                     # (B, 6)

Two heads read the CLS output (``ResidualConfig.head``), each its own class:

* :class:`PaperHead` ("paper"): ``dA = Linear(CLS)``, trained with the L1 of the normalised residual.
* :class:`GatedOffsetHead` ("gated_offset", not in the paper). The labels of the lateral position are 0 above
  the approach height (pre region) and the socket offset below it (human, post): a product that one linear
  read-out of the encoder cannot form. This head forms it explicitly::

      e_hat    = Linear_e(CLS)                      lateral error p^h_end,xy - x_t,xy, which only the images show
      offset   = (x_t,xy - A_hat_xy) + e_hat        the offset of the correction's end pose from A_hat   # (B, 2)
      g        = sigmoid(Linear_g(CLS))             in [0, 1]                                            # (B, 1)
      dp_xy    = (1 - g) * Linear(CLS)_xy + g * offset                                                  # (B, 2)

  ``offset`` is trained with the L1 against ``p^h_end,xy - A_hat_xy``, ``g`` with the binary cross entropy
  against the sample's region (pre 0, human / post 1, transition left out), both times
  ``offset_loss_weight``; the residual's L1 trains ``Linear`` alone (``g`` and ``offset`` detached in it).

The residual output layers are zero-initialised, so an untrained paper head returns exactly ``dA = 0`` (the
gated head's untrained gate and offset are not zero, and so neither is its untrained lateral residual).
Composition (world frame): ``p = p_base + dp``, ``q = exp(dr) * q_base`` (``terdagger.editing.apply_residual``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from terdagger.editing import apply_residual
from terdagger.policies.backbones import ImageTokenizer
from terdagger.policies.config import ResidualConfig
from terdagger.policies.cvae import transformer_encoder
from terdagger.policies.normalization import Normalizer

PRE_REGION = 0  # terdagger.editing.REGIONS.index("pre")
TRANSITION_REGION = 1  # terdagger.editing.REGIONS.index("transition")


def _zero_linear(d_in: int, d_out: int) -> nn.Linear:
    layer = nn.Linear(d_in, d_out)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


@dataclass
class HeadOutput:
    """A head's read-out, all normalised like the residual (``residual_scale``)."""

    residual: torch.Tensor  # (B, 6)
    offset: torch.Tensor | None = None  # (B, 2): p^h_end,xy - A_hat_xy ("gated_offset" only)
    gate_logit: torch.Tensor | None = None  # (B, 1)


class PaperHead(nn.Module):
    """The paper's read-out: ``dA = Linear(CLS)``."""

    needs: tuple[str, ...] = ()  # batch entries the loss needs beyond the residual label

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.residual = _zero_linear(d_model, 6)

    def forward(self, cls: torch.Tensor, hold_xy: torch.Tensor, detach: bool = False) -> HeadOutput:
        """``cls (B, D)``; ``hold_xy (B, 2)``: ``x_t,xy - A_hat_xy`` normalised (unused here)."""
        return HeadOutput(self.residual(cls))

    def losses(self, out: HeadOutput, target: torch.Tensor, batch: dict, weight: float) -> dict[str, torch.Tensor]:
        l1 = (out.residual - target).abs().mean()
        return {"loss": l1, "residual_l1": l1}


class GatedOffsetHead(nn.Module):
    """``dp_xy = (1 - g) Linear(CLS)_xy + g ((x_t - A_hat)_xy + e_hat)`` (module docstring)."""

    needs: tuple[str, ...] = ("aux_offset", "region")

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.residual = _zero_linear(d_model, 6)
        self.error = nn.Linear(d_model, 2)  # e_hat = p^h_end,xy - x_t,xy
        self.gate = nn.Linear(d_model, 1)

    def forward(self, cls: torch.Tensor, hold_xy: torch.Tensor, detach: bool = False) -> HeadOutput:
        """``detach`` (training): the residual's gate and offset carry no gradient (each has its own loss)."""
        res = self.residual(cls)  # (B, 6)
        offset = hold_xy + self.error(cls)  # (B, 2)
        logit = self.gate(cls)  # (B, 1)
        g = torch.sigmoid(logit)
        g_in, offset_in = (g.detach(), offset.detach()) if detach else (g, offset)
        xy = (1.0 - g_in) * res[:, :2] + g_in * offset_in  # (B, 2)
        return HeadOutput(torch.cat([xy, res[:, 2:]], dim=1), offset, logit)

    def losses(self, out: HeadOutput, target: torch.Tensor, batch: dict, weight: float) -> dict[str, torch.Tensor]:
        """``batch["aux_offset"]`` (B, 2) is ``p^h_end,xy - A_hat_xy`` already normalised like ``dp_xy``."""
        assert out.offset is not None and out.gate_logit is not None  # (this head's forward sets both)
        l1 = (out.residual - target).abs().mean()
        offset_l1 = (out.offset - batch["aux_offset"]).abs().mean()
        bce = gate_loss(out.gate_logit[:, 0], batch["region"])
        return {"loss": l1 + weight * (offset_l1 + bce), "residual_l1": l1, "aux_offset_l1": offset_l1, "gate_bce": bce}


HEADS: dict[str, type[PaperHead] | type[GatedOffsetHead]] = {"paper": PaperHead, "gated_offset": GatedOffsetHead}


class ResidualModel(nn.Module):
    def __init__(self, config: ResidualConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        d = c.d_model
        self.normalizer = Normalizer()
        self.images = ImageTokenizer(
            c.backbone, c.cnn_channels, len(c.cameras), d, c.image_hw, shared=True, shift_px=c.shift_px
        )
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pose_proj = nn.Linear(7, d)
        self.action_proj = nn.Linear(7, d)
        self.state_pos = nn.Parameter(torch.randn(3, d) * 0.02)  # (3, D)
        self.encoder = transformer_encoder(d, c.n_heads, c.dim_feedforward, c.dropout, c.n_layers)
        self.head: PaperHead | GatedOffsetHead = HEADS[c.head](d)

    def encode(self, images: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor) -> torch.Tensor:
        """Raw inputs ``(B, K, ...), (B, 7), (B, 7)`` -> the CLS token's output ``(B, D)``."""
        nz = self.normalizer
        b = ee_pose.shape[0]
        state = torch.stack(
            [self.pose_proj(nz.normalize("ee_pose", ee_pose)), self.action_proj(nz.normalize("action", base_action))],
            dim=1,
        )  # (B, 2, D)
        state = torch.cat([self.cls_token.expand(b, -1, -1), state], dim=1) + self.state_pos[None]  # (B, 3, D)
        img_tokens, img_pos = self.images(images)  # (B, Si, D), (Si, D)
        out = self.encoder(torch.cat([state, img_tokens + img_pos[None]], dim=1))  # (B, 3+Si, D)
        return out[:, 0]

    def read_out(
        self, images: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor, detach: bool = False
    ) -> HeadOutput:
        """Raw inputs -> the head's normalised outputs."""
        hold_xy = (ee_pose[:, :2] - base_action[:, :2]) / self.normalizer.residual_scale[:2]  # (B, 2)
        return self.head(self.encode(images, ee_pose, base_action), hold_xy, detach)

    def forward_normalized(
        self, images: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor
    ) -> torch.Tensor:
        """Raw inputs ``(B, K, ...), (B, 7), (B, 7)`` -> normalised residual ``(B, 6)``."""
        return self.read_out(images, ee_pose, base_action).residual

    def predict(self, images: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor) -> torch.Tensor:
        """Unbounded residual ``[dp m, dr rad]`` ``(B, 6)`` relative to ``base_action``."""
        return self.normalizer.unnormalize_residual(self.forward_normalized(images, ee_pose, base_action))

    def predict_with_offset(
        self, images: torch.Tensor, ee_pose: torch.Tensor, base_action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`predict` ``(B, 6)`` and, from the same encoding, the gated head's lateral offset
        ``p^h_end,xy - A_hat_xy`` ``(B, 2)`` [m] (None for the paper's head)."""
        out = self.read_out(images, ee_pose, base_action)
        offset = None if out.offset is None else out.offset * self.normalizer.residual_scale[:2]
        return self.normalizer.unnormalize_residual(out.residual), offset

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The head's losses: the L1 between normalised predicted and labelled residuals, plus the gated head's
        weighted offset L1 and gate cross entropy."""
        missing = [k for k in self.head.needs if k not in batch]
        if missing:
            raise KeyError(
                f"the {self.config.head!r} head needs batches with {missing} "
                "(ResidualDataset(aux_offset=True, region=True))"
            )
        out = self.read_out(batch["images"], batch["ee_pose"], batch["base_action"], detach=True)
        target = self.normalizer.normalize_residual(batch["residual"])  # (B, 6)
        if "aux_offset" in batch:
            batch = {**batch, "aux_offset": batch["aux_offset"] / self.normalizer.residual_scale[:2]}
        return self.head.losses(out, target, batch, self.config.offset_loss_weight)


def gate_loss(logit: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """Mean binary cross entropy of the offset gate ``sigmoid(logit) (B,)`` against the region: 0 in pre rows
    (keep the base action), 1 in human and post rows (the socket offset); transition rows, which blend the two,
    are left out. 0 when a batch has no pre / human / post row."""
    keep = region != TRANSITION_REGION  # (B,)
    if not bool(keep.any()):
        return logit.sum() * 0.0
    target = (region[keep] != PRE_REGION).to(logit.dtype)
    return nn.functional.binary_cross_entropy_with_logits(logit[keep], target)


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
    """``A_exec = [p_base + dp, exp(dr) * q_base]`` (world frame) for ``(..., 7)`` and ``(..., 6)``: the
    editing's ``apply_residual``, which makes the labels; exactly the base action where ``dA = 0``."""
    if not np.any(residual):  # exactly the base action (no float round-off from re-normalising q)
        return np.array(base_action, dtype=np.float64, copy=True)
    return np.asarray(apply_residual(base_action, residual), dtype=np.float64)
