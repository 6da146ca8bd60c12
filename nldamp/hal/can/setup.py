"""Start-up of the CAN devices, before the cyclic path runs: blocking, with timeouts.

* :func:`configure_drives` — every drive over SDO (the ``canopen`` package as SDO client, its
  receive thread running only for the duration of the set-up): checks that it is a CiA 402 drive
  with cyclic synchronous torque and the rated torque the joint scale assumes, selects CST,
  writes the SYNC and interpolation period, maps the PDOs of :mod:`.cia402` (synchronous, every
  SYNC) and switches every other PDO off, sets heartbeat producer, consumer of our heartbeat and
  the reaction to losing it; then NMT start. A node that answers more SDO requests than it was sent is two
  devices with one node id: the start is refused, naming it (docs/can.md, one drive set per controller).
* :func:`read_ati` — the ATI sensor's serial number, firmware, active calibration, counts per
  unit, units and calibration matrix: the conversion from gauges to SI of every later sample.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import canopen
import numpy as np
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError
from numpy.typing import NDArray

from nldamp.errors import BackendError, ConfigError, FrameError
from nldamp.hal.can.ati import (
    FORCE_UNIT_SI,
    TORQUE_UNIT_SI,
    AtiOp,
    ati_id,
    decode_ati_calibration,
    decode_ati_counts,
    decode_ati_firmware,
    decode_ati_matrix_part,
    decode_ati_serial,
    decode_ati_units,
    encode_ati_request,
)
from nldamp.hal.can.canopen301 import (
    ABORT_NO_OBJECT,
    MAP_OFFSET,
    OD_COMM_CYCLE_PERIOD,
    OD_CONSUMER_HEARTBEAT,
    OD_DEVICE_TYPE,
    OD_IDENTITY,
    OD_PRODUCER_HEARTBEAT,
    OD_TPDO1_COMM,
    OD_UNUSED_PDO_COMMS,
    PDO_INVALID,
    PDO_NO_RTR,
    PDO_TRANSMISSION_SYNC,
    SDO_REQUEST_BASE,
    SDO_RESPONSE_BASE,
    NmtCommand,
    encode_nmt,
    map_value,
)
from nldamp.hal.can.cia402 import (
    CST_PDOS,
    DEVICE_PROFILE,
    MODE_CST,
    OD_ABORT_CONNECTION_OPTION,
    OD_INTERPOLATION_PERIOD,
    OD_MODES_DISPLAY,
    OD_MODES_OF_OPERATION,
    OD_RATED_TORQUE,
    OD_SUPPORTED_MODES,
    OD_TARGET_TORQUE,
    OD_TORQUE_OFFSET,
    SUPPORTED_MODES_CST,
    interpolation_period,
)
from nldamp.hal.can.config import AtiConfig, CanConfig
from nldamp.hal.can.frame import Frame, from_message, to_message

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DriveInfo:
    node: int
    vendor_id: int
    product_code: int
    revision: int
    serial: int
    rated_torque_mnm: int


class _Network(canopen.Network):
    """canopen's network (``send_message`` is its documented hook), counting each drive's SDO requests and answers:
    one server answers each request once, so more answers than requests are a second device with that node id —
    a second drive set on the bus (another robot, a spare left at the id) whose TPDOs would overwrite our drive's
    in the cyclic path, and which our RPDOs would move along with it."""

    def __init__(self, bus: can.BusABC, nodes: dict[int, str]) -> None:
        super().__init__(bus)
        self.labels = nodes  #: node id → the joint's label, for the message
        self.requests = dict.fromkeys(nodes, 0)
        self.answers = dict.fromkeys(nodes, 0)
        for n in nodes:
            self.subscribe(SDO_RESPONSE_BASE + n, self._answered)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        node = can_id - SDO_REQUEST_BASE
        if node in self.requests:  # counted before it goes out: its answer cannot come first
            self.requests[node] += 1
        super().send_message(can_id, data, remote)

    def _answered(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.answers[can_id - SDO_RESPONSE_BASE] += 1  # in canopen's receive thread, the only writer

    def one_server(self, node: int, wait: float = 0.0) -> None:
        """Refuse the start (BackendError naming the joint and node) if node ``node`` has answered more SDO
        requests than it was sent. ``wait`` [s]: after a failed transfer that got as many answers as requests,
        how long to wait for one more — a second device's late answer to the transfer before, taken by canopen
        for this one's (refused as an answer to another object), leaves this one's still to come."""
        deadline = time.monotonic() + wait
        while self.answers[node] == self.requests[node] and time.monotonic() < deadline:
            time.sleep(1e-3)
        answers, requests = self.answers[node], self.requests[node]
        if answers > requests:
            raise BackendError(f"{self.labels[node]}: {answers} SDO answers from node {node} to {requests} "
                               f"request(s): a second device answers with node id {node} (a second drive set on "
                               f"this bus?); refusing to start: each drive needs its own node id")


class _Sdo:
    """Typed SDO access to one node with errors that name the drive and the object; every transfer first checks
    that one device answers as the node (:meth:`_Network.one_server`)."""

    def __init__(self, node: canopen.RemoteNode, timeout: float, network: _Network, node_id: int) -> None:
        self.node, self.network, self.node_id = node, network, node_id
        node.sdo.RESPONSE_TIMEOUT = timeout
        node.sdo.MAX_RETRIES = 1  # canopen counts attempts: 1 = no retry (0 would retry forever)

    def _call(self, what: str, index: int, sub: int, fn: Callable[[], bytes | None],
              optional: bool = False) -> tuple[bool, bytes | None]:
        """(present, answer) of one transfer; an object the drive lacks is (False, None) when
        ``optional``, every other abort or silence a BackendError naming the drive and object."""
        self.network.one_server(self.node_id)
        try:
            return True, fn()
        except SdoAbortedError as exc:
            self.network.one_server(self.node_id)  # a second device's answer, taken for this one's, says why
            if optional and exc.code == ABORT_NO_OBJECT:
                return False, None
            raise BackendError(f"drive {self.node.id}: {what} {index:#06x}:{sub} refused: {exc}") from exc
        except SdoCommunicationError as exc:
            self.network.one_server(self.node_id, wait=self.node.sdo.RESPONSE_TIMEOUT)
            raise BackendError(f"drive {self.node.id}: no SDO answer to {what} {index:#06x}:{sub} ({exc}): is the "
                               f"drive powered, on this bus, with node id {self.node.id} and the same bit "
                               f"rate?") from exc

    def read(self, index: int, sub: int = 0, fmt: str = "<I", optional: bool = False) -> int | None:
        """A value (None: an ``optional`` object the drive does not have)."""
        present, raw = self._call("read", index, sub, lambda: self.node.sdo.upload(index, sub), optional)
        if not present:
            return None
        size = struct.calcsize(fmt)
        if raw is None or len(raw) < size:
            raise BackendError(f"drive {self.node.id}: {index:#06x}:{sub} returned {raw!r}, expected {size} bytes")
        return int(struct.unpack_from(fmt, raw)[0])

    def value(self, index: int, sub: int = 0, fmt: str = "<I") -> int:
        """A value the drive must have."""
        v = self.read(index, sub, fmt)
        if v is None:  # cannot happen: read raises for a missing object unless optional
            raise BackendError(f"drive {self.node.id}: {index:#06x}:{sub} missing")
        return v

    def write(self, index: int, sub: int, fmt: str, value: int, optional: bool = False) -> bool:
        """Download a value; False: an ``optional`` object the drive does not have."""
        data = struct.pack(fmt, value)
        return self._call("write", index, sub, lambda: self.node.sdo.download(index, sub, data), optional)[0]


def _check_drive(sdo: _Sdo, joint: int, config: CanConfig) -> DriveInfo:
    """What the drive of ``joint`` (0-based) is: a CiA 402 drive with CST and the rated torque its
    joint's scale assumes, or a ConfigError naming the joint, the node and both values."""
    j = config.joints[joint]
    node, scale, label = j.node, j.scale, config.joint_label(joint)
    device_type = sdo.value(OD_DEVICE_TYPE)
    if device_type & 0xFFFF != DEVICE_PROFILE:
        raise ConfigError(f"{label}: node {node} is not a CiA 402 drive: device type 0x1000 = {device_type:#010x}")
    vendor_id, product_code, revision, serial = (sdo.value(OD_IDENTITY, s) for s in range(1, 5))
    modes = sdo.value(OD_SUPPORTED_MODES)
    if not modes & SUPPORTED_MODES_CST:
        raise ConfigError(f"{label}: drive {node} does not support cyclic synchronous torque mode: 0x6502 = "
                          f"{modes:#010x}")
    rated = sdo.value(OD_RATED_TORQUE)
    # 0x6076 is whole mN m: the description's rated torque must be the drive's to that rounding
    if abs(rated - scale.motor_rated_torque_exact_mnm) > 0.5 + 1e-9 * rated:
        at_joint = rated / 1000.0 * scale.gear_ratio * scale.efficiency
        raise ConfigError(f"{label}: drive {node} reports motor rated torque 0x6076 = {rated} mN m, × gear "
                          f"{scale.gear_ratio:g} × efficiency {scale.efficiency:g} = {at_joint:g} N m at the joint, "
                          f"but the joint's scale says rated_torque {scale.rated_torque:g} N m: expected 0x6076 = "
                          f"{scale.motor_rated_torque_mnm} mN m. Fix the joint's scale in the configuration "
                          f"(rated_torque, gear_ratio, efficiency), or put the joint's own drive at node {node}")
    return DriveInfo(node, vendor_id, product_code, revision, serial, rated)


