"""runconfig.py and the command line made from it: every setting declared once, every field of every config a
run builds reachable as a flag with help, a stored config read back exactly (--config)."""
import ast
import dataclasses
import glob
import json
import os

import pytest

import runconfig
from machinery.flags import NOT_FLAGS, field_type
import toy_env
import train
from runconfig import RunConfig
from dit import DiTConfig
from langforce import LangForceConfig
from tiny_vlm import VLMConfig
from machinery import flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# what the run derives instead of reading a field: from the world, the backbone or the measure
DERIVED = {toy_env.EnvConfig: {"split"}, LangForceConfig: set(),
           VLMConfig: {"obs", "n_objects", "object_dim", "vocab_size", "max_instr_len", "max_queries"},
           DiTConfig: {"action_dim", "horizon", "cond_dim", "state_dim"}}
PREFIX = {toy_env.EnvConfig: "", **dict(runconfig.MIRRORED)}


pytestmark = pytest.mark.usefixtures("in_tmp")


def test_every_field_of_every_config_the_run_builds_is_a_run_field_or_derived():
    names = {f.name for f in dataclasses.fields(RunConfig)}
    for cls, derived in DERIVED.items():
        for f in dataclasses.fields(cls):
            assert f.name in derived or PREFIX[cls] + f.name in names, f"{cls.__name__}.{f.name} is not reachable"


@pytest.mark.parametrize("flag, value, built", [
    ("--head-width", "32", lambda c: train.head_config(c, 64).width == 32),
    ("--head-n-heads", "2", lambda c: train.head_config(c, 64).n_heads == 2),
    ("--head-depth", "4", lambda c: train.head_config(c, 64).depth == 4),
    ("--n-heads", "2", lambda c: train.vlm_config(c).n_heads == 2),
    ("--patch-size", "4", lambda c: train.vlm_config(c).patch_size == 4),
    ("--hard-token-k", "3", lambda c: train.method_config(c).hard_token_k == 3),
    ("--gate-temp", "0.25", lambda c: train.method_config(c).gate_temp == 0.25),
    ("--arena", "300", lambda c: c.env_config("cf_both").arena == 300.0),
    ("--max-steps", "50", lambda c: c.env_config().max_steps == 50),
])
def test_a_flag_reaches_the_config_it_sets(flag, value, built):
    args = flags.parse_args([flag, value, "--methods", "baseline", "--seeds", "0"])
    assert built(args.cfgs[0])


def test_every_field_is_a_flag_with_help_and_its_default():
    p = flags.build_parser()
    actions = {a.dest: a for a in p._actions}
    default = RunConfig()
    for f in dataclasses.fields(RunConfig):
        if f.name in NOT_FLAGS:
            continue
        assert f.name in actions, f"--{f.name.replace('_', '-')} is missing"
        assert actions[f.name].help and actions[f.name].default == getattr(default, f.name)
    for a in p._actions:
        assert a.help, f"{a.option_strings} has no help"
    text = p.format_help()
    assert "--head-repeats" in text and "DiTConfig.n_heads: attention heads" in text


@pytest.mark.slow
def test_each_flag_parses_its_own_default():
    """The flag of every field takes its default written out, and gives back the same config."""
    base = flags.parse_args(["--methods", "baseline", "--seeds", "0"]).cfgs[0]
    for f in dataclasses.fields(RunConfig):
        if f.name in NOT_FLAGS:
            continue
        value = getattr(base, f.name)
        argv = [f"--{'' if value else 'no-'}{f.name.replace('_', '-')}"] if field_type(f) is bool else \
            [f"--{f.name.replace('_', '-')}", str(value)] + (["--regime", base.regime] if f.name == "rho" else [])
        args = flags.parse_args(argv + ["--methods", "baseline", "--seeds", "0"])
        assert args.cfgs[0] == base, f.name


