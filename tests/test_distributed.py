"""torchrun's path of train.py (distributed.py): 2 gloo ranks on the CPU against one process, and the recipe
for a real backbone (parameter groups, float32 master weights under bf16 autocast).

How two ranks can equal one process. The flow-matching head draws its noise (eps, t) from torch's generator,
and each rank has its own stream (rank 0 the stream of one process, rank r > 0 one seeded with
distributed.rank_seed), so one process that ran the global batch through a single loss call would draw other
noise and end elsewhere. The reference here (`one_process`) is one process that sees every global batch
whole, drawn from the same data generator, and for each rank's share in turn switches to that rank's
stream, runs the loss and accumulates loss / N into the gradients; then one clipped AdamW step. Each sample
thus meets the same noise in both, and the sum of the shares' gradients / N is what DDP's all-reduce
averages, so the parameters must agree up to the order of float additions (1e-5). The reference is written
from that recipe with a plain AdamW, not from train.py's loop.

What would fail: gradients not averaged (each rank steps on its own share), overlapping shares (every rank
the same block), every rank on the same stream, or a rank's stream not restored on --resume.
"""
import contextlib
import dataclasses
import os
import shutil
import socket

import pytest
import torch
import torch.multiprocessing as mp

from commands import usage_error
import runconfig
from machinery import distributed, flags
from machinery import folders
import train
from evaluate import all_measures
from toy_data import load_data, to_model_inputs
from runconfig import RunConfig


WORLD = 2
CFG = RunConfig(mode="langforce", regime="ambiguous", pretrain=False, steps=4, batch_size=8, n_demos=6, eval_episodes=2,
                      cmi_scenes=1, eval_every=0)
HAS_TRANSFORMERS = __import__("importlib").util.find_spec("transformers") is not None


def _rank(rank: int, port: int, cwd: str, jobs: list) -> None:
    """One rank of a job started by `spawn`, as torchrun would start it: its environment, then train.py's calls."""
    os.chdir(cwd)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(WORLD),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    with distributed.joined("cpu"):
        for fn, args, kw in jobs:
            getattr(train, fn)(*args, **kw)


def spawn(cwd, jobs) -> None:
    """Run `jobs` [(train function name, args, kwargs)] on WORLD gloo ranks, each a process of one thread."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_rank, args=(port, str(cwd), jobs), nprocs=WORLD)


def one_process(cfg: RunConfig, world: int = WORLD) -> tuple[torch.nn.Module, list[float]]:
    """cfg.steps steps of one process on each whole global batch, each rank's share run with that rank's stream
    (module docstring); the trained policy and each step's mean total loss over the global batch."""
    data = load_data(cfg, cfg.n_demos, seed=cfg.seed)
    policy = train.make_policy(cfg)
    streams = [torch.get_rng_state()] + [torch.Generator().manual_seed(distributed.rank_seed(cfg.seed, r)).get_state()
                                         for r in range(1, world)]
    backbone = list(policy.backbone.parameters())  # the backbone at its own rate, the queries and head at lr
    rest = [p for p in policy.parameters() if all(p is not q for q in backbone)]
    peaks = (cfg.backbone_lr or cfg.lr, cfg.lr)
    opt = torch.optim.AdamW([dict(params=backbone, lr=peaks[0]), dict(params=rest, lr=peaks[1])], weight_decay=0.01)
    gen, b, totals = torch.Generator().manual_seed(cfg.seed), cfg.batch_size // world, []
    for step in range(cfg.steps):
        idx = torch.randint(0, len(data["task"]), (cfg.batch_size,), generator=gen).numpy()
        opt.zero_grad()
        total = 0.0
        for r in range(world):
            torch.set_rng_state(streams[r])
            part = idx[r * b:(r + 1) * b]
            x, ids, mask, state = to_model_inputs(data[cfg.obs][part], data["instruction"][part], data["agent"][part])
            loss = policy.loss(x, ids, mask, torch.as_tensor(data["actions"][part]), state=state)["total"] / world
            loss.backward()
            total += loss.item()
            streams[r] = torch.get_rng_state()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        for g, peak in zip(opt.param_groups, peaks):
            g["lr"] = train.lr_at(step, cfg, peak)
        opt.step()
        totals.append(total)
    return policy, totals


def stored(run_dir) -> dict:
    return torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)


