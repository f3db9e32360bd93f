"""The house: the concepts at the top level, the machinery and the adapters in two folders, and an import
graph that runs one way, read from the source with ast (nothing is imported).

Layers, top to bottom (a module may import only modules of lower layers, anywhere in its file, function
bodies and __main__ demos included):

    claims, generalisation, try_policy       the two studies; a trained policy on the words one types
    ecosystem.lerobot_policy                 the exported policy as a LeRobot policy type (needs LeRobot)
    ecosystem.export                         a trained policy as LeRobot's files and acting interface
    train                                    one policy's training and the command line
    machinery.videos                         the episodes a command shows
    pretrain, machinery.flags,               the stand-in VLM's pretraining; flags generated from RunConfig;
      machinery.study_report, machinery.study  the claims study's report; what the two studies share
    machinery.report                         statistics, tables, plots
    evaluate                                 every measure and the rollout
    runconfig                                every setting of a run
    machinery.checkpoints, machinery.pool    a run's checkpoint; many runs in parallel processes
    machinery.folders, machinery.distributed results folders and files; torchrun's ranks
    tiny_vlm, ecosystem.qwen3vl, ecosystem.lerobot_format   the two backbones; LeRobot's dataset format;
      toy_data                                 the world's data
    langforce, toy_env                       the method and its interface; the world
    queries, dit, toy_scene                  the sequences and masks; the action head; a scene and its words
"""
import ast
import importlib.metadata
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FOLDERS = ("machinery", "ecosystem")
LAYER = {"try_policy": 13, "claims": 13, "generalisation": 13, "ecosystem.lerobot_policy": 12, "ecosystem.export": 11,
         "train": 10, "machinery.videos": 9, "pretrain": 8, "machinery.study": 8,
         "machinery.flags": 8, "machinery.study_report": 8, "machinery.report": 7, "evaluate": 6, "runconfig": 5, "machinery.checkpoints": 4,
         "machinery.pool": 4, "machinery.folders": 3, "machinery.distributed": 3, "tiny_vlm": 2,
         "ecosystem.qwen3vl": 2, "ecosystem.lerobot_format": 2, "toy_data": 2, "langforce": 1, "toy_env": 1,
         "queries": 0, "dit": 0, "toy_scene": 0}
THE_METHOD = ("queries", "dit", "langforce", "tiny_vlm")
# packages a user of this project may well install beside it, whose import names we must not take
ECOSYSTEM = {"lerobot", "gym_pusht", "starvla", "openpi", "transformers", "datasets", "accelerate", "peft",
             "diffusers", "huggingface_hub", "safetensors", "torchvision", "av", "gymnasium", "distributed",
             "dask", "runs", "adapters", "wandb", "hydra", "omegaconf", "config"}  # config: PyPI's config package


def path_of(module: str) -> str:
    return os.path.join(ROOT, *module.split(".")) + ".py"


def imported(module: str) -> set[str]:
    """Every module name `module` imports, at any depth of its syntax tree, as written (a.b for from a import b)."""
    names = set()
    for node in ast.walk(ast.parse(open(path_of(module)).read())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return names


def imports_of(module: str) -> set[str]:
    """Our modules that `module` imports."""
    return imported(module) & LAYER.keys()


def test_every_python_file_of_the_house_has_a_layer():
    found = {f[:-3] for f in os.listdir(ROOT) if f.endswith(".py")}
    for folder in FOLDERS:
        found |= {f"{folder}.{f[:-3]}" for f in os.listdir(os.path.join(ROOT, folder))
                  if f.endswith(".py") and f != "__init__.py"}
    assert found == set(LAYER)


def test_the_folders_are_packages_that_hand_nothing_on():
    for folder in FOLDERS:
        tree = ast.parse(open(os.path.join(ROOT, folder, "__init__.py")).read())
        assert ast.get_docstring(tree), f"{folder}/__init__.py says what the folder holds"
        assert all(isinstance(n, ast.Expr) for n in tree.body), f"{folder}/__init__.py holds only its docstring"


@pytest.mark.parametrize("module", sorted(LAYER))
def test_imports_point_down_only(module):
    up = {m for m in imports_of(module) if LAYER[m] >= LAYER[module]}
    assert not up, f"{module} imports {sorted(up)}, which are not below it"


def test_the_layering_test_sees_an_upward_import(tmp_path, monkeypatch):
    """The checks above would pass on any graph if `imported` missed imports: it must see all three forms."""
    (tmp_path / "probe.py").write_text("import train\nfrom machinery import report\n"
                                       "def f():\n    from ecosystem.export import x\n")
    monkeypatch.setattr(f"{__name__}.path_of", lambda m: str(tmp_path / "probe.py"))
    assert imports_of("probe") == {"train", "machinery.report", "ecosystem.export"}


def test_the_world_imports_only_its_scene_and_the_scene_and_the_head_nothing_of_ours():
    assert imports_of("toy_scene") == imports_of("dit") == imports_of("queries") == set()
    assert imports_of("toy_env") == {"toy_scene"}


@pytest.mark.parametrize("module", THE_METHOD)
def test_the_method_knows_no_toy_world_no_machinery_and_no_transformers(module):
    top = {name.split(".")[0] for name in imported(module)}
    assert not top & {"toy_env", "toy_scene", "toy_data", "evaluate", "runconfig", "train", "transformers",
                      *FOLDERS}


def test_the_dataset_format_needs_only_the_world_and_its_file_libraries():
    top = {name.split(".")[0] for name in imported("ecosystem.lerobot_format")}
    assert top - {"io", "json", "fractions", "pathlib"} == {"toy_env", "toy_scene", "numpy", "pyarrow", "PIL", "av"}


def test_no_module_of_ours_shadows_a_package_a_user_may_install():
    """From the repository's root, `import X` finds our X first: none of our top-level names may be the
    import name of an installed distribution or of a package of the ecosystem users bring."""
    ours = {f[:-3] for f in os.listdir(ROOT) if f.endswith(".py")} | set(FOLDERS)
    installed = set(importlib.metadata.packages_distributions())
    assert not ours & (installed | ECOSYSTEM)
