"""``ssconv-jax config``: print a task's full run config as YAML (a starting point for
``ssconv-jax train --config``)."""

from __future__ import annotations

import argparse

from ssconv_jax.cli.args import add_command, add_set, add_task

__all__ = ["add_config_parser", "config_yaml", "run_config_cmd"]


def config_yaml(config) -> str:
    """``config.to_dict()`` as YAML (keys in field order; ``RunConfig.load`` reads it back)."""
    import yaml

    from ssconv_jax.common.jsonio import jsonable

    # jsonable: tuples -> lists, numpy scalars -> numbers (yaml.safe_dump takes plain types only)
    return yaml.safe_dump(jsonable(config.to_dict()), sort_keys=False)


def run_config_cmd(args: argparse.Namespace) -> int:
    from ssconv_jax.cli.tasks import apply_overrides, check_preset, task_spec

    spec = task_spec(args.task)
    if args.preset is None:
        cfg = spec.run_config()
    else:
        cfg = spec.presets[check_preset(spec, args.preset)]().run
    print(config_yaml(apply_overrides(cfg, args.set)), end="")
    return 0


def add_config_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``config`` on an argparse subparsers object."""
    p = add_command(
        subparsers, "config", func=run_config_cmd,
        help="print a task's full run config (defaults or a preset) as YAML",
        description="Print every key of the run config of a task as YAML: the defaults, or the\n"
                    "run config of a demo preset, with --set overrides applied. The output is\n"
                    "a valid --config file for `ssconv-jax train`.",
        examples="  ssconv-jax config --task category > cat.yaml\n"
                 "  ssconv-jax config --preset cpu --set train.steps=200 > run.yaml\n"
                 "  ssconv-jax train --config run.yaml --dataset data/lm --out runs/lm\n")
    add_task(p)
    p.add_argument("--preset", default=None,
                   help="print this demo preset's run config instead of the defaults (e.g. cpu)")
    add_set(p)
    return p
