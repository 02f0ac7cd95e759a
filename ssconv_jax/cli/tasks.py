"""``ssconv-jax demo | train | evaluate`` for every task of
:mod:`ssconv_jax.pipelines.registry` (instance, category, tracking); ``predict`` is
:mod:`ssconv_jax.cli.predict`.

The commands know no task: ``--task`` names a registry entry (``evaluate`` and ``predict`` read
the task from the run folder) and every task-specific piece (run-config class, presets, the
train / evaluate / demo / predict functions, the printed report) comes from that entry. Heavy
imports happen inside the command functions so that ``ssconv-jax --help`` stays fast.
"""

from __future__ import annotations

import argparse
import inspect

from ssconv_jax.cli.args import add_command, add_quiet, add_set, add_task, object_ids, positive_int
from ssconv_jax.cli.errors import UsageError

__all__ = ["EVALUATE_OPTIONS", "add_task_parsers", "apply_overrides", "check_preset", "run_demo_cmd",
           "accepts", "names_table", "run_evaluate_cmd", "run_spec", "run_train_cmd",
           "task_spec"]

#: evaluate flags that only some tasks take: flag -> keyword of the task's ``evaluate``.
EVALUATE_OPTIONS = {"--n-iter": "n_iter", "--iou": "iou_method", "--names": "names", "--which": "which",
                    "--lost": "lost", "--protocol": "protocol", "--layout": "layout",
                    "--mask": "test_mask", "--detections": "detections",
                    "--allow-pickle": "allow_pickle", "--refine": "refine", "--views": "views",
                    "--in-flight": "in_flight"}
#: train flags of the instance task's dataset: flag -> run-config field
TRAIN_DATASET_OPTIONS = {"--layout": "layout", "--mask": "test_mask"}


def task_spec(name: str):
    """The registry entry of task ``name`` (ValueError naming the known tasks)."""
    from ssconv_jax.pipelines.registry import get_task

    return get_task(name)


def run_spec(run_dir):
    """The registry entry of the task that trained ``run_dir`` (FileNotFoundError naming the
    folder when it holds no run)."""
    from ssconv_jax.pipelines.registry import task_of_run

    return task_spec(task_of_run(run_dir))


def check_preset(spec, preset: str) -> str:
    """``preset`` if the task ``spec`` has it, else a UsageError listing the task's presets."""
    if preset not in spec.presets:
        raise UsageError(f"--preset {preset!r}: task {spec.name!r} has the presets "
                         f"{', '.join(map(repr, spec.presets))}")
    return preset


def apply_overrides(config, overrides):
    """``--set KEY=VALUE`` entries applied to a run config (errors name the key)."""
    from ssconv_jax.pipelines.run_config import apply_overrides as apply

    return apply(config, overrides)


def _with_fields(config, **values):
    """``config`` with some top-level fields replaced, checked by the run config's own
    ``from_dict`` (a bad value is a ConfigError naming the field)."""
    return type(config).from_dict({**config.to_dict(), **values})


