"""ACT-style CVAE chunk policies: ``act``, ``filic`` and ``base`` (ours), one model class.

Shape letters: B batch, n chunk size, K cameras, S tokens, D model width, L latent size.

CVAE encoder (training, and the KL / reconstruction detectors)::

    [CLS, pose x_t, step_1 .. step_n]  ->  transformer  ->  CLS  ->  (mu, logvar)     # (B, 2+n, D)
    step_i = Linear(A_{t+i})                 act, filic
    step_i = Linear([A_{t+i}, F_{t+i+1}])    base: the action and the wrench measured after it

Decoder ("the policy")::

    memory = encoder([z, x_t, (F_t), image tokens of each camera])                     # (B, S, D)
    out    = decoder(n learned queries, memory)                                        # (B, n, D)
    A_hat  = Linear(out) (B, n, 7);  F_hat = Linear(out) (B, n, 6)  [base only]

Loss (ACT): ``L1(A_hat, A) + kl_weight * KL(q(z|.) || N(0, I)) [+ wrench_loss_weight * L1(F_hat, F)]``
over non-padded steps of normalised quantities. At inference ``z = 0`` (the prior mean).
"""

from __future__ import annotations

import torch
from torch import nn

from terdagger.policies.backbones import ImageTokenizer, sine_embedding_1d
from terdagger.policies.config import BasePolicyConfig, ChunkPolicyConfig
from terdagger.policies.normalization import Normalizer