def assert_same(a: dict, b: dict, atol: float) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=atol, equal_nan=True, msg=k)


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    """One 2-rank job: a whole run through run_one (train, evaluate, write), and a run interrupted after 2
    steps then resumed; returns its folder."""
    cwd = tmp_path_factory.mktemp("ranks")
    spawn(cwd, [("run_one", ((CFG, "runs/whole", False),), {}),
                ("train_policy", (CFG, "runs/cut"), dict(stop_after=2)),
                ("train_policy", (CFG, "runs/cut"), dict(resume=True))])
    return cwd


@pytest.mark.slow
def test_two_ranks_end_where_one_process_with_the_whole_global_batch_ends(two_ranks, monkeypatch):
    monkeypatch.chdir(two_ranks)
    ck = stored("runs/whole")
    policy, totals = one_process(CFG)
    assert_same(ck["model"], policy.state_dict(), atol=1e-5)
    assert len(ck["rng"]) == WORLD and not torch.equal(ck["rng"][0]["cpu"], ck["rng"][1]["cpu"])
    # the logged loss is the mean over the whole global batch (4 steps, logged once at the end)
    assert ck["log"][-1]["step"] == CFG.steps
    assert ck["log"][-1]["total"] == pytest.approx(sum(totals) / len(totals), abs=1e-5)


@pytest.mark.slow
def test_a_resumed_two_rank_run_ends_where_an_uninterrupted_one_ends(two_ranks, monkeypatch):
    monkeypatch.chdir(two_ranks)
    whole, cut = stored("runs/whole"), stored("runs/cut")
    assert cut["step"] == CFG.steps
    assert_same(whole["model"], cut["model"], atol=0)
    assert whole["log"] == cut["log"]


@pytest.mark.slow
def test_rank_0_alone_evaluates_and_gets_what_one_process_gets_from_the_same_weights(two_ranks, monkeypatch):
    monkeypatch.chdir(two_ranks)
    metrics = folders.load_stored("runs/whole/metrics.json", CFG.saved())
    policy = train.make_policy(CFG)
    policy.load_state_dict(stored("runs/whole")["model"])
    alone = all_measures(policy.eval(), CFG)
    assert {k: metrics[k] for k in alone} == pytest.approx(alone, nan_ok=True)
    assert sorted(os.listdir("runs/whole")) == ["checkpoint.pt", "metrics.json", "seconds.json"]  # no temporary file


@pytest.mark.slow
def test_resume_refuses_a_checkpoint_of_another_world_size(two_ranks, tmp_path, monkeypatch):
    shutil.copytree(two_ranks / "runs" / "whole", tmp_path / "runs" / "whole")
    shutil.copytree(two_ranks / "data", tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=r"written by 2 rank\(s\), and this run has 1: .*--nproc_per_node 2"):
        train.train_policy(CFG, "runs/whole", resume=True)


FSDP_CFG = RunConfig(mode="langforce", regime="ambiguous", backbone="qwen3vl-tiny", obs="pixels", steps=3,
                           batch_size=4, n_demos=4, eval_episodes=1, cmi_scenes=1, eval_every=0, fsdp=True)


@pytest.mark.slow
@pytest.mark.skipif(not HAS_TRANSFORMERS, reason="the tiny Qwen3-VL needs transformers")
def test_fsdp2_on_two_gloo_ranks_trains_what_one_process_trains(tmp_path, monkeypatch):
    """FSDP2 (each decoder layer of the tiny Qwen3-VL its own unit, the rest the root) on the CPU, against the
    same one-process reference; its checkpoint holds the full weights, and a resumed run ends where it ends."""
    spawn(tmp_path, [("train_policy", (FSDP_CFG, "runs/whole"), {}),
                     ("train_policy", (FSDP_CFG, "runs/cut"), dict(stop_after=1)),
                     ("train_policy", (FSDP_CFG, "runs/cut"), dict(resume=True))])
    monkeypatch.chdir(tmp_path)
    policy, _ = one_process(FSDP_CFG)
    whole = stored("runs/whole")
    assert_same(whole["model"], policy.state_dict(), atol=1e-5)
    assert_same(whole["model"], stored("runs/cut")["model"], atol=0)


