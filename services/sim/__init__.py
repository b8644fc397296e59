"""The simulated rig: physics (``physics.Rig``), webcam-like measurement, and the gymnasium env.

``SoftStewartEnv`` is imported lazily so that importing ``services.sim`` (e.g. for the
CLI) does not pull in gymnasium.
"""

from __future__ import annotations

__all__ = ["SoftStewartEnv"]


def __getattr__(name: str):
    if name == "SoftStewartEnv":
        from services.sim.env import SoftStewartEnv

        return SoftStewartEnv
    raise AttributeError(f"module 'services.sim' has no attribute {name!r}")