def _select_cst(sdo: _Sdo, config: CanConfig) -> None:
    """Cyclic synchronous torque at the SYNC period."""
    node = sdo.node.id
    sdo.write(OD_MODES_OF_OPERATION, 0, "<b", MODE_CST)
    shown = sdo.value(OD_MODES_DISPLAY, 0, "<b")
    if shown != MODE_CST:
        raise BackendError(f"drive {node}: asked for cyclic synchronous torque (0x6060 = {MODE_CST}), but 0x6061 "
                           f"shows mode {shown}")
    period_us = round(config.period * 1e6)
    sdo.write(OD_COMM_CYCLE_PERIOD, 0, "<I", period_us)
    ip_value, ip_index = interpolation_period(config.period)
    sdo.write(OD_INTERPOLATION_PERIOD, 1, "<B", ip_value)
    sdo.write(OD_INTERPOLATION_PERIOD, 2, "<b", ip_index)


def _map_pdos(sdo: _Sdo, node: int) -> None:
    """The PDOs of :data:`~.cia402.CST_PDOS`, synchronous, at their default COB-IDs; every other one off.
    Each is made invalid while its mapping is written, as CiA 301 requires."""
    for comm in OD_UNUSED_PDO_COMMS:  # only bit 31 changes: the COB-ID stays what the drive has
        cob = sdo.read(comm, 1, optional=True)
        if cob is not None and not cob & PDO_INVALID:
            sdo.write(comm, 1, "<I", cob | PDO_INVALID)
    for comm, base, mapping in CST_PDOS:
        mapping_index = comm + MAP_OFFSET
        rtr = PDO_NO_RTR if comm >= OD_TPDO1_COMM else 0  # a TPDO answers no remote request
        cob = base + node
        sdo.write(comm, 1, "<I", PDO_INVALID | rtr | cob)
        sdo.write(mapping_index, 0, "<B", 0)
        for i, entry in enumerate(mapping, start=1):
            sdo.write(mapping_index, i, "<I", map_value(entry))
        sdo.write(mapping_index, 0, "<B", len(mapping))
        sdo.write(comm, 2, "<B", PDO_TRANSMISSION_SYNC)
        sdo.write(comm, 1, "<I", rtr | cob)


