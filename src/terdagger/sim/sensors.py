"""Simulated sensors: a joint-torque sensor (noise and bias drift) and camera image noise."""

from __future__ import annotations

import numpy as np


class JointTorqueSensor:
    """``tau_ext`` as a joint-torque sensor reports it: truth + white noise + a bounded random-walk bias."""

    def __init__(self, rng: np.random.Generator, noise_std_nm: float, drift_nm: float, bias_max_nm: float, n: int = 7):
        self.rng = rng
        self.noise_std_nm = float(noise_std_nm)
        self.drift_nm = float(drift_nm)
        self.bias_max_nm = float(bias_max_nm)
        self.bias_nm = np.zeros(n)
        self.n = n

    def read(self, tau_true_nm: np.ndarray) -> np.ndarray:
        out = tau_true_nm.copy()
        if self.drift_nm > 0:
            self.bias_nm += self.drift_nm * self.rng.standard_normal(self.n)
            np.clip(self.bias_nm, -self.bias_max_nm, self.bias_max_nm, out=self.bias_nm)
            out += self.bias_nm
        if self.noise_std_nm > 0:
            out += self.noise_std_nm * self.rng.standard_normal(self.n)
        return out


def add_image_noise(img: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    """Gaussian pixel noise on a uint8 image (returns a new array)."""
    if std <= 0:
        return img
    noisy = img.astype(np.int16) + np.rint(rng.normal(0.0, std, img.shape)).astype(np.int16)
    return np.clip(noisy, 0, 255).astype(np.uint8)
