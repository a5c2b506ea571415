"""Image encoders and the image-token layer shared by the chunk and residual policies.

* ``resnet18``: torchvision's ResNet-18 without its pooling and classifier (stride 32, 512 channels),
  randomly initialised (no weights can be downloaded here) or loaded from a user-supplied file.
* ``small_cnn``: a light stack of stride-2 3x3 convolutions with GroupNorm (stride ``2**len(channels)``),
  for the CPU profile (see docs/policies.md for the benchmark that chose it).

Images enter as uint8 ``(B, K, H, W, 3)`` or ``(B, K, 3, H, W)`` and leave as tokens ``(B, K*h*w, D)``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import cast

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from terdagger.policies.config import BACKBONES

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class SmallCNN(nn.Module):
    """``len(channels)`` blocks of [3x3 conv stride 2, GroupNorm, ReLU]; the first conv is 5x5."""

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(channels):
            k = 5 if i == 0 else 3
            layers += [
                nn.Conv2d(c_in, c, k, stride=2, padding=k // 2, bias=False),
                nn.GroupNorm(min(8, c) if c % min(8, c) == 0 else 1, c),
                nn.ReLU(inplace=True),
            ]
            c_in = c
        self.body = nn.Sequential(*layers)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) -> (B, C, H/2^L, W/2^L)
        return self.body(x)


class ResNet18Trunk(nn.Module):
    """ResNet-18 up to ``layer4`` (stride 32, 512 channels)."""

    def __init__(self) -> None:
        super().__init__()
        net = torchvision.models.resnet18(weights=None)
        self.body = nn.Sequential(
            net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4
        )
        self.out_channels = 512

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) -> (B, 512, H/32, W/32)
        return self.body(x)


def build_backbone(name: str, cnn_channels: tuple[int, ...]) -> nn.Module:
    if name == "resnet18":
        return ResNet18Trunk()
    if name == "small_cnn":
        return SmallCNN(cnn_channels)
    raise ValueError(f"unknown backbone {name!r}; valid backbones: {BACKBONES}")


_RESNET_KEYS = ("conv1", "bn1", "layer1", "layer2", "layer3", "layer4")


def load_resnet18_weights(trunk: nn.Module, path: str | Path) -> None:
    """Load a torchvision-format ResNet-18 state dict (``fc.*`` ignored) into a :class:`ResNet18Trunk`."""
    if not isinstance(trunk, ResNet18Trunk):
        raise TypeError(f"backbone weights are for resnet18; this backbone is {type(trunk).__name__}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a ResNet-18 state dict, got {type(state).__name__}")
    names = {k: i for i, k in enumerate(_RESNET_KEYS)}
    mapped: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        key = key.removeprefix("module.")
        head = key.split(".", 1)[0]
        if head == "fc":
            continue
        if head not in names:
            raise ValueError(f"{path}: unexpected key {key!r} for a torchvision ResNet-18 state dict")
        # body indices: 0 conv1, 1 bn1, 2 relu, 3 maxpool, 4.. layer1..4
        idx = names[head] if names[head] < 2 else names[head] + 2
        mapped[f"body.{idx}.{key.split('.', 1)[1]}"] = value
    missing, unexpected = trunk.load_state_dict(mapped, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{path}: ResNet-18 weights do not match (missing {missing[:5]}..., unexpected {unexpected[:5]}...)"
        )


def sine_embedding_2d(h: int, w: int, dim: int, device: torch.device | None = None) -> torch.Tensor:
    """Fixed 2-D sine/cosine embedding ``(h*w, dim)``: half the channels encode y, half x."""
    quarter = dim // 4
    freq = torch.exp(-math.log(10000.0) * torch.arange(quarter, device=device) / max(quarter, 1))  # (Q,)
    ys = torch.arange(h, device=device, dtype=torch.float32)[:, None] * freq  # (h, Q)
    xs = torch.arange(w, device=device, dtype=torch.float32)[:, None] * freq  # (w, Q)
    ey = torch.cat([ys.sin(), ys.cos()], dim=-1)[:, None, :].expand(h, w, 2 * quarter)  # (h, w, D/2)
    ex = torch.cat([xs.sin(), xs.cos()], dim=-1)[None, :, :].expand(h, w, 2 * quarter)  # (h, w, D/2)
    return torch.cat([ey, ex], dim=-1).reshape(h * w, 4 * quarter)  # (h*w, D)


def sine_embedding_1d(n: int, dim: int) -> torch.Tensor:
    """Fixed 1-D sine/cosine embedding ``(n, dim)`` (as in the transformer paper)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half) / max(half, 1))  # (D/2,)
    pos = torch.arange(n, dtype=torch.float32)[:, None] * freq  # (n, D/2)
    emb = torch.zeros(n, dim)
    emb[:, 0 : 2 * half : 2] = pos.sin()
    emb[:, 1 : 2 * half : 2] = pos.cos()
    return emb


