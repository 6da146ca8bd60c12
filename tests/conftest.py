"""Suite-wide set-up: what a failure on another machine needs to be understood, printed before the first test.

The last bits of a float computation depend on the processor (numpy's runtime SIMD dispatch, the OpenBLAS kernel
chosen at load time, numba's target) and on the package versions; a tolerance that holds here may not hold there.
So every run starts by saying which processor, which kernels and which versions it ran on.
"""

from __future__ import annotations

import contextlib
import io
import os
import platform
import tempfile
from importlib import metadata

import numpy as np
import pytest
import scipy.linalg  # noqa: F401  (loaded, so that show_runtime lists scipy's OpenBLAS and its kernel too)
from llvmlite import binding

#: the distributions whose numerics or transport the suite compares across implementations
REPORTED = ("numpy", "scipy", "numba", "llvmlite", "pin", "mujoco", "eclipse-zenoh", "python-can", "canopen",
            "filterpy")


def processor() -> str:
    """The CPU's model name and its widest vector extensions, from /proc/cpuinfo (platform.processor() is empty)."""
    model, flags = platform.processor() or platform.machine(), set[str]()
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as info:
        for line in info:
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    vector = [f for f in ("avx512f", "avx2", "fma") if f in flags]
    return f"{model} ({', '.join(vector) or 'no AVX'})"


def numpy_runtime() -> str:
    """numpy.show_runtime(): the SIMD extensions numpy dispatches to here, and the BLAS with its kernel."""
    out = io.StringIO()  # show_runtime only prints
    with contextlib.redirect_stdout(out):
        np.show_runtime()
    return out.getvalue().rstrip()


def numba_target() -> str:
    """The CPU numba compiles for: the host's, unless NUMBA_CPU_NAME says otherwise (FMA contraction follows it)."""
    return os.environ.get("NUMBA_CPU_NAME") or f"{binding.get_host_cpu_name()} (host)"


def versions() -> str:
    found = []
    for name in REPORTED:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            found.append(f"{name} (not installed)")
    return ", ".join(found)


def pytest_sessionstart(session: pytest.Session) -> None:
    if hasattr(session.config, "workerinput"):  # a pytest-xdist worker: the controller has printed it
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is None:
        return
    reporter.write_line(f"machine: {processor()}, Python {platform.python_version()}")
    reporter.write_line(f"versions: {versions()}")
    overrides = {k: os.environ[k] for k in ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE") if k in os.environ}
    reporter.write_line(f"numba target: {numba_target()}; dispatch overrides: {overrides or 'none'}")
    reporter.write_line("numpy runtime:")
    for line in numpy_runtime().splitlines():
        reporter.write_line(f"  {line}")


def pytest_configure(config: pytest.Config) -> None:
    """Fault records of the runs under test (`nldamp run` keeps one per fault in its state directory, by default
    ~/.local/state/nldamp) go to a directory of this session, not the home of whoever runs the suite."""
    if not hasattr(config, "workerinput"):
        os.environ["XDG_STATE_HOME"] = tempfile.mkdtemp(prefix="nldamp-test-state-")
