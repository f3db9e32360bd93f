"""What a reader has besides the code: docstrings on the public classes, and the files of docs/."""
import pytest

import dit
import evaluate
import langforce
import queries
import tiny_vlm
import train

PUBLIC = [langforce.LangForcePolicy, langforce.LangForceConfig, langforce.Backbone, langforce.BranchOutput,
          tiny_vlm.TinyVLM, tiny_vlm.VLMConfig, dit.DiTConfig, dit.FlowMatchingHead, evaluate.EvalConfig,
          train.RunConfig, queries.LatentActionQueries]


@pytest.mark.parametrize("cls", PUBLIC, ids=lambda c: c.__name__)
def test_a_public_class_has_a_docstring_of_its_own(cls):
    doc = cls.__dict__.get("__doc__")
    assert doc, f"{cls.__name__} has no docstring: help() shows its base's"
    assert not doc.startswith(f"{cls.__name__}("), f"{cls.__name__} has only the signature dataclass writes"
    assert all(doc != base.__doc__ for base in cls.__mro__[1:])


def test_the_qwen3vl_classes_have_docstrings_of_their_own():
    qwen3vl = pytest.importorskip("qwen3vl")
    for cls in (qwen3vl.Qwen3VLBackbone, qwen3vl.AdapterConfig):
        test_a_public_class_has_a_docstring_of_its_own(cls)


def test_act_says_its_actions_are_unclipped():
    doc = " ".join(langforce.LangForcePolicy.act.__doc__.split())
    assert "unclipped" in doc and "clips each to [-1, 1]" in doc