def _configure_one(sdo: _Sdo, joint: int, config: CanConfig) -> DriveInfo:
    info = _check_drive(sdo, joint, config)
    _select_cst(sdo, config)
    _map_pdos(sdo, info.node)
    sdo.write(OD_TARGET_TORQUE, 0, "<h", 0)  # zero torque and offset until the cyclic path
    sdo.write(OD_TORQUE_OFFSET, 0, "<h", 0, optional=True)
    hb_ms = round(config.heartbeat_period * 1e3)
    sdo.write(OD_PRODUCER_HEARTBEAT, 0, "<H", hb_ms)
    sdo.write(OD_CONSUMER_HEARTBEAT, 1, "<I", config.master_node << 16 | round(config.heartbeat_timeout * 1e3))
    sdo.write(OD_ABORT_CONNECTION_OPTION, 0, "<h", config.abort_connection_option)
    return info


def configure_drives(buses: list[can.BusABC], config: CanConfig) -> list[DriveInfo]:
    """Configure every drive of ``config`` over SDO on its bus and start them (NMT operational)."""
    infos: dict[int, DriveInfo] = {}
    for i, bus in enumerate(buses):
        joints = [k for k, j in enumerate(config.joints) if j.bus == i]
        if joints:
            infos.update({d.node: d for d in _configure_bus(bus, joints, config)})
    return [infos[j.node] for j in config.joints]


