"""Machine files: the shipped catalog loads, and every kind of bad file is rejected with file, key and
what was expected."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from modpkm_cnc.errors import MachineFileError
from modpkm_cnc.kinematics import list_machines, load_machine, machines_dir

CATALOG = Path(__file__).resolve().parents[1] / "machines"
BASE = (CATALOG / "biglide4.toml").read_text(encoding="utf-8")


def test_catalog_lists_the_shipped_machines():
    assert list_machines() == ["biglide2", "biglide3", "biglide4", "biglide5", "orthoglide"]
    assert machines_dir().resolve() == CATALOG.resolve()


@pytest.mark.parametrize("name, axes, nj", [
    ("biglide2", ("X", "Y"), 2), ("biglide3", ("X", "Y", "Z"), 3), ("orthoglide", ("X", "Y", "Z"), 3),
    ("biglide4", ("X", "Y", "Z", "B"), 4), ("biglide5", ("X", "Y", "Z", "A", "B"), 5)])
def test_catalog_machine_fields(name, axes, nj):
    m = load_machine(name)
    assert m.name == name and m.axes == axes and len(m.joint_names) == nj
    assert m.text == (CATALOG / f"{name}.toml").read_text(encoding="utf-8")
    assert Path(m.source).resolve() == (CATALOG / f"{name}.toml").resolve()
    assert m.stroke.shape == (nj, 2) and m.vmax.shape == (nj,) and m.amax.shape == (nj,)
    assert m.workspace_lo.shape == m.workspace_hi.shape == m.home.shape == (len(axes),)
    assert (m.stroke[:, 0] <= m.home_joints).all() and (m.home_joints <= m.stroke[:, 1]).all()
    assert m.psi_bounds == (0.5, 2.0) and m.kappa_max == 4.0
    assert m.path_tolerance > 0 and m.orientation_tolerance > 0 and m.tool_length == 150.0
    # plausible linear-motor machine-tool limits (mm/s, mm/s²)
    assert ((m.vmax >= 300) & (m.vmax <= 3000)).all() and ((m.amax >= 3000) & (m.amax <= 30000)).all()
    with pytest.raises(ValueError):
        m.stroke[0, 0] = 1.0  # read-only


def test_load_by_path_and_env_override(tmp_path, monkeypatch):
    path = tmp_path / "mybig.toml"
    path.write_text(BASE, encoding="utf-8")
    assert load_machine(path).name == "mybig"
    assert load_machine(str(path)).axes == ("X", "Y", "Z", "B")
    monkeypatch.setenv("MODPKM_MACHINES", str(tmp_path))
    assert list_machines() == ["mybig"]
    assert load_machine("mybig").source == str(path)


def test_unknown_catalog_name():
    with pytest.raises(MachineFileError, match="no such machine in the catalog.*biglide2"):
        load_machine("nosuch")


def _load(tmp_path: Path, text: str):
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    return load_machine(path)


def mutate(old: str, new: str) -> str:
    assert BASE.count(old) == 1, old
    return BASE.replace(old, new)


BAD = [
    # (replace, by, key, message fragment)
    ("[tool]\n", "[tool]\ncolour = \"red\"\n", "tool.colour", "unknown key"),
    ("[machine]\n", "[machin]\n", "machin", "unknown key"),
    ("link_length = 900.0", "link_length = \"900\"", "actuators.q4.link_length", "expected a number"),
    ("link_length = 900.0", "link_length = true", "actuators.q4.link_length", "expected a number"),
    ("direction = [1.0, 0.0, 0.0]", "direction = [1.0, 0.1, 0.0]", "actuators.q1.direction",
     "expected a unit vector"),
    ("direction = [1.0, 0.0, 0.0]", "direction = [1.0, 0.0]", "actuators.q1.direction", "list of 3 numbers"),
    ("direction = [1.0, 0.0, 0.0]", "direction = [0.6, 0.0, 0.8]", "actuators.q1.direction",
     "XY plane"),
    ("vmax = 500.0\n", "", "actuators.q3.vmax", "missing"),
    ("amax = 5000.0", "amax = 0.0", "actuators.q3.amax", "positive"),
    ("vmax = 500.0", "vmax = -5.0", "actuators.q3.vmax", "positive"),
    ("stroke = [820.0, 960.0]", "stroke = [910.0, 960.0]", "actuators.q4.stroke", "home value 900.000"),
    ("stroke = [820.0, 960.0]", "stroke = [960.0, 820.0]", "actuators.q4.stroke", "min < max"),
    ("mode = 1                          #", "mode = 2 #", "actuators.q4.mode", "+1 or -1"),
    ("kind = \"puu\"", "kind = \"ppu\"", "actuators.q4.kind", "expected one of"),
    ("axes = [\"X\", \"Y\", \"Z\", \"B\"]", "axes = [\"X\", \"Y\", \"Z\", \"A\"]", "machine.axes",
     "expected ['X', 'Y', 'Z', 'B']"),
    ("kind = \"revolute\"", "kind = \"universal\"", "actuators", "universal rotation module needs 2 puu"),
    ("kind = \"biglide\"", "kind = \"orthoglide\"", "translation.plane_z", "only a biglide"),
    ("lever_arm = 100.0", "lever_arm = 0", "rotation.lever_arm", "positive"),
    ("B = [-30.0, 30.0]\n", "", "workspace.B", "missing"),
    ("B = [-30.0, 30.0]", "B = [-30.0, 30.0]\nC = [0.0, 1.0]", "workspace.C", "unknown key"),
    ("home = [0.0, 0.0, 0.0, 0.0]", "home = [0.0, 0.0, 0.0]", "workspace.home", "list of 4 numbers"),
    ("home = [0.0, 0.0, 0.0, 0.0]", "home = [0.0, 0.0, 0.0, 45.0]", "workspace.home", "outside"),
    # workspace checks on the grid: conditioning, stroke, reach
    ("X = [-100.0, 100.0]", "X = [-100.0, 180.0]", "workspace", "joint q1 = 670.0512 mm is above its stroke"),
    ("kappa_max = 4.0", "kappa_max = 2.0", "workspace", "kappa = "),
    ("Z = [-150.0, 150.0]", "Z = [-150.0, 170.0]", "workspace", "joint q3"),
    ("Y = [-100.0, 100.0]", "Y = [-100.0, 460.0]", "workspace", "out of reach of leg q1"),
    ("psi = [0.5, 2.0]", "psi = [0.5, 1.5]", "workspace", "psi max"),
    ("serial_margin_min = 0.5", "serial_margin_min = 0.95", "workspace", "serial margin of leg"),
    ("path_tolerance = 0.01", "path_tolerance = 0", "path.path_tolerance", "positive"),
    ("path_tolerance = 0.01", "path_tolerance = 1e300", "path.path_tolerance", "at most 100 mm"),
    ("orientation_tolerance = 0.05", "orientation_tolerance = 1e6", "path.orientation_tolerance",
     "at most 90"),
    ("vmax = 500.0", "vmax = 1" + "0" * 400, "actuators.q3.vmax", "finite number"),  # a TOML integer
    ("[path]\npath_tolerance = 0.01\norientation_tolerance = 0.05\n", "", "path", "missing table"),
    ("length = 150.0", "length = -1.0", "tool.length", "non-negative"),
]


@pytest.mark.parametrize("old, new, key, fragment", BAD, ids=[b[2] + ":" + b[3][:20] for b in BAD])
def test_bad_file_is_rejected(tmp_path, old, new, key, fragment):
    with pytest.raises(MachineFileError) as info:
        _load(tmp_path, mutate(old, new))
    err = info.value
    assert err.file == str(tmp_path / "bad.toml")
    assert err.key == key
    assert fragment in err.message
    assert str(err).startswith(f"{tmp_path / 'bad.toml'}: {key}: ")


def test_bad_toml_syntax(tmp_path):
    with pytest.raises(MachineFileError, match="not valid TOML.*line"):
        _load(tmp_path, BASE + "\n[oops\n")


def test_unreadable_file(tmp_path):
    with pytest.raises(MachineFileError, match="cannot read"):
        load_machine(tmp_path / "absent.toml")


def test_direction_within_tolerance_is_normalised(tmp_path):
    m = _load(tmp_path, mutate("direction = [1.0, 0.0, 0.0]", "direction = [1.0000004, 0.0, 0.0]"))
    assert np.isclose(np.linalg.norm(m.geometry.direction[0]), 1.0, atol=1e-15)


def test_plane_must_match_rails(tmp_path):
    with pytest.raises(MachineFileError) as info:
        _load(tmp_path, mutate("plane_z = 150.0", "plane_z = 100.0"))
    assert info.value.key == "translation.plane_z"


def test_serial_axis_on_orthoglide_rejected(tmp_path):
    text = (CATALOG / "orthoglide.toml").read_text(encoding="utf-8") + (
        "\n[actuators.q4]\nkind = \"serial\"\ndirection = [0.0, 0.0, 1.0]\nstroke = [-1.0, 1.0]\n"
        "vmax = 500.0\namax = 5000.0\n")
    # the TOML appends the actuator after [conditioning]/[path]: it must still be an actuators table
    with pytest.raises(MachineFileError) as info:
        _load(tmp_path, text)
    assert info.value.key == "actuators.q4" and "biglide only" in info.value.message


def test_error_names_the_line(tmp_path):
    text = mutate("direction = [1.0, 0.0, 0.0]", "direction = [1.0, 0.1, 0.0]")
    line = text.splitlines().index("direction = [1.0, 0.1, 0.0]") + 1
    with pytest.raises(MachineFileError) as info:
        _load(tmp_path, text)
    assert info.value.message.endswith(f"(line {line})")


def test_an_integer_wider_than_64_bits_is_a_number(tmp_path):
    # TOML integers are unbounded; 10**20 mm/s is a (silly but) finite limit, not a traceback.
    machine = _load(tmp_path, mutate("vmax = 500.0", "vmax = 100000000000000000000"))
    assert machine.vmax[2] == 1e20
