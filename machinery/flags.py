"""train.py's command line, generated from RunConfig: one flag per field, its help the field's own.

`add_config_flags` adds every RunConfig field (but NOT_FLAGS) as a flag in the group of the config it
belongs to, with its help and default; `stored_defaults` reads a stored run as the flags' defaults
(`--config`); `command_configs` builds one RunConfig per (method, seed) of a command. `parse_args` is
the whole command line of train.py, checked before anything starts: what --quick (QUICK) and
--ambiguous (AMBIGUOUS) set, the workers, the folders.
"""
import argparse
import dataclasses
import json
import os
import sys
import typing
import warnings
from typing import Annotated

import toy_data
import toy_env
from runconfig import STORED_ALWAYS, MIRRORED, EvalConfig, RunConfig
from langforce import MODES
from machinery import distributed, folders

NOT_FLAGS = ("mode", "seed", "split")  # --methods and --seeds give the first two; each measure sets its split


def field_type(f: dataclasses.Field) -> type:
    """The type of a field declared `name: Annotated[type, help] = default` (or `name: type = default`)."""
    return typing.get_args(f.type)[0] if typing.get_origin(f.type) is Annotated else f.type


def field_help(cls) -> dict[str, str]:
    """{field: its help}, declared with the field as `Annotated[type, help]`, over cls and its bases; a field
    of RunConfig without one mirrors the field of its name in a method config (MIRRORED) and takes its help."""
    docs = {f.name: f.type.__metadata__[0] for f in dataclasses.fields(cls) if typing.get_origin(f.type) is Annotated}
    for owner, prefix in (MIRRORED if cls is RunConfig else ()):
        for name, text in field_help(owner).items():
            docs.setdefault(prefix + name, f"{owner.__name__}.{name}: {text}")
    return docs


def flag_group(name: str) -> str:
    """The config a RunConfig field belongs to (its group in --help)."""
    if name in {f.name for f in dataclasses.fields(toy_env.EnvConfig)} - {"action"}:
        return "the world (toy_env.EnvConfig)"
    if name in {f.name for f in dataclasses.fields(EvalConfig)}:
        return "the evaluation (runconfig.EvalConfig)"
    for owner, prefix in MIRRORED:
        if name.startswith(prefix) and name[len(prefix):] in {f.name for f in dataclasses.fields(owner)}:
            return f"{owner.__module__}.{owner.__name__}"
    return "the run"


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per RunConfig field (but NOT_FLAGS), grouped by the config it belongs to, with its help and
    its default; a bool field is a --flag / --no-flag pair."""
    groups, docs, default = {}, field_help(RunConfig), RunConfig()
    for f in dataclasses.fields(RunConfig):
        if f.name in NOT_FLAGS:
            continue
        name = flag_group(f.name)
        group = groups.get(name) or groups.setdefault(name, parser.add_argument_group(name))
        kind = dict(action=argparse.BooleanOptionalAction) if field_type(f) is bool else dict(type=field_type(f))
        group.add_argument("--" + f.name.replace("_", "-"), default=getattr(default, f.name),
                           help=docs[f.name].replace("%", "%%"), **kind)


def stored_defaults(path: str) -> dict:
    """The flags' defaults from a stored config (ValueError naming what is wrong with it)."""
    try:
        stored = json.load(open(path))
    except (OSError, ValueError) as e:
        raise ValueError(f"--config {path} cannot be read as JSON: {e}") from e
    stored = stored.get("config", stored)
    unknown = sorted(set(stored) - {f.name for f in dataclasses.fields(RunConfig)})
    if unknown:
        raise ValueError(f"--config {path} holds settings this RunConfig does not know: {', '.join(unknown)}")
    missing = sorted(STORED_ALWAYS - set(stored))
    if missing:
        warnings.warn(f"--config {path} lacks {', '.join(missing)}: those take the flags' defaults", stacklevel=2)
    out = {k: v for k, v in stored.items() if k not in NOT_FLAGS}
    return out | {k: str(stored[f]) for k, f in (("methods", "mode"), ("seeds", "seed")) if f in stored}


def command_configs(fields: dict, methods: str, seeds: str) -> tuple[RunConfig, list[RunConfig], list[int]]:
    """The base config of a command line, one config per (method, seed), and the seeds (ValueError naming
    what is wrong with them)."""
    modes = methods.split(",")
    for m in modes:
        if m not in MODES:
            raise ValueError(f"unknown method {m!r} in --methods; choose from {', '.join(MODES)}")
    try:
        seed_list = [int(s) for s in seeds.split(",")]
    except ValueError:
        raise ValueError(f"--seeds must be comma-separated integers, got {seeds!r}") from None
    for flag, text, items in (("--methods", methods, modes), ("--seeds", seeds, seed_list)):
        repeated = sorted({str(x) for x in items if items.count(x) > 1})
        if repeated:  # a repeated run is not another sample, and two processes would write one folder
            raise ValueError(f"{flag} {text} repeats {', '.join(repeated)}")
    base = RunConfig(**fields)
    return base, [dataclasses.replace(base, mode=m, seed=s) for m in modes for s in seed_list], seed_list


# -----------------------------------------------------------------------------
# train.py's command line

# What --quick sets, where a flag does not say otherwise (its wall time: README, "Tests")
# (max_steps: episodes of a policy that fails run 20 steps, not 80: most of its evaluation time)
QUICK = dict(steps=60, n_demos=40, eval_episodes=8, seeds="0", methods="baseline,langforce",
             pretrain_steps=100, max_steps=20)