def images_to_float(images: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """uint8 ``(B, K, H, W, 3)`` or ``(B, K, 3, H, W)`` -> ImageNet-normalised float ``(B, K, 3, h, w)``."""
    if images.dtype != torch.uint8:
        raise TypeError(f"images must be uint8, got {images.dtype}")
    if images.ndim != 5:
        raise ValueError(f"images must be (B, K, H, W, 3) or (B, K, 3, H, W), got {tuple(images.shape)}")
    if images.shape[-1] == 3 and images.shape[2] != 3:
        images = images.permute(0, 1, 4, 2, 3)  # (B, K, 3, H, W)
    b, k, c, h, w = images.shape
    x = images.reshape(b * k, c, h, w).float().div_(255.0)  # (B*K, 3, H, W)
    if (h, w) != tuple(image_hw):
        x = F.interpolate(x, size=tuple(image_hw), mode="bilinear", align_corners=False, antialias=True)
    mean = x.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = x.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    x = (x - mean) / std
    return x.reshape(b, k, 3, *image_hw)  # (B, K, 3, h, w)


def random_shift(x: torch.Tensor, shift_px: int) -> torch.Tensor:
    """Random-shift augmentation (DrQ, Kostrikov et al. 2020): each image of ``x`` ``(N, C, H, W)`` is padded by
    ``shift_px`` pixels replicating its border, then cropped back to ``(H, W)`` at an offset drawn uniformly from
    ``{0, .., 2 shift_px}^2``, independently per image (torch's global generator)."""
    if shift_px <= 0:
        return x
    n, _, h, w = x.shape
    padded = F.pad(x, (shift_px,) * 4, mode="replicate")  # (N, C, H + 2s, W + 2s)
    off = torch.randint(0, 2 * shift_px + 1, (n, 2)).tolist()
    return torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(off)])


class ImageTokenizer(nn.Module):
    """Camera images -> feature tokens with positional embeddings.

    ``shared=True`` uses one backbone for every camera (the residual policy); otherwise one backbone
    per camera (ACT). Each token gets a fixed 2-D sine embedding plus a learned camera embedding. In training
    mode each image is first shifted at random by up to ``shift_px`` pixels (:func:`random_shift`).
    """

    pos_2d: torch.Tensor  # a buffer (registered in __init__)

    def __init__(
        self,
        backbone: str,
        cnn_channels: tuple[int, ...],
        n_cameras: int,
        d_model: int,
        image_hw: tuple[int, int],
        shared: bool,
        shift_px: int = 0,
    ) -> None:
        super().__init__()
        self.image_hw = cast(tuple[int, int], tuple(image_hw))
        self.shift_px = int(shift_px)
        self.n_cameras = n_cameras
        self.shared = shared
        n_nets = 1 if shared else n_cameras
        self.backbones = nn.ModuleList([build_backbone(backbone, cnn_channels) for _ in range(n_nets)])
        c = cast(int, self.backbones[0].out_channels)  # every build_backbone module sets it
        self.proj = nn.Conv2d(c, d_model, kernel_size=1)
        self.camera_embed = nn.Parameter(torch.zeros(n_cameras, d_model))
        nn.init.normal_(self.camera_embed, std=0.02)
        probe = self.backbones[0]
        probe.eval()  # a shape probe must not touch BatchNorm's running statistics
        with torch.no_grad():
            fh, fw = probe(torch.zeros(1, 3, *self.image_hw)).shape[-2:]
        probe.train()
        self.feature_hw = (int(fh), int(fw))
        self.register_buffer("pos_2d", sine_embedding_2d(fh, fw, d_model), persistent=False)  # (h*w, D)

    @property
    def n_tokens(self) -> int:
        return self.n_cameras * self.feature_hw[0] * self.feature_hw[1]

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 images ``(B, K, ...)`` -> tokens ``(B, K*h*w, D)`` and positions ``(K*h*w, D)``."""
        x = images_to_float(images, self.image_hw)  # (B, K, 3, H, W)
        b, k = x.shape[:2]
        if k != self.n_cameras:
            raise ValueError(f"expected {self.n_cameras} camera images, got {k}")
        if self.training and self.shift_px:
            x = random_shift(x.flatten(0, 1), self.shift_px).reshape(x.shape)
        if self.shared:
            feats = self.backbones[0](x.flatten(0, 1))  # (B*K, C, h, w)
            feats = self.proj(feats).flatten(2).transpose(1, 2)  # (B*K, h*w, D)
            tokens = feats.reshape(b, k * feats.shape[1], -1)  # (B, K*h*w, D)
        else:
            per_cam = [
                self.proj(net(x[:, i])).flatten(2).transpose(1, 2)  # (B, h*w, D)
                for i, net in enumerate(self.backbones)
            ]
            tokens = torch.cat(per_cam, dim=1)  # (B, K*h*w, D)
        pos = (self.pos_2d[None, :, :] + self.camera_embed[:, None, :]).reshape(-1, tokens.shape[-1])
        return tokens, pos  # (B, K*h*w, D), (K*h*w, D)
