"""The import graph of the project's files runs one way, read from their source with ast (nothing is imported).

Layers, top to bottom: claims, export (a trained policy as LeRobot's files and interface) -> train ->
pretrain (the captioning stage) -> report (tables, plots) -> runs (results folders, checkpoints, many runs)
-> config (every setting of a run) -> distributed (the ranks of torchrun) -> evaluate (the measures and the
rollout) -> the two backbones -> langforce (the method and its interface), lerobot (the LeRobot v3 dataset
format) -> queries, dit; toy_env (the world) beside them.
Every import of one of our modules, anywhere in a file (function bodies and __main__ demos included), must
point to a lower layer.
"""
import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAYER = dict(claims=9, export=9, train=8, pretrain=7.5, report=7, runs=6, config=5, distributed=4, evaluate=3,
             tiny_vlm=2, qwen3vl=2, langforce=1, lerobot=1, queries=0, dit=0, toy_env=0)


def imports_of(module: str) -> set[str]:
    """Our modules that `module`.py imports, at any depth of its syntax tree."""
    tree = ast.parse(open(os.path.join(ROOT, f"{module}.py")).read())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return names & LAYER.keys()


def test_every_python_file_of_the_root_has_a_layer():
    assert {f[:-3] for f in os.listdir(ROOT) if f.endswith(".py")} == set(LAYER)


@pytest.mark.parametrize("module", sorted(LAYER))
def test_imports_point_down_only(module):
    up = {m for m in imports_of(module) if LAYER[m] >= LAYER[module]}
    assert not up, f"{module}.py imports {sorted(up)}, which are not below it"


def test_the_world_and_the_head_import_nothing_of_ours():
    assert imports_of("toy_env") == imports_of("dit") == set()


def test_the_dataset_format_needs_only_the_world_and_its_file_libraries():
    tree = ast.parse(open(os.path.join(ROOT, "lerobot.py")).read())
    top = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names} | \
        {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 0}
    assert top - {"io", "json", "pathlib"} == {"toy_env", "numpy", "pyarrow", "PIL"}
