"""The simulated world behind the in-process and Zenoh backends: a plant, a held torque, brakes,
and a force/torque sensor mounted on the tool.

It advances the plant to whatever time the loop's clock says (whole plant steps), records every
plant sample (unless ``record`` is off: a run until stopped keeps no trace), and produces sensor
samples as a real sensor would read them: in the sensor frame, with the tool's weight, and
corrupted by a :class:`~nldamp.sim.sensor.SensorModel`.

The plant is the planar arm's (:class:`~nldamp.sim.plant.Plant`, wrench (F_x, F_y, τ_z)) or any URDF arm's in
SE(3) (:class:`~nldamp.sim.spatial_plant.SpatialPlant`, the 6-D wrench about the tool point); the tool pose
and the wrench's components come from it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from nldamp.errors import ConfigError
from nldamp.ft.frames import PLANAR_COMPONENTS, SensorMounting, ToolLoad, planar_tool_pose
from nldamp.model.base import Mat, Vec
from nldamp.sim.plant import Plant
from nldamp.sim.sensor import SensorModel, SensorNoise, sensor_reading
from nldamp.sim.spatial_plant import SpatialPlant

#: the injected spike [N, N m] on each sensor-frame axis
SPIKE = np.array([50.0, 50.0, 50.0, 5.0, 5.0, 5.0])


class SimWorld:
    """A plant under a held torque, with brakes and a sensor; see the module docstring."""

    def __init__(self, plant: Plant | SpatialPlant, mounting: SensorMounting | None = None,
                 tool: ToolLoad | None = None, sensor: SensorModel | None = None, record: bool = True) -> None:
        self.plant = plant
        self.n_joints = plant.arm.n_joints
        # load the compiled plant kernels now, not inside the first control cycle
        zero = np.zeros(self.n_joints)
        if isinstance(plant, SpatialPlant):
            SpatialPlant(plant.arm, plant.contact, plant.q, plant.qd, plant.dt).advance(zero, 1)
            self.components: tuple[int, ...] = (0, 1, 2, 3, 4, 5)  #: what the plant's wrench holds of the 6-D one
        else:
            Plant(plant.arm, plant.workpiece, plant.q, plant.qd, plant.dt).advance(zero, 1)
            self.components = PLANAR_COMPONENTS
        self.mounting = mounting or SensorMounting()
        self.tool = tool or ToolLoad()
        # and the sensor's frame kernels: compiling them in a cold cache can take seconds, inside a first request
        sensor_reading(np.zeros(len(self.components)), np.eye(3), np.zeros(3), self.mounting, self.tool,
                       self.components)
        self._noise = SensorNoise(sensor or SensorModel())
        self._tau = np.zeros(self.n_joints)
        self._braked = True
        #: keep every plant sample for :meth:`trace` (a finite run); off, memory stays flat (a service)
        self.record = record
        self._t: list[Vec] = [np.zeros(1)]
        self._q: list[Mat] = [plant.q[None, :]]
        self._w: list[Mat] = [plant.wrench[None, :]]
        self._sensor_off = np.zeros(6)
        #: injected faults, for tests and demos: "freeze" (the world stops: every sample goes
        #: stale), "hang" (the world blocks whoever advances it until the fault is removed: a
        #: driver call that never returns), "drop" (F/T samples lost), "nan" (F/T samples NaN),
        #: "spike" (±SPIKE on every F/T sample, alternating in sign: a sensor that has gone bad),
        #: "fail" (advancing raises RuntimeError: a bug in the simulator)
        self.inject: set[str] = set()
        self._spike_sign = 1.0

    @property
    def t(self) -> float:
        return self.plant.t

    def advance_to(self, t: float) -> None:
        """Advance whole plant steps up to time ``t`` [s] under the held torque (or the brakes)."""
        while "hang" in self.inject:
            time.sleep(1e-3)
        if "freeze" in self.inject:
            return
        if "fail" in self.inject:
            raise RuntimeError("injected fault: the world fails to advance")
        target = math.floor(t / self.plant.dt + 1e-6)
        steps = target - self.plant.steps
        if steps <= 0:
            return
        seg = self.plant.hold(steps) if self._braked else self.plant.advance(self._tau, steps)
        if self.record:
            self._t.append(seg.t)
            self._q.append(seg.q)
            self._w.append(seg.wrench)

    def set_torque(self, tau: Vec) -> None:
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (self.n_joints,) or not np.all(np.isfinite(tau)):
            raise ConfigError(f"torque must be {self.n_joints} finite values, got {tau!r}")
        self._tau = tau.copy()

    @property
    def torque(self) -> Vec:
        """The held torque [N m] (zero while braked)."""
        return self._tau.copy()

    @property
    def braked(self) -> bool:
        return self._braked

    def brake(self, on: bool) -> None:
        self._braked = on
        if on:
            self._tau = np.zeros(self.n_joints)

    def joint_state(self) -> tuple[Vec, Vec, float, int]:
        return self.plant.q.copy(), self.plant.qd.copy(), self.plant.t, self.plant.steps

    def sensor_sample(self) -> tuple[Vec | None, float, int]:
        plant = self.plant
        R, p = plant.tool_pose() if isinstance(plant, SpatialPlant) else planar_tool_pose(plant.arm.pose(plant.q))
        clean = sensor_reading(plant.wrench, R, p, self.mounting, self.tool, self.components) - self._sensor_off
        sample = self._noise.apply(clean)
        if "drop" in self.inject:
            sample = None
        elif "nan" in self.inject:
            sample = np.full(6, np.nan)
        elif "spike" in self.inject and sample is not None:
            self._spike_sign = -self._spike_sign
            sample = sample + self._spike_sign * SPIKE
        return sample, self.plant.t, self.plant.steps

    def tare_sensor(self) -> None:
        """A device-side zero: cancels the simulated bias, as a sensor with hardware tare does."""
        self._sensor_off = np.asarray(self._noise.model.bias, dtype=float).copy()

    def trace(self) -> tuple[Vec, Mat, Mat]:
        """Every plant sample so far: times [s], joint angles, true contact wrench (F_x, F_y, τ_z; the 6-D one of
        a spatial plant)."""
        return np.concatenate(self._t), np.concatenate(self._q), np.concatenate(self._w)
