"""The ``ssconv-jax`` parser: help on every flag, an example per subcommand, ``--version``, and
``--help`` without importing jax."""

import argparse
import subprocess
import sys

import pytest

import ssconv_jax
from ssconv_jax.cli import build_parser, main, version_text

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("cli_runs")

COMMANDS = {"selftest", "synth", "demo", "train", "evaluate", "predict", "export", "config",
            "convert-nocs", "score"}


def _subparsers(parser):
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return action.choices


def test_every_command_is_registered():
    assert set(_subparsers(build_parser())) == COMMANDS


def test_every_flag_has_help_and_every_command_an_example():
    parser = build_parser()
    parsers = {"ssconv-jax": parser} | {f"ssconv-jax {k}": p for k, p in _subparsers(parser).items()}
    for name, p in parsers.items():
        assert p.epilog and "ssconv-jax" in p.epilog, f"{name}: no example in the epilog"
        assert p.formatter_class is argparse.RawDescriptionHelpFormatter, name
        for action in p._actions:
            what = f"{name} {'/'.join(action.option_strings) or action.dest}"
            assert action.help and action.help.strip(), f"{what}: no help text"
        p.format_help()  # every %(default)s / %(choices)s expands


def test_each_command_help_shows_its_example(capsys):
    for command in COMMANDS:
        with pytest.raises(SystemExit) as exc:
            main([command, "--help"])
        assert exc.value.code == 0
        out = capsys.readouterr().out
        assert "examples:" in out and f"ssconv-jax {command}" in out, command


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out == version_text()
    assert out.startswith(f"ssconv-jax {ssconv_jax.__version__} (jax ")
    assert "flax " in out


def test_parse_errors_are_one_line_and_exit_2(capsys):
    cases = {
        ("train",): ("ssconv-jax train: error:", "--out"),
        ("synth", "x", "--n-train", "abc"): ("ssconv-jax synth: error:", "--n-train"),
        ("synth", "x", "--objects", "1,a"): ("ssconv-jax synth: error:", "--objects"),
        ("train", "--out", "x", "--bogus"): ("ssconv-jax train: error:", "--bogus"),
        ("nosuchcommand",): ("ssconv-jax: error:", "nosuchcommand"),
        ("synth", "x", "--layout", "nocs", "--n-train", "3"): ("ssconv-jax synth: error:", "--n-train"),
    }
    for argv, (prefix, culprit) in cases.items():
        assert main(list(argv)) == 2, argv
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and err.startswith(prefix) and culprit in err, (argv, err)


def test_debug_shows_the_traceback(capsys):
    assert main(["--debug", "train"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "--out" in err
    assert main(["synth", "x", "--layout", "nocs", "--frames", "2", "--n-train", "3", "--debug"]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_help_does_not_import_jax():
    code = ("import sys, contextlib, io, ssconv_jax.cli as c\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "    c.main(['--help'])\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "    c.main(['--version'])\n"
            "assert 'jax' not in sys.modules, 'jax imported'\n"
            "assert not [m for m in sys.modules if m.startswith('ssconv_jax.pipelines')]\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
