import pytest

from ssconv_jax.cli import build_parser, main


def test_cli_lists_subcommands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "selftest" in out
    args = build_parser().parse_args(["selftest", "--grid", "16"])
    assert args.grid == 16


@pytest.mark.slow
def test_selftest_runs_and_passes(tmp_path):
    import json

    path = tmp_path / "self.json"
    assert main(["selftest", "--grid", "16", "--mul", "1", "--repeats", "1", "--json", str(path)]) == 0
    res = json.loads(path.read_text())
    assert res["basis_equivariance_error"] < 1e-5
    assert res["network_equivariance_eval"]["max_rel"] < 1e-4
    assert res["layer"]["relative_error_vs_dense"] < 1e-4
