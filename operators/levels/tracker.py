"""A constant-velocity Kalman filter (filterpy) of a position along the spine.

Live, a level's position is re-estimated each time the signals grow: the causal filters and the
running normalisation move a peak by millimetres from one update to the next, and a position
jumps when a new peak changes which level it is. The fusion keeps one tracker per level; it
predicts to each update's stamp and corrects with the new estimate, so the published position
is smoothed, has a standard deviation, and can be predicted between updates (``predict_to``).
State: position (m) and velocity (m/s) in the patient frame, where a vertebra is still unless the
tissue shifts under the probe; white-acceleration process noise (``Q_discrete_white_noise``).
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

NS_PER_S = 1_000_000_000


class ConstantVelocityTracker:
    """Position and velocity along one axis from noisy position measurements at given stamps."""

    def __init__(self, position_m: float, *, stamp_ns: int, measurement_std_m: float = 0.003,
                 acceleration_std_mps2: float = 0.01, initial_velocity_std_mps: float = 0.01,
                 velocity_mps: float = 0.0) -> None:
        if not (measurement_std_m > 0 and acceleration_std_mps2 >= 0 and initial_velocity_std_mps >= 0):
            raise ValueError("measurement std must be positive, acceleration and velocity stds non-negative")
        if not math.isfinite(position_m):
            raise ValueError(f"initial position must be finite, got {position_m}")
        self.acceleration_std_mps2 = float(acceleration_std_mps2)
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x = np.array([[float(position_m)], [float(velocity_mps)]])
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[measurement_std_m**2]])
        kf.P = np.diag([measurement_std_m**2, initial_velocity_std_mps**2])
        kf.F = np.eye(2)
        kf.Q = np.zeros((2, 2))
        self._kf = kf
        self.stamp_ns = int(stamp_ns)
        self.updates = 1

    def predict_to(self, stamp_ns: int) -> float:
        """Advance the state to ``stamp_ns`` (no-op for an earlier or equal stamp); the position."""
        dt = (int(stamp_ns) - self.stamp_ns) / NS_PER_S
        if dt > 0.0:
            self._kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            self._kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=self.acceleration_std_mps2**2)
            self._kf.predict()
            self.stamp_ns = int(stamp_ns)
        return self.position_m

    def update(self, measured_m: float, stamp_ns: int) -> float:
        """Predict to ``stamp_ns`` and correct with a measured position; the filtered position."""
        if not math.isfinite(measured_m):
            raise ValueError(f"measured position must be finite, got {measured_m}")
        self.predict_to(stamp_ns)
        self._kf.update(np.array([[float(measured_m)]]))
        self.updates += 1
        return self.position_m

    @property
    def position_m(self) -> float:
        return float(self._kf.x[0, 0])

    @property
    def velocity_mps(self) -> float:
        return float(self._kf.x[1, 0])

    @property
    def position_std_m(self) -> float:
        return float(math.sqrt(max(self._kf.P[0, 0], 0.0)))
