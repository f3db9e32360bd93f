"""A run's checkpoint: everything a run needs to continue exactly where an uninterrupted run would be.

`TrainingState` is what a checkpoint holds (weights, optimizer, EMA, every rank's random streams, the data
order, the log); `save_checkpoint` writes it atomically on rank 0, `resume_from` reads it back.
"""
from dataclasses import dataclass, field

import torch

from machinery import distributed
from machinery.folders import atomic_write, load_stored

@dataclass
class TrainingState:
    """Everything a checkpoint holds: the policy (and its wrapped form, whose collectives every rank joins),
    the optimizer, the EMA weights, the data order, the step, the log and the sums since its last line."""
    cfg: object                 # runconfig.RunConfig
    policy: torch.nn.Module     # langforce.LangForcePolicy
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    ema: torch.nn.Module | None
    gen: torch.Generator
    step: int = 0
    log: list = field(default_factory=list)
    sums: dict = field(default_factory=dict)  # each loss term summed since the last log line


def resume_from(training: TrainingState, path: str, device: torch.device) -> None:
    """Continue from a checkpoint: weights, optimizer, EMA, this rank's random streams, data order, log."""
    d, ck = distributed.current(), load_stored(path, training.cfg.saved(), training.cfg.device)
    rngs = ck["rng"]
    if len(rngs) != d.world:
        raise ValueError(f"--resume: {path} was written by {len(rngs)} rank(s), and this run has {d.world}: "
                         f"each rank continues its own random stream, so resume with torchrun --nproc_per_node "
                         f"{len(rngs)}" + (" (or without torchrun)" if len(rngs) == 1 else ""))
    if training.cfg.fsdp:
        distributed.load_full_state(training.model, training.opt, ck["model"], ck["opt"])
    else:
        training.policy.load_state_dict(ck["model"])
        training.opt.load_state_dict(ck["opt"])
    if training.ema is not None:
        training.ema.load_state_dict(ck["ema"])
    training.step, training.log = ck["step"], ck["log"]
    training.sums = ck["sums"]
    distributed.set_rng_state(rngs[d.rank], device)
    training.gen.set_state(ck["gen"])


def save_checkpoint(training: TrainingState, path: str, device: torch.device) -> None:
    """Write (rank 0, atomically) what resume_from reads; every rank takes part in the collectives."""
    d = distributed.current()
    rngs = distributed.gather_rng(device)  # collectives first: every rank takes part
    weights, opt_state = distributed.full_state(training.model, training.opt) if training.cfg.fsdp else \
        (training.policy.state_dict(), training.opt.state_dict())
    if d.main:
        ck = dict(model=weights, opt=opt_state, step=training.step, log=training.log, sums=training.sums, rng=rngs,
                  gen=training.gen.get_state(), config=training.cfg.saved())
        if training.ema is not None:
            ck["ema"] = training.ema.state_dict()
        atomic_write(path, lambda p: torch.save(ck, p))
    # no rank goes on before the file is there: a rank that resumed next from an older one (or from none)
    # would run other steps than rank 0 and wait forever in a collective
    distributed.barrier()
