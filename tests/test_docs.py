"""What a reader has besides the code: docstrings on the public classes, the snippets of docs/install.md
(run here), the license and the citation files."""
import os
import re

import pytest

import dit
import langforce
import queries
import runconfig
import tiny_vlm
from runconfig import RunConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER_TITLE = "LangForce: Bayesian Decomposition of Vision Language Action Models via Latent Action Queries"
PUBLIC = [langforce.LangForcePolicy, langforce.LangForceConfig, langforce.Backbone, langforce.BranchOutput,
          tiny_vlm.TinyVLM, tiny_vlm.VLMConfig, dit.DiTConfig, dit.FlowMatchingHead, runconfig.EvalConfig,
          RunConfig, queries.LatentActionQueries]


@pytest.mark.parametrize("cls", PUBLIC, ids=lambda c: c.__name__)
def test_a_public_class_has_a_docstring_of_its_own(cls):
    doc = cls.__dict__.get("__doc__")
    assert doc, f"{cls.__name__} has no docstring: help() shows its base's"
    assert not doc.startswith(f"{cls.__name__}("), f"{cls.__name__} has only the signature dataclass writes"
    assert all(doc != base.__doc__ for base in cls.__mro__[1:])


def test_the_qwen3vl_classes_have_docstrings_of_their_own():
    qwen3vl = pytest.importorskip("ecosystem.qwen3vl")
    for cls in (qwen3vl.Qwen3VLBackbone, qwen3vl.AdapterConfig):
        test_a_public_class_has_a_docstring_of_its_own(cls)


def python_blocks(path: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", open(os.path.join(ROOT, path)).read(), re.S | re.M)


@pytest.mark.parametrize("i", range(len(python_blocks("docs/install.md"))))
def test_the_snippets_of_install_md_run(i, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the data cache of a snippet stays in the test's folder
    exec(compile(python_blocks("docs/install.md")[i], f"docs/install.md, python block {i}", "exec"),
         {"__name__": "__main__"})
    assert capsys.readouterr().out  # each block shows what it does


def bib_fields(path: str) -> dict:
    """The fields of the one entry of a .bib file, their braces and line breaks removed."""
    text = open(path).read()
    return {k: " ".join(v.replace("{", "").replace("}", "").split())
            for k, v in re.findall(r"^\s*(\w+)\s*=\s*\{(.*?)\},?\s*$", text, re.S | re.M)}


def test_the_citation_the_license_and_the_bib_agree_with_each_other_and_the_paper():
    yaml = pytest.importorskip("yaml")
    cff = yaml.safe_load(open(os.path.join(ROOT, "CITATION.cff")))
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software"
    assert open(os.path.join(ROOT, "LICENSE")).readline().split()[0] == cff["license"]  # "MIT License"
    (paper,), bib = cff["references"], bib_fields(os.path.join(ROOT, "docs", "paper.bib"))
    assert paper["title"] == bib["title"] == PAPER_TITLE and str(paper["year"]) == bib["year"]
    assert any(i["value"] == f"arXiv:{bib['eprint']}" for i in paper["identifiers"])
    bib_authors = [a.split(",")[0].strip() for a in bib["author"].split(" and ")]
    assert [a["family-names"] for a in paper["authors"]] == bib_authors


def local_links(path: str) -> list[str]:
    """The targets of the markdown links and images of `path` that name a file of the repository."""
    targets = re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", open(os.path.join(ROOT, path)).read())
    return [t.split("#")[0] for t in targets if not re.match(r"[a-z]+:", t) and not t.startswith("#")]


DOCS = ["README.md"] + sorted(os.path.relpath(os.path.join(d, f), ROOT) for d, _, fs in os.walk(os.path.join(ROOT, "docs"))
                              for f in fs if f.endswith(".md"))


@pytest.mark.parametrize("path", DOCS)
def test_every_local_link_and_image_of_the_docs_exists(path):
    missing = [t for t in local_links(path) if not os.path.exists(os.path.join(ROOT, os.path.dirname(path), t))]
    assert not missing, f"{path} links to files that are not there: {missing}"


def test_install_md_says_where_to_stand():
    text = " ".join(open(os.path.join(ROOT, "docs", "install.md")).read().split())
    assert "Stand in the repository's root for every command and snippet below" in text
    assert "export PYTHONPATH=/path/to/the/repository" in text


def test_the_results_quote_the_claims_studys_constants():
    import claims
    text = " ".join(open(os.path.join(ROOT, "docs", "results", "README.md")).read().split())
    assert f"`BUDGET`: {RunConfig().steps} steps a run" in text
    assert f"`RHOS` = {', '.join(f'{r:g}' for r in claims.RHOS)}," in text
    assert f"`FIRST_SEEDS` = {len(claims.FIRST_SEEDS)} seeds to start with" in text


def test_ci_runs_every_tier_of_the_tests():
    """The README's `python -m pytest` runs the fast tier (addopts deselects the markers of pytest.ini);
    .ci/run runs that command as the README writes it, and then each deselected marker's tier by itself,
    so no test is left out of CI. Every declared marker is used by some test."""
    import configparser
    ini = configparser.ConfigParser()
    ini.read(os.path.join(ROOT, "pytest.ini"))
    addopts = ini["pytest"].get("addopts", "")
    markers = [line.split(":")[0].strip() for line in ini["pytest"].get("markers", "").splitlines() if line.strip()]
    deselected = re.findall(r"-m\s+['\"]?not (\w+)", addopts)
    assert set(deselected) <= set(markers) and markers, "every deselected tier is a declared marker"
    used = "".join(open(os.path.join(ROOT, "tests", f)).read() for f in os.listdir(os.path.join(ROOT, "tests"))
                   if f.endswith(".py"))
    assert all(f"mark.{m}" in used for m in markers)
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    readme = " ".join(open(os.path.join(ROOT, "README.md")).read().split())
    command = "pip install -q -r requirements-dev.txt -r requirements-qwen.txt && python -m pytest"
    assert command in readme and command + "\n" in ci
    for m in deselected:
        assert re.search(rf"^python -m pytest -m {m}\b", ci, re.M), f".ci/run does not run the {m} tier"


def test_the_starvla_mapping_gives_todays_defaults():
    """docs/starvla.md maps each run setting to starVLA's key, beside its value here: a number in that
    column is the RunConfig default (or the stand-in VLM's / the head's, for the fields RunConfig mirrors)."""
    text = open(os.path.join(ROOT, "docs", "starvla.md")).read()
    default = RunConfig()
    rows = re.findall(r"^\| `(\w+)`[^|]* \| ([-+.\deE]+) \|", text, flags=re.M)
    checked = [(name, value) for name, value in rows if hasattr(default, name)]
    assert len(checked) >= 10, checked  # the table is there and parsed
    for name, value in checked:
        assert float(value) == float(getattr(default, name)), \
            f"docs/starvla.md: {name} {value}, default {getattr(default, name)}"
