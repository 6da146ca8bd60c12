"""What a received frame is, on a bus that carries CANopen drives and the ATI sensor side by side.

Above the protocol modules because it needs both: :mod:`.canopen301` and :mod:`.cia402` name the
per-node COB-IDs and the PDO lengths, :mod:`nldamp.hal.can.ati` the sensor's opcodes. The bus plan
(:mod:`.busplan`) refuses an ATI base whose IDs overlap a node's, so the two never compete for
an ID.
"""

from __future__ import annotations

from collections.abc import Collection

from nldamp.errors import FrameError
from nldamp.hal.can.ati import ATI_KINDS
from nldamp.hal.can.canopen301 import COB_KIND, NMT_ID, SYNC_ID
from nldamp.hal.can.cia402 import RPDO1_DLC, TPDO1_DLC, TPDO2_DLC
from nldamp.hal.can.frame import Classified, Frame, FrameKind, malformed

#: DLCs each CANopen kind may have (the ATI kinds' are in :data:`~.ati.ATI_KINDS`)
CANOPEN_DLC: dict[FrameKind, tuple[int, ...]] = {
    FrameKind.NMT: (2,), FrameKind.SYNC: (0, 1), FrameKind.EMCY: (8,), FrameKind.TPDO1: (TPDO1_DLC,),
    FrameKind.TPDO2: (TPDO2_DLC,), FrameKind.RPDO1: (RPDO1_DLC,), FrameKind.SDO_RESPONSE: (8,),
    FrameKind.SDO_REQUEST: (8,), FrameKind.HEARTBEAT: (1,),
}


def classify(frame: Frame, nodes: Collection[int], ati_base: int | None = None, *,
             master_node: int | None = None) -> Classified:
    """Name the kind and node of a received frame, or raise FrameError (unknown ID, wrong DLC).

    ``nodes``: the drives on this bus; ``ati_base``: the F/T sensor's base on this bus (None: no
    sensor); ``master_node``: our own node id, whose heartbeat the simulated drives receive. The
    ATI range is checked first: the bus plan refuses a base that overlaps a node's IDs. Values are
    not checked here; the matching ``decode_*`` does that.
    """
    cid = frame.can_id
    if ati_base is not None and cid >> 4 == ati_base:
        return _classify_ati(frame)
    node: int | None
    if cid == NMT_ID:
        kind, node = FrameKind.NMT, None
    elif cid == SYNC_ID:
        kind, node = FrameKind.SYNC, None
    else:
        node = cid & 0x7F
        found = COB_KIND.get(cid & 0x780)
        known = node in nodes or (found is FrameKind.HEARTBEAT and node == master_node)
        if found is None or node == 0 or not known:
            sensor = f", ATI sensor at base {ati_base:#04x}" if ati_base is not None else ""
            raise FrameError(f"unknown ID {cid:#05x} ({frame}): not NMT, SYNC or the EMCY/PDO/SDO/"
                             f"heartbeat of nodes {sorted(nodes)}{sensor}")
        kind = found
    dlcs = CANOPEN_DLC[kind]
    if frame.dlc not in dlcs:
        want = " or ".join(str(d) for d in dlcs)
        who = f" of node {node}" if node is not None else ""
        raise malformed(kind.value + who, frame, f"expected DLC {want}, got {frame.dlc}")
    return Classified(kind, node)


def _classify_ati(frame: Frame) -> Classified:
    op = frame.can_id & 0xF
    by_dlc = ATI_KINDS.get(op)
    if by_dlc is None:
        raise malformed("ATI", frame, f"opcode {op:#x} is not one the product uses "
                        f"(uses {', '.join(f'{o:#x}' for o in sorted(ATI_KINDS))})")
    kind = by_dlc.get(frame.dlc)
    if kind is None:
        names = " / ".join(f"{k.value} DLC {d}" for d, k in by_dlc.items())
        raise malformed("ATI", frame, f"opcode {op:#x} expects {names}, got DLC {frame.dlc}")
    return Classified(kind, None)
