"""Between a drive's units and SI at the joint: torque in ‰ of rated torque, position in encoder
counts, velocity in counts/s, each joint with its own :class:`JointScale` (docs/can.md).

Both sides use the same functions: the master turns what the drives report into joint values
and the torque commands into ‰, the simulated drives the other way round, so a round trip is
exact to the quantisation step.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from nldamp._validate import positive
from nldamp.errors import ConfigError, FrameError
from nldamp.hal.can.frame import INT16_MAX, INT32_MAX, INT32_MIN, check_int


@dataclass(frozen=True, slots=True)
class JointScale:
    """How one drive's units map to the joint.

    rated_torque [N m]: the joint torque at 1000 ‰ — the motor rated torque 0x6076 [mN m] / 1000
    × the gear ratio × the gear's efficiency when the drive reports motor torque; counts_per_rev:
    encoder counts per motor revolution; gear_ratio: motor revolutions per joint revolution;
    direction: +1, or −1 when positive joint motion and torque are negative on the drive; offset
    [rad]: the joint angle at position count 0; efficiency: the gear's torque efficiency (0, 1].
    """

    rated_torque: float
    counts_per_rev: float
    gear_ratio: float = 1.0
    direction: int = 1
    offset: float = 0.0
    efficiency: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "rated_torque", positive("rated_torque [N m]", self.rated_torque))
        object.__setattr__(self, "counts_per_rev", positive("counts_per_rev", self.counts_per_rev))
        object.__setattr__(self, "gear_ratio", positive("gear_ratio", self.gear_ratio))
        if isinstance(self.direction, bool) or self.direction not in (1, -1):
            raise ConfigError(f"direction must be +1 or -1, got {self.direction!r}")
        object.__setattr__(self, "direction", int(self.direction))
        if isinstance(self.offset, bool) or not isinstance(self.offset, numbers.Real) or not math.isfinite(self.offset):
            raise ConfigError(f"offset [rad] must be a finite number, got {self.offset!r}")
        object.__setattr__(self, "offset", float(self.offset))
        eff = positive("efficiency", self.efficiency)
        if eff > 1.0:
            raise ConfigError(f"efficiency must be in (0, 1] (a gear gives no torque), got {self.efficiency!r}")
        object.__setattr__(self, "efficiency", eff)

    @property
    def rad_per_count(self) -> float:
        """Joint angle per encoder count [rad]: 2π / (counts per rev × gear ratio)."""
        return 2.0 * math.pi / (self.counts_per_rev * self.gear_ratio)

    @property
    def peak_torque(self) -> float:
        """The largest joint torque the drive can be asked for [N m]: INT16_MAX ‰ of rated torque."""
        return self.rated_torque * INT16_MAX / 1000.0

    @property
    def motor_rated_torque_mnm(self) -> int:
        """The motor rated torque 0x6076 [mN m] of this joint's drive: rated_torque / (gear ratio ×
        efficiency), in mN m (what the drive must report; a simulated drive of this joint does)."""
        return round(self.motor_rated_torque_exact_mnm)

    @property
    def motor_rated_torque_exact_mnm(self) -> float:
        """rated_torque / (gear ratio × efficiency) [mN m], unrounded."""
        return self.rated_torque / (self.gear_ratio * self.efficiency) * 1000.0


def torque_to_permille(tau: float, scale: JointScale, *, limit: int = INT16_MAX) -> int:
    """Target torque [‰ of rated] for a joint torque ``tau`` [N m], rounded and clamped to
    ±``limit`` (≤ INT16; e.g. the drive's max torque 0x6072). A non-finite torque is never
    turned into a command: FrameError."""
    if not math.isfinite(tau):
        raise FrameError(f"torque command must be finite, got {tau!r}")
    lim = check_int("torque limit [‰]", limit, 0, INT16_MAX)
    pm = round(scale.direction * tau / scale.rated_torque * 1000.0)
    return max(-lim, min(lim, pm))


def permille_to_torque(permille: int, scale: JointScale) -> float:
    """Joint torque [N m] of a drive torque [‰ of rated]."""
    return scale.direction * permille * scale.rated_torque / 1000.0


def counts_to_rad(counts: int, scale: JointScale) -> float:
    """Joint angle [rad] of a position actual [counts]."""
    return scale.direction * counts * scale.rad_per_count + scale.offset


def rad_to_counts(q: float, scale: JointScale) -> int:
    """Position [counts] of a joint angle [rad], rounded; beyond INT32 raises FrameError."""
    if not math.isfinite(q):
        raise FrameError(f"joint angle must be finite, got {q!r}")
    return check_int("position [counts]", round(scale.direction * (q - scale.offset) / scale.rad_per_count),
                      INT32_MIN, INT32_MAX)


def counts_per_s_to_rad_per_s(velocity: int, scale: JointScale) -> float:
    """Joint velocity [rad/s] of a velocity actual [counts/s]."""
    return scale.direction * velocity * scale.rad_per_count


def rad_per_s_to_counts_per_s(qd: float, scale: JointScale) -> int:
    """Velocity [counts/s] of a joint velocity [rad/s], rounded; beyond INT32 raises FrameError."""
    if not math.isfinite(qd):
        raise FrameError(f"joint velocity must be finite, got {qd!r}")
    return check_int("velocity [counts/s]", round(scale.direction * qd / scale.rad_per_count),
                      INT32_MIN, INT32_MAX)
