"""CLI of the kinematics stage: ``machines``, ``ik``, ``fk`` and ``analyze``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from modpkm_cnc.errors import KinematicsError, ModpkmError

from .machine import Machine, list_machines, load_machine


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("machines", help="list the machine catalog (axes, joints, workspace)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_machines)

    p = sub.add_parser("ik", help="inverse kinematics of one tool-tip pose (mm, deg)",
                       description="Joint values, psi and kappa of the tip pose X Y [Z] [A] [B] "
                       "(the machine's axes, in G-code order; mm and deg in the machine frame).")
    p.add_argument("machine", help="catalog name or path to a machine file (.toml)")
    p.add_argument("values", nargs="+", type=float, metavar="X",
                   help="pose values in the machine's axis order")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_ik)

    p = sub.add_parser("fk", help="forward kinematics of one set of joint values (mm)")
    p.add_argument("machine", help="catalog name or path to a machine file (.toml)")
    p.add_argument("values", nargs="+", type=float, metavar="q",
                   help="joint values in the machine's joint order")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_fk)

    p = sub.add_parser("analyze", help="workspace map: psi/kappa, singular curves, declared box (PNG)")
    p.add_argument("machine", help="catalog name or path to a machine file (.toml)")
    p.add_argument("-o", "--output", required=True, type=Path, help="PNG file to write")
    p.set_defaults(func=_analyze)


def _values(m: Machine, values: list[float], names: tuple[str, ...], what: str) -> np.ndarray:
    if len(values) != len(names):
        raise ModpkmError(f"{m.name}: {what} expects {len(names)} values ({' '.join(names)}), "
                          f"got {len(values)}")
    bad = [f"{n} = {v}" for n, v in zip(names, values, strict=True) if not np.isfinite(v)]
    if bad:
        raise ModpkmError(f"{m.name}: {what} expects finite numbers, got {', '.join(bad)}")
    return np.array([values], dtype=float)


def _summary(m: Machine) -> dict:
    return {
        "name": m.name, "description": m.description, "source": m.source, "axes": list(m.axes),
        "joints": list(m.joint_names),
        "workspace": {a: [float(lo), float(hi)] for a, lo, hi in zip(m.axes, m.workspace_lo, m.workspace_hi,
                                                                       strict=True)},
        "home": m.home.tolist(), "tool_length": m.tool_length,
    }


def _machines(args: argparse.Namespace) -> int:
    machines = [load_machine(name) for name in list_machines()]
    if args.json:
        print(json.dumps([_summary(m) for m in machines], indent=2))
        return 0
    for m in machines:
        box = "  ".join(f"{a} [{lo:g}, {hi:g}]" for a, lo, hi in zip(m.axes, m.workspace_lo, m.workspace_hi,
                                                                      strict=True))
        print(f"{m.name:<12} axes {''.join(m.axes):<6} joints {' '.join(m.joint_names):<16} {box}")
        print(f"{'':<12} {m.description}")
    return 0


def _pose_report(m: Machine, pose: np.ndarray, q: np.ndarray) -> dict:
    cond = m.conditioning(pose)
    try:
        m.check(pose)
        status = "ok"
    except KinematicsError as exc:
        status = str(exc).split(": ", 1)[-1]
    return {
        "machine": m.name,
        "pose": dict(zip(m.axes, pose[0].tolist(), strict=True)),
        "joints": dict(zip(m.joint_names, q[0].tolist(), strict=True)),
        "psi": cond.psi[0].tolist(), "kappa": float(cond.kappa[0]),
        "serial_margin": float(cond.serial_margin[0]), "parallel_margin": float(cond.parallel_margin[0]),
        "in_workspace": bool(((pose[0] >= m.workspace_lo) & (pose[0] <= m.workspace_hi)).all()),
        "status": status,
    }


def _print_report(report: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(report, indent=2))
        return
    unit = lambda a: "deg" if a in "ABC" else "mm"  # noqa: E731
    print("pose    " + "  ".join(f"{a}={v:.6f} {unit(a)}" for a, v in report["pose"].items()))
    print("joints  " + "  ".join(f"{j}={v:.6f} mm" for j, v in report["joints"].items()))
    print("psi     " + "  ".join(f"{v:.4f}" for v in report["psi"]) + f"   kappa {report['kappa']:.4f}")
    print(f"margins serial {report['serial_margin']:.4f}  parallel {report['parallel_margin']:.4f}")
    inside = "inside" if report["in_workspace"] else "outside"
    print(f"status  {report['status']} ({inside} the declared workspace)")


def _ik(args: argparse.Namespace) -> int:
    m = load_machine(args.machine)
    pose = _values(m, args.values, m.axes, "ik")
    q = m.inverse(pose)
    _print_report(_pose_report(m, pose, q), args.json)
    return 0


def _fk(args: argparse.Namespace) -> int:
    m = load_machine(args.machine)
    q = _values(m, args.values, m.joint_names, "fk")
    pose = m.forward(q)
    _print_report(_pose_report(m, pose, q), args.json)
    return 0


def _analyze(args: argparse.Namespace) -> int:
    from .figure import draw

    m = load_machine(args.machine)
    if args.output.suffix.lower() != ".png":
        raise ModpkmError(f"{args.output}: expected a .png output file")
    try:
        draw(m, args.output)
    except OSError as exc:
        raise ModpkmError(f"{args.output}: cannot write: {exc.strerror}") from None
    print(f"wrote {args.output}")
    return 0
