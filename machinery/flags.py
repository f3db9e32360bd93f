"""The command line of a run, generated from RunConfig: one flag per field, its help the field's own.

`add_config_flags` adds every RunConfig field (but NOT_FLAGS) as a flag in the group of the config it
belongs to, with its help and default; `stored_defaults` reads a stored run as the flags' defaults
(`--config`); `command_configs` builds one RunConfig per (method, seed) of a command.
"""
import argparse
import dataclasses
import json
import typing
import warnings
from typing import Annotated

import toy_env
from runconfig import STORED_ALWAYS, MIRRORED, EvalConfig, RunConfig
from langforce import MODES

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
