"""The backend contract, shipped: test mixins that a backend's own test suite runs under pytest.

A backend — built in, or a third party's registered in the entry-point group ``nldamp.backends``
(:mod:`nldamp.hal.registry`) — subclasses :class:`RobotContract` and :class:`ForceSensorContract` in one of its
test modules and implements their hooks: ``make_robot`` / ``make_sensor`` (a fresh device and the lockstep clock it
runs on), ``make_biased_sensor`` (one whose samples carry a known bias, for the tare cases), ``freeze`` (a dead
link); it says whether its sensor tares itself (``device_tare``: True or False, the case requires what it says) and
may set ``period`` (one sample period [s]) and the other tare attributes (``tare_tolerance``, …). pytest
collects the inherited ``test_*`` methods (the rules: :mod:`nldamp.testing.contract`). For a package ``mybus``
whose test rig ``mybus.testing.Rig`` simulates its devices::

    import math

    from mybus.testing import Rig

    from nldamp.clock import LockstepClock
    from nldamp.hal import registry
    from nldamp.testing import ForceSensorContract, RobotContract

    BIAS = (0.8, -1.2, 0.5, 0.02, -0.01, 0.03)  # [N, N m], sensor frame


    class MyBus:
        def open(self, max_age=math.inf, bias=0.0):
            clock, self.rig = LockstepClock(), Rig(bias=bias)
            robot, sensor = registry.get("mybus").open(rig=self.rig, clock=clock, max_age=max_age)
            self.add_cleanup(robot.close)  # closes the partner of the device under test
            self.add_cleanup(sensor.close)
            return robot, sensor, clock

        def freeze(self, device):
            self.rig.unplug()


    class TestMyBusRobot(MyBus, RobotContract):
        def make_robot(self, max_age=math.inf):
            robot, _, clock = self.open(max_age)
            return robot, clock


    class TestMyBusSensor(MyBus, ForceSensorContract):
        device_tare = True  # the sensor zeroes itself (else False: tare() must refuse, naming the chain's)

        def make_sensor(self, max_age=math.inf):
            _, sensor, clock = self.open(max_age)
            return sensor, clock

        def make_biased_sensor(self):
            _, sensor, clock = self.open(bias=BIAS)
            return sensor, clock, BIAS

``add_cleanup`` callbacks run after each test (``teardown_method``; a subclass with its own calls
``super().teardown_method()``). A device that cannot be given a known bias raises :class:`unittest.SkipTest` from
``make_biased_sensor``. The built-in backends run the contract in the repository's ``tests/contract/``.
"""

from nldamp.testing.contract import ForceSensorContract, RobotContract

__all__ = ["ForceSensorContract", "RobotContract"]