@pytest.mark.slow
@pytest.mark.skipif(not HAS_TRANSFORMERS, reason="the tiny Qwen3-VL needs transformers")
def test_fsdp2_with_bf16_computes_the_layers_in_bf16_and_keeps_float32_weights(tmp_path, monkeypatch):
    cfg = dataclasses.replace(FSDP_CFG, steps=1, bf16=True)
    spawn(tmp_path, [("train_policy", (cfg, "runs/bf16"), {})])
    monkeypatch.chdir(tmp_path)
    mixed, start = stored("runs/bf16")["model"], train.make_policy(cfg).state_dict()
    assert {v.dtype for v in mixed.values() if v.is_floating_point()} == {torch.float32}
    assert all(torch.isfinite(v).all() for k, v in mixed.items() if k != "gate_nll_ema")  # NaN until a gate runs
    layer = "backbone.model.model.language_model.layers.0.mlp.down_proj.weight"
    assert not torch.equal(mixed[layer], start[layer])


# -----------------------------------------------------------------------------
# the recipe for a real backbone, on the CPU

def first_step(cfg: RunConfig, monkeypatch) -> tuple[dict, dict, list]:
    """The weights before and after one step of train.train_policy, and the dtypes that the Linear layers output."""
    before, dtypes, make = {}, [], train.make_policy

    def watched(c, device=None):
        policy = make(c, device)
        before.update({k: v.clone() for k, v in policy.state_dict().items()})
        for m in policy.modules():
            if isinstance(m, torch.nn.Linear):
                m.register_forward_hook(lambda mod, inp, out: dtypes.append(out.dtype))
        return policy

    monkeypatch.setattr(train, "make_policy", watched)
    after = train.train_policy(cfg, "runs/step").state_dict()
    return before, after, dtypes


@pytest.mark.slow
def test_the_backbone_and_the_queries_and_head_step_at_their_own_rates(tmp_path, monkeypatch):
    """Adam's first step moves every weight whose gradient is well above eps by its group's rate (plus the
    weight decay lr * 0.01 * w), whatever the gradient's size, and a weight without gradient not at all: the
    step itself tells each weight's rate."""
    monkeypatch.chdir(tmp_path)
    cfg = RunConfig(mode="langforce", regime="ambiguous", pretrain=False, steps=1, batch_size=8, n_demos=6, eval_episodes=1,
                          cmi_scenes=1, eval_every=0, lr=1e-4, backbone_lr=1e-5)
    before, after, _ = first_step(cfg, monkeypatch)
    for prefix, lr in (("backbone.", 1e-5), ("queries.", 1e-4), ("head.", 1e-4)):
        names = [k for k in before if k.startswith(prefix) and k != "gate_nll_ema"]
        assert names
        moved = torch.cat([(after[k] - before[k] * (1 - lr * 0.01)).abs().flatten() for k in names])
        stepped = moved[moved > lr / 10]  # the rest had no gradient yet (behind the zero-initialised branches)
        assert len(stepped) >= 64 and stepped.median().item() == pytest.approx(lr, rel=0.02), prefix
    groups = train.param_groups(train.make_policy(cfg), cfg)
    assert [(g["name"], g["peak"]) for g in groups] == [("backbone", 1e-5), ("queries and head", 1e-4)]
    assert train.lr_at(0, cfg, 1e-5) == pytest.approx(1e-5)


