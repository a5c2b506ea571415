"""Insertion task definitions: socket and plug geometry, success test, realism knobs.

A task is a frozen dataclass registered by name. Geometry is in the socket frame: z up, origin on the
socket's top face at the centre of the hole pattern, x along the socket's long side. All lengths in metres.

Chamfer default (``chamfer_m = 1.0e-3``): real USB-A receptacles and mains sockets have lead-ins of roughly
0.5-1.5 mm. NOTES.md measured that the capture range of a 45-degree chamfer of width c is c + 0.05 mm (the
half-clearance) at the stiffnesses used here, so the default of 1 mm gives a capture range of 1.05 mm: a base
policy that localises the socket from 120x160 images (about 0.5 mm per wrist-camera pixel at the approach
height) has a real chance but no margin, which is the regime the paper studies.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Hole:
    """One hole of the socket and the matching plug feature.

    ``shape`` is ``"rect"`` (size_m = (width x, height y) of the receptacle) or ``"round"`` (size_m = (diameter,
    diameter)). The plug feature is ``clearance_m`` smaller in each dimension (0.1 mm: 0.05 mm per side).
    """

    shape: str
    center_m: tuple[float, float]
    size_m: tuple[float, float]

    def __post_init__(self) -> None:
        if self.shape not in ("rect", "round"):
            raise ValueError(f"Hole.shape must be 'rect' or 'round', got {self.shape!r}")


@dataclass(frozen=True)
class Realism:
    """Per-episode randomisation and sensor realism. Each knob is off when its size is 0 / flag False.

    Defaults: the paper's set-up (only the socket's y varies) plus the sensor-level realism that a real camera
    and a real FR3 give: pixel noise on both cameras and joint-torque sensor noise with a slow bias drift.
    """

    # scene randomisation (off by default: the paper varies only the socket's y)
    lighting: bool = False  # random light direction and intensity
    texture: bool = False  # random table / socket / plug colours
    camera_jitter_m: float = 0.0  # front-camera position jitter (uniform, per axis)
    camera_jitter_rad: float = 0.0  # front-camera orientation jitter (uniform, per axis)
    socket_yaw_rad: float = 0.0  # socket yaw, uniform in [-a, a]
    plug_offset_m: float = 0.0  # plug mounting offset in the hand, uniform in [-a, a] along x and y
    # sensor realism (on by default)
    image_noise_std: float = 2.0  # Gaussian pixel noise [uint8 levels]
    torque_noise_std_nm: float = 0.05  # joint-torque sensor white noise [Nm]
    torque_bias_drift_nm: float = 0.002  # random-walk bias increment per 1 ms step [Nm]
    torque_bias_max_nm: float = 0.3  # bound of the bias drift [Nm]
    torque_filter_hz: float = 30.0  # first-order low-pass on the estimate (0 = off), like Franka's filtered values

    @classmethod
    def clean(cls) -> "Realism":
        """No noise and no randomisation at all (ground-truth tests)."""
        return cls(image_noise_std=0.0, torque_noise_std_nm=0.0, torque_bias_drift_nm=0.0, torque_filter_hz=0.0)

    @classmethod
    def hard(cls) -> "Realism":
        """A real cell: everything on."""
        return cls(
            lighting=True,
            texture=True,
            camera_jitter_m=0.005,
            camera_jitter_rad=0.01,
            socket_yaw_rad=np.deg2rad(0.3),
            plug_offset_m=0.0003,
        )


@dataclass(frozen=True)
class TaskSpec:
    """A registered insertion task."""

    name: str
    holes: tuple[Hole, ...]
    hole_depth_m: float  # depth of every hole below the top face
    plug_length_m: float  # length of the plug features (shell / pins) below the plug carrier
    success_depth_m: float  # insertion depth of the plug tip below the top face that counts as success
    # ... with the tip this close to the socket axis: a plug at that depth further out went down beside the
    # block (its top is socket_height_m above the table), not into the holes, whose clearance is 0.1 mm
    success_lateral_m: float = 1.0e-3
    clearance_m: float = 1.0e-4  # plug feature is this much smaller than the hole (total, not per side)
    chamfer_m: float = 1.0e-3  # 45-degree lead-in width around every hole opening
    socket_half_extent_m: tuple[float, float] = (0.02, 0.015)  # half size of the socket block in x, y
    socket_height_m: float = 0.03  # top face height above the table
    carrier_half_m: tuple[float, float, float] = (0.012, 0.008, 0.006)  # plug carrier box half sizes
    round_sides: int = 8  # faces of the polygonal wall approximating a round hole
    socket_x_m: float = 0.5  # socket position in the robot base frame
    socket_y_range_m: tuple[float, float] = (-0.05, 0.05)  # sampled uniformly per episode
    start_height_m: float = 0.30  # initial plug-tip height above the socket top
    approach_height_m: float = 0.08  # the experts' approach pose above the target
    max_steps: int = 500  # 10 s at 50 Hz
    jam_force_n: float = 20.0  # |F| of the filtered estimate above this for jam_hold_steps -> "jam" termination
    jam_hold_steps: int = 5
    realism: Realism = field(default_factory=Realism)

    def __post_init__(self) -> None:
        if not self.holes:
            raise ValueError(f"task {self.name!r} has no holes")
        if self.chamfer_m < 0 or self.clearance_m <= 0:
            raise ValueError(f"task {self.name!r}: chamfer must be >= 0 and clearance > 0")
        if not 0.0 < self.success_lateral_m < min(self.socket_half_extent_m):
            raise ValueError(f"task {self.name!r}: success_lateral_m must be in (0, the socket's half extent)")
        if self.success_depth_m >= min(self.hole_depth_m, self.plug_length_m):
            raise ValueError(f"task {self.name!r}: success depth must be less than hole depth and plug length")

    @property
    def capture_range_m(self) -> float:
        """Lateral misalignment the chamfer still guides in: c + clearance / 2 (measured in NOTES.md)."""
        return self.chamfer_m + 0.5 * self.clearance_m

    def replace(self, **changes) -> "TaskSpec":
        """A copy with fields changed; ``realism`` may be given as a dict of Realism fields."""
        if isinstance(changes.get("realism"), dict):
            changes["realism"] = dataclasses.replace(self.realism, **changes["realism"])
        return dataclasses.replace(self, **changes)


_REGISTRY: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec) -> TaskSpec:
    if spec.name in _REGISTRY:
        raise ValueError(f"task {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def get_task(name: str) -> TaskSpec:
    """The registered task ``name``; an unknown name lists the valid ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(sorted(_REGISTRY))}") from None


