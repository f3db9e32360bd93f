"""distributed.py: one policy trained across processes with PyTorch's own engine (torchrun + torch.distributed).

    torchrun --nproc_per_node N train.py ...          N ranks, one policy (DistributedDataParallel)
    torchrun --nproc_per_node N train.py --fsdp ...   the same, the model sharded over the ranks (FSDP2)

Concept: torchrun starts N copies of train.py, the ranks. Every rank draws the same global batch of B
samples from the same data generator and keeps its own share of B / N samples (`share`); backward averages
the gradients over the ranks, so each optimizer step sees the whole global batch, and the same flags give
the same optimisation at any N. With DDP every rank holds the whole model and its optimizer state; with
FSDP2 (`wrap(policy, d, fsdp=True)`) each holds 1/N of every parameter, gradient and optimizer moment, and
a decoder layer's full weights exist only while that layer runs.

Conventions
- The backend follows the device: gloo on CPU, nccl on CUDA, where each rank's "cuda" is its own GPU,
  cuda:LOCAL_RANK (`setup`).
- Rank r's share of a global batch is the contiguous block [r B/N, (r + 1) B/N); N must divide B.
- Seeds: every rank builds the model from the run's seed (the same initial weights; DDP also broadcasts rank
  0's). For what training draws from torch's generator (the head's flow-matching noise eps, t), rank 0 keeps
  the stream one process has always used, so a run without torchrun is unchanged, and rank r > 0 reseeds
  from `rank_seed(seed, r)`. Each rank's generator state goes into the checkpoint (`gather_rng`), so a resumed
  run continues every rank's stream.
- Rank 0 alone writes files and evaluates; the others wait at a barrier (`rank0_first` for shared caches).
- Without torchrun everything here is the identity: `current()` is rank 0 of 1 and `wrap` adds no hook.

NOTE (deviations):
- The same flags give the same optimisation at any N, not the same numbers: each rank draws the noise of its
  own share, so the noise differs with N. tests/test_distributed.py pins what is equal (two ranks against one
  process that replays each rank's share with that rank's stream).
- Mixed precision keeps float32 weights and optimizer state: bf16 autocast (train.py) and, under FSDP2, the
  decoder layers in bf16 by FSDP2's MixedPrecisionPolicy (gradients reduced in float32), see `wrap`.
"""

import contextlib
import gc
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn


@dataclass(frozen=True)
class Dist:
    """Where this process stands among the ranks of a torchrun job (rank 0 of 1 without torchrun)."""
    rank: int = 0          # this process's rank, 0 .. world - 1
    world: int = 1         # number of ranks N
    local_rank: int = 0    # rank on this node: the index of its GPU

    @property
    def main(self) -> bool:
        """The rank that writes files and evaluates."""
        return self.rank == 0


def launched() -> bool:
    """True under torchrun (it sets RANK and WORLD_SIZE for each process it starts)."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def check_device(device: str) -> None:
    """Raise ValueError for a CUDA device that this rank cannot have: no CUDA, or fewer GPUs than the node's
    ranks (nccl needs one GPU per rank), naming the counts."""
    if torch.device(device).type != "cuda":
        return
    if not torch.cuda.is_available():
        raise ValueError(f"device {device!r} under torchrun needs CUDA for the nccl backend, and torch "
                         f"{torch.__version__} has none here: use --device cpu (backend gloo)")
    local = int(os.environ.get("LOCAL_RANK", 0))
    if local >= torch.cuda.device_count():
        raise ValueError(f"local rank {local} needs GPU {local}, and this node has {torch.cuda.device_count()}: "
                         f"give torchrun --nproc_per_node <= {torch.cuda.device_count()}")


def check_available(device: str) -> None:
    """Raise ValueError for a device this machine lacks (CUDA, a GPU index, MPS), when the flags are read
    rather than after the data are generated; a string that is no device at all RunConfig names later."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        return
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: torch {torch.__version__} here has no CUDA (torch.cuda.is_available() "
                         f"is False): use --device cpu, or install the CUDA build of torch (docs/install.md)")
    if dev.type == "cuda" and (dev.index or 0) >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: this machine has {torch.cuda.device_count()} GPU(s): give cuda:0 to "
                         f"cuda:{torch.cuda.device_count() - 1}")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"--device mps: torch {torch.__version__} here has no MPS backend: use --device cpu")


