"""One exception root for everything nldamp raises on purpose."""


class NldampError(Exception):
    """Root of every error nldamp raises deliberately."""


class ConfigError(NldampError, ValueError):
    """A parameter, gain or option is invalid; raised before anything moves.

    The message names the parameter, the bad value and what is allowed; ``param``, when one parameter is at fault,
    is its name as the raiser knows it (``"gap"``, ``"kv"``), which a config file maps to its own key.
    """

    def __init__(self, message: str, param: str | None = None) -> None:
        super().__init__(message)
        self.param = param


class ModelError(NldampError):
    """A kinematic or dynamic model cannot be built or evaluated (e.g. missing Pinocchio)."""


class BackendError(NldampError):
    """A robot or sensor backend failed: device missing, I/O error, protocol violation, bad state."""


class StaleData(BackendError):
    """A backend has had no new sample for longer than allowed."""


class SensorFault(BackendError):
    """A force/torque sample is unusable (non-finite, wrong shape); it is never read as zero."""


class FrameError(BackendError):
    """A malformed CAN frame (wrong DLC, unknown ID, bad value), or a value that cannot be encoded.

    Counted and dropped by the backend, never decoded into a value or a command. The message names
    the frame, the expected and the actual DLC or value.
    """


class DeviceFault(BackendError):
    """A device reported a failure or stopped answering (drive EMCY or fault state, lost
    heartbeat, bus-off): latched by the backend until an explicit reset (enable()).

    kind: a short machine-readable name ("emcy", "heartbeat_lost", "bus_off", …); joint: the
    joint index (0-based) or None for the whole bus; values: what was seen.
    """

    def __init__(self, message: str, kind: str, joint: int | None = None, **values: object) -> None:
        super().__init__(message)
        self.kind = kind
        self.joint = joint
        self.values = values


class DeviceLost(DeviceFault):
    """A device has gone (its heartbeat stopped) or has lost its set-up (it rebooted): no reset can bring it back,
    only a new run that sets the devices up again — the loop ends the run (docs/architecture.md, the fault table)."""


class RunAborted(NldampError):
    """The run started and its loop aborted on an error (e.g. the simulated plant diverged under a safe stop): the
    loop latched INTERNAL and recorded it, so ``nldamp run`` exits 1, as a run that ends with a fault latched —
    not 2, which says the input was refused and nothing started."""


class PeerLost(BackendError):
    """The process on the other side (a simulator, a device server) has gone: as :class:`DeviceLost`, the run ends."""