def transformer_encoder(d: int, heads: int, ff: int, dropout: float, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d, heads, ff, dropout, activation="relu", batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


def kl_to_standard_normal(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """``KL(N(mu, exp(logvar)) || N(0, I))`` summed over latent dims: ``(B, L) -> (B,)``."""
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """Mean |pred - target| over non-padded steps: ``(B, n, C), (B, n, C), (B, n) -> ()``."""
    valid = (~pad).unsqueeze(-1).to(pred.dtype)  # (B, n, 1)
    return ((pred - target).abs() * valid).sum() / (valid.sum() * pred.shape[-1]).clamp_min(1.0)


class ChunkCVAE(nn.Module):
    """The CVAE transformer of ACT, with the wrench inputs/outputs its config type asks for."""

    vae_pos: torch.Tensor  # a buffer (registered in __init__)

    def __init__(self, config: ChunkPolicyConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        d, n = c.d_model, c.chunk_size
        self.normalizer = Normalizer()

        # CVAE encoder q(z | x_t, A, [F])
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.vae_pose_proj = nn.Linear(7, d)
        self.vae_step_proj = nn.Linear(7 + (6 if c.wrench_in_posterior else 0), d)
        self.vae_encoder = transformer_encoder(d, c.n_heads, c.dim_feedforward, c.dropout, c.n_vae_encoder_layers)
        self.register_buffer("vae_pos", sine_embedding_1d(2 + n, d), persistent=False)  # (2+n, D)
        self.latent_head = nn.Linear(d, 2 * c.latent_dim)

        # decoder p(A, [F] | z, x_t, [F_t], images)
        self.images = ImageTokenizer(
            c.backbone, c.cnn_channels, len(c.cameras), d, c.image_hw, shared=False, shift_px=c.shift_px
        )
        self.latent_proj = nn.Linear(c.latent_dim, d)
        self.pose_proj = nn.Linear(7, d)
        self.wrench_proj = nn.Linear(6, d) if c.wrench_input else None
        self.n_state_tokens = 2 + int(c.wrench_input)
        self.state_pos = nn.Parameter(torch.randn(self.n_state_tokens, d) * 0.02)  # (S0, D)
        self.encoder = transformer_encoder(d, c.n_heads, c.dim_feedforward, c.dropout, c.n_encoder_layers)
        self.queries = nn.Parameter(torch.randn(n, d) * 0.02)  # (n, D)
        dec_layer = nn.TransformerDecoderLayer(
            d, c.n_heads, c.dim_feedforward, c.dropout, activation="relu", batch_first=True
        )
        self.decoder = nn.TransformerDecoder(dec_layer, c.n_decoder_layers, norm=nn.LayerNorm(d))
        self.action_head = nn.Linear(d, 7)
        self.wrench_head = nn.Linear(d, 6) if c.predicts_wrench else None

    # -- pieces (normalised tensors) -------------------------------------------------------------

    def encode_posterior(
        self, pose_n: torch.Tensor, action_n: torch.Tensor, action_pad: torch.Tensor, wrench_n: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 7), (B, n, 7), (B, n) bool, (B, n, 6) | None -> mu, logvar (B, L)``."""
        b = pose_n.shape[0]
        steps = action_n
        if self.config.wrench_in_posterior:
            if wrench_n is None:
                raise ValueError(f"the {self.config.type} policy's CVAE encoder needs the wrench chunk")
            steps = torch.cat([action_n, wrench_n], dim=-1)  # (B, n, 13)
        tokens = torch.cat(
            [self.cls_token.expand(b, -1, -1), self.vae_pose_proj(pose_n)[:, None], self.vae_step_proj(steps)], dim=1
        )  # (B, 2+n, D)
        tokens = tokens + self.vae_pos[None]
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=pose_n.device), action_pad], dim=1)
        out = self.vae_encoder(tokens, src_key_padding_mask=pad)  # (B, 2+n, D)
        mu, logvar = self.latent_head(out[:, 0]).chunk(2, dim=-1)  # (B, L) each
        return mu, logvar

    def decode(
        self, z: torch.Tensor, pose_n: torch.Tensor, wrench_n: torch.Tensor | None, images: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``z (B, L), pose (B, 7), F_t (B, 6) | None, images (B, K, ...) -> A (B, n, 7), F (B, n, 6) | None``."""
        state = [self.latent_proj(z), self.pose_proj(pose_n)]  # [(B, D)] * 2
        if self.wrench_proj is not None:
            if wrench_n is None:
                raise ValueError(f"the {self.config.type} policy needs the current wrench ee_wrench")
            state.append(self.wrench_proj(wrench_n))
        state_tokens = torch.stack(state, dim=1) + self.state_pos[None]  # (B, S0, D)
        img_tokens, img_pos = self.images(images)  # (B, Si, D), (Si, D)
        memory = self.encoder(torch.cat([state_tokens, img_tokens + img_pos[None]], dim=1))  # (B, S, D)
        queries = self.queries[None].expand(z.shape[0], -1, -1)  # (B, n, D)
        out = self.decoder(queries, memory)  # (B, n, D)
        wrench = self.wrench_head(out) if self.wrench_head is not None else None  # (B, n, 6)
        return self.action_head(out), wrench  # (B, n, 7)

    # -- training --------------------------------------------------------------------------------

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Batch of raw tensors (see ``terdagger.training.datasets.ChunkDataset``) -> losses.

        Returns ``loss`` (to minimise) and its parts ``action_l1``, ``kl`` and (base) ``wrench_l1``.
        In eval mode ``z`` is the posterior mean (deterministic) and ``action_l1_prior`` (decoding
        with ``z = 0``, as at inference) is added.
        """
        nz = self.normalizer
        pose_n = nz.normalize("ee_pose", batch["ee_pose"])  # (B, 7)
        action_n = nz.normalize("action", batch["action"])  # (B, n, 7)
        wrench_now = nz.normalize("ee_wrench", batch["ee_wrench"]) if self.config.wrench_input else None
        wrench_chunk = (
            nz.normalize("ee_wrench", batch["wrench_chunk"])
            if self.config.wrench_in_posterior or self.config.predicts_wrench
            else None
        )
        mu, logvar = self.encode_posterior(pose_n, action_n, batch["action_pad"], wrench_chunk)
        if self.training:
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()  # reparameterisation, (B, L)
        else:
            z = mu  # evaluation: deterministic
        action_hat, wrench_hat = self.decode(z, pose_n, wrench_now, batch["images"])
        action_l1 = masked_l1(action_hat, action_n, batch["action_pad"])
        kl = kl_to_standard_normal(mu, logvar).mean()
        losses = {"action_l1": action_l1, "kl": kl}
        if not self.training:  # what inference (z = 0) achieves
            prior_hat, _ = self.decode(torch.zeros_like(mu), pose_n, wrench_now, batch["images"])
            losses["action_l1_prior"] = masked_l1(prior_hat, action_n, batch["action_pad"])
        loss = action_l1 + self.config.kl_weight * kl
        if wrench_hat is not None:
            # a wrench head: predicts_wrench, so the base policy, and wrench_chunk was normalised above
            cfg = self.config
            assert isinstance(cfg, BasePolicyConfig) and wrench_chunk is not None
            wrench_l1 = masked_l1(wrench_hat, wrench_chunk, batch["wrench_pad"])
            losses["wrench_l1"] = wrench_l1
            loss = loss + cfg.wrench_loss_weight * wrench_l1
        losses["loss"] = loss
        return losses

    # -- inference (raw units) -------------------------------------------------------------------

    def predict(
        self, images: torch.Tensor, ee_pose: torch.Tensor, ee_wrench: torch.Tensor | None, z: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Absolute poses ``(B, n, 7)`` (unit quaternions) and wrenches ``(B, n, 6) | None``; z = 0 by default."""
        nz = self.normalizer
        pose_n = nz.normalize("ee_pose", ee_pose)
        wrench_n = None
        if self.config.wrench_input:
            if ee_wrench is None:
                raise ValueError(f"the {self.config.type} policy needs the current wrench ee_wrench")
            wrench_n = nz.normalize("ee_wrench", ee_wrench)
        if z is None:
            z = pose_n.new_zeros(pose_n.shape[0], self.config.latent_dim)  # prior mean
        action_hat, wrench_hat = self.decode(z, pose_n, wrench_n, images)
        poses = nz.unnormalize("action", action_hat)
        wrenches = nz.unnormalize("ee_wrench", wrench_hat) if wrench_hat is not None else None
        return poses, wrenches

    def posterior(
        self, ee_pose: torch.Tensor, action: torch.Tensor, action_pad: torch.Tensor, wrench_chunk: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ``(B, 7), (B, n, 7), (B, n), (B, n, 6) | None -> mu, logvar (B, L)``."""
        nz = self.normalizer
        wrench_n = None
        if self.config.wrench_in_posterior:
            if wrench_chunk is None:
                raise ValueError(f"the {self.config.type} policy's CVAE encoder needs the wrench chunk")
            wrench_n = nz.normalize("ee_wrench", wrench_chunk)
        return self.encode_posterior(
            nz.normalize("ee_pose", ee_pose), nz.normalize("action", action), action_pad, wrench_n
        )


def pad_like(x: torch.Tensor) -> torch.Tensor:
    """All-False padding mask ``(B, n)`` for a chunk ``(B, n, C)``."""
    return torch.zeros(x.shape[:2], dtype=torch.bool, device=x.device)


__all__ = ["ChunkCVAE", "kl_to_standard_normal", "masked_l1", "pad_like"]
