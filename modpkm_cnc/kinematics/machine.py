"""Machine files: loading, validation and the :class:`Machine` API the rest of the pipeline uses.

A machine file (TOML) composes a translational module (``biglide`` | ``orthoglide``), an optional serial
prismatic axis, an optional rotation module (``revolute`` | ``universal``) and a tool; see
``docs/kinematics.md`` for the format. Loading validates every key and checks the declared workspace
on a grid (reach, stroke, conditioning); anything wrong raises :class:`MachineFileError` naming the file,
the dotted key and what was expected.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from modpkm_cnc.errors import ConditioningError, KinematicsError, MachineFileError

from . import analysis, biglide, kernels, model, orthoglide
from .analysis import Conditioning
from .rotation import KINDS as ROTATION_KINDS

AXIS_ORDER = ("X", "Y", "Z", "A", "B")
TRANSLATIONS = {"biglide": biglide, "orthoglide": orthoglide}
GRID_POINTS = 7  # per axis for the load-time workspace check (corners included)


def machines_dir() -> Path:
    """The catalog folder: ``$MODPKM_MACHINES`` or ``machines/`` at the repository root."""
    env = os.environ.get("MODPKM_MACHINES")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "machines"


def list_machines() -> list[str]:
    """Names of the catalog machines (file stems), sorted."""
    folder = machines_dir()
    return sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []


def _as_2d(array: Any, width: int, what: str) -> np.ndarray:
    out = np.atleast_2d(np.asarray(array, dtype=float))
    if out.ndim != 2 or out.shape[1] != width:
        raise ValueError(f"{what} must have shape (N, {width}), got {np.shape(array)}")
    return out


@dataclass(frozen=True, eq=False)
class Machine:
    """A validated machine. Poses are tip poses in M in the order of ``axes`` (mm, deg); joints in the
    order of ``joint_names`` (mm). Arrays are read-only."""

    name: str
    source: str
    text: str
    description: str
    axes: tuple[str, ...]
    joint_names: tuple[str, ...]
    stroke: np.ndarray
    vmax: np.ndarray
    amax: np.ndarray
    workspace_lo: np.ndarray
    workspace_hi: np.ndarray
    home: np.ndarray
    home_joints: np.ndarray
    psi_bounds: tuple[float, float]
    kappa_max: float
    serial_margin_min: float
    parallel_margin_min: float
    path_tolerance: float
    orientation_tolerance: float
    tool_length: float
    lever_arm: float
    geometry: model.Geometry

    # -- kinematics ---------------------------------------------------------------------------------

    def inverse(self, poses: Any, check: bool = True) -> np.ndarray:
        """Joint values (N, nj) mm of tip poses (N, naxes). Reach is always checked (ReachError);
        ``check`` adds the strokes (StrokeError)."""
        q, _ = model.inverse(self.geometry, _as_2d(poses, len(self.axes), "poses"))
        if check:
            self._raise(analysis.stroke_violation(self.joint_names, self.stroke, q.value))
        return q.value

    def inverse_derivatives(self, poses: Any, d1: Any, d2: Any,
                            check: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, dq/ds, d²q/ds² (N, nj) for poses and their path derivatives dx/ds, d²x/ds² (N, naxes),
        all in pose units (mm, deg): the exact chain rule through the leg equation."""
        n = len(self.axes)
        x, x1, x2 = _as_2d(poses, n, "poses"), _as_2d(d1, n, "d1"), _as_2d(d2, n, "d2")
        q, dq, ddq, disc = kernels.inverse_jet(self.geometry, x, x1, x2)
        if not np.all(disc >= 0.0):  # out of reach somewhere: the model names the pose and the leg
            model.inverse(self.geometry, x, x1, x2)
        if check:
            self._raise(analysis.stroke_violation(self.joint_names, self.stroke, q))
        return q, dq, ddq

    def forward(self, joints: Any, seed: Any = None, check: bool = True) -> np.ndarray:
        """Tip poses (N, naxes) of joint values (N, nj). ``seed`` (N, naxes) or (naxes,) poses pick the
        assembly branch and start the orientation Newton solve (default: the home branch)."""
        q = _as_2d(joints, len(self.joint_names), "joints")
        if check:
            self._raise(analysis.stroke_violation(self.joint_names, self.stroke, q))
        if seed is not None:
            seed = np.broadcast_to(_as_2d(seed, len(self.axes), "seed"), (len(q), len(self.axes)))
        return model.forward(self.geometry, q, seed)

    def matrices(self, poses: Any) -> tuple[np.ndarray, np.ndarray]:
        """The paper's A (N, nj, naxes) and B (N, nj, nj) with A·xdot_P = B·rhodot (P, rad/s)."""
        q, piv = model.inverse(self.geometry, _as_2d(poses, len(self.axes), "poses"))
        return model.matrices(self.geometry, piv, q.value)

    def jacobian(self, poses: Any, at: str = "tip") -> np.ndarray:
        """J (N, naxes, nj): actuator rates (mm/s) -> pose rates (mm/s, deg/s) at the tip or at P."""
        q, piv = model.inverse(self.geometry, _as_2d(poses, len(self.axes), "poses"))
        a_mat, b_mat = model.matrices(self.geometry, piv, q.value)
        try:
            jac = model.jacobian_pivot(a_mat, b_mat)
        except np.linalg.LinAlgError:
            index = int(np.argmin(np.abs(np.linalg.det(model.normalised_rows(self.geometry, a_mat)))))
            raise ConditioningError(f"pose {index}: parallel singularity (det A = 0), J is not defined",
                                    index=index, what="parallel margin", value=0.0,
                                    bound=self.parallel_margin_min) from None
        if at == "tip":
            jac = model.tip_transform(self.geometry, piv) @ jac
        elif at != "pivot":
            raise ValueError(f"at must be 'tip' or 'pivot', not {at!r}")
        jac[:, self.geometry.rotation_axes] /= model.DEG
        return jac

    def conditioning(self, poses: Any, at: str = "pivot") -> Conditioning:
        """psi, kappa and singularity margins (see :mod:`.analysis`) at P (default) or at the tip."""
        q, piv = model.inverse(self.geometry, _as_2d(poses, len(self.axes), "poses"))
        return analysis.conditioning(self.geometry, piv, q.value, at)

    def check(self, poses: Any) -> Conditioning:
        """Raise the first violation over the batch (lowest pose index): reach, stroke, psi/kappa bounds,
        serial and parallel margins. Returns the conditioning at P of the poses, all within bounds."""
        return self._check(poses, analysis.pivot_conditioning)

    def _check(self, poses: Any, conditioning: Callable[..., Conditioning]) -> Conditioning:
        x = _as_2d(poses, len(self.axes), "poses")
        q, piv = model.inverse(self.geometry, x)
        cond = conditioning(self.geometry, piv, q.value)
        self._raise(analysis.first_error(
            analysis.stroke_violation(self.joint_names, self.stroke, q.value),
            analysis.conditioning_violation(cond, self.psi_bounds, self.kappa_max, self.serial_margin_min,
                                            self.parallel_margin_min, self.joint_names)))
        return cond

    def with_tool_length(self, length: float) -> Machine:
        """The same machine with another pivot-to-tip length ℓ (mm), e.g. from G43 H."""
        geom = dataclasses.replace(self.geometry, tool_length=float(length))
        return dataclasses.replace(self, tool_length=float(length), geometry=geom)

    @staticmethod
    def _raise(error: KinematicsError | None) -> None:
        if error is not None:
            raise error


