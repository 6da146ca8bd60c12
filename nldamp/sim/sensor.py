"""A simulated 6-axis F/T sensor: what the plant's contact wrench looks like from the sensor.

:func:`sensor_reading` expresses the plant's task wrench F_s (F_x, F_y, τ_z at the tool tip, base
frame, as :mod:`nldamp.sim.contact`) as the clean sensor-frame sample a sensor mounted with a
:class:`~nldamp.ft.frames.SensorMounting` would give, tool weight included. It uses the F/T chain's
own transforms backwards, so :meth:`nldamp.ft.chain.WrenchChain.process` of a clean reading gives
F_s back to rounding. :class:`SensorNoise` then corrupts that stream as a real sensor does:
constant bias, white noise, spikes, a transport delay and lost samples, reproducibly for a seed.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from nldamp._validate import axis_vector, whole
from nldamp.errors import ConfigError
from nldamp.ft.frames import PLANAR_COMPONENTS, SensorMounting, ToolLoad, base_to_sensor, gravity_reading
from nldamp.model.base import Mat, Vec

#: Example sensor-frame noise std (F_x, F_y, F_z [N], τ_x, τ_y, τ_z [N m]) at 1 kHz, of the order
#: given for the ATI Mini45 (≈ 0.06 N, ≈ 0.0013 N m). An example only: use your sensor's data sheet.
EXAMPLE_NOISE_STD = (0.06, 0.06, 0.06, 0.0013, 0.0013, 0.0013)


def sensor_reading(task_wrench: ArrayLike, R_base_tool: Mat, p_base_tool: Vec,
                   mounting: SensorMounting, tool: ToolLoad,
                   components: Sequence[int] = PLANAR_COMPONENTS) -> Vec:
    """The clean sensor-frame sample (6,) [N, N m] for task wrench F_s at a tool pose.

    ``task_wrench`` holds the ``components`` of the base-frame wrench about the tool point (the
    others are zero: a planar contact has no F_z, τ_x, τ_y); the result is that wrench moved to
    the sensor origin and rotated into the sensor frame, plus what the tool's weight makes the
    sensor read — the inverse of :meth:`~nldamp.ft.chain.WrenchChain.process` without bias/filter.
    p_base_tool only has its shape checked (the wrench is about the tool point).
    """
    f = np.asarray(task_wrench, dtype=float)
    idx = list(components)
    if f.shape != (len(idx),):
        raise ConfigError(f"task wrench must have {len(idx)} values for components {tuple(idx)}, "
                          f"got shape {f.shape}")
    R = np.asarray(R_base_tool, dtype=float)
    if R.shape != (3, 3) or np.shape(p_base_tool) != (3,):
        raise ConfigError(f"tool pose must be R_base_tool (3, 3) and p_base_tool (3,), got shapes "
                          f"{R.shape} and {np.shape(p_base_tool)}")
    w_base = np.zeros(6)
    w_base[idx] = f
    return base_to_sensor(w_base, mounting, R) + gravity_reading(tool, R @ mounting.rotation)


def _probability(name: str, value: float) -> float:
    p = float(value)
    if not (math.isfinite(p) and 0.0 <= p <= 1.0):
        raise ConfigError(f"{name} must be a probability in [0, 1], got {value!r}")
    return p


@dataclass(frozen=True, eq=False)
class SensorModel:
    """How a simulated sensor corrupts the clean sensor-frame wrench; all per-axis values (6,)
    in the sensor frame (a scalar applies to every axis).

    noise_std [N, N m]: white Gaussian noise per sample (e.g. :data:`EXAMPLE_NOISE_STD`);
    bias [N, N m]: a constant offset (what a tare removes); delay: whole samples between the
    measurement and its delivery (≥ 0); dropout: probability that a sample is lost (delivered as
    None); spike_probability: probability that a sample carries a spike, which adds
    ±spike_magnitude [N, N m] (independent random sign per axis); seed: of the numpy Generator,
    so a model gives the same stream every run. Compared by identity (holds arrays).
    """

    noise_std: ArrayLike = 0.0
    bias: ArrayLike = 0.0
    delay: int = 0
    dropout: float = 0.0
    spike_probability: float = 0.0
    spike_magnitude: ArrayLike = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "noise_std", axis_vector("noise_std", self.noise_std, 6, low=0.0))
        object.__setattr__(self, "bias", axis_vector("bias", self.bias, 6))
        object.__setattr__(self, "spike_magnitude",
                           axis_vector("spike_magnitude", self.spike_magnitude, 6, low=0.0))
        whole("delay [samples]", self.delay)
        object.__setattr__(self, "dropout", _probability("dropout", self.dropout))
        object.__setattr__(self, "spike_probability",
                           _probability("spike_probability", self.spike_probability))
        whole("seed", self.seed)


class SensorNoise:
    """Applies a :class:`SensorModel` to a stream of clean sensor-frame wrenches, one per sample.

    Per sample, in this order: + bias, + noise, + spike (with its probability), lost (with the
    dropout probability), then the delay line: :meth:`apply` returns the sample taken ``delay``
    calls earlier, or None if that one was lost — and None for the first ``delay`` calls, when
    nothing has arrived yet. Every call draws the same amount of randomness whatever happens, so
    a delayed stream is the undelayed one shifted by exactly ``delay`` samples, lost samples
    included. Counters: :attr:`dropped`, :attr:`spikes`.
    """

    def __init__(self, model: SensorModel) -> None:
        self.model = model
        self._bias = np.asarray(model.bias)
        self._std = np.asarray(model.noise_std)
        self._spike = np.asarray(model.spike_magnitude)
        self.reset()

    def reset(self) -> None:
        """Back to the start of the stream: same seed, empty delay line, zero counters."""
        self._rng = np.random.default_rng(int(self.model.seed))
        self._line: deque[Vec | None] = deque()
        self.dropped = 0
        self.spikes = 0

    def apply(self, values: ArrayLike) -> Vec | None:
        """The sample (6,) the reader gets for clean sensor-frame ``values`` (6,), or None."""
        v = np.asarray(values, dtype=float)
        if v.shape != (6,):
            raise ConfigError(f"a sensor sample must have 6 values, got shape {v.shape}")
        rng = self._rng
        noise = rng.standard_normal(6)
        signs = rng.integers(0, 2, 6) * 2.0 - 1.0
        u_spike, u_drop = rng.random(2)
        out: Vec | None = v + self._bias + self._std * noise
        if u_spike < self.model.spike_probability:
            self.spikes += 1
            out = out + signs * self._spike
        if u_drop < self.model.dropout:
            self.dropped += 1
            out = None
        self._line.append(out)
        if len(self._line) <= self.model.delay:
            return None
        return self._line.popleft()


#: the simulated sensor of non-ideal runs: data-sheet noise, a bias of a few N, one sample late
REAL_SENSOR = SensorModel(noise_std=EXAMPLE_NOISE_STD, bias=(0.8, -1.2, 0.5, 0.02, -0.01, 0.03), delay=1)
