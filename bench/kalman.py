"""Does the Kalman filter of the F/T chain beat a first-order low-pass at equal noise reduction?

Takes the paper's impact (``simulate(Scenario(), PRESETS['nonlinear_damping'], 1000.0)``), turns
the true task wrench at the controller's samples into what a sensor would read (mounted 8 cm behind
the tip, rotated 0.5 rad, carrying a 0.4 kg tool, with a bias), adds white noise of a data-sheet
level (nldamp.sim.sensor.EXAMPLE_NOISE_STD, an example of the order of an ATI Mini45; fixed seed),
tares, and runs the whole chain (bias, gravity, frame, filter) once with each filter:

    python bench/kalman.py [--out DIR]

For each target noise gain g (output noise std / input noise std on F_n) the low-pass τ is set
analytically (LowPassParams.for_noise_gain) and the Kalman filter's process noise q by bisection on
its steady-state gain (KalmanParams.noise_gain); the measured noise is then the std of the error
on the last 0.5 s (constant force). The lag is the delay d that best aligns the filtered F_n with
the true F_n(t − d) over 0.085–0.25 s (true F_n from the 10 kHz plant samples); the transient error
is the RMS of filtered − true F_n over 0.09–0.2 s. "KF" is the gated filter (99.9 %) holding for
max_rejects = 3 samples before it follows a change; "KF max_rejects=1" (the chain's default, chosen
from this comparison) and "KF no gate" are the same filter with a shorter hold and with the gate
off, to show what the gate and its hold at the impact cost. Per-step costs: the
filter alone (best of 5 passes) and the whole chain.process. A second table repeats the noise figures
with spikes injected (0.5 % of samples, ±2 N / ±0.05 N m). Writes kalman.png to bench/out/.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from nldamp.control.controller import PRESETS
from nldamp.ft.chain import ChainParams, WrenchChain
from nldamp.ft.filters import KalmanParams, LowPass, LowPassParams, TaskFilter, WrenchKalman
from nldamp.ft.frames import SensorMounting, ToolLoad, planar_tool_pose, propagate_noise_std
from nldamp.model.base import Mat, Vec
from nldamp.sim.scenario import Scenario, SimResult, simulate
from nldamp.sim.sensor import EXAMPLE_NOISE_STD, SensorModel, SensorNoise, sensor_reading
from nldamp.types import Wrench

DEFAULT_OUT = Path(__file__).resolve().parent / "out"
RATE_HZ = 1000.0
T = 1.0 / RATE_HZ
GAINS = (0.5, 0.3, 0.2)
MOUNTING = SensorMounting.planar(0.5, (-0.08, 0.0))
TOOL = ToolLoad(mass=0.4, com=(0.03, 0.0, 0.02))
BIAS = (0.8, -0.5, 1.2, 0.02, -0.01, 0.03)
STEADY = (1.0, 1.5)          # constant-force stretch [s]
TRANSIENT = (0.09, 0.2)      # RMS error window [s]
LAG_WINDOW = (0.085, 0.25)   # delay fit window [s]


@dataclass
class Stream:
    """The sensor stream of one run and what is needed to judge the filters."""

    result: SimResult
    t: Vec              # controller sample times [s]
    true: Mat           # true task wrench at t
    poses: list[tuple[Mat, Vec]]
    samples: list[Wrench | None]
    tare: list[Wrench]
    sigma_task: Vec     # noise std of (F_x, F_y, τ_z) after the frame change


def make_stream(result: SimResult, model: SensorModel) -> Stream:
    scen = result.scenario
    idx = np.searchsorted(result.t, result.ctrl_t)
    true = result.wrench[idx]
    noise = SensorNoise(model)
    # tare: 200 samples at rest at q0, out of contact, before the run
    R0, p0 = planar_tool_pose(scen.arm.pose(np.array(scen.q0)))
    clean0 = sensor_reading(np.zeros(3), R0, p0, MOUNTING, TOOL)
    tare = []
    for k in range(200):
        v = noise.apply(clean0)
        if v is not None:
            tare.append(Wrench(v, (k - 200) * T, k))
    poses = [planar_tool_pose(scen.arm.pose(q)) for q in result.q[idx]]
    samples: list[Wrench | None] = []
    for k, ((R, p), f) in enumerate(zip(poses, true, strict=True)):
        v = noise.apply(sensor_reading(f, R, p, MOUNTING, TOOL))
        samples.append(None if v is None else Wrench(v, float(result.ctrl_t[k]), 200 + k))
    sigma = propagate_noise_std(model.noise_std, MOUNTING, poses[0][0])
    return Stream(result, np.asarray(result.ctrl_t), true, poses, samples, tare, sigma)


def kalman_for_gain(gain: float, sigma: Vec, gate: bool = True, max_rejects: int = 3) -> KalmanParams:
    """The q (per axis, same tracking index q T³/σ² on every axis) whose steady-state noise gain
    on the force axes is ``gain``."""
    ratio = (sigma / sigma[0]) ** 2

    def params(q: float) -> KalmanParams:
        return KalmanParams(period=T, noise_std=sigma, accel_psd=q * ratio,
                            gate_probability=0.999 if gate else 1.0, max_rejects=max_rejects)

    lo, hi = math.log(1e-6), math.log(1e12)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if params(math.exp(mid)).noise_gain()[0] < gain:
            lo = mid
        else:
            hi = mid
    return params(math.exp(0.5 * (lo + hi)))


@dataclass
class Run:
    name: str
    values: Mat
    us_filter: float
    us_chain: float
    rejected: Vec       # 1.0 where the sample was not accepted
    reinits: int


def run_chain(stream: Stream, name: str, make: Callable[[], TaskFilter]) -> Run:
    chain = WrenchChain(ChainParams(MOUNTING, TOOL), make())
    chain.tare(stream.tare, *stream.poses[0])
    out = np.full_like(stream.true, np.nan)
    last = np.full(3, np.nan)
    rejected = np.zeros(len(stream.samples))
    t0 = time.perf_counter()
    for k, (w, (R, p)) in enumerate(zip(stream.samples, stream.poses, strict=True)):
        if w is not None:
            tw = chain.process(w, R, p)
            last = tw.value
            rejected[k] = not tw.accepted
        out[k] = last                           # a lost sample: the last value is held
    us_chain = (time.perf_counter() - t0) / len(stream.samples) * 1e6
    # the filter alone on the same raw inputs; the best of 5 passes (the host is shared)
    raws = [chain.compensate(np.asarray(w.values), R)[[0, 1, 5]]
            for w, (R, _) in zip(stream.samples, stream.poses, strict=True) if w is not None]
    passes = []
    for _ in range(5):
        filt = make()
        t0 = time.perf_counter()
        for z in raws:
            filt.step(z)
        passes.append((time.perf_counter() - t0) / len(raws) * 1e6)
    us_filter = min(passes)
    reinits = int(np.sum(getattr(chain.filter, "reinits", 0)))
    return Run(name, out, us_filter, us_chain, rejected, reinits)


def f_n(stream: Stream, w: Mat) -> Vec:
    return np.asarray(w[:, :2] @ stream.result.scenario.normal)


def metrics(stream: Stream, run: Run) -> dict[str, float]:
    t = stream.t
    est, true = f_n(stream, run.values), f_n(stream, stream.true)
    steady = (t >= STEADY[0]) & (t < STEADY[1])
    trans = (t >= TRANSIENT[0]) & (t < TRANSIENT[1])
    lagw = (t >= LAG_WINDOW[0]) & (t < LAG_WINDOW[1])
    fine_t, fine_f = stream.result.t, stream.result.f_n
    delays = np.arange(0.0, 20.0001, 0.05) * 1e-3
    errs = [np.sqrt(np.mean((est[lagw] - np.interp(t[lagw] - d, fine_t, fine_f)) ** 2)) for d in delays]
    return {"rej_trans": float(run.rejected[trans].sum()), "rej_other": float(run.rejected[~trans].sum()),
            "noise": float(np.std(est[steady] - true[steady])),
            "lag_ms": float(delays[int(np.argmin(errs))] * 1e3),
            "trans_rms": float(np.sqrt(np.mean((est[trans] - true[trans]) ** 2))),
            "peak_err": float(np.max(np.abs(est[trans] - true[trans])))}


def filters_for(gain: float, sigma: Vec) -> list[tuple[str, Callable[[], TaskFilter]]]:
    lp = LowPassParams.for_noise_gain(gain, T, dim=3)
    kf = kalman_for_gain(gain, sigma)
    kf1 = kalman_for_gain(gain, sigma, max_rejects=1)
    kf_open = kalman_for_gain(gain, sigma, gate=False)
    return [(f"LPF τ={lp.tau * 1e3:.2f} ms", lambda: LowPass(lp)),
            (f"KF q={np.asarray(kf.accel_psd)[0]:.3g} N²/s³", lambda: WrenchKalman(kf)),
            ("KF max_rejects=1", lambda: WrenchKalman(kf1)),
            ("KF no gate", lambda: WrenchKalman(kf_open))]


Rows = dict[float, list[tuple[Run, dict[str, float]]]]


def table(stream: Stream, label: str) -> Rows:
    sig_fn = float(np.sqrt(np.sum((stream.result.scenario.normal * stream.sigma_task[:2]) ** 2)))
    print(f"\n{label}: input noise on F_n {sig_fn:.4f} N; σ_task (F_x, F_y, τ_z) = "
          f"{np.array2string(stream.sigma_task, precision=4)}")
    head = ("| g | filter | noise std after [N] | noise / input | lag [ms] | transient RMS [N] | "
            "peak err [N] | rejected in / out of 0.09–0.2 s | reinits | µs/step filter | µs/step chain |")
    print(head)
    print("|---" * (head.count("|") - 1) + "|")
    runs: Rows = {}
    for g in GAINS:
        runs[g] = []
        for name, make in filters_for(g, stream.sigma_task):
            run = run_chain(stream, name, make)
            m = metrics(stream, run)
            runs[g].append((run, m))
            print(f"| {g:.2f} | {name} | {m['noise']:.4f} | {m['noise'] / sig_fn:.3f} | {m['lag_ms']:.2f} | "
                  f"{m['trans_rms']:.3f} | {m['peak_err']:.2f} | "
                  f"{m['rej_trans']:.0f} / {m['rej_other']:.0f} | {run.reinits} | "
                  f"{run.us_filter:.1f} | {run.us_chain:.1f} |")
    return runs


def plot(stream: Stream, runs: list[tuple[Run, dict[str, float]]], gain: float, path: Path) -> None:
    t = stream.t
    fine_t, fine_f = stream.result.t, stream.result.f_n
    noisy = np.full(t.shape, np.nan)               # the unfiltered chain output, for the dots
    chain = WrenchChain(ChainParams(MOUNTING, TOOL), LowPass(LowPassParams(1e-3, T)))
    chain.tare(stream.tare, *stream.poses[0])
    normal = stream.result.scenario.normal
    for k, (w, (R, _)) in enumerate(zip(stream.samples, stream.poses, strict=True)):
        if w is not None:
            noisy[k] = chain.compensate(np.asarray(w.values), R)[:2] @ normal
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5), gridspec_kw={"width_ratios": [3, 3, 2]})
    for ax, (lo, hi) in zip(axes, ((0.07, 0.3), (0.088, 0.112), (1.3, 1.35)), strict=True):
        sel = (t >= lo) & (t <= hi)
        fsel = (fine_t >= lo) & (fine_t <= hi)
        ax.plot(t[sel], noisy[sel], ".", color="0.7", ms=3, label="measured (noisy)")
        ax.plot(fine_t[fsel], fine_f[fsel], "k-", lw=1.2, label="true F_n")
        for (run, m), color in zip(runs, ("tab:orange", "tab:blue", "tab:purple", "tab:green"), strict=True):
            ax.step(t[sel], f_n(stream, run.values)[sel], where="post", color=color, lw=1.2,
                    label=f"{run.name} (lag {m['lag_ms']:.2f} ms)")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("F_n [N]")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"impact, equal noise gain g = {gain}")
    axes[1].set_title("zoom on the first contact")
    axes[2].set_title("constant force: equal residual noise")
    axes[2].set_ylim(19.8, 20.2)
    axes[1].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = simulate(Scenario(), PRESETS["nonlinear_damping"], RATE_HZ)
    clean = make_stream(result, SensorModel(noise_std=EXAMPLE_NOISE_STD, bias=BIAS, seed=1))
    runs = table(clean, "white noise")
    spiky = make_stream(result, SensorModel(noise_std=EXAMPLE_NOISE_STD, bias=BIAS, seed=1,
                                            spike_probability=0.005,
                                            spike_magnitude=(2.0, 2.0, 2.0, 0.05, 0.05, 0.05)))
    table(spiky, "white noise + spikes (0.5 %, ±2 N)")
    plot(clean, runs[0.3], 0.3, args.out / "kalman.png")
    print(f"\nwrote {args.out / 'kalman.png'}; {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