# ---------------------------------------------------------------------------------------------------
# Loading


def load_machine(name_or_path: str | Path) -> Machine:
    """A catalog machine by name (``machines/<name>.toml``) or a machine file by path."""
    text_name = str(name_or_path)
    path = Path(name_or_path)
    if path.suffix != ".toml" and os.sep not in text_name and "/" not in text_name:
        path = machines_dir() / f"{text_name}.toml"
        if not path.is_file():
            known = ", ".join(list_machines()) or "none"
            raise MachineFileError(text_name, "", f"no such machine in the catalog (known: {known})")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise MachineFileError(str(path), "", f"cannot read: {exc.strerror}") from None
    return parse_machine(text, str(path), path.stem)


def parse_machine(text: str, source: str, name: str) -> Machine:
    """Validate machine-file ``text`` (named ``source`` in errors) into a :class:`Machine`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MachineFileError(source, "", f"not valid TOML: {exc}") from None
    return _Reader(source, name, text).build(data)


_SCHEMA: dict[str, set[str]] = {
    "machine": {"description", "axes"},
    "translation": {"kind", "plane_z"},
    "rotation": {"kind", "lever_arm"},
    "tool": {"length"},
    "actuators": set(),  # one table per actuator, keys in _ACTUATOR_KEYS
    "workspace": set(),  # home and one range per axis of machine.axes
    "conditioning": {"psi", "kappa_max", "serial_margin_min", "parallel_margin_min"},
    "path": {"path_tolerance", "orientation_tolerance"},
}
_ACTUATOR_KEYS = {
    "ppa": {"kind", "origin", "direction", "link_length", "attachment", "mode", "stroke", "vmax", "amax"},
    "puu": {"kind", "origin", "direction", "link_length", "attachment", "mode", "stroke", "vmax", "amax"},
    "serial": {"kind", "direction", "stroke", "vmax", "amax"},
}


class _Reader:
    """Typed access to the parsed TOML with errors that name the dotted key."""

    def __init__(self, source: str, name: str, text: str) -> None:
        self.source, self.name, self.text = source, name, text

    def fail(self, key: str, message: str) -> MachineFileError:
        line = self.line_of(key)
        return MachineFileError(self.source, key, f"{message} (line {line})" if line else message)

    def line_of(self, key: str) -> int:
        """1-based line of a dotted key (its table header, then its own line), 0 when not written."""
        parts = key.split(".") if key else []
        lines = self.text.splitlines()
        for split in range(len(parts), 0, -1):
            header, leaf = ".".join(parts[:split]), parts[split:]
            start = next((i for i, text in enumerate(lines) if text.strip().startswith(f"[{header}]")), None)
            if start is None:
                continue
            if not leaf:
                return start + 1
            for i in range(start + 1, len(lines)):
                stripped = lines[i].strip()
                if stripped.startswith("["):
                    break
                if stripped.split("=", 1)[0].strip() == leaf[0]:
                    return i + 1
            return start + 1
        return 0

    def table(self, data: dict, key: str, required: bool = True) -> dict:
        value = data.get(key.rsplit(".", 1)[-1])
        if value is None:
            if required:
                raise self.fail(key, "missing table")
            return {}
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a table, got {type(value).__name__}")
        return value

    def unknown(self, table: dict, key: str, allowed: set[str]) -> None:
        for k in table:
            if k not in allowed:
                raise self.fail(f"{key}.{k}" if key else k, f"unknown key (expected one of: "
                                f"{', '.join(sorted(allowed))})")

    def number(self, table: dict, key: str, *, default: float | None = None, positive: bool = False,
               nonnegative: bool = False) -> float:
        leaf = key.rsplit(".", 1)[-1]
        if leaf not in table:
            if default is None:
                raise self.fail(key, "missing (expected a number)")
            return default
        value = table[leaf]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"expected a number, got {type(value).__name__} {value!r}")
        try:
            value = float(value)  # a TOML integer has no bound: 10**30 is a float here, 10**400 is not
        except OverflowError:
            raise self.fail(key, f"expected a finite number, got {value}") from None
        if not np.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {value}")
        if positive and value <= 0:
            raise self.fail(key, f"expected a positive number, got {value}")
        if nonnegative and value < 0:
            raise self.fail(key, f"expected a non-negative number, got {value}")
        return float(value)

    def vector(self, table: dict, key: str, size: int, default: list[float] | None = None) -> np.ndarray:
        leaf = key.rsplit(".", 1)[-1]
        if leaf not in table:
            if default is None:
                raise self.fail(key, f"missing (expected a list of {size} numbers)")
            return np.array(default, dtype=float)
        value = table[leaf]
        if not isinstance(value, list) or len(value) != size or any(
                isinstance(v, bool) or not isinstance(v, int | float) for v in value):
            raise self.fail(key, f"expected a list of {size} numbers, got {value!r}")
        out = np.array(value, dtype=float)
        if not np.isfinite(out).all():
            raise self.fail(key, f"expected finite numbers, got {value!r}")
        return out

    def range_(self, table: dict, key: str, default: list[float] | None = None) -> np.ndarray:
        out = self.vector(table, key, 2, default)
        if not out[0] < out[1]:
            raise self.fail(key, f"expected [min, max] with min < max, got {out.tolist()}")
        return out

    def choice(self, table: dict, key: str, options: tuple[str, ...]) -> str:
        leaf = key.rsplit(".", 1)[-1]
        value = table.get(leaf)
        if value not in options:
            got = "missing" if value is None else repr(value)
            raise self.fail(key, f"expected one of {', '.join(map(repr, options))}, got {got}")
        return value

    def unit(self, table: dict, key: str) -> np.ndarray:
        v = self.vector(table, key, 3)
        norm = float(np.linalg.norm(v))
        if abs(norm - 1.0) > 1e-6:
            raise self.fail(key, f"expected a unit vector, got {v.tolist()} (norm {norm:.6g})")
        return v / norm

    # -- the whole file -----------------------------------------------------------------------------

    def build(self, data: dict) -> Machine:
        self.unknown(data, "", set(_SCHEMA))
        head = self.table(data, "machine")
        self.unknown(head, "machine", _SCHEMA["machine"])
        description = head.get("description", "")
        if not isinstance(description, str):
            raise self.fail("machine.description", "expected a string")
        axes = head.get("axes")
        if not isinstance(axes, list) or not all(isinstance(a, str) for a in axes) or not axes:
            raise self.fail("machine.axes", f"expected a list of axis letters, got {axes!r}")
        axes = tuple(a.upper() for a in axes)

        trans = self.table(data, "translation")
        self.unknown(trans, "translation", _SCHEMA["translation"])
        t_kind = self.choice(trans, "translation.kind", tuple(TRANSLATIONS))
        if t_kind != "biglide" and "plane_z" in trans:
            raise self.fail("translation.plane_z", "only a biglide works in a plane")
        plane_z = self.number(trans, "translation.plane_z", default=0.0)

        rot = self.table(data, "rotation", required=False)
        self.unknown(rot, "rotation", _SCHEMA["rotation"])
        r_kind = self.choice(rot, "rotation.kind", tuple(ROTATION_KINDS)) if rot else ""
        lever = self.number(rot, "rotation.lever_arm", positive=True) if rot else 1.0

        tool = self.table(data, "tool")
        self.unknown(tool, "tool", _SCHEMA["tool"])
        tool_length = self.number(tool, "tool.length", nonnegative=True)

        acts = self.table(data, "actuators")
        if not acts:
            raise self.fail("actuators", "expected at least one actuator table")
        names = tuple(acts)
        legs: list[dict] = []
        serial: tuple[int, np.ndarray] | None = None
        stroke, vmax, amax = [], [], []
        for j, jname in enumerate(names):
            key = f"actuators.{jname}"
            act = self.table(acts, key)
            kind = self.choice(act, f"{key}.kind", tuple(_ACTUATOR_KEYS))
            self.unknown(act, key, _ACTUATOR_KEYS[kind])
            stroke.append(self.range_(act, f"{key}.stroke"))
            vmax.append(self.number(act, f"{key}.vmax", positive=True))
            amax.append(self.number(act, f"{key}.amax", positive=True))
            direction = self.unit(act, f"{key}.direction")
            if kind == "serial":
                if serial is not None:
                    raise self.fail(key, "only one serial axis is supported")
                if t_kind != "biglide":
                    raise self.fail(key, "a serial axis completes a biglide only (the Orthoglide is 3-D)")
                if abs(direction[2]) < 0.1:
                    raise self.fail(f"{key}.direction", "expected a direction out of the biglide plane "
                                    f"(|z| >= 0.1), got {direction.tolist()}")
                serial = (j, direction)
                continue
            mode = self.number(act, f"{key}.mode")
            if mode not in (1.0, -1.0):
                raise self.fail(f"{key}.mode", f"expected +1 or -1 (working mode sigma), got {mode:g}")
            origin = self.vector(act, f"{key}.origin", 3)
            if kind == "ppa" and t_kind == "biglide" and abs(direction[2]) > 1e-9:
                raise self.fail(f"{key}.direction", "biglide rails must lie in the XY plane (z = 0), got "
                                f"{direction.tolist()}")
            legs.append(dict(joint=j, puu=kind == "puu", origin=origin, direction=direction,
                             length=self.number(act, f"{key}.link_length", positive=True),
                             attachment=self.vector(act, f"{key}.attachment", 3), sigma=mode, key=key))

        n_ppa = sum(not leg["puu"] for leg in legs)
        n_puu = sum(leg["puu"] for leg in legs)
        module = TRANSLATIONS[t_kind]
        if n_ppa != module.LEGS:
            raise self.fail("actuators", f"a {t_kind} needs {module.LEGS} ppa actuators, found {n_ppa}")
        want_puu = ROTATION_KINDS[r_kind][1] if r_kind else 0
        if n_puu != want_puu:
            what = f"a {r_kind} rotation module" if r_kind else "no rotation module"
            raise self.fail("actuators", f"{what} needs {want_puu} puu actuators, found {n_puu}")
        provided = [*module.AXES, *(["Z"] if serial else []), *(ROTATION_KINDS[r_kind][0] if r_kind else [])]
        expected = tuple(a for a in AXIS_ORDER if a in provided)
        if axes != expected:
            parts = [t_kind, *(["serial axis"] if serial else []),
                     *([f"{r_kind} rotation"] if r_kind else [])]
            raise self.fail("machine.axes", f"expected {list(expected)} for {' + '.join(parts)}, "
                            f"got {list(axes)}")
        if t_kind == "biglide":
            heights = {round(float(leg["origin"][2] - leg["attachment"][2]), 9)
                       for leg in legs if not leg["puu"]}
            if len(heights) != 1 or abs(heights.pop() - plane_z) > 1e-9:
                raise self.fail("translation.plane_z", "expected the ppa rails to sit in the plane of P "
                                "(origin.z - attachment.z = plane_z for every ppa leg)")

        geom = model.Geometry(
            axes=axes, joint_names=names, translation=t_kind, rotation=r_kind, plane_z=plane_z,
            lever_arm=lever, tool_length=tool_length, home=np.zeros(len(axes)),
            leg_joint=np.array([leg["joint"] for leg in legs]),
            leg_puu=np.array([leg["puu"] for leg in legs]),
            origin=np.array([leg["origin"] for leg in legs]),
            direction=np.array([leg["direction"] for leg in legs]),
            attachment=np.array([leg["attachment"] for leg in legs]),
            length=np.array([leg["length"] for leg in legs]), sigma=np.array([leg["sigma"] for leg in legs]),
            serial_joint=serial[0] if serial else -1,
            serial_direction=serial[1] if serial else np.zeros(3))

        ws = self.table(data, "workspace")
        self.unknown(ws, "workspace", {"home", *axes})
        lo, hi = np.array([self.range_(ws, f"workspace.{a}") for a in axes]).T
        home = self.vector(ws, "workspace.home", len(axes))
        outside = (home < lo) | (home > hi)
        if outside.any():
            i = int(np.argmax(outside))
            raise self.fail("workspace.home", f"expected a pose inside the workspace box; {axes[i]} = "
                            f"{home[i]:g} is outside [{lo[i]:g}, {hi[i]:g}]")
        if r_kind and ((np.abs(lo[geom.rotation_axes]) > 90) | (np.abs(hi[geom.rotation_axes]) > 90)).any():
            raise self.fail("workspace", "angle ranges must stay within [-90, 90] deg")
        geom = dataclasses.replace(geom, home=home)

        cond = self.table(data, "conditioning", required=False)
        self.unknown(cond, "conditioning", _SCHEMA["conditioning"])
        psi = self.range_(cond, "conditioning.psi", [0.5, 2.0])
        if psi[0] <= 0:
            raise self.fail("conditioning.psi", f"expected 0 < min < max, got {psi.tolist()}")
        kappa_max = self.number(cond, "conditioning.kappa_max", default=float(psi[1] / psi[0]), positive=True)
        serial_min = self.number(cond, "conditioning.serial_margin_min", default=0.1, nonnegative=True)
        parallel_min = self.number(cond, "conditioning.parallel_margin_min", default=0.1, nonnegative=True)

        path = self.table(data, "path")
        self.unknown(path, "path", _SCHEMA["path"])
        path_tol = self.number(path, "path.path_tolerance", positive=True)
        orient_tol = self.number(path, "path.orientation_tolerance", positive=True)
        # As the service bounds the options: a blend wider than that is no tolerance, and verify weighs
        # a degree as path_tolerance / orientation_tolerance mm.
        if path_tol > 100:
            raise self.fail("path.path_tolerance", f"expected at most 100 mm, got {path_tol:g}")
        if orient_tol > 90:
            raise self.fail("path.orientation_tolerance", f"expected at most 90 deg, got {orient_tol:g}")

        stroke_arr = np.array(stroke)
        machine = Machine(
            name=self.name, source=self.source, text=self.text, description=description, axes=axes,
            joint_names=names, stroke=stroke_arr, vmax=np.array(vmax), amax=np.array(amax),
            workspace_lo=lo, workspace_hi=hi, home=home, home_joints=np.zeros(len(names)),
            psi_bounds=(float(psi[0]), float(psi[1])), kappa_max=kappa_max, serial_margin_min=serial_min,
            parallel_margin_min=parallel_min, path_tolerance=path_tol, orientation_tolerance=orient_tol,
            tool_length=tool_length, lever_arm=lever, geometry=geom)
        try:
            home_q = machine.inverse(home, check=False)[0]
        except KinematicsError as exc:
            raise self.fail("workspace.home", f"the home pose is not reachable: {exc}") from None
        for j, jname in enumerate(names):
            if not stroke_arr[j, 0] <= home_q[j] <= stroke_arr[j, 1]:
                raise self.fail(f"actuators.{jname}.stroke", f"expected a stroke containing the home value "
                                f"{home_q[j]:.3f} mm, got {stroke_arr[j].tolist()}")
        machine = dataclasses.replace(machine, home_joints=home_q)
        self.check_workspace(machine)
        g = machine.geometry
        for value in (machine.stroke, machine.vmax, machine.amax, machine.workspace_lo, machine.workspace_hi,
                      machine.home, machine.home_joints, g.home, g.leg_joint, g.leg_puu, g.origin,
                      g.direction, g.attachment, g.length, g.sigma, g.serial_direction):
            value.setflags(write=False)
        return machine

    def check_workspace(self, machine: Machine) -> None:
        """Reach, stroke and conditioning over a grid of the declared box (corners included)."""
        poses = analysis.grid(machine.workspace_lo, machine.workspace_hi, GRID_POINTS)
        try:
            # by LAPACK: loading a machine (also in the service's web process) needs no compiler
            machine._check(poses, analysis.conditioning)
        except KinematicsError as exc:
            pose = ", ".join(f"{a}={v:g}" for a, v in zip(machine.axes, poses[exc.index], strict=True))
            detail = str(exc).split(": ", 1)[-1]
            raise self.fail("workspace", f"expected every pose of the declared box to be usable; at "
                            f"({pose}): {detail}") from None