def task_names() -> list[str]:
    return sorted(_REGISTRY)


# USB-A: a 12.0 x 4.5 mm receptacle, the plug shell 0.1 mm smaller (11.9 x 4.4 mm).
register_task(
    TaskSpec(
        name="usb",
        holes=(Hole("rect", (0.0, 0.0), (0.0120, 0.0045)),),
        hole_depth_m=0.012,
        plug_length_m=0.014,
        success_depth_m=0.009,
        socket_half_extent_m=(0.015, 0.010),
        carrier_half_m=(0.009, 0.005, 0.006),
    )
)

# Two round pins (4.0 mm, 19 mm apart, as a Europlug) into two 4.1 mm holes.
register_task(
    TaskSpec(
        name="two_pin",
        holes=(Hole("round", (-0.0095, 0.0), (0.0041, 0.0041)), Hole("round", (0.0095, 0.0), (0.0041, 0.0041))),
        hole_depth_m=0.017,
        plug_length_m=0.016,
        success_depth_m=0.012,
        socket_half_extent_m=(0.02, 0.012),
        carrier_half_m=(0.016, 0.008, 0.006),
    )
)

# Three round pins (4.0 mm) in a triangle into 4.1 mm holes: two line pins and one earth pin.
register_task(
    TaskSpec(
        name="three_pin",
        holes=(
            Hole("round", (-0.0095, -0.0045), (0.0041, 0.0041)),
            Hole("round", (0.0095, -0.0045), (0.0041, 0.0041)),
            Hole("round", (0.0, 0.009), (0.0041, 0.0041)),
        ),
        hole_depth_m=0.017,
        plug_length_m=0.016,
        success_depth_m=0.012,
        socket_half_extent_m=(0.02, 0.018),
        carrier_half_m=(0.016, 0.013, 0.006),
    )
)
