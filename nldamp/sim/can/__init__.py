"""Simulated CAN devices: CiA 402 drives in cyclic synchronous torque (CST) mode and an ATI Net
CAN OEM force/torque sensor, on any python-can bus — the ``virtual`` interface in tests, SocketCAN
``vcan0`` under ``nldamp can-sim``. A real CANopen master (the ``canopen`` package, can-utils, the
product's ``CanRobot``) talks to them as to real devices; every frame they send or accept is the
one :mod:`nldamp.hal.can` encodes, from the same tables (docs/can.md).

Modules:

* :mod:`.drive` — :class:`~.drive.SimDrive`, one CiA 402 drive per joint: NMT (boot-up,
  pre-operational, operational, stopped, resets), an SDO server, the CiA 402 power state machine
  (the table of :mod:`nldamp.hal.can.cia402`, the master's) driven by controlword writes by SDO
  or RPDO, and EMCY;
* :mod:`.od` — its object dictionary (:func:`~.od.drive_object_dictionary`: identity, supported
  modes with CST, PDO communication and mapping parameters readable and writable, heartbeat
  producer 0x1017 and consumer 0x1016, reaction 0x6007 to a lost master) and the checks of every
  write;
* :mod:`.arm` — :class:`~.arm.SimCanArm`, the joints of one arm: N drives sharing one
  :class:`~nldamp.sim.world.SimWorld`. Torque ‰ → N m and rad → counts with each joint's own
  :class:`~nldamp.hal.can.scaling.JointScale`;
* :mod:`.ati` — :class:`~.ati.SimAtiSensor`, answers ATI requests from the world's sensor sample,
  through a calibration matrix and counts per unit (:func:`~.ati.realistic_calibration`);
* :mod:`.faults` — fault injection (:data:`~.faults.FAULT_KINDS`);
* :mod:`.devices` — the I/O and the device set: :class:`~.devices.SimCanDevices` receives frames
  from one bus, routes them, sends the answers, runs the timers (heartbeats, heartbeat consumer,
  late frames) on an injected :class:`~nldamp.clock.Clock` and takes the faults to inject;
  :func:`~.devices.scenario_devices` and :func:`~.devices.config_devices` build the set of an arm.

**Lockstep.** The plant advances on SYNC, one communication cycle period (0x1006) per SYNC, so a
run is deterministic whatever the machine's speed. On each SYNC (docs/can.md, the cycle) every drive in
NMT operational, in this order:

1. the world advances one period under the torques applied at the previous SYNC — a joint is
   *driven* when its drive is NMT operational, in operation enabled and in CST (0x6061 = 10); the
   others get zero torque, and with ``brakes=True`` (the default) the whole arm is held by its
   brakes while any joint is not driven (the plant brakes all joints together);
2. RPDOs received since the previous SYNC are applied (controlword → state machine, target
   torque latched for the coming period);
3. TPDO1 (statusword, torque actual) and TPDO2 (position, velocity) are sent, sampled at this
   SYNC: the world now sits at the SYNC instant.

So a torque sent after the TPDOs of SYNC k acts over the period from SYNC k + 1 to SYNC k + 2,
as on a real CST drive: one period of transport delay, which ``nldamp simulate`` does not have.
Between SYNCs the world stands still at the last SYNC instant, so an F/T request answered after
SYNC k reads the wrench of the same instant as the joint state in the TPDOs of SYNC k. Without
SYNC the world does not move (the lockstep clock is the master's SYNC).

**canopen pieces.** The object dictionary is a :class:`canopen.ObjectDictionary` built in code
(exportable as an EDS with :func:`canopen.export_od`); each drive's SDO server is
:class:`canopen.LocalNode`'s (expedited, segmented and abort handling, its data store, read and
write callbacks), attached to a :class:`canopen.Network` subclass that never connects and sends
through :class:`~.devices.SimCanDevices` (canopen's documented hook for custom back ends). canopen's
``NmtSlave`` heartbeat (a wall-clock periodic task) and its PDO classes (no TPDOs on SYNC for a
local node, docs/can.md) are not used: NMT, heartbeat, EMCY and the cyclic path are ours, on the
injected clock.

**Faults.** :meth:`~.devices.SimCanDevices.inject` queues a fault that takes effect at the
devices' next processing step; :data:`~.faults.FAULT_KINDS` lists them with their parameters.

**Simplifications** (a real drive may differ): only CST is implemented (0x6502 says so; 0x6060
accepts 0 and 10); a write of 0x1006 to any drive sets the period of the whole arm (the world has
one clock; it must be a whole number of plant steps); 0x60C2 is stored, not used; TPDO
transmission types 0 (on SYNC when changed) and 1..240 (every n-th SYNC) are supported, RPDO
types 0..240 (applied at the next SYNC) and 254/255 (at once); SYNC start value, inhibit time and
event timer are stored, not used; a lost master heartbeat does not change the NMT state (as if
0x1029 = 1); fault reaction and quick stop ramp last until the next SYNC or one period.
"""
