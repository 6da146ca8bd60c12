"""Commands to a running control loop over Zenoh: set the force reference, enable, disable, reset.

A queryable at ``nldamp/v1/<robot>/cmd``; a request is a small JSON object (commands are rare and
people type them), the reply says whether it was accepted::

    {"command": "set_force", "force": [-3.87, 29.75, 0.0]}  → {"ok": true} (30 N along the task's direction)
    {"command": "set_force", "force": [0, -20, 0]}          → {"ok": false, "reason": "F_r points 3.012 rad from …"}
    {"command": "set_force", "force": [0, 900, 0]}          → {"ok": false, "reason": "… would reach the limits …"}
    {"command": "disable"} | {"command": "enable"} | {"command": "reset"}

Every command is checked here (shape, values, the configured limits: F_r within the task's direction cone and
leaving the law's overshoot below the force limit, :meth:`~nldamp.runtime.safety.SafetyLimits.reference_problem`)
and refused with a reason;
an accepted one runs in the loop's own thread before its next cycle (``ControlLoop.submit``):
nothing here touches the devices. ``disable`` is a safe stop (latched, like every stop), ``reset``
clears a latched fault, ``enable`` is ``reset`` for a loop stopped on purpose.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np
import zenoh

from nldamp.errors import ConfigError
from nldamp.hal.zenoh.wire import key
from nldamp.runtime.loop import ControlLoop
from nldamp.runtime.safety import FaultCode

log = logging.getLogger(__name__)

COMMANDS = ("set_force", "enable", "disable", "reset")


def command_key(robot: str) -> str:
    return key(robot, "cmd")


class CommandServer:
    """Serves the commands of ``loop`` as robot ``robot`` until :meth:`close`."""

    def __init__(self, session: zenoh.Session, loop: ControlLoop, robot: str = "arm") -> None:
        self.loop = loop
        self.accepted = 0
        self.refused = 0
        self._queryable = session.declare_queryable(command_key(robot), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        data = b"" if query.payload is None else query.payload.to_bytes()
        try:
            self.handle(data)
        except ConfigError as exc:
            self.refused += 1
            log.warning("command refused: %s", exc)
            reply: dict[str, Any] = {"ok": False, "reason": str(exc)}
        else:
            self.accepted += 1
            reply = {"ok": True}
        query.reply(query.key_expr, json.dumps(reply).encode())

    def handle(self, data: bytes) -> None:
        """Check one command and queue it for the loop; ConfigError with the reason if refused."""
        try:
            msg = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"a command is a JSON object, got {data[:40]!r} ({exc})") from None
        if not isinstance(msg, dict) or msg.get("command") not in COMMANDS:
            raise ConfigError(f"unknown command {msg.get('command') if isinstance(msg, dict) else msg!r}: "
                              f"one of {list(COMMANDS)}")
        name = msg["command"]
        extra = set(msg) - {"command", "force"} if name == "set_force" else set(msg) - {"command"}
        if extra:
            raise ConfigError(f"command {name!r} takes no {sorted(extra)}")
        loop = self.loop
        if name == "set_force":
            force = msg.get("force")
            if not isinstance(force, list) or len(force) != 3 or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in force):
                raise ConfigError(f"set_force needs force: [F_x, F_y, τ_z] in N and N m, got {force!r}")
            loop.set_force_reference(np.array(force, dtype=float))
        elif name == "disable":
            loop.submit(lambda: loop.safe_stop(FaultCode.COMMAND, "disable commanded over Zenoh"))
        else:  # enable, reset: clear the latch; the drives' own refusal is logged by the loop
            loop.submit(loop.reset)

    def close(self) -> None:
        self._queryable.undeclare()  # type: ignore[no-untyped-call]
