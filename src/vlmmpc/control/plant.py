"""The engine-lag plant after feedback linearisation (paper eq. 9–13, SPEC §2).

State x = [s, v, a] (m, m/s, m/s²), input u = desired acceleration (m/s²):
ṡ = v, v̇ = a, ȧ = (u − a)/τ. Discretised exactly under a zero-order hold on u at Δt.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.linalg import expm


@lru_cache(maxsize=32)
def discretize(tau: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH matrices ``(A, B)``, shapes (3, 3) and (3,), for lag ``tau`` (s) and step ``dt`` (s)."""
    if tau <= 0 or dt <= 0:
        raise ValueError(f"tau and dt must be positive, got tau={tau}, dt={dt}")
    ac = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
    bc = np.array([0.0, 0.0, 1.0 / tau])
    m = np.zeros((4, 4))
    m[:3, :3] = ac
    m[:3, 3] = bc
    e = expm(m * dt)
    a, b = e[:3, :3], e[:3, 3]
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b


@dataclass
class Plant:
    """Simulated ego longitudinal dynamics. ``step(u)`` advances by ``dt``; v never goes below 0
    (no reversing: on reaching 0 the car stays, with a ≥ 0)."""

    tau: float = 0.5
    dt: float = 0.1
    x: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.x = np.asarray(self.x, dtype=float).copy()
        self._a, self._b = discretize(self.tau, self.dt)

    def step(self, u: float) -> np.ndarray:
        self.advance(u)
        return self.x.copy()

    def advance(self, u: float) -> None:
        """:meth:`step` without the returned copy (the closed loop's per-step call). The product
        stays a NumPy matmul: scalar Python arithmetic rounds differently (BLAS uses FMA)."""
        nxt = self._a @ self.x
        nxt += self._b * float(u)
        if nxt[1] < 0.0:  # it stops within this step and stays there (never reverses)
            nxt[0] = min(max(nxt[0], self.x[0]), self.x[0] + max(self.x[1], 0.0) * self.dt)
            nxt[1] = 0.0
            nxt[2] = max(nxt[2], 0.0)
        self.x = nxt