# What --ambiguous sets, where a flag (or --config) does not say otherwise: post-training on one
# template, so that the evaluation can ask for the two others, which the pretraining's language
# holds (held-out phrasing)
AMBIGUOUS = dict(paraphrase=0)


def check_workers(parser: argparse.ArgumentParser, workers: int) -> None:
    """A usage error unless 1 <= workers <= the machine's cores (one-thread processes: one per
    core)."""
    cores = os.cpu_count() or 1
    if not 1 <= workers <= cores:
        parser.error(f"--workers must be between 1 and {cores} (the cores of this machine), "
                     f"got {workers}")


def build_parser(description: str = "") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train.py", description=description,
                                allow_abbrev=False,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--ambiguous", action="store_true",
                   help=f"the main job: ambiguous data (--regime ambiguous), post-trained on "
                        f"instructions in one template (--paraphrase {AMBIGUOUS['paraphrase']}, "
                        f"unless given) and evaluated on the others as well (held-out phrasing)")
    p.add_argument("--methods", default="baseline,vision_only,langforce",
                   help=f"comma-separated modes of {MODES}")
    p.add_argument("--seeds", default="0,1", help="comma-separated seeds")
    add_config_flags(p)
    g = p.add_argument_group("the command")
    g.add_argument("--config", default=None,
                   help="a stored config (a run's metrics.json, or the config alone as JSON): its "
                        "settings are the defaults; flags given still win")
    g.add_argument("--workers", type=int, default=None,
                   help="parallel one-thread processes, at most the machine's cores (default: 2 or "
                        "the cores if fewer; under torchrun 1, the only choice: the ranks share "
                        "each run)")
    g.add_argument("--out", default=None, help="output directory (default runs/<name>)")
    g.add_argument("--video", type=int, default=0, metavar="N",
                   help="write GIFs of the first N closed-loop episodes of each split, for the "
                        "first seed of each method (out/videos), and the filmstrip's episode side "
                        "by side")
    g.add_argument("--data-dir", default=None,
                   help="the caches of expert datasets and pretrained backbones "
                        f"(default ${toy_data.DATA_DIR}, else data/ here)")
    g.add_argument("--resume", action="store_true",
                   help="continue interrupted runs from their checkpoints, and reuse finished "
                        "ones; refused if a stored run was made with other settings")
    g.add_argument("--overwrite", action="store_true",
                   help="without --resume: move run folders that hold results of other settings "
                        "aside (<folder>.old<N>) instead of refusing the command")
    quick = ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in QUICK.items())
    g.add_argument("--quick", action="store_true",
                   help=f"a smoke test of the whole path (CI): sets {quick}, except the flags "
                        "given explicitly; goal-driven data unless --ambiguous, every success 0.00 "
                        "at these budgets (it checks the path, not the policy)")
    return p


def parse_args(argv=None, description: str = ""):
    """The command line, checked before anything starts: --config's and --quick's settings where no
    flag was given for them, the device there, every run's config built, the output and data folders
    writable and, under --resume, the stored runs made with the same settings (without it, none made
    with others, unless --overwrite). A bad value is a usage error (one line naming it, exit status
    2)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    p = build_parser(description)
    args = p.parse_args(argv)
    # their settings as defaults, then parsed again: the flags given still win; a stored run's its
    # own
    if args.config or args.quick or args.ambiguous:
        try:
            p.set_defaults(**(AMBIGUOUS if args.ambiguous and not args.config else {})
                           | (QUICK if args.quick else {})
                           | (stored_defaults(args.config) if args.config else {}))
        except ValueError as e:
            p.error(str(e))
        args = p.parse_args(argv)
    given = {a.split("=")[0] for a in argv if a.startswith("--")}
    if not 0.0 <= args.rho <= 1.0:
        p.error(f"--rho must lie in [0, 1], got {args.rho}")
    if args.ambiguous and given & {"--rho", "--regime"}:
        p.error(f"--ambiguous and {' and '.join(sorted(given & {'--rho', '--regime'}))} are "
                "exclusive")
    args.regime = "ambiguous" if args.ambiguous else \
        "graded" if "--rho" in given and "--regime" not in given else args.regime
    try:
        args.workers = distributed.check_command(args.workers, args.batch_size, args.device,
                                                 args.fsdp, args.shortcut_gate)
    except ValueError as e:
        p.error(str(e))
    check_workers(p, args.workers)
    try:
        args.base, args.cfgs, args.seed_list = command_configs(
            {f.name: getattr(args, f.name) for f in dataclasses.fields(RunConfig)
             if f.name not in NOT_FLAGS},
            args.methods, args.seeds)
    except ValueError as e:
        p.error(str(e))
    args.name = args.base.regime if args.base.regime != "graded" else f"rho{args.base.rho:g}"
    # its settings are its folder's defaults
    main_job = AMBIGUOUS if args.ambiguous and not args.config else {}
    args.out = args.out or folders.command_folder(args.base, RunConfig(**main_job), args.name,
                                                  QUICK if args.quick else {})
    if args.video < 0:
        p.error(f"--video must be an integer >= 0, got {args.video}")
    args.data_dir = args.data_dir or toy_data.data_dir()
    try:
        jobs = [(c.saved(), folders.run_folder(c, args.out)) for c in args.cfgs]
        folders.check_folders(jobs, args.out, args.data_dir, args.resume, args.overwrite)
    except ValueError as e:
        p.error(str(e))
    return args
