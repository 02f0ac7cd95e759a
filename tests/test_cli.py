import json

import pytest

import ssconv_jax.pipelines.selftest as selftest
from ssconv_jax.cli import build_parser, main


def test_cli_lists_subcommands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "selftest" in out
    args = build_parser().parse_args(["selftest", "--grid", "16"])
    assert args.grid == 16


def test_selftest_command_reports_a_failed_check(monkeypatch, capsys, tmp_path):
    def failing(*args):
        raise AssertionError("steerable basis is not equivariant")

    monkeypatch.setattr(selftest, "run_selftest", failing)
    assert main(["selftest", "--json", str(tmp_path / "s.json")]) == 1
    assert "selftest FAILED: steerable basis is not equivariant" in capsys.readouterr().out
    assert not (tmp_path / "s.json").exists()

    seen = []
    monkeypatch.setattr(selftest, "run_selftest", lambda *a: seen.append(a) or {"err": float("nan")})
    assert main(["selftest", "--grid", "8", "--mul", "2", "--repeats", "1", "--seed", "4",
                 "--json", str(tmp_path / "s.json")]) == 0
    assert seen == [(8, 2, 1, 4)]
    assert json.loads((tmp_path / "s.json").read_text()) == {"err": None}  # strict JSON


@pytest.mark.slow
def test_selftest_runs_and_passes(tmp_path):
    path = tmp_path / "self.json"
    assert main(["selftest", "--grid", "16", "--mul", "1", "--repeats", "1", "--json", str(path)]) == 0
    res = json.loads(path.read_text())
    assert res["basis_equivariance_error"] < 1e-5
    assert res["network_equivariance_eval"]["max_rel"] < 1e-4
    assert res["layer"]["relative_error_vs_dense"] < 1e-4