def _configure_bus(bus: can.BusABC, joints: list[int], config: CanConfig) -> list[DriveInfo]:
    """The drives of ``joints`` (indices), all on one bus. They are first sent to pre-operational
    (they may still be operational from an earlier run). canopen's notifier thread reads ``bus``
    during the set-up only; afterwards the bus belongs to the cyclic path alone."""
    nodes = [config.joints[k].node for k in joints]
    network = _Network(bus, {config.joints[k].node: config.joint_label(k) for k in joints})
    network.NOTIFIER_CYCLE = 0.02  # its receive thread stops within 20 ms
    network.connect()
    try:
        for n in nodes:
            network.send_message(*_nmt(NmtCommand.PRE_OPERATIONAL, n))
        infos = []
        for k, n in zip(joints, nodes, strict=True):
            remote = network.add_node(n, canopen.ObjectDictionary())  # type: ignore[no-untyped-call]
            infos.append(_configure_one(_Sdo(remote, config.sdo_timeout, network, n), k, config))
            log.info("%s, drive %d: vendor %#010x product %#010x revision %#010x serial %#010x, rated %d mN m",
                     config.joint_label(k), *(getattr(infos[-1], f) for f in (
                         "node", "vendor_id", "product_code", "revision", "serial", "rated_torque_mnm")))
        for n in nodes:  # a second device's answers to the last transfers have come by now for all but the last
            network.one_server(n)
        for n in nodes:
            network.send_message(*_nmt(NmtCommand.START, n))
        return infos
    finally:
        if network.notifier is not None:
            network.notifier.stop()
            network.notifier = None


def _nmt(command: NmtCommand, node: int) -> tuple[int, bytes]:
    frame = encode_nmt(command, node)
    return frame.can_id, frame.data


# ============================================================================================
# the ATI sensor

@dataclass(frozen=True)
class AtiInfo:
    """What the sensor reported at start, and the gauge → SI matrix made of it."""

    serial: str
    firmware: tuple[int, int, int]
    calibration: int
    counts_per_force: int
    counts_per_torque: int
    force_unit: str
    torque_unit: str
    matrix: NDArray[np.float64]      #: the sensor's calibration matrix (6×6, float32 values)
    to_si: NDArray[np.float64]       #: wrench [N, N m] = to_si @ gauges

    def describe(self) -> str:
        return (f"ATI sensor {self.serial}, firmware {'.'.join(map(str, self.firmware))}, calibration "
                f"{self.calibration}, {self.counts_per_force} counts/{self.force_unit}, "
                f"{self.counts_per_torque} counts/{self.torque_unit}")


