"""Run a command where SocketCAN ``vcan`` exists: natively if this kernel has it, else in a QEMU VM.

This machine's kernel has no CAN (``socket(AF_CAN, ...)`` fails with errno 97, docs/can.md), so the
HIL tests boot Debian's own kernel (package ``linux-image-amd64``) under QEMU software emulation with
virtme-ng. The guest's root is the host's ``/`` (read-only, over 9p), so it runs the same venv and
checkout; only the ``rwdir`` given to :func:`run_with_vcan` is writable and seen by the host. The
command line this module builds, checked on this machine (2 cores, virtme-ng 1.42, QEMU 7.2, kernel
6.1.0-58-amd64; ~7 s from launch to the command, ~8-10 s with the power-off)::

    PATH=.venv/bin:$PATH vng --run ~/.cache/nldamp-hil/vmlinux-6.1.0-58-amd64 --user root --force-9p \
        --disable-kvm --cpus 2 --memory 1G --rodir=/etc/udev/rules.d=RWDIR/.vm/udev-rules \
        --rwdir=RWDIR --cwd / \
        "--qemu-opts=-fsdev local,id=hilroot,path=/,security_model=none,readonly=on,multidevs=remap \
                     -device virtio-9p-pci,fsdev=hilroot,mount_tag=hilroot" \
        --exec "sh RWDIR/.vm/run.sh"

The plain ``vng --run /boot/vmlinuz-6.1.0-58-amd64 --user root --disable-kvm --exec ...`` works too,
in ~30 s to the command and with imports 3-5x slower. What each difference buys:

* ``--disable-kvm``: ``/dev/kvm`` exists here but a KVM guest hangs (``NLDAMP_VM_KVM=1`` tries KVM).
* ``--force-9p``: vng otherwise tries QEMU 7.2's old ``/usr/lib/qemu/virtiofsd``, which rejects its
  arguments, twice, for ~6.5 s, before falling back to 9p anyway.
* ``vmlinux``: the bzImage's payload, uncompressed once on the host and cached (:func:`_pvh_kernel`);
  QEMU boots it through its PVH entry and skips ~3 s of emulated decompression.
* ``--rodir``: masks every udev rule but the virtio-ports one; otherwise udev's coldplug loads kvm,
  ahci, cdrom, crypto ... modules and runs its helpers under emulation, ~12 s of the boot.
* ``--qemu-opts``: a second export of ``/`` that ``run.sh`` mounts with ``cache=loose`` and chroots
  into (``/tmp`` gets a writable overlay, ``rwdir`` is bound in). vng's own root mount has no cache,
  and Python's imports then take 3-5x longer (``import numpy`` 16-25 s instead of ~5 s).
* The command runs from scripts in ``RWDIR/.vm``: the kernel command line holds 2 KiB at most.
* ``vng`` calls ``virtme-run`` through ``PATH``: the venv's ``bin`` is put first on it.
* The guest's environment is not the host's: ``PATH`` (venv first), ``HOME`` and the ``NLDAMP_*``,
  ``PYTHON*``, ``OPENBLAS_*`` variables are passed on explicitly, with ``env``.
* stdin is ``/dev/null``: vng forwards stdin to the guest.
* ``vng`` exits with the command's status.

Command line: ``python -m tests.hil.vm status`` says which mode applies here;
``python -m tests.hil.vm run -- candump -L vcan0`` runs a command with vcan; ``send``, ``recv`` and
``figures`` are the guest-side roles of tests/hil/test_vcan_smoke.py (this module imports neither
pytest nor python-can at the top: each import costs seconds in the VM).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

REQUIRE_ENV = "NLDAMP_REQUIRE_VCAN"
"""Set to 1 (``.ci/run`` does) to make a missing vcan a test failure instead of a skip."""

CHANNELS = ("vcan0", "vcan1")
"""The interfaces created in the VM (``deploy/vcan-setup.sh`` creates the same on a development machine)."""

_VCAN_MODULE = "kernel/drivers/net/can/vcan.ko"
_FORWARDED_PREFIXES = ("NLDAMP_", "PYTHON", "OPENBLAS_")
_FORWARDED_NAMES = ("LANG", "LC_ALL", "TZ", "CI")
_SO_RCVBUFFORCE = 33  # Linux; the socket module has no name for it
_UDEV_RULE_DIRS = ("/usr/lib/udev/rules.d", "/lib/udev/rules.d", "/etc/udev/rules.d")
# The one udev rule the guest needs: virtme-ng-init finds the command's stdio under /dev/virtio-ports.
_VIRTIO_PORTS_RULE = (
    'SUBSYSTEM=="virtio-ports", KERNEL=="vport*", ATTR{name}=="?*", SYMLINK+="virtio-ports/$attr{name}"\n'
)


class VcanRun(subprocess.CompletedProcess[str]):
    """A finished command with how it ran: ``mode`` is ``"native"`` or ``"vm"``.

    ``wall_s`` is the host's time from launch to exit. In the VM, ``script_s`` is the guest's time
    inside the command (with the vcan setup), ``boot_s`` = ``wall_s - script_s`` (launch, boot and
    power-off) and ``guest_uptime_s`` the guest kernel's uptime when the command started.
    """

    mode: str
    wall_s: float
    script_s: float | None = None
    boot_s: float | None = None
    guest_uptime_s: float | None = None


def native_vcan(channel: str = "vcan0") -> bool:
    """Whether a python-can ``socketcan`` bus opens on ``channel`` here and the interface is up."""
    try:
        import can
    except ImportError:
        return False
    try:
        if not int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16) & 0x1:  # IFF_UP
            return False
    except (OSError, ValueError):
        return False
    try:
        bus = can.Bus(interface="socketcan", channel=channel)
    except (OSError, can.CanError):
        return False
    bus.shutdown()
    return True


def _version_key(name: str) -> list[tuple[int, int | str]]:
    return [(0, int(p)) if p.isdigit() else (1, p) for p in re.split(r"(\d+)", name) if p]


def _has_vcan_module(version: str) -> bool:
    mods = Path("/lib/modules") / version
    if any((mods / (_VCAN_MODULE + ext)).exists() for ext in ("", ".xz", ".zst", ".gz")):
        return True
    try:
        return _VCAN_MODULE in (mods / "modules.builtin").read_text()
    except OSError:
        return False


def find_vm_kernel() -> tuple[Path | None, str]:
    """The newest ``/boot/vmlinuz-*`` with a vcan module under ``/lib/modules``, or why there is none.

    ``NLDAMP_VM_KERNEL`` overrides the choice. The running host kernel does not matter: the VM boots
    the installed distribution kernel (Debian's ``linux-image-amd64``).
    """
    override = os.environ.get("NLDAMP_VM_KERNEL")
    candidates = (
        [Path(override)]
        if override
        else sorted(Path("/boot").glob("vmlinuz-*"), key=lambda p: _version_key(p.name), reverse=True)
    )
    if not candidates:
        return None, "no kernel image /boot/vmlinuz-* (Debian: apt-get install linux-image-amd64)"
    problems = []
    for kernel in candidates:
        version = kernel.name.removeprefix("vmlinuz-")
        if not kernel.exists():
            problems.append(f"{kernel} does not exist")
        elif not os.access(kernel, os.R_OK):
            problems.append(f"{kernel} is not readable (Ubuntu's /boot/vmlinuz-* are root's only)")
        elif not _has_vcan_module(version):
            problems.append(f"{kernel}: no vcan module under /lib/modules/{version}")
        else:
            return kernel, ""
    return None, "no usable VM kernel: " + "; ".join(problems)


def _vng() -> Path | None:
    found = shutil.which("vng")
    if found:
        return Path(found)
    beside = Path(sys.executable).parent / "vng"  # the venv's, when it is not activated
    return beside if beside.exists() else None


@functools.cache
def vm_available() -> tuple[bool, str]:
    """Whether :func:`run_with_vcan` can boot a VM here; the reason when it cannot."""
    problems = []
    vng = _vng()
    if vng is None:
        problems.append("vng not found (pip install virtme-ng)")
    elif not (vng.parent / "virtme-run").exists() and not shutil.which("virtme-run"):
        problems.append(f"virtme-run not found beside {vng}")
    qemu = f"qemu-system-{platform.machine()}"
    if not shutil.which(qemu):
        problems.append(f"{qemu} not found (Debian: apt-get install qemu-system-x86)")
    if not any(shutil.which(b) for b in ("busybox-static", "busybox.static", "busybox")):
        problems.append("busybox not found (Debian: apt-get install busybox-static)")
    for tool in ("modprobe", "ip"):
        if not shutil.which(tool, path=os.environ.get("PATH", "") + ":/usr/sbin:/sbin"):
            problems.append(f"{tool} not found (Debian: apt-get install kmod iproute2)")
    kernel, why = find_vm_kernel()
    if kernel is None:
        problems.append(why)
    if problems:
        return False, "no QEMU VM for vcan: " + "; ".join(problems)
    return True, f"QEMU VM with {kernel}"


def vcan_mode(channels: Sequence[str] = ("vcan0",)) -> tuple[str | None, str]:
    """``("native", ...)`` when every channel is usable here, else ``("vm", ...)``, else ``(None, reason)``."""
    try:
        import can  # noqa: F401
    except ImportError:
        return None, "python-can is not installed"
    if all(native_vcan(c) for c in channels):
        return "native", "native SocketCAN " + ", ".join(channels)
    ok, why = vm_available()
    if ok:
        return "vm", why
    return None, f"no native {'/'.join(channels)} ({_native_problem()}) and {why}"


def _native_problem() -> str:
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"this kernel has no SocketCAN: {exc}"
    return "not up here: deploy/vcan-setup.sh creates them where the kernel has the vcan module"


def require_vcan(channels: Sequence[str] = ("vcan0",)) -> str:
    """The mode the channels are available in; otherwise skip the test, or fail it if NLDAMP_REQUIRE_VCAN=1."""
    import pytest

    mode, why = vcan_mode(channels)
    if mode is not None:
        return mode
    if os.environ.get(REQUIRE_ENV, "") not in ("", "0"):
        pytest.fail(f"{REQUIRE_ENV}=1 but vcan is unavailable: {why}", pytrace=False)
    pytest.skip(f"vcan unavailable: {why}")


def _forwarded_env(extra: Mapping[str, str] | None) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k.startswith(_FORWARDED_PREFIXES) or k in _FORWARDED_NAMES
    }
    env.update(extra or {})
    return env


def _run_group(argv: list[str], timeout: float, **kw: object) -> tuple[int, str, str]:
    """Run argv in its own process group; on timeout kill that group (vng → virtme-run → qemu)."""
    proc = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True, **kw,  # type: ignore[call-overload]
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except BaseException as exc:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        if isinstance(exc, subprocess.TimeoutExpired):
            raise subprocess.TimeoutExpired(argv, timeout, out, err) from None
        raise
    return proc.returncode, out, err


def _udev_rules(directory: Path) -> Path:
    """A stand-in for the guest's /etc/udev/rules.d: every rule file masked, but the virtio-ports one.

    Under emulation udev's coldplug would load kvm, ahci, cdrom, crypto ... modules and run its helper
    programs for every device: ~12 s of the boot. The guest needs none of it (vcan is loaded by hand).
    """
    directory.mkdir(parents=True, exist_ok=True)
    for rule_dir in _UDEV_RULE_DIRS:
        for rule in Path(rule_dir).glob("*.rules"):
            (directory / rule.name).write_text("")
    (directory / "50-udev-default.rules").write_text(_VIRTIO_PORTS_RULE)
    return directory


def _pvh_kernel(kernel: Path, scratch: Path) -> Path:
    """An uncompressed copy of ``kernel`` (an ELF ``vmlinux``), which QEMU boots directly (PVH entry).

    It skips the emulated decompression of the bzImage (~3 s here). Cached in ~/.cache/nldamp-hil
    (else in ``scratch``); ``kernel`` itself when the kernel has no PVH entry or is not xz/gzip-compressed.
    """
    import lzma
    import zlib

    version = kernel.name.removeprefix("vmlinuz-")
    try:
        if "CONFIG_PVH=y" not in (kernel.parent / f"config-{version}").read_text().splitlines():
            return kernel
        stat = kernel.stat()
    except OSError:
        return kernel
    source = f"{kernel.resolve()} {stat.st_size} {stat.st_mtime_ns}\n"
    cache_home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    for cache in (cache_home / "nldamp-hil", scratch / ".vm"):
        target, stamp = cache / f"vmlinux-{version}", cache / f"vmlinux-{version}.source"
        try:
            if target.exists() and stamp.read_text() == source:
                return target
        except OSError:
            pass
    image = kernel.read_bytes()
    elf = b""
    for magic, open_stream in (
        (b"\xfd7zXZ\x00", lambda: lzma.LZMADecompressor(format=lzma.FORMAT_XZ)),
        (b"\x1f\x8b\x08", lambda: zlib.decompressobj(16 + zlib.MAX_WBITS)),
    ):
        at = image.find(magic)
        if at < 0:
            continue
        try:
            elf = open_stream().decompress(image[at:])
        except (lzma.LZMAError, zlib.error):
            continue
        if elf[:4] == b"\x7fELF":
            break
    if elf[:4] != b"\x7fELF":
        return kernel
    for cache in (cache_home / "nldamp-hil", scratch / ".vm"):
        target, stamp = cache / f"vmlinux-{version}", cache / f"vmlinux-{version}.source"
        try:
            cache.mkdir(parents=True, exist_ok=True)
            partial = target.with_name(f"{target.name}.{os.getpid()}.partial")
            partial.write_bytes(elf)
            partial.replace(target)
            stamp.write_text(source)
        except OSError:
            continue
        return target
    return kernel


def run_with_vcan(
    command: list[str] | str,
    timeout: float,
    rwdir: Path,
    *,
    cwd: Path | None = None,
    env: Mapping[str, str] | None = None,
    channels: Sequence[str] = CHANNELS,
    mode: str | None = None,
) -> VcanRun:
    """Run ``command`` (argv, or a ``sh`` script) with vcan: natively if ``channels`` all exist here,
    else in a VM where they are created first (``vcan0``, ``vcan1``).

    The command starts in ``cwd`` (default: the current directory) with the venv's ``bin`` first on
    ``PATH``, ``NLDAMP_HIL_RWDIR`` = ``rwdir`` and ``NLDAMP_HIL_MODE`` = ``native`` or ``vm``. In the VM
    the host's files are read-only except under ``rwdir``, where the command writes its results.
    Raises ``subprocess.TimeoutExpired`` (after killing the VM) past ``timeout`` seconds, and
    ``RuntimeError`` when there is no vcan at all.
    """
    rwdir = Path(rwdir).resolve()
    rwdir.mkdir(parents=True, exist_ok=True)
    cwd = Path(cwd or os.getcwd()).resolve()
    if mode is None:
        mode, why = vcan_mode(channels)
        if mode is None:
            raise RuntimeError(why)
    venv_bin = str(Path(sys.executable).parent)
    fwd = _forwarded_env(env)
    fwd.update(NLDAMP_HIL_RWDIR=str(rwdir), NLDAMP_HIL_MODE=mode)
    start = time.monotonic()

    if mode == "native":
        argv = ["/bin/sh", "-c", command] if isinstance(command, str) else list(command)
        native_env = {**os.environ, **fwd, "PATH": venv_bin + os.pathsep + os.environ.get("PATH", "")}
        rc, out, err = _run_group(argv, timeout, cwd=cwd, env=native_env)
        result = VcanRun(argv, rc, out, err)
        result.mode, result.wall_s = mode, time.monotonic() - start
        return result

    vng = _vng()
    kernel, why = find_vm_kernel()
    if vng is None or kernel is None:
        raise RuntimeError(vm_available()[1])
    if any(c.isspace() for c in str(rwdir)):  # vng hands its arguments to virtme-run through a shell
        raise RuntimeError(f"the VM's rwdir must not contain whitespace: {rwdir!r}")
    vmdir = rwdir / ".vm"
    rules = _udev_rules(vmdir / "udev-rules")
    kernel = _pvh_kernel(kernel, rwdir)
    (vmdir / "command.sh").write_text(command if isinstance(command, str) else shlex.join(command))
    q = shlex.quote
    root = "/run/hil-root"
    inner = [
        f"export PATH={q(venv_bin)}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin HOME=/tmp/home",
        *(f"export {k}={q(v)}" for k, v in sorted(fwd.items())),
        'mkdir -p "$HOME"',
        f"cd {q(str(cwd))}",
        f"exec sh {q(str(vmdir / 'command.sh'))}",
    ]
    outer = [
        "set -e",
        f"cat /proc/uptime > {q(str(vmdir / 'uptime.start'))}",
        "modprobe vcan",
        *(f"ip link add dev {q(c)} type vcan && ip link set up {q(c)}" for c in channels),
        # The guest's root is 9p without a page cache: every stat goes to the host, and imports take
        # 3-5x longer. The same tree exported again (tag hilroot) and mounted with cache=loose serves
        # repeated reads from the guest's cache; the command runs chrooted into it. The host's files
        # do not change during the run, except rwdir, which is bound in from its own (uncached) mount.
        "set +e",
        f"mkdir -p {root} && mount -t 9p -o trans=virtio,version=9p2000.L,cache=loose,msize=512000,ro"
        f" hilroot {root} 2>/dev/null",
        "if [ $? = 0 ]; then",
        "  set -e",
        f"  for d in dev proc sys; do mount --rbind /$d {root}/$d; done",
        # /tmp stays the host's (a checkout or venv may live there) with a writable layer on top
        "  mkdir -p /run/hil-tmp && mount -t tmpfs tmpfs /run/hil-tmp && mkdir /run/hil-tmp/u /run/hil-tmp/w",
        f"  mount -t overlay overlay -o lowerdir={root}/tmp,upperdir=/run/hil-tmp/u,workdir=/run/hil-tmp/w"
        f" {root}/tmp",
        f"  mount -t tmpfs tmpfs {root}/run",
        f"  mkdir -p {root}{q(str(rwdir))} && mount --bind {q(str(rwdir))} {root}{q(str(rwdir))}",
        f"  chroot={q(root)}",
        "else",
        "  echo 'tests/hil/vm.py: no cached root (hilroot), running on the uncached one' >&2",
        "  chroot=/",
        "fi",
        "set +e",
        f'chroot "$chroot" /bin/sh {q(str(vmdir / "inner.sh"))}',
        "rc=$?",
        f"cat /proc/uptime > {q(str(vmdir / 'uptime.end'))}",
        "exit $rc",
    ]
    (vmdir / "inner.sh").write_text("\n".join(inner) + "\n")
    (vmdir / "run.sh").write_text("\n".join(outer) + "\n")
    for stale in ("uptime.start", "uptime.end"):
        (vmdir / stale).unlink(missing_ok=True)
    argv = [
        str(vng), "--run", str(kernel), "--user", "root", "--force-9p", "--cpus", "2", "--memory", "1G",
        f"--rodir=/etc/udev/rules.d={rules}", f"--rwdir={rwdir}", "--cwd", "/",  # inner.sh cds to cwd
        "--qemu-opts=-fsdev local,id=hilroot,path=/,security_model=none,readonly=on,multidevs=remap"
        " -device virtio-9p-pci,fsdev=hilroot,mount_tag=hilroot",
        "--exec", f"sh {q(str(vmdir / 'run.sh'))}",
    ]  # fmt: skip
    if os.environ.get("NLDAMP_VM_KVM", "") in ("", "0"):
        argv.insert(5, "--disable-kvm")
    else:
        argv.insert(5, "--disable-microvm")  # the extra 9p export is a PCI device
    host_env = {**os.environ, "PATH": str(vng.parent) + os.pathsep + os.environ.get("PATH", "")}
    rc, out, err = _run_group(argv, timeout, cwd="/", env=host_env)
    result = VcanRun(argv, rc, out, err)
    result.mode, result.wall_s = mode, time.monotonic() - start
    try:
        t0 = float((vmdir / "uptime.start").read_text().split()[0])
        t1 = float((vmdir / "uptime.end").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        pass
    else:
        result.script_s, result.guest_uptime_s = t1 - t0, t0
        result.boot_s = result.wall_s - result.script_s
    return result


# --- guest-side roles (python -m tests.hil.vm send|recv|figures) -----------------------------------


def smoke_frame(i: int) -> tuple[int, bool, bytes]:
    """Frame ``i`` of the smoke pattern: (arbitration id, extended?, data); every DLC 0-8 and both ID kinds."""
    extended = i % 5 == 4
    arbitration_id = (0x1ABC0000 | (i & 0xFFFF)) if extended else 0x100 + i % 0x400
    payload = bytes([(i >> 8) & 0xFF, i & 0xFF, *((i * 31 + k * 7) & 0xFF for k in range(6))])
    return arbitration_id, extended, payload[: i % 9]


def _wait_for(path: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path} did not appear within {timeout} s")
        time.sleep(0.02)


def send_frames(channel: str, count: int, rate: float) -> float:
    """Send the smoke pattern's first ``count`` frames at ``rate`` frames/s; returns the seconds taken."""
    import can

    with can.Bus(interface="socketcan", channel=channel) as bus:
        start = next_t = time.perf_counter()
        for i in range(count):
            arbitration_id, extended, data = smoke_frame(i)
            bus.send(can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data), timeout=1.0)
            next_t += 1.0 / rate
            ahead = next_t - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
        return time.perf_counter() - start


