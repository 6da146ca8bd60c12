"""The chain from one raw sensor sample to the task wrench F_s: bias, tool gravity, frame, selection, filter.

See :mod:`nldamp.ft.frames` for the sign convention and the frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nldamp._jit import jit
from nldamp._validate import axis_vector
from nldamp.errors import ConfigError
from nldamp.ft.filters import TaskFilter, WrenchKalman, _kalman_cycle
from nldamp.ft.frames import PLANAR_COMPONENTS, SensorMounting, ToolLoad, _compensate, gravity_reading
from nldamp.model.base import Mat, Vec
from nldamp.types import Wrench


@dataclass(frozen=True, slots=True)
class TaskWrench:
    """One processed sample of the task wrench (default (F_x, F_y, τ_z) at the tool, base frame).

    value: filtered [N, N, N m]; rate: its filtered time derivative [per s]; raw: the unfiltered
    task wrench after bias, gravity and frame (NaN where the sample was non-finite); accepted:
    the sample passed the gate on every axis (False: held/predicted, see :class:`~nldamp.ft.filters.WrenchKalman`);
    stamp [s], seq: those of the sensor sample; d2: per-axis innovation distance; reinit: the
    filter re-initialised an axis on this sample.
    """

    value: Vec
    rate: Vec
    raw: Vec
    accepted: bool
    stamp: float
    seq: int
    d2: Vec
    reinit: bool


@dataclass(frozen=True)
class ChainParams:
    """How sensor samples become the task wrench: mounting, tool load, the selected components
    (indices into the base-frame 6-D wrench about the tool point, default (F_x, F_y, τ_z))."""

    mounting: SensorMounting = field(default_factory=SensorMounting)
    tool: ToolLoad = field(default_factory=ToolLoad)
    components: tuple[int, ...] = PLANAR_COMPONENTS

    def __post_init__(self) -> None:
        c = tuple(self.components)
        if not c or len(set(c)) != len(c) or any(
                isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < 6 for i in c):
            raise ConfigError(f"components must be distinct indices in 0..5 (F_x, F_y, F_z, τ_x, τ_y, "
                              f"τ_z), got {self.components!r}")
        object.__setattr__(self, "components", c)


class WrenchChain:
    """Bias → tool gravity → frame → selection → filter, one :meth:`process` per sample.

    The parameters are frozen; the chain holds two pieces of state: the bias (sensor frame,
    (6,) [N, N m]; zero, or ``bias``, until :meth:`tare` replaces it) and the filter.
    """

    def __init__(self, params: ChainParams, filt: TaskFilter, bias: ArrayLike | None = None) -> None:
        if filt.dim != len(params.components):
            raise ConfigError(f"the filter has {filt.dim} axes but {len(params.components)} components "
                              f"{params.components} are selected: give the filter one axis per component")
        self.params = params
        self.filter = filt
        #: the filter when it is the Kalman filter, whose usual step then runs in one call with the chain's
        self._kalman = filt if type(filt) is WrenchKalman else None
        self._bias = axis_vector("bias", 0.0 if bias is None else bias, 6).copy()
        self._idx = np.array(params.components)
        m, tool = params.mounting, params.tool
        # the frozen parameters as the kernel takes them, converted once rather than every sample
        self._constants = (np.ascontiguousarray(m.rotation), np.ascontiguousarray(m.offset), float(tool.mass),
                           np.ascontiguousarray(tool.com), np.ascontiguousarray(tool.gravity))

    @property
    def bias(self) -> Vec:
        """The current bias [N, N m], sensor frame (a copy)."""
        return self._bias.copy()

    def kernel_bias(self) -> Vec:
        """The bias itself (not a copy), for a compiled step outside the chain (the loop's usual cycle)."""
        return self._bias

    def compensate(self, values: Vec, R_base_tool: Mat) -> Vec:
        """Steps 1–3: the raw sensor-frame sample (6,) → the base-frame wrench at the tool (6,)."""
        m, tool = self.params.mounting, self.params.tool
        return np.asarray(_compensate(values, self._bias, R_base_tool, m.rotation, m.offset, tool.mass,
                                      np.asarray(tool.com), np.asarray(tool.gravity)))

    def process(self, wrench: Wrench, R_base_tool: Mat, p_base_tool: Vec) -> TaskWrench:
        """One sensor sample at tool pose (R_base_tool, p_base_tool [m]) → the task wrench.

        The result is about the tool point wherever it is, so p_base_tool only has its shape
        checked; it is part of the signature so callers always pass the whole pose.

        A sample with any non-finite value (even in a component that is not selected: the whole
        frame is suspect) reaches the filter as NaN: not used, accepted=False, raw NaN.
        """
        values = np.asarray(wrench.values, dtype=float)
        if values.shape != (6,):
            raise ConfigError(f"a wrench sample must have 6 values, got shape {values.shape}")
        R = np.asarray(R_base_tool, dtype=float)
        p = np.asarray(p_base_tool, dtype=float)
        if R.shape != (3, 3) or p.shape != (3,):
            raise ConfigError(f"tool pose must be R_base_tool (3, 3) and p_base_tool (3,), got shapes "
                              f"{R.shape} and {p.shape}")
        R = np.ascontiguousarray(R)
        kf = self._kalman
        if kf is not None and kf.initialised:
            # the Kalman filter's usual step: steps 1-5 in one compiled call
            raw, value, rate, d2, ok, accepted, finite = _chain_kalman(
                values, self._bias, R, self._constants, self._idx, *kf.begin(), kf.kernel_constants)
            if accepted:  # no FilterStep in between
                return TaskWrench(value, rate, raw, True, wrench.stamp, wrench.seq, d2, False)
            out = kf.finish(raw, value, rate, d2, ok, accepted, finite)
        else:
            # steps 1-4 in one compiled call (the same arithmetic as compensate(), then the selection)
            raw = _task_raw(values, self._bias, R, self._constants, self._idx)
            out = self.filter.step(raw)
        return TaskWrench(out.value, out.rate, raw, out.accepted, wrench.stamp, wrench.seq, out.d2,
                          out.reinit)

    def tare(self, samples: Sequence[Wrench], R_base_tool: Mat, p_base_tool: Vec) -> Vec:
        """Set the bias from raw samples taken at rest and out of contact at one tool pose.

        bias = mean(samples) − gravity_reading(pose) (sensor frame); the filter is reset because
        its estimate was made with the old bias. Returns the new bias (a copy).
        """
        if len(samples) == 0:
            raise ConfigError("tare needs at least one wrench sample, got none")
        vals = np.array([np.asarray(s.values, dtype=float) for s in samples])
        if vals.ndim != 2 or vals.shape[1] != 6:
            raise ConfigError(f"tare samples must have 6 values each, got shape {vals.shape}")
        bad = np.flatnonzero(~np.isfinite(vals).all(axis=1))
        if bad.size:
            raise ConfigError(f"tare samples must be finite: sample(s) {bad.tolist()[:5]} are not; "
                              "re-take the tare with the sensor working")
        R = np.asarray(R_base_tool, dtype=float)
        bias: Vec = vals.mean(axis=0) - gravity_reading(self.params.tool, R @ self.params.mounting.rotation)
        self._bias = bias
        self.filter.reset()
        return bias.copy()


@jit
def _task_raw(values: Vec, bias: Vec, R_base_tool: Mat, constants: tuple[Mat, Vec, float, Vec, Vec],
              idx: NDArray[np.int64]) -> Vec:
    """The selected components of the compensated sample, or NaN on every one if any value is not finite;
    ``constants``: the mounting's R_tool_sensor and p_tool_sensor, the tool's mass, com and gravity."""
    R_tool_sensor, p_tool_sensor, mass, com, g = constants
    out = np.empty(idx.shape[0])
    for v in values:
        if not math.isfinite(v):
            out[:] = math.nan
            return out
    w = _compensate(values, bias, R_base_tool, R_tool_sensor, p_tool_sensor, mass, com, g)
    for k in range(idx.shape[0]):
        out[k] = w[idx[k]]
    return out


@jit
def _chain_kalman(values: Vec, bias: Vec, R_base_tool: Mat, constants: tuple[Mat, Vec, float, Vec, Vec],
                  idx: NDArray[np.int64], x: Vec, P: Mat, run: NDArray[np.int64],
                  kalman: tuple[float, Vec, Vec, float]) -> tuple[Vec, Vec, Vec, Vec, NDArray[np.bool_], bool, bool]:
    """:func:`_task_raw` then the Kalman filter's :func:`~nldamp.ft.filters._kalman_cycle`: (raw, value, rate, d2,
    ok, accepted, finite)."""
    raw = _task_raw(values, bias, R_base_tool, constants, idx)
    value, rate, d2, ok, accepted, finite = _kalman_cycle(x, P, run, raw, kalman)
    return raw, value, rate, d2, ok, accepted, finite
