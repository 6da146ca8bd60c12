"""A simulated ATI Net CAN OEM force/torque sensor, answering the requests of
:mod:`nldamp.hal.can.ati` from the world's sensor sample."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nldamp.errors import ConfigError, FrameError
from nldamp.hal.can.ati import (
    ATI_STATUS_ANY_ERROR,
    ATI_STATUS_BAD_CALIBRATION,
    AtiOp,
    ati_ids,
    ati_wrench_to_gauges,
    decode_ati_request,
    encode_ati_calibration,
    encode_ati_counts,
    encode_ati_firmware,
    encode_ati_matrix_row,
    encode_ati_serial,
    encode_ati_sg,
    encode_ati_units,
)
from nldamp.hal.can.frame import INT16_MAX, Frame
from nldamp.sim.world import SimWorld


def realistic_calibration(force_range: float = 290.0, torque_range: float = 10.0,
                          counts_per_force: int = 1_000_000, counts_per_torque: int = 1_000_000,
                          full_scale: float = 0.8, crosstalk: float = 0.02,
                          seed: int = 45) -> NDArray[np.float64]:
    """A calibration matrix (6×6, rows F_x..τ_z, columns SG0..SG5) of the shape a real one has.

    Three beams at 0°, 120°, 240°, two gauges each: an even gauge bends with the tangential force
    and τ_z, an odd one with F_z and the bending moments; a few per cent of cross-talk from a fixed
    seed. Gauges reach ``full_scale`` of INT16 at ``force_range`` [N] (F_z at twice that) and
    ``torque_range`` [N m]. Rounded to float32, as the sensor stores and sends it, so host and
    simulated sensor use exactly the same numbers.
    """
    angles = np.deg2rad([0.0, 120.0, 240.0])
    g_max = full_scale * INT16_MAX
    C = np.zeros((6, 6))  # gauges per unit wrench
    for i, a in enumerate(angles):
        C[2 * i] = [-math.sin(a) * g_max / force_range, math.cos(a) * g_max / force_range, 0.0,
                    0.0, 0.0, g_max / torque_range / 3.0]
        C[2 * i + 1] = [0.0, 0.0, g_max / (2 * force_range) / 3.0,
                        math.sin(a) * g_max / torque_range, -math.cos(a) * g_max / torque_range, 0.0]
    rng = np.random.default_rng(seed)
    C = C + crosstalk * rng.uniform(-1.0, 1.0, (6, 6)) * np.abs(C).max(axis=1, keepdims=True)
    counts = np.array([counts_per_force] * 3 + [counts_per_torque] * 3, dtype=float)
    M: NDArray[np.float64] = (counts[:, None] * np.linalg.inv(C)).astype(np.float32).astype(np.float64)
    return M


class SimAtiSensor:
    """An ATI Net CAN OEM sensor at CAN base ``base`` reading the world's sensor sample.

    Answers READ_SG (status + six gauges in two frames), READ_MATRIX rows, READ_SERIAL,
    SET_CALIBRATION (echo; an index ≥ ``calibrations`` sets "bad active calibration"),
    READ_COUNTS_PER_UNIT, READ_UNIT_CODES (N, N-m), READ_FIRMWARE; RESET selects calibration 0
    and answers nothing. The sample is :meth:`SimWorld.sensor_sample` — the plant's contact
    wrench at the tool pose through :func:`~nldamp.sim.sensor.sensor_reading`, with the world's
    :class:`~nldamp.sim.sensor.SensorModel` noise, bias, delay and dropout — turned into gauges by
    the inverse of the calibration (:func:`~nldamp.hal.can.ati.ati_wrench_to_gauges`). A lost
    sample (dropout, or the model's delay line still empty) gets no answer; a non-finite one
    (the world's ``nan`` fault) is sent as zero gauges with status "any error"; a saturated one
    carries the saturation status of :func:`~nldamp.hal.can.ati.ati_wrench_to_gauges`.
    """

    def __init__(self, world: SimWorld, base: int = 0x68, matrix: ArrayLike | None = None,
                 counts_per_force: int = 1_000_000, counts_per_torque: int = 1_000_000,
                 serial: str = "FT-SIM01", firmware: tuple[int, int, int] = (2, 1, 0x0100),
                 calibrations: int = 1) -> None:
        self.world = world
        self.base = base
        ati_ids(base)  # validates the base
        M = realistic_calibration(counts_per_force=counts_per_force, counts_per_torque=counts_per_torque) \
            if matrix is None else np.asarray(matrix, dtype=np.float32).astype(np.float64)
        if M.shape != (6, 6) or not np.all(np.isfinite(M)) or abs(np.linalg.det(M)) < 1e-300:
            raise ConfigError(f"ATI calibration matrix must be 6×6, finite and invertible, got shape {M.shape}")
        self.matrix = M
        self.counts_per_force = counts_per_force
        self.counts_per_torque = counts_per_torque
        encode_ati_counts(base, counts_per_force, counts_per_torque)  # validates the counts
        encode_ati_serial(base, serial)
        encode_ati_firmware(base, *firmware)
        if not 1 <= calibrations <= 16:
            raise ConfigError(f"calibrations must be 1..16, got {calibrations!r}")
        self.serial = serial
        self.firmware = firmware
        self.calibrations = calibrations
        self.calibration = 0
        self.samples = 0
        # injected faults, set by the devices' fault injection (:mod:`.faults`)
        self.status_bits = 0
        self.status_count: int | None = None
        self.drop_count = 0
        self.bad_dlc_count = 0

    def gauges(self, values: ArrayLike) -> tuple[tuple[int, int, int, int, int, int], int]:
        """The raw gauges and status for a sensor-frame sample (6,) [N, N m]."""
        v = np.asarray(values, dtype=float)
        if not np.all(np.isfinite(v)):
            return (0, 0, 0, 0, 0, 0), ATI_STATUS_ANY_ERROR
        return ati_wrench_to_gauges(v, self.matrix, self.counts_per_force, self.counts_per_torque)

    def handle(self, frame: Frame) -> list[Frame]:
        """The answer frames to one request (FrameError: not a request this sensor answers)."""
        op, arg = decode_ati_request(frame, self.base)
        b = self.base
        if op is AtiOp.READ_SG:
            return self._sg()
        if op is AtiOp.READ_MATRIX:
            return list(encode_ati_matrix_row(b, self.matrix[int(arg or 0)].tolist()))
        if op is AtiOp.READ_SERIAL:
            return [encode_ati_serial(b, self.serial)]
        if op is AtiOp.SET_CALIBRATION:
            self.calibration = int(arg or 0)
            return [encode_ati_calibration(b, self.calibration)]
        if op is AtiOp.READ_COUNTS_PER_UNIT:
            return [encode_ati_counts(b, self.counts_per_force, self.counts_per_torque)]
        if op is AtiOp.READ_UNIT_CODES:
            return [encode_ati_units(b, "N", "N-m")]
        if op is AtiOp.READ_FIRMWARE:
            return [encode_ati_firmware(b, *self.firmware)]
        if op is AtiOp.RESET:
            self.calibration = 0
            return []
        raise FrameError(f"ATI request {frame}: opcode {op.name} is not answered by the simulated sensor")

    def _sg(self) -> list[Frame]:
        sample, _, _ = self.world.sensor_sample()
        self.samples += 1
        if self.drop_count > 0:
            self.drop_count -= 1
            return []
        if sample is None:
            return []
        gauges, status = self.gauges(sample)
        if self.calibration >= self.calibrations:
            status |= ATI_STATUS_BAD_CALIBRATION | ATI_STATUS_ANY_ERROR
        if self.status_bits and (self.status_count is None or self.status_count > 0):
            status |= self.status_bits
            if self.status_count is not None:
                self.status_count -= 1
        even, odd = encode_ati_sg(self.base, status, gauges)
        if self.bad_dlc_count > 0:
            self.bad_dlc_count -= 1
            odd = Frame(odd.can_id, odd.data[:-1])
        return [even, odd]