def receive_frames(channel: str, count: int, timeout: float, ready: Path | None = None) -> list[list[Any]]:
    """Receive up to ``count`` frames (``timeout`` s at most): ``[id, extended, dlc, data hex, timestamp]`` each.

    ``ready`` is created once the bus is open, for the sender to wait on.
    """
    import socket

    import can

    with can.Bus(interface="socketcan", channel=channel) as bus:
        sock = getattr(bus, "socket", None)
        if sock is not None:  # room for bursts while this slow (emulated) process is descheduled
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, 4 << 20)  # past rmem_max: root only
            except OSError:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        if ready is not None:
            ready.write_text("ready\n")
        got: list[list[Any]] = []
        deadline = time.monotonic() + timeout
        while len(got) < count and time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if msg is not None:
                got.append([msg.arbitration_id, msg.is_extended_id, msg.dlc, bytes(msg.data).hex(), msg.timestamp])
        return got


def round_trip_us(channel: str, n: int = 300) -> dict[str, float]:
    """One send on a bus and its receipt on another bus of the same interface: median and p99 in µs."""
    import can

    times = []
    with (
        can.Bus(interface="socketcan", channel=channel) as tx,
        can.Bus(interface="socketcan", channel=channel) as rx,
    ):
        for i in range(n):
            msg = can.Message(arbitration_id=0x7E0, is_extended_id=False, data=i.to_bytes(4, "big"))
            t0 = time.perf_counter()
            tx.send(msg)
            got = rx.recv(1.0)
            times.append(time.perf_counter() - t0)
            if got is None or bytes(got.data) != bytes(msg.data):
                raise RuntimeError(f"round trip {i} on {channel}: sent {msg}, got {got}")
    times.sort()
    return {"median_us": times[n // 2] * 1e6, "p99_us": times[min(n - 1, int(0.99 * n))] * 1e6, "n": float(n)}


def python_bench(repeat: int = 3) -> dict[str, float]:
    """Best-of-``repeat`` seconds of a pure-Python loop and of a small-array numpy loop (a controller's sizes)."""
    import numpy as np

    def pure() -> None:
        s = 0
        for i in range(100_000):
            s += i * i % 7

    def vector() -> None:
        a = np.full((6, 6), 0.01)
        v = np.ones(6)
        for _ in range(2_000):
            v = a @ v + np.sin(v)

    out = {}
    for name, fn in (("pure_python_s", pure), ("numpy_s", vector)):
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        out[name] = best
    return out


def _figures(rt_channel: str) -> dict[str, Any]:
    return {
        "python": python_bench(),
        "round_trip": round_trip_us(rt_channel) if native_vcan(rt_channel) else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.hil.vm", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("status", help="say whether vcan is native here, or a VM can provide it")
    run = sub.add_parser("run", help="run a command with vcan0 and vcan1 (natively or in the VM)")
    run.add_argument("--rwdir", type=Path, help="writable output directory (default: a new temporary one)")
    run.add_argument("--timeout", type=float, default=600.0)
    run.add_argument("command", nargs="+")
    send = sub.add_parser("send", help="send the smoke pattern")
    recv = sub.add_parser("recv", help="receive frames into a JSON file")
    for p in (send, recv):
        p.add_argument("--channel", default="vcan0")
        p.add_argument("--count", type=int, required=True)
    send.add_argument("--rate", type=float, default=2000.0, help="frames per second")
    send.add_argument("--wait-ready", type=Path, help="a file to wait for before sending")
    send.add_argument("--out", type=Path, help="JSON file for the send time")
    send.add_argument("--figures", type=Path, help="then measure as `figures` does, into this JSON file")
    send.add_argument("--rt-channel", default="vcan1", help="the round trip's channel, for --figures")
    recv.add_argument("--out", type=Path, required=True)
    recv.add_argument("--ready", type=Path)
    recv.add_argument("--timeout", type=float, default=120.0)
    figures = sub.add_parser("figures", help="round trip and Python loop timings, as JSON")
    figures.add_argument("--rt-channel", default="vcan1")
    figures.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    if args.cmd == "status":
        mode, why = vcan_mode(CHANNELS)
        print(f"{mode or 'unavailable'}: {why}")
        return 0 if mode else 1
    if args.cmd == "send":
        if args.wait_ready:
            _wait_for(args.wait_ready, 120.0)
        seconds = send_frames(args.channel, args.count, args.rate)
        if args.out:
            args.out.write_text(json.dumps({"send_s": seconds, "count": args.count}))
        if args.figures:
            args.figures.write_text(json.dumps(_figures(args.rt_channel)))
        return 0
    if args.cmd == "recv":
        got = receive_frames(args.channel, args.count, args.timeout, args.ready)
        args.out.write_text(json.dumps(got))
        return 0 if len(got) == args.count else 1
    if args.cmd == "figures":
        args.out.write_text(json.dumps(_figures(args.rt_channel)))
        return 0
    import tempfile

    rwdir = args.rwdir or Path(tempfile.mkdtemp(prefix="nldamp-hil-"))
    result_run = run_with_vcan(args.command, args.timeout, rwdir)
    sys.stdout.write(result_run.stdout)
    sys.stderr.write(result_run.stderr)
    boot = f", boot {result_run.boot_s:.1f} s" if result_run.boot_s is not None else ""
    took = f"{result_run.wall_s:.1f} s{boot}"
    print(f"[{result_run.mode}] exit {result_run.returncode}, {took}; rwdir {rwdir}", file=sys.stderr)
    return result_run.returncode


if __name__ == "__main__":
    sys.exit(main())