@pytest.mark.slow
def test_under_bf16_autocast_the_master_weights_stay_float32_and_keep_updates_below_bf16s_resolution(
        tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = RunConfig(mode="langforce", regime="ambiguous", pretrain=False, steps=1, batch_size=8, n_demos=6, eval_episodes=1,
                          cmi_scenes=1, eval_every=0, lr=1e-6, backbone_lr=1e-6, bf16=True)
    before, after, dtypes = first_step(cfg, monkeypatch)
    assert torch.bfloat16 in dtypes  # autocast ran the matmuls in bf16
    assert {v.dtype for k, v in after.items() if v.is_floating_point()} == {torch.float32}
    big = torch.cat([before[k].flatten() for k in before if before[k].is_floating_point()])
    new = torch.cat([after[k].flatten() for k in before if before[k].is_floating_point()])
    # where |w| > 0.05 bf16's spacing is >= 2^-12 ~ 2.4e-4, far above Adam's first step of ~lr = 1e-6; the
    # weights that the step moved (those with a gradient: most branches start at zero) moved by ~1e-6 ...
    moved = (new != big) & (big.abs() > 0.05)
    assert moved.sum() > 100
    assert (new - big)[moved].abs().median().item() == pytest.approx(1e-6, rel=0.1)
    w = big[moved].bfloat16()  # ... which bf16 weights would have lost: the same steps leave them as they were
    assert torch.equal((w.float() + (new - big)[moved]).bfloat16(), w)


# -----------------------------------------------------------------------------
# bad input, named

@pytest.fixture
def under_torchrun(monkeypatch, tmp_path):
    """parse_args as rank 0 of a torchrun job of 3 ranks sees it (no process group is started)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "3")
    monkeypatch.setenv("LOCAL_RANK", "0")


@pytest.mark.parametrize("raised", [False, True])
def test_joined_waits_for_the_other_ranks_only_on_a_clean_exit_and_always_leaves_the_group(raised, monkeypatch):
    """A one-rank gloo job in this process: leaving it cleanly passes a barrier (the other ranks may still be
    writing) and destroys the group; leaving it by an exception destroys it without the barrier, which
    ranks that never reach it would hang in."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    for k, v in dict(RANK="0", WORLD_SIZE="1", LOCAL_RANK="0", MASTER_ADDR="127.0.0.1",
                     MASTER_PORT=str(port)).items():
        monkeypatch.setenv(k, v)
    barriers, barrier = [], torch.distributed.barrier
    monkeypatch.setattr(torch.distributed, "barrier", lambda *a, **kw: barriers.append(1) or barrier(*a, **kw))
    with pytest.raises(RuntimeError, match="a rank failed") if raised else contextlib.nullcontext():
        with distributed.joined("cpu") as d:
            assert torch.distributed.is_initialized() and (d.rank, d.world) == (0, 1)
            if raised:
                raise RuntimeError("a rank failed")
    assert not torch.distributed.is_initialized()
    assert barriers == ([] if raised else [1])


def test_a_global_batch_that_the_ranks_cannot_share_is_refused(under_torchrun, capsys):
    assert "--batch-size 64 is the global batch and must split into 3 equal shares" in usage_error([], capsys)
    assert flags.parse_args(["--batch-size", "66"]).workers == 1


def test_workers_beside_torchrun_are_refused(under_torchrun, capsys):
    assert "--workers 2: under torchrun" in usage_error(["--batch-size", "66", "--workers", "2"], capsys)


def test_the_shortcut_gate_is_refused_under_torchrun_where_each_rank_would_keep_its_own_statistic(under_torchrun,
                                                                                                 capsys, monkeypatch):
    assert "--shortcut-gate keeps a running mean of the instruction NLL per process" in \
        usage_error(["--batch-size", "66", "--shortcut-gate"], capsys)
    monkeypatch.delenv("RANK")  # without torchrun: one process, one statistic
    assert flags.parse_args(["--shortcut-gate"]).base.shortcut_gate


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without CUDA")
def test_a_cuda_device_without_cuda_is_refused_under_torchrun(under_torchrun, capsys):
    assert "device 'cuda' under torchrun needs CUDA for the nccl backend" in \
        usage_error(["--batch-size", "66", "--device", "cuda"], capsys)


def test_fsdp_needs_torchrun_and_a_qwen3vl_backbone(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert "--fsdp shards the model over the ranks of torchrun" in usage_error(["--fsdp"], capsys)
    with pytest.raises(ValueError, match="backbone 'tiny' has none"):
        RunConfig(fsdp=True)
    with pytest.raises(ValueError, match="backbone_lr must be finite and >= 0 .*-1"):
        RunConfig(backbone_lr=-1)


def test_later_fields_are_stored_only_away_from_their_defaults():
    # a run at the defaults stores exactly the fields stored always (so its metrics.json keeps its bytes)
    assert set(RunConfig().saved()) == runconfig.STORED_ALWAYS
    stored = RunConfig(bf16=True, backbone_lr=1e-5, arena=300.0, head_width=32).saved()
    assert set(stored) - runconfig.STORED_ALWAYS == {"bf16", "arena", "head_width"}
    assert stored["backbone_lr"] == 1e-5 and RunConfig(**stored) == \
        RunConfig(bf16=True, backbone_lr=1e-5, arena=300.0, head_width=32)