def test_config_file_repeats_a_stored_run_and_flags_still_win(capsys):
    stored = RunConfig(mode="vision_only", seed=3, regime="ambiguous", head_width=32, lr=2e-3, steps=7)
    with open("metrics.json", "w") as fh:
        json.dump(dict(config=stored.saved(), id_success=0.5), fh)
    args = flags.parse_args(["--config", "metrics.json"])
    assert args.cfgs == [stored]
    args = flags.parse_args(["--config", "metrics.json", "--steps", "9", "--seeds", "0,1"])
    assert args.cfgs == [dataclasses.replace(stored, steps=9, seed=s) for s in (0, 1)]
    with open("bad.json", "w") as fh:
        json.dump(dict(config=dict(stored.saved(), warp_drive=1)), fh)
    with pytest.raises(SystemExit) as e:
        flags.parse_args(["--config", "bad.json"])
    assert e.value.code == 2 and "warp_drive" in capsys.readouterr().err.strip().splitlines()[-1]


def numeric_defaults(cls) -> dict:
    """{field: default} of cls's fields whose default is a number (strings name choices, such as a mode
    or a regime, that code may pick for its own reasons)."""
    return {f.name: f.default for f in dataclasses.fields(cls)
            if isinstance(f.default, (int, float)) and not isinstance(f.default, bool)}


def distinctive(value) -> bool:
    """A number that would be a restated default rather than a coincidence (0 and 1 are not)."""
    return value not in (0, 1, -1)


CONFIGS = {c.__name__: c for c in (toy_env.EnvConfig, runconfig.EvalConfig, RunConfig, LangForceConfig, VLMConfig,
                                   DiTConfig)}


def restated(paths) -> list[str]:
    """Where a config field's default is written a second time: `C(x=<its default>)` for a config class C,
    `dict(x=...)`, `replace(c, x=...)`, `{"x": ...}` or `(c.x, ...) == (<literal>, ...)` with RunConfig's
    default of x, or a RunConfig field declared with the literal default of the field it mirrors."""
    run, mirrored = numeric_defaults(RunConfig), {}
    for cls, prefix in runconfig.MIRRORED + ((toy_env.EnvConfig, ""),):
        mirrored |= {prefix + k: v for k, v in numeric_defaults(cls).items()}
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(open(path).read())):
            pairs, table = [], run
            if isinstance(node, ast.Call):
                name = getattr(node.func, "id", getattr(node.func, "attr", ""))
                table = numeric_defaults(CONFIGS[name]) if name in CONFIGS else run
                pairs = [(k.arg, k.value) for k in node.keywords] if name in CONFIGS or name in ("dict", "replace") \
                    else []
            elif isinstance(node, ast.Dict):
                pairs = [(k.value, v) for k, v in zip(node.keys, node.values) if isinstance(k, ast.Constant)]
            elif isinstance(node, ast.Compare) and isinstance(node.left, ast.Tuple) and \
                    isinstance(node.comparators[0], ast.Tuple):
                pairs = [(getattr(a, "attr", None), b) for a, b in zip(node.left.elts, node.comparators[0].elts)]
            elif isinstance(node, ast.ClassDef) and node.name in ("EvalConfig", "RunConfig"):
                table = mirrored
                pairs = [(s.target.id, s.value) for s in node.body if isinstance(s, ast.AnnAssign)]
            for name, value in pairs:
                if isinstance(value, ast.Constant) and name in table and value.value == table[name] and \
                        not isinstance(value.value, bool) and distinctive(value.value):
                    found.append(f"{name}={value.value!r} at {os.path.basename(path)}:{value.lineno}")
    return found


PROJECT = sorted(glob.glob(os.path.join(ROOT, "*.py")) + glob.glob(os.path.join(ROOT, "benchmarks", "*.py")))


def test_no_literal_default_of_a_config_field_appears_twice_in_the_code():
    """Each setting's default is written once (tests and notebooks may use literals)."""
    assert restated(PROJECT) == []


@pytest.mark.parametrize("text", ["GRID = dict(lam=0.3, steps=10)\n", "if (cfg.lam, cfg.beta) == (0.3, 0.1):\n    pass\n",
                                  "d = {'beta': 0.1}\n", "c = RunConfig(steps=1500)\n", "h = DiTConfig(depth=4)\n",
                                  "class RunConfig:\n    lam: float = 0.3\n"])
def test_the_scan_finds_a_restated_default(tmp_path, text):
    (tmp_path / "x.py").write_text(text)
    assert restated([str(tmp_path / "x.py")]), text
