"""The drives of one arm on a shared :class:`~nldamp.sim.world.SimWorld`, advanced in lockstep
with SYNC (:mod:`nldamp.sim.can`): each joint its own drive, with its own scale."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

import numpy as np
from canopen.sdo.exceptions import SdoAbortedError

from nldamp.errors import ConfigError
from nldamp.hal.can.canopen301 import ABORT_VALUE_RANGE
from nldamp.hal.can.scaling import JointScale, permille_to_torque
from nldamp.sim.can.drive import SimDrive
from nldamp.sim.can.od import DriveConfig
from nldamp.sim.world import SimWorld

log = logging.getLogger(__name__)


class SimCanArm:
    """The drives of one arm on a shared :class:`~nldamp.sim.world.SimWorld`, advanced in lockstep
    with SYNC (:mod:`nldamp.sim.can`, lockstep).

    nodes: the CANopen node id of each joint, in joint order; scales: one
    :class:`~nldamp.hal.can.scaling.JointScale` per joint (or one for all); period [s]: the
    communication cycle period the drives ship with (0x1006), a whole number of plant steps;
    brakes: hold the whole arm while any joint is not driven (else undriven joints get zero torque).
    """

    def __init__(self, world: SimWorld, nodes: Sequence[int], scales: JointScale | Sequence[JointScale],
                 period: float = 1e-3, config: DriveConfig | None = None, brakes: bool = True) -> None:
        n = world.n_joints
        ids = list(nodes)
        if len(ids) != n:
            raise ConfigError(f"the arm has {n} joints: give one node id per joint, got {ids}")
        if len(set(ids)) != n or not all(isinstance(i, int) and 1 <= i <= 127 for i in ids):
            raise ConfigError(f"node ids must be distinct integers in 1..127, got {ids}")
        per_joint = [scales] * n if isinstance(scales, JointScale) else list(scales)
        if len(per_joint) != n:
            raise ConfigError(f"give one JointScale per joint ({n}), got {len(per_joint)}")
        self.world = world
        self.brakes = brakes
        self.period = float(period)
        if not (math.isfinite(self.period) and self.period > 0) or \
                self._period_steps(round(self.period * 1e6)) is None:
            raise ConfigError(f"period must be a whole number of plant steps of {world.plant.dt * 1e6:g} µs, "
                              f"got {period!r} s")
        self.config = config or DriveConfig()
        self.drives = [SimDrive(self, node, j, per_joint[j], self.config, self.period) for j, node in enumerate(ids)]
        self.syncs = 0
        self._ports: list[object] = []  #: the SimCanDevices of the buses the drives are on
        self._pending: dict[int, int] = {}  #: SYNCs received per port and not yet acted on
        self._deferred: list[Callable[[], None]] = []  #: what waits for the cycle in progress

    @property
    def steps_per_period(self) -> int:
        return round(self.period / self.world.plant.dt)

    def _period_steps(self, period_us: int) -> int | None:
        """Plant steps in a communication cycle period [µs], or None if not a whole number ≥ 1."""
        steps = period_us * 1e-6 / self.world.plant.dt
        return round(steps) if round(steps) >= 1 and abs(steps - round(steps)) <= 1e-6 else None

    def set_period_us(self, period_us: int) -> None:
        """A master wrote 0x1006: the world advances that much per SYNC from now on (0: not
        set, keep the period); refused unless a whole number of plant steps."""
        if period_us == 0:
            return
        if self._period_steps(period_us) is None:
            log.warning("communication cycle period %d µs refused: not a whole number of plant steps of %g µs",
                        period_us, self.world.plant.dt * 1e6)
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        self.period = period_us * 1e-6

    def drive(self, node: int) -> SimDrive:
        for d in self.drives:
            if d.node == node:
                return d
        raise ConfigError(f"no drive with node id {node}: the arm has nodes {[d.node for d in self.drives]}")

    def attach(self, port: object) -> None:
        """A SimCanDevices serving some of these drives on its bus."""
        self._ports.append(port)
        self._pending[id(port)] = 0

    @property
    def mid_cycle(self) -> bool:
        """Some buses have had this cycle's SYNC, not all: the world has not advanced yet."""
        return any(v > 0 for v in self._pending.values())

    def after_cycle(self, action: Callable[[], None]) -> None:
        """Run ``action`` once the cycle in progress is done (at once if none is): an F/T request
        on another bus that overtook the last SYNC reads the world at that SYNC, as on one bus."""
        if self.mid_cycle:
            self._deferred.append(action)
        else:
            action()

    def on_sync(self, port: object, seq: int) -> None:
        """A SYNC on one bus; once every bus the drives are on has had it: advance, latch the
        RPDOs, send the TPDOs (module docstring). One bus: at once."""
        self._pending[id(port)] = self._pending.get(id(port), 0) + 1
        if min(self._pending.values()) == 0:
            return
        for key in self._pending:
            self._pending[key] -= 1
        self.syncs += 1
        torques = [d.torque_command() for d in self.drives]
        driven = [d.driven for d in self.drives]
        tau = np.array([permille_to_torque(pm, d.scale) for pm, d in zip(torques, self.drives, strict=True)])
        if all(driven):
            self.world.brake(False)
            self.world.set_torque(tau)
        elif self.brakes:
            self.world.brake(True)
            torques = [0] * len(torques)
        else:
            self.world.brake(False)
            self.world.set_torque(np.where(driven, tau, 0.0))
        plant = self.world.plant
        self.world.advance_to((plant.steps + self.steps_per_period) * plant.dt)
        for d, pm in zip(self.drives, torques, strict=True):
            d.advanced(pm)
        for d in self.drives:
            d.latch()
        for d in self.drives:
            d.transmit(seq)
        deferred, self._deferred = self._deferred, []
        for action in deferred:
            action()
