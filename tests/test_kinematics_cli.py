"""CLI of the kinematics stage: machines, ik, fk, analyze; wrong usage gives a message, not a traceback."""

from __future__ import annotations

import json

import numpy as np
import pytest

from modpkm_cnc.cli import main
from modpkm_cnc.kinematics import load_machine


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_machines_json(capsys):
    code, out, _ = run(capsys, "machines", "--json")
    data = {m["name"]: m for m in json.loads(out)}
    assert code == 0 and set(data) == {"biglide2", "biglide3", "biglide4", "biglide5", "orthoglide"}
    assert data["biglide5"]["axes"] == ["X", "Y", "Z", "A", "B"]
    assert data["orthoglide"]["workspace"]["X"] == [-126.5, 73.0]


def test_ik_then_fk_round_trip(capsys):
    code, out, _ = run(capsys, "ik", "biglide4", "10", "-20", "5", "12.5", "--json")
    report = json.loads(out)
    assert code == 0 and report["status"] == "ok" and report["in_workspace"]
    q = list(report["joints"].values())
    assert np.allclose(q, load_machine("biglide4").inverse([[10, -20, 5, 12.5]])[0], atol=1e-9)
    code, out, _ = run(capsys, "fk", "biglide4", *map(repr, q), "--json")
    assert code == 0 and np.allclose(list(json.loads(out)["pose"].values()), [10, -20, 5, 12.5], atol=1e-9)


def test_ik_text_reports_psi_and_bounds(capsys):
    code, out, _ = run(capsys, "ik", "biglide2", "250", "250")
    assert code == 0 and "psi max" in out and "outside the declared workspace" in out and "kappa" in out


@pytest.mark.parametrize("argv, fragment", [
    (["ik", "biglide2", "1", "2", "3"], "expects 2 values (X Y), got 3"),
    (["ik", "biglide2", "0", "460"], "out of reach of leg q1"),
    (["fk", "biglide2", "700", "450"], "above its stroke max"),
    (["ik", "nosuch", "0", "0"], "no such machine"),
    (["ik", "biglide5", "inf", "0", "0", "0", "0"], "expects finite numbers, got X = inf"),
    (["fk", "biglide2", "nan", "400"], "expects finite numbers, got q1 = nan"),
    (["analyze", "biglide2", "-o", "map.svg"], "expected a .png"),
])
def test_wrong_usage_is_a_clear_error(capsys, argv, fragment):
    code, out, err = run(capsys, *argv)
    assert code == 2 and fragment in err and "Traceback" not in err


def test_analyze_writes_png(capsys, tmp_path):
    out_file = tmp_path / "map.png"
    code, _, _ = run(capsys, "analyze", "biglide2", "-o", str(out_file))
    assert code == 0 and out_file.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("x", ["-1e-3", "-1E-3", "-.5e1", "-2.", "-0.001"])
def test_negative_numbers_in_any_spelling_are_numbers(capsys, x):
    """argparse took "-1e-3" for an option ("unrecognized arguments")."""
    assert main(["ik", "biglide3", x, "0", "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pose"]["X"] == pytest.approx(float(x))