def check_command(workers: int | None, batch_size: int, device: str, fsdp: bool,
                  shortcut_gate: bool = False) -> int:
    """The worker processes of a command (ValueError naming what does not fit): under torchrun 1, the ranks
    being the parallelism, with a global batch they divide and a device each can have; else `workers`, by
    default 2 or the cores if fewer. The shortcut gate is refused under torchrun: its statistic, a running
    mean of the batch's instruction NLL kept in a buffer, would be each rank's own."""
    if not launched():
        check_available(device)
        if fsdp:
            raise ValueError("--fsdp shards the model over the ranks of torchrun: launch with "
                             "torchrun --nproc_per_node N train.py --fsdp ...")
        return min(2, os.cpu_count() or 1) if workers is None else workers
    if workers not in (None, 1):
        raise ValueError(f"--workers {workers}: under torchrun every rank trains each run together with the "
                         f"others, one run after another; give --workers 1 or leave it out")
    check_divides(batch_size, int(os.environ["WORLD_SIZE"]))
    check_device(device)
    if shortcut_gate:
        raise ValueError("--shortcut-gate keeps a running mean of the instruction NLL per process, so under "
                         "torchrun each rank would gate by its own: train it without torchrun")
    return 1


def setup(device: str) -> Dist:
    """Join the torchrun job, if any: the process group with the backend of `device` (gloo on CPU, nccl on
    CUDA, where "cuda" then means this rank's GPU, cuda:LOCAL_RANK). Without torchrun: rank 0 of 1 and no
    process group."""
    if not launched():
        return Dist()
    check_device(device)
    backend = "gloo"
    if torch.device(device).type == "cuda":
        torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
        backend = "nccl"
    if not dist.is_initialized():
        dist.init_process_group(backend)
    return current()


def current() -> Dist:
    """This process's place in the job that `setup` joined (rank 0 of 1 if none)."""
    if not dist.is_initialized():
        return Dist()
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


def teardown(clean: bool = True) -> None:
    """Leave the torchrun job: on a clean exit every rank first waits for the others (rank 0 may still be
    writing its report), then the process group goes while the interpreter is whole.

    NOTE: why the collections. FSDP2's modules and hooks hold one another in reference cycles, and through
    them the process group and the gloo work they last waited on; left to the interpreter's shutdown, a gloo
    worker thread can drop the last reference to a tensor after Python is finalised, take the GIL, and the
    thread's forced exit aborts the process ("terminate called without an active exception"). Collecting
    the cycles before and after the group is destroyed frees all of it while Python still runs."""
    if not dist.is_initialized():
        return
    if clean:
        dist.barrier()
    gc.collect()
    dist.destroy_process_group()
    gc.collect()


@contextlib.contextmanager
def joined(device: str):
    """`setup`, the block, `teardown`: without the barrier when the block raised, since the other ranks may
    never reach it."""
    d = setup(device)
    try:
        yield d
    except BaseException:
        teardown(clean=False)
        raise
    teardown()


def barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


@contextlib.contextmanager
def rank0_first():
    """Rank 0 runs the block first (e.g. fills a cache), the other ranks after it (and then read the cache)."""
    d = current()
    if not d.main:
        barrier()
    yield
    if d.main:
        barrier()


# -----------------------------------------------------------------------------
# data and seeds

def check_divides(batch_size: int, world: int) -> None:
    """Raise ValueError unless the global batch splits into equal shares."""
    if batch_size % world:
        raise ValueError(f"--batch-size {batch_size} is the global batch and must split into {world} equal shares "
                         f"(one per rank): give a multiple of {world}")


def share(idx, d: Dist):
    """Rank d.rank's contiguous block of the global batch `idx` (len(idx) divisible by d.world)."""
    b = len(idx) // d.world
    return idx[d.rank * b:(d.rank + 1) * b]


def rank_seed(seed: int, rank: int) -> int:
    """The torch seed of rank > 0 of a run of `seed` (< 1000, runconfig.RunConfig): 1000 * rank + seed, distinct
    for every (seed, rank) and never the seed of a run, whose stream rank 0 keeps."""
    return 1000 * rank + seed


def rng_state(device: torch.device) -> dict:
    """This process's generator states: the CPU one and, on CUDA, the device's."""
    state = dict(cpu=torch.get_rng_state())
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["cpu"].cpu())
    if "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


