"""Cartesian impedance control, wrench estimation and safety limits — pure numpy, shared by sim and real robot."""

from terdagger.control.impedance import (
    CartesianImpedanceController,
    ControllerFault,
    ImpedanceGains,
    SafetyLimits,
    TargetReport,
)
from terdagger.control.wrench import WrenchEstimator, estimate_wrench

__all__ = [
    "CartesianImpedanceController",
    "ControllerFault",
    "ImpedanceGains",
    "SafetyLimits",
    "TargetReport",
    "WrenchEstimator",
    "estimate_wrench",
]