def accepts(fn, name: str) -> bool:
    """Whether ``fn`` takes the keyword ``name`` (or any keyword)."""
    params = inspect.signature(fn).parameters.values()
    return any(p.name == name or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


# ----------------------------------------------------------------------------- commands
def run_demo_cmd(args: argparse.Namespace) -> int:
    spec = task_spec(args.task)
    out = args.out or f"ssconv_demo_{spec.name}"
    report = spec.demo(out, check_preset(spec, args.preset), progress=not args.quiet,
                       overrides=args.set)
    print(report.text)
    return 0


def config_arg(spec, path):
    """The run config of ``--config PATH``: a run config file (``ssconv-jax config`` prints
    one), or a run folder's ``config.json``, read as the run config that run was given
    (``meta.run``; the task must be ``spec``'s)."""
    from ssconv_jax.common.config import ConfigError, load_mapping
    from ssconv_jax.training.run_files import parse_run_config

    data = load_mapping(path)
    if not {"meta", "versions"} <= data.keys():
        return spec.run_config.from_dict(data)
    _, meta = parse_run_config(data, path)  # a run folder's config.json
    if meta.get("task") != spec.name:
        raise UsageError(f"--config {path}: the config.json of a run of task "
                         f"{meta.get('task')!r}, not of --task {spec.name}")
    if not isinstance(meta.get("run"), dict):
        raise ConfigError(f"{path}: a run folder's config.json without its run config (meta.run)")
    return spec.run_config.from_dict(meta["run"])


def run_train_cmd(args: argparse.Namespace) -> int:
    spec = task_spec(args.task)
    cfg = config_arg(spec, args.config) if args.config else spec.run_config()
    given = {}
    if args.dataset:
        given["dataset"] = args.dataset
    if args.objects:
        given["objects"] = list(args.objects)
    for flag, key in TRAIN_DATASET_OPTIONS.items():
        value = getattr(args, flag[2:])
        if value is None:
            continue
        if key not in cfg.to_dict():
            raise UsageError(f"{flag} does not apply to --task {spec.name} (instance level only)")
        given[key] = value
    if given:
        cfg = _with_fields(cfg, **given)
    cfg = apply_overrides(cfg, args.set)
    out = spec.train(cfg, args.out, resume=not args.no_resume, progress=not args.quiet)
    s = out["summary"]
    print(f"trained {s['steps']} steps in {s['train_seconds']:.0f} s; best {s.get('best_metric')} = "
          f"{s.get('best_value')} (step {s.get('best_step')})")
    print(f"run folder: {args.out}")
    return 0


def names_table(kind: str) -> dict[int, str]:
    """Object names of ``--names``: "linemod" (the LineMOD objects), "synthetic" (the objects of
    ``ssconv-jax synth``), "ids" (none: the table shows ids)."""
    if kind == "linemod":
        from ssconv_jax.data.readers.linemod_meta import LINEMOD_NAMES

        return dict(LINEMOD_NAMES)
    if kind == "synthetic":
        from ssconv_jax.data.synth.meshes import object_library

        return {k: v.name for k, v in object_library().items()}
    return {}


def run_evaluate_cmd(args: argparse.Namespace) -> int:
    spec = run_spec(args.checkpoint)
    options = {}
    for flag, key in EVALUATE_OPTIONS.items():
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is None:  # not given: the task's default
            continue
        if not accepts(spec.evaluate, key):
            raise UsageError(f"{flag} does not apply to {spec.name} runs ({args.checkpoint})")
        if key == "names":
            value = names_table(value)
        elif key == "refine":
            value = value == "icp"
        elif key == "views":
            value = value == "consensus"
        options[key] = value
    if args.overwrite:
        if not accepts(spec.evaluate, "overwrite"):
            raise UsageError(f"--overwrite does not apply to {spec.name} runs ({args.checkpoint})")
        options["overwrite"] = True
    report = spec.evaluate(args.checkpoint, dataset=args.dataset, split=args.split,
                           objects=args.objects, out_dir=args.out, progress=not args.quiet,
                           **options)
    print(report.text)
    return 0


# ----------------------------------------------------------------------------- parsers
def add_task_parsers(sub) -> None:
    """Register demo, train and evaluate on an argparse subparsers object."""
    p = add_command(
        sub, "demo", func=run_demo_cmd,
        help="synthetic data -> train -> evaluate, for any task",
        description="Generate a synthetic dataset if absent, train, evaluate on held-out data and\n"
                    "print the tables. --task instance: LineMOD-style objects, ADD(-S) per object\n"
                    "(presets cpu <= 15 min on 2 cores, gpu); --task category: NOCS-style scenes,\n"
                    "mAP at IoU25/50/75 and n deg m cm; --task tracking: NOCS-style videos, 6-PACK\n"
                    "tracking metrics and FPS. Rerunning resumes the training in the same folder.",
        examples="  ssconv-jax demo\n"
                 "  ssconv-jax demo --preset gpu --out demo_gpu\n"
                 "  ssconv-jax demo --task category --set train.steps=300\n")
    add_task(p)
    p.add_argument("--out", default=None, help="output folder (default ssconv_demo_<task>)")
    p.add_argument("--preset", default="cpu",
                   help="named preset of the task (default cpu; instance also has gpu; "
                        "`ssconv-jax config --task T --preset P` prints it)")
    add_set(p)
    add_quiet(p)

    p = add_command(
        sub, "train", func=run_train_cmd,
        help="train a pose network (BOP dataset; NOCS for category / tracking)",
        description="Train the task's network from its run config (defaults, or --config, then\n"
                    "--dataset / --objects, then each --set). A folder that already holds a run\n"
                    "is resumed from its latest checkpoint; Ctrl-C saves a checkpoint first.",
        examples="  ssconv-jax train --dataset path/to/lm --objects 1,5,9 --out runs/lm "
                 "--set train.steps=20000\n"
                 "  ssconv-jax train --dataset Linemod_preprocessed --mask segnet --out runs/df\n"
                 "  ssconv-jax config --task category > cat.yaml   # edit, then:\n"
                 "  ssconv-jax train --task category --config cat.yaml --dataset data/nocs "
                 "--out runs/cat\n")
    add_task(p)
    p.add_argument("--config", help="YAML/JSON run config of the task (`ssconv-jax config` "
                                    "prints the defaults), or a run folder's config.json (the "
                                    "config that run was given)")
    p.add_argument("--dataset", help="BOP / NOCS dataset root, or DenseFusion's "
                                     "Linemod_preprocessed (overrides the config)")
    p.add_argument("--objects", type=object_ids, metavar="IDS",
                   help="comma-separated object ids (category, tracking: NOCS class ids)")
    p.add_argument("--layout", choices=("auto", "bop", "densefusion"), default=None,
                   help="instance: the dataset's layout (default auto: BOP when "
                        "models/models_info.json exists, DenseFusion's Linemod_preprocessed when "
                        "models/models_info.yml and data/ do)")
    p.add_argument("--mask", choices=("gt", "segnet"), default=None,
                   help="instance, DenseFusion layout: the test masks that evaluate uses by "
                        "default, gt (data/XX/mask) or segnet (segnet_results/, the paper's "
                        "protocol); training always uses the gt masks (default gt)")
    p.add_argument("--out", required=True, help="run folder (resumed if it holds a run)")
    add_set(p)
    p.add_argument("--no-resume", action="store_true",
                   help="refuse to continue a run already in --out")
    add_quiet(p)

    p = add_command(
        sub, "evaluate", func=run_evaluate_cmd,
        help="score a trained run (its task is read from the run folder)",
        description="Evaluate a run folder of `ssconv-jax train` on its test data or on another\n"
                    "dataset / split, print the task's tables and write them under the run folder\n"
                    "(or --out; earlier results are kept unless --overwrite).",
        examples="  ssconv-jax evaluate --checkpoint runs/lm --dataset path/to/lm --split test\n"
                 "  ssconv-jax evaluate --checkpoint runs/df --mask segnet   # DenseFusion LineMOD\n"
                 "  ssconv-jax evaluate --checkpoint runs/lm --lost fail   # BOP: lost = wrong\n"
                 "  ssconv-jax evaluate --checkpoint runs/lm --refine none --views none   # one pass\n"
                 "  ssconv-jax evaluate --checkpoint runs/cat --split real/test --iou legacy\n")
    p.add_argument("--checkpoint", required=True, help="run folder of `ssconv-jax train`")
    p.add_argument("--dataset", help="BOP / NOCS root or DenseFusion's Linemod_preprocessed "
                                     "(default: the run's dataset)")
    p.add_argument("--layout", choices=("auto", "bop", "densefusion"), default=None,
                   help="instance: the dataset's layout (default: the run's for its own dataset, "
                        "else auto-detected)")
    p.add_argument("--mask", choices=("gt", "segnet"), default=None,
                   help="instance, DenseFusion layout: test masks, gt or segnet (DenseFusion's "
                        "predicted masks, the paper's protocol; default: the run's --mask)")
    p.add_argument("--split", help="split folder, or NOCS subset such as real/test (default: the "
                                   "run's test split)")
    p.add_argument("--objects", type=object_ids, metavar="IDS",
                   help="comma-separated object ids to score (default: all of the run)")
    p.add_argument("--n-iter", type=int, default=None,
                   help="refinement passes (instance, category; default: the run's config)")
    p.add_argument("--refine", choices=("icp", "none"), default=None,
                   help="instance: refine the network's poses by ICP against the object model "
                        "(icp) or score them as they are (none, the paper's protocol; default: "
                        "the run's config, icp in the cpu demo preset)")
    p.add_argument("--views", choices=("consensus", "none"), default=None,
                   help="instance: the pose is the consensus of the network on turned copies of "
                        "each cloud (pipelines.pose_views), or one pass (none, the paper's "
                        "protocol; default: the run's config, consensus in the cpu demo preset)")
    p.add_argument("--in-flight", type=positive_int, default=None, metavar="K",
                   help="instance, category: batches predicted at once on threads (default 2: "
                        "on a CPU one call leaves the second core mostly idle; 1: one after the "
                        "other)")
    p.add_argument("--iou", choices=("exact", "aabb", "legacy"), default=None,
                   help="category: 3D IoU of the main table (default exact; the legacy value is "
                        "always printed too)")
    p.add_argument("--names", choices=("linemod", "synthetic", "ids"), default=None,
                   help="instance: object names of the table (default: from the dataset)")
    p.add_argument("--which", choices=("best", "latest"), default=None,
                   help="checkpoint to score: best (the best validation step; the latest where a "
                        "run has none) or latest (default: the task's)")
    p.add_argument("--lost", choices=("exclude", "fail"), default=None,
                   help="instance: samples whose mask selects no valid depth (lost detections) are "
                        "counted in the results either way; exclude leaves them out of the "
                        "accuracy (the DenseFusion / SS-Conv protocol, default), fail counts them "
                        "as wrong (BOP)")
    p.add_argument("--protocol", choices=("both", "exact", "6pack"), default=None,
                   help="tracking: metric rules, ours (exact), 6-PACK's benchmark.py (6pack) or "
                        "both side by side (default both)")
    p.add_argument("--detections", default=None, metavar="DIR",
                   help="category: folder of Mask R-CNN result pickles (results_*.pkl, e.g. "
                        "segmentation_results/REAL275): score with their masks, classes and "
                        "scores, as the published tables (needs --allow-pickle)")
    p.add_argument("--allow-pickle", action="store_true", default=None,
                   help="category: read the --detections pickles (they can run code: only "
                        "files you trust)")
    p.add_argument("--out", help="folder for the result files (default: under the run folder)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results of an earlier evaluation of the same dataset and "
                        "split (default: refuse)")
    add_quiet(p)
