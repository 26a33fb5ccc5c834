"""Servo-rate samples of a :class:`RunPlan`: actuator position, velocity and acceleration.

Exact constant-acceleration reconstruction, vectorised per block: i = searchsorted(t_i, t),
s = s_i + ṡ_i·tau + s̈_i·tau²/2, then q = IK(x(s)), q̇ = q'·ṡ, q̈ = q''·ṡ² + q'·s̈.
Sample k is at the global time k / rate (s), so runs planned one after another share one clock.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from modpkm_cnc.planning.checks import SampleReport, check_block
from modpkm_cnc.planning.topp import RunPlan
from modpkm_cnc.planning.window import feed_caps


@dataclass(frozen=True)
class SampleBlock:
    """Samples ``k0 .. k0 + n - 1``: times ``t`` (n,) in s (global clock), path ``s`` (mm), ``sd`` (mm/s),
    ``sdd`` (mm/s²), actuator ``q`` (n, nj) in mm (deg for rotary joints), ``dq`` per s, ``ddq`` per s²,
    and the tool ``poses`` they come from."""

    k0: int
    t: np.ndarray
    s: np.ndarray
    sd: np.ndarray
    sdd: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    poses: np.ndarray  # tool poses (n, naxes) in M, mm/deg


def sample_indices(t0: float, duration: float, rate: float) -> tuple[int, int]:
    """Integer sample range [k0, k1) whose times k / rate lie in [t0, t0 + duration]."""
    k0 = int(np.ceil(t0 * rate - 1e-9))
    k1 = int(np.floor((t0 + duration) * rate + 1e-9)) + 1
    return k0, max(k0, k1)


def state_at(plan: RunPlan, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Path state (s, ṡ, s̈) at times ``tau`` (s from the start of the run), exact between gridpoints."""
    n = plan.sdd.size
    tau = np.clip(tau, 0.0, plan.duration)
    i = np.clip(np.searchsorted(plan.t, tau, side="right") - 1, 0, n - 1)
    dt = tau - plan.t[i]
    u = plan.sdd[i]
    s = np.clip(plan.s[i] + plan.sd[i] * dt + 0.5 * u * dt * dt, plan.s[i], plan.s[i + 1])
    sd = np.maximum(plan.sd[i] + u * dt, 0.0)
    return s, sd, u


def sample_run(
    plan: RunPlan, rate: float = 1000.0, t0: float = 0.0, block: int = 100_000,
    report: SampleReport | None = None, ticks: tuple[int, int] | None = None,
) -> Iterator[SampleBlock]:
    """Yield blocks of <= ``block`` samples of ``plan`` started at global time ``t0`` (s): every tick of
    the run, or those in ``ticks`` = [k_a, k_b) (a part of :func:`sample_indices`; ``plan`` may then be
    :func:`plan_window` of that part).

    With ``report`` every block is post-checked against the plan's limits, machine x (1 - margin),
    within 1e-6 relative (raises :class:`PlanningError` naming the line on a violation), and the
    report's maxima are updated.
    """
    if plan.sdd.size == 0:
        return
    space = plan.space
    k0, k1 = sample_indices(t0, plan.duration, rate) if ticks is None else ticks
    linear = [j for j, a in enumerate(space.machine.axes) if a in ("X", "Y", "Z")]
    prev_acc = None
    for k in range(k0, k1, block):
        ks = np.arange(k, min(k + block, k1))
        t = ks / rate
        s, sd, sdd = state_at(plan, t - t0)
        poses, q, d1, d2, tangent = space.jet(s)
        dq = d1 * sd[:, None]
        ddq = d2 * (sd * sd)[:, None] + d1 * sdd[:, None]
        if report is not None:
            run = space.run
            tip = np.linalg.norm(tangent[:, linear], axis=1) * sd
            check_block(report, run, plan.file, s, sd, dq, ddq, 1.0 / rate,
                        feed_cap=feed_caps(run, s, plan.feed_override, tangent), tip_speed=tip,
                        prev_acc=prev_acc, limits=(plan.vmax, plan.amax))
            prev_acc = ddq[-1]
        yield SampleBlock(k0=int(ks[0]), t=t, s=s, sd=sd, sdd=sdd, q=q, dq=dq, ddq=ddq, poses=poses)


def plan_window(plan: RunPlan, tau_lo: float, tau_hi: float) -> RunPlan:
    """The stages of ``plan`` holding run times [``tau_lo``, ``tau_hi``] (s since its start) on the
    pieces of its run they cover (:meth:`~modpkm_cnc.path.Run.window`): :func:`state_at` and the samples
    there are those of the whole plan, bit for bit, from a plan the size of the window."""
    n = plan.sdd.size
    lo, hi = np.clip(np.searchsorted(plan.t, np.clip([tau_lo, tau_hi], 0.0, plan.duration), side="right") - 1,
                     0, n - 1).tolist()
    stages, points = slice(lo, hi + 1), slice(lo, hi + 2)
    space = plan.space
    run = space.run.window(float(plan.s[lo]), float(plan.s[hi + 1]))
    return dataclasses.replace(plan, space=dataclasses.replace(space, run=run), s=plan.s[points],
                               sd=plan.sd[points], sdd=plan.sdd[stages], t=plan.t[points])


def new_report(machine) -> SampleReport:
    """An empty :class:`SampleReport` for ``machine`` (true limits, without the planning margin)."""
    return SampleReport(tuple(machine.joint_names), np.asarray(machine.vmax, dtype=float),
                        np.asarray(machine.amax, dtype=float))


def verify_run(plan: RunPlan, rate: float = 1000.0, block: int = 100_000) -> SampleReport:
    """Sample ``plan`` and post-check every sample; returns the maxima (raises on a violation)."""
    report = new_report(plan.space.machine)
    for _ in sample_run(plan, rate, block=block, report=report):
        pass
    return report
