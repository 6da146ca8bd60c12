"""Guest side of tests/hil/test_can_hil.py: what SocketCAN gives a socket of the frames it sent itself.

The CAN master takes a SYNC (or a heartbeat with its node id) it receives for another master's
(nldamp/hal/can/master.py): that rests on SocketCAN delivering a frame to the other sockets on the
interface only, unless the sender asked for its own (``receive_own_messages``). ``python -m
tests.hil.own_frames OUT.json`` checks it on vcan0 and writes what each socket got.
"""

from __future__ import annotations

import json
import sys

import can

from nldamp.hal.can.backend import receives_own_frames


def main(out: str) -> None:
    sender = can.Bus(interface="socketcan", channel="vcan0")
    other = can.Bus(interface="socketcan", channel="vcan0")
    asks = can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=True)
    try:
        sender.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        got = {"other": other.recv(1.0), "sender": sender.recv(0.3), "asks": asks.recv(1.0)}
        asks.send(can.Message(arbitration_id=0x080, data=b"\x01", is_extended_id=False))
        echo = asks.recv(1.0)
        result = {
            "other_got_it": got["other"] is not None and got["other"].arbitration_id == 0x080,
            "sender_got_it": got["sender"] is not None,
            "asking_socket_got_the_senders": got["asks"] is not None,
            "asking_socket_got_its_own": echo is not None and bytes(echo.data) == b"\x01",
            "receives_own_frames": {"sender": receives_own_frames(sender), "other": receives_own_frames(other),
                                    "asks": receives_own_frames(asks)},
        }
    finally:
        for bus in (sender, other, asks):
            bus.shutdown()
    with open(out, "w") as f:
        json.dump(result, f)


if __name__ == "__main__":
    main(sys.argv[1])