def gather_rng(device: torch.device) -> list[dict]:
    """Every rank's generator states, in rank order (a collective: every rank calls it)."""
    mine = rng_state(device)
    if not dist.is_initialized():
        return [mine]
    every = [None] * dist.get_world_size()
    dist.all_gather_object(every, {k: v.cpu() for k, v in mine.items()})
    return every


def mean_over_ranks(values: torch.Tensor) -> torch.Tensor:
    """The mean over the ranks of a tensor of per-rank means (equal shares: the global batch's mean)."""
    if not dist.is_initialized() or dist.get_world_size() == 1:
        return values
    values = values.clone()
    dist.all_reduce(values)
    return values / dist.get_world_size()


# -----------------------------------------------------------------------------
# the model across the ranks

class LossModule(nn.Module):
    """The policy with its loss as `forward`: DDP and FSDP2 hook a module's forward (to synchronise the
    gradients, to gather the shards), and LangForcePolicy has `loss`, not `forward`."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, images, instr_ids, instr_mask, actions, state=None, other_ids=None) -> dict:
        return self.policy.loss(images, instr_ids, instr_mask, actions, state=state, other_ids=other_ids)


def decoder_layers(policy: nn.Module) -> nn.ModuleList:
    """The decoder layers of a Qwen3-VL backbone's text model (transformers' module tree); ValueError otherwise."""
    try:
        return policy.backbone.model.model.language_model.layers
    except AttributeError:
        raise ValueError(f"--fsdp shards the decoder layers of a Qwen3-VL backbone, and "
                         f"{type(policy.backbone).__name__} has none: train it with DDP (no --fsdp)") from None


def wrap(policy: nn.Module, d: Dist, fsdp: bool = False, find_unused: bool = False, bf16: bool = False) -> nn.Module:
    """The module that training calls: `policy.loss` as forward, under DDP (world > 1) or FSDP2 (`fsdp`).

    FSDP2 shards each decoder layer of the text model as its own unit (its weights are gathered just before
    it runs and freed after), then everything else (vision tower, embeddings, queries, head) as the root unit.
    With `bf16` the decoder layers gather bf16 copies of their float32 shards and reduce the gradients in
    float32 (FSDP2's MixedPrecisionPolicy): autocast alone would gather float32 and keep a bf16 copy of every
    layer's weights for the whole forward (its cast cache). The root unit stays under autocast.
    `find_unused`: some parameters get no gradient in this mode (DDP must then look for them each step).
    """
    module = LossModule(policy)
    if fsdp:
        from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard
        mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) if bf16 else \
            MixedPrecisionPolicy()
        for layer in decoder_layers(policy):
            fully_shard(layer, mp_policy=mp)
        fully_shard(module)
        return module
    if d.world == 1:
        return module
    # no buffer changes in training (the shortcut gate's running mean, the one that would, is refused under
    # torchrun: check_command), so rank 0's need not be copied to the others before every forward
    on_gpu = next(policy.parameters()).is_cuda
    return nn.parallel.DistributedDataParallel(module, device_ids=[torch.cuda.current_device()] if on_gpu else None,
                                               forward_sync_buffers=False, find_unused_parameters=find_unused)


def full_state(module: nn.Module, opt: torch.optim.Optimizer | None = None) -> tuple[dict, dict | None]:
    """The policy's full state dict (and the optimizer's) on rank 0 of an FSDP2 module, in the plain
    policy's keys, on the CPU; the other ranks get empty dicts. A collective: every rank calls it."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_state_dict
    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    if opt is None:
        model, optim = get_model_state_dict(module, options=options), None
    else:
        model, optim = get_state_dict(module, opt, options=options)
    return {k.removeprefix("policy."): v for k, v in model.items()}, optim


def load_full_state(module: nn.Module, opt: torch.optim.Optimizer, model: dict, optim: dict) -> None:
    """Load full state dicts, as `full_state` gave them, into an FSDP2 module and its optimizer: every rank
    passes the whole dicts (read from the checkpoint) and keeps its own shard of each."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_state_dict
    set_state_dict(module, opt, model_state_dict={f"policy.{k}": v for k, v in model.items()},
                   optim_state_dict=optim, options=StateDictOptions(full_state_dict=True))
