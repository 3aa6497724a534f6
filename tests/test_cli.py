"""The command line: `jaxcal demo` runs, prints the comparison, and fails clearly."""

import pytest

from jaxcal.cli import main


def test_demo_prints_the_calibration_against_the_truth(capsys):
    assert main(["demo", "--views", "1", "--noise", "0"]) == 0
    out = capsys.readouterr().out
    for name in ("fx", "fy", "skew", "u0", "v0"):
        assert name in out
    # noise-free: every printed error is zero to the printed precision
    errors = [
        float(line.split()[3])
        for line in out.splitlines()
        if line.split()[:1] in (["fx"], ["fy"], ["skew"], ["u0"], ["v0"])
    ]
    assert errors and max(abs(e) for e in errors) < 1e-3
    assert "status OK" in out


def test_demo_refine_prints_standard_deviations(capsys):
    assert main(["demo", "--refine"]) == 0
    out = capsys.readouterr().out
    assert "1-sigma" in out


def test_demo_with_too_few_spheres_fails_with_the_reason(capsys):
    assert main(["demo", "--views", "1", "--spheres", "2"]) == 2
    err = capsys.readouterr().err
    assert "TOO_FEW_SPHERES" in err and "needs" in err


def test_help_exits_cleanly():
    with pytest.raises(SystemExit) as info:
        main(["demo", "--help"])
    assert info.value.code == 0
