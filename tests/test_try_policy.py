"""try_policy.py: a trained policy acts on the words a user types, and refuses words it cannot."""
import numpy as np
import pytest
from PIL import Image

import evaluate
import toy_scene
import train
import try_policy
from ecosystem import export
from runconfig import RunConfig

CFG = RunConfig(mode="baseline", regime="ambiguous", steps=4, batch_size=8, n_demos=4, eval_episodes=1,
                cmi_scenes=0, pretrain=False, max_steps=12)

pytestmark = pytest.mark.usefixtures("in_tmp")


@pytest.fixture
def checkpoint():
    train.train_policy(CFG, "run")
    return "run/checkpoint.pt"


def spy_instructions(monkeypatch) -> list:
    """Every instruction the policy is handed, as words (decoded here by hand from VOCAB)."""
    seen, real = [], evaluate.policy_fn

    def spying(policy, **kw):
        act = real(policy, **kw)

        def wrapped(x, state, ids):
            seen.extend(" ".join(toy_scene.VOCAB[i] for i in row if i != toy_scene.PAD_ID) for row in np.asarray(ids))
            return act(x, state, ids)
        return wrapped
    monkeypatch.setattr(evaluate, "policy_fn", spying)
    return seen


@pytest.mark.parametrize("source", ["checkpoint", "export"])
def test_the_policy_acts_on_the_typed_words_in_any_template_and_writes_the_gif(checkpoint, source, monkeypatch,
                                                                              capsys):
    path = checkpoint if source == "checkpoint" else export.export_checkpoint(checkpoint, "exported")
    words = "slide the blue block all the way into the right zone"  # template 2; post-training saw template -1
    seen = spy_instructions(monkeypatch)
    assert try_policy.main([path, words, "--scene", "2", "--out", "x.gif"]) == 0
    out = capsys.readouterr().out
    assert seen and set(seen) == {words}  # every call of the policy, every step of the rollout
    assert f'the words: "{words}"' in out and "blocks red, blue" in out
    steps = int(out.split(" in ")[1].split(" steps")[0])
    gif = Image.open("x.gif")
    assert gif.n_frames == steps + 1 and 1 <= steps <= CFG.max_steps


def test_an_unknown_word_is_refused_with_the_vocabulary_and_a_block_not_in_the_scene_too(checkpoint, capsys):
    with pytest.raises(SystemExit):
        try_policy.main([checkpoint, "push the purple block to the left goal"])
    err = capsys.readouterr().err
    assert "purple" in err and " ".join(toy_scene.VOCAB[1:]) in err
    with pytest.raises(SystemExit):
        try_policy.main([checkpoint, "green block to left goal"])  # the plain world's blocks are red and blue
    err = capsys.readouterr().err
    assert "names no single task of this scene" in err and "(red, blue)" in err


def test_a_missing_policy_and_a_split_the_world_lacks_are_refused_naming_them(checkpoint, capsys):
    with pytest.raises(SystemExit):
        try_policy.main(["nowhere.pt", "red block to left goal"])
    assert "nowhere.pt: neither a run's checkpoint.pt" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        try_policy.main([checkpoint, "red block to left goal", "--split", "held_out_colour"])
    assert "held_out_colour" in capsys.readouterr().err