def _ask(bus: can.BusABC, request: Frame, answers: tuple[int, ...], timeout: float) -> list[Frame]:
    """Send ``request``, return the frames with the IDs ``answers`` in that order (other frames
    on the bus are skipped); BackendError if they do not all come within ``timeout``."""
    bus.send(to_message(request))
    got: list[Frame] = []
    end = time.perf_counter() + timeout
    while len(got) < len(answers):
        left = end - time.perf_counter()
        msg = bus.recv(timeout=max(left, 0.0)) if left > 0 else None
        if msg is None:
            raise BackendError(f"ATI sensor: no answer to {request} within {timeout * 1e3:.0f} ms (got "
                               f"{[str(f) for f in got]}): is the sensor powered, at this base ID and bit rate?")
        if msg.is_error_frame or msg.arbitration_id != answers[len(got)]:
            continue
        try:
            got.append(from_message(msg))
        except FrameError as exc:
            raise BackendError(f"ATI sensor: malformed answer to {request}: {exc}") from exc
    return got


def read_ati(bus: can.BusABC, config: AtiConfig, timeout: float) -> AtiInfo:
    """Select the calibration and read what converting the gauges needs."""
    b = config.base
    try:
        (echo,) = _ask(bus, encode_ati_request(b, AtiOp.SET_CALIBRATION, config.calibration),
                       (ati_id(b, AtiOp.SET_CALIBRATION),), timeout)
        calibration = decode_ati_calibration(echo, b)
        (s,) = _ask(bus, encode_ati_request(b, AtiOp.READ_SERIAL), (ati_id(b, AtiOp.READ_SERIAL),), timeout)
        serial = decode_ati_serial(s, b)
        (fw,) = _ask(bus, encode_ati_request(b, AtiOp.READ_FIRMWARE), (ati_id(b, AtiOp.READ_FIRMWARE),), timeout)
        firmware = decode_ati_firmware(fw, b)
        (c,) = _ask(bus, encode_ati_request(b, AtiOp.READ_COUNTS_PER_UNIT),
                    (ati_id(b, AtiOp.READ_COUNTS_PER_UNIT),), timeout)
        cpf, cpt = decode_ati_counts(c, b)
        (u,) = _ask(bus, encode_ati_request(b, AtiOp.READ_UNIT_CODES), (ati_id(b, AtiOp.READ_UNIT_CODES),), timeout)
        force_unit, torque_unit = decode_ati_units(u, b)
        rows = []
        ids = tuple(ati_id(b, op) for op in (AtiOp.READ_MATRIX, AtiOp.MATRIX_2, AtiOp.MATRIX_3))
        for row in range(6):
            parts = _ask(bus, encode_ati_request(b, AtiOp.READ_MATRIX, row), ids, timeout)
            rows.append([v for p in parts for v in decode_ati_matrix_part(p, b)[1]])
    except FrameError as exc:
        raise BackendError(f"ATI sensor at base {b:#04x}: {exc}") from exc
    if calibration != config.calibration:
        raise BackendError(f"ATI sensor: asked for calibration {config.calibration}, it echoed {calibration}")
    if config.serial is not None and serial != config.serial:
        raise ConfigError(f"ATI sensor at base {b:#04x} is serial {serial!r}, the configuration expects "
                          f"{config.serial!r}: wrong sensor, or update the configuration")
    if cpf <= 0 or cpt <= 0:
        raise BackendError(f"ATI sensor: counts per unit must be > 0, got {cpf} (force) and {cpt} (torque)")
    matrix = np.array(rows, dtype=np.float64)
    if not np.all(np.isfinite(matrix)) or abs(np.linalg.det(matrix)) < 1e-300:
        raise BackendError("ATI sensor: its calibration matrix is not finite and invertible; recalibrate it")
    scale = np.array([FORCE_UNIT_SI[force_unit] / cpf] * 3 + [TORQUE_UNIT_SI[torque_unit] / cpt] * 3)
    return AtiInfo(serial, firmware, calibration, cpf, cpt, force_unit, torque_unit, matrix, scale[:, None] * matrix)
