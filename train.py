"""One policy's training on the toy world, and the command line that trains, evaluates and reports
many.

    python train.py                  goal-driven data (deterministic regime, H(l|v) = 0)
    python train.py --ambiguous      ambiguous data (H(l|v) = log #tasks), a phrasing held out
    python train.py --rho 0.1        graded: a fraction rho of the scenes is ambiguous
    python train.py --quick          the same path on tiny budgets (CI; --help says what it sets)
    python train.py --config runs/x/deterministic_rho0/baseline_s0/metrics.json  repeat a stored run
    torchrun --nproc_per_node N train.py ...   each run as one policy across N processes

Stages: expert data (toy_data.py, or a LeRobot folder); the stand-in VLM's pretraining, one backbone
for every method (pretrain.py; --no-pretrain starts from scratch); post-training in one of the modes
of langforce.py (`train_policy`); every measure of evaluate.py (`run_one`). Every setting is a field
of runconfig.RunConfig and a flag (machinery/flags.py). Under torchrun `--batch-size` is the global
batch, split over the ranks; rank 0 alone writes and evaluates.
"""

import copy
import math
import os
import shlex
import sys
import time

import numpy as np
import torch

import evaluate
import pretrain
import toy_data
import toy_scene
from runconfig import RunConfig, from_stored, head_config, method_config, vlm_config
from ecosystem import lerobot_format
from evaluate import closed_loop, rate
from langforce import LangForcePolicy
from machinery import distributed, folders, pool, report, videos
from machinery.checkpoints import TrainingState, resume_from, save_checkpoint
from machinery.flags import parse_args
from tiny_vlm import TinyVLM
from toy_data import load_data, to_model_inputs

# -----------------------------------------------------------------------------
# model

def make_backbone(cfg: RunConfig):
    if cfg.backbone == "tiny":
        return TinyVLM(vlm_config(cfg))
    from ecosystem.qwen3vl import Qwen3VLBackbone  # optional dependency: transformers
    if cfg.backbone == "qwen3vl-tiny":
        return Qwen3VLBackbone.tiny_random(list(toy_scene.VOCAB), image_size=cfg.image_size,
                                           seed=cfg.seed)
    # float32 weights on every device: the optimizer's updates of a fine-tuning rate are far below
    # bf16's resolution (8 bits of mantissa) and would round away; cfg.bf16 runs the matmuls in bf16
    # (autocast)
    try:
        return Qwen3VLBackbone.from_pretrained(cfg.model_id, list(toy_scene.VOCAB),
                                               resize_to=cfg.resize_to or None, dtype=torch.float32)
    # a model that cannot be had, or that does not fit: the same for every run
    except ValueError as e:
        raise pool.RunFault(str(e)) from None


def pretrains(cfg: RunConfig) -> bool:
    """Whether the run starts from pretrain.py's backbone: the stand-in VLM's; a Qwen3-VL arrives
    pretrained."""
    return cfg.pretrain and cfg.backbone == "tiny"


def make_policy(cfg: RunConfig, device: str | None = None) -> LangForcePolicy:
    """The run's policy, initialised from cfg.seed, on `device` (default cfg.device)."""
    torch.manual_seed(cfg.seed)
    backbone = make_backbone(cfg)
    return LangForcePolicy(backbone, method_config(cfg),
                           head_config(cfg, backbone.d_model)).to(device or cfg.device)


def load_policy(path: str) -> tuple[LangForcePolicy, RunConfig]:
    """The trained policy of a run's checkpoint.pt (its EMA weights where it kept one), in eval
    mode."""
    ck = folders.read_checkpoint(path, "train that run again, or give the checkpoint.pt of another",
                              keys=("config", "model"))
    cfg = from_stored(ck["config"], path)
    policy = make_policy(cfg)
    try:
        policy.load_state_dict(ck.get("ema", ck["model"]))
    except RuntimeError as e:  # the weights of another architecture
        raise ValueError(f"{path}: its weights do not fit the policy of its config "
                         f"({str(e).splitlines()[0]}); train that run again") from None
    return policy.eval(), cfg


def param_groups(policy: LangForcePolicy, cfg: RunConfig) -> list[dict]:
    """AdamW's parameter groups: the backbone at cfg.backbone_lr (cfg.lr if 0), the queries and the
    head at cfg.lr. Each group's `peak` is its peak rate, which lr_at scales by the schedule. A
    pretrained VLM is fine-tuned far below the fresh parts' rate (README, "More than one GPU", gives
    starVLA's values)."""
    backbone = list(policy.backbone.parameters())
    in_backbone = {id(p) for p in backbone}
    rest = [p for p in policy.parameters() if id(p) not in in_backbone]
    peak = cfg.backbone_lr or cfg.lr
    return [dict(params=backbone, lr=peak, peak=peak, name="backbone"),
            dict(params=rest, lr=cfg.lr, peak=cfg.lr, name="queries and head")]


# -----------------------------------------------------------------------------
# stage 2: post-training

def training_data(cfg: RunConfig) -> dict:
    """The demonstrations a run trains on: the toy expert's (evaluate.load_data), or those of the
    LeRobot v3 folder cfg.dataset, read into the same arrays (lerobot_format.read_dataset: chunked
    to the horizon, frames resized to the world's image_size). ValueError if the folder's actions or
    objects are not the world's."""
    if not cfg.dataset:
        return load_data(cfg, cfg.n_demos, seed=cfg.seed)
    data = lerobot_format.read_dataset(cfg.dataset, cfg.horizon, image_size=cfg.image_size,
                                       action=cfg.action)
    rows = data["objects"].shape[1:] if "objects" in data else "none"
    if cfg.obs == "objects" and rows != (cfg.n_objects, toy_scene.OBJECT_DIM):
        raise ValueError(f"dataset {cfg.dataset}: the policy reads {cfg.n_objects} object rows of "
                         f"{toy_scene.OBJECT_DIM}, the folder holds {rows}")
    return data


def other_instructions(instr: np.ndarray, cfg: RunConfig) -> np.ndarray:
    """(N, M, L): for each instruction (N, L), the scene's M = n_tasks - 1 other instructions, its
    own words with the block and goal names of every other task (the counterfactual contrast,
    cf_weight)."""
    names = toy_scene.task_names(cfg)
    word = {w: i for i, w in enumerate(toy_scene.VOCAB)}
    out = np.repeat(instr[:, None], len(names) - 1, axis=1)                          # (N, M, L)
    for n, ids in enumerate(instr):
        task = toy_scene.parse_instruction(ids, cfg)
        if task < 0:
            raise ValueError(f"instruction {n} ({toy_scene.detokenize(ids)!r}) names no single "
                             "task")
        for m, (block, goal) in enumerate(t for i, t in enumerate(names) if i != task):
            out[n, m][ids == word[names[task][0]]] = word[block]
            out[n, m][ids == word[names[task][1]]] = word[goal]
    return out


def lr_at(step: int, cfg: RunConfig, peak: float) -> float:
    """The rate of a parameter group of peak rate `peak` at `step`."""
    warmup = min(100, cfg.steps // 10)
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, cfg.steps - warmup)
    return peak * (0.1 + 0.45 * (1 + math.cos(math.pi * progress)))


def policy_to_evaluate(training: TrainingState, device: torch.device) -> LangForcePolicy | None:
    """The weights to evaluate, on rank 0 (None on the others): under FSDP2, gathered into a plain
    policy."""
    d = distributed.current()
    if not training.cfg.fsdp:
        return (training.ema or training.policy) if d.main else None
    weights, _ = distributed.full_state(training.model)
    if not d.main:
        return None
    # make_policy seeds torch: this rank's stream must go on untouched
    rng = distributed.rng_state(device)
    plain = make_policy(training.cfg)
    distributed.set_rng_state(rng, device)
    plain.load_state_dict(weights)
    return plain


def curve_point(training: TrainingState, device: torch.device) -> float | None:
    """Closed-loop success on the fixed ID scenes, measured on rank 0 and the same in every rank's
    log."""
    policy, success = policy_to_evaluate(training, device), [None]
    if policy is not None:
        policy.eval()
        success[0] = rate(closed_loop(policy, training.cfg, "train"), lambda e: e["success"])
        training.model.train()
    if distributed.current().world > 1:
        torch.distributed.broadcast_object_list(success)
    return success[0]


def update_ema(ema: LangForcePolicy, model: torch.nn.Module, step: int, max_decay: float) -> None:
    """Diffusion Policy's schedule: decay 1 - (1 + step)^-0.75, capped at max_decay. `model` is the
    module the step trains: the policy, maybe wrapped, whose parameters come in the policy's own
    order."""
    decay = min(max_decay, 1.0 - (1.0 + step) ** -0.75)
    with torch.no_grad():
        for e, p in zip(ema.parameters(), model.parameters()):
            e.lerp_(p, 1.0 - decay)


def check_finite(what: str, value: torch.Tensor, training: TrainingState, terms: dict) -> None:
    if not torch.isfinite(value):
        raise FloatingPointError(f"{training.cfg.name}: {what} is {value.item()} at step "
                                 f"{training.step}: "
                                 + ", ".join(f"{k}={v.item():.4g}" for k, v in terms.items()))


def start(cfg: RunConfig, out_dir: str, resume: bool, device: torch.device) -> TrainingState:
    """The run's training state at step 0, or where its checkpoint left it: the policy (its backbone
    pretrain.py's where cfg asks for it), the module each step calls (under torchrun wrapped in DDP
    or FSDP2), AdamW, the EMA copy and the data order's generator."""
    d = distributed.current()
    distributed.check_divides(cfg.batch_size, d.world)
    # cached: found, not made again
    pretrained = pretrain.pretrain_backbone(cfg) if pretrains(cfg) else None
    # FSDP2 moves each shard to its GPU
    policy = make_policy(cfg, device="cpu" if cfg.fsdp else cfg.device)
    if pretrained:
        policy.backbone.load_state_dict(folders.read_checkpoint(pretrained,
                                                                "delete it to pretrain again",
                                                                cfg.device))
    # rank 0 keeps the stream of one process; every rank draws the noise of its own share
    if d.rank:
        torch.manual_seed(distributed.rank_seed(cfg.seed, d.rank))
    # only langforce's loss reaches every parameter (its LLR reads the LM head, which Qwen3-VL does
    # not tie)
    model = distributed.wrap(policy, d, fsdp=cfg.fsdp, find_unused=cfg.mode != "langforce",
                             bf16=cfg.bf16)
    training = TrainingState(
        cfg, policy, model,
        # after wrap: FSDP2's shards
        opt=torch.optim.AdamW(param_groups(policy, cfg), weight_decay=0.01),
        ema=copy.deepcopy(policy).requires_grad_(False) if cfg.ema else None,
        # the same on every rank: each draws the global batch
        gen=torch.Generator().manual_seed(cfg.seed))
    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    if resume and os.path.exists(ckpt_path):
        resume_from(training, ckpt_path, device)
    return training


def get_batch(data: dict, others: np.ndarray | None, training: TrainingState) -> tuple:
    """This rank's share of a global batch of cfg.batch_size demonstrations drawn with replacement:
    (x, ids, mask, agent, actions, other_ids) on the device, `other_ids` (the contrast's words) None
    without it."""
    cfg = training.cfg
    idx = torch.randint(0, len(data["task"]), (cfg.batch_size,), generator=training.gen).numpy()
    idx = distributed.share(idx, distributed.current())
    x, ids, mask, agent = to_model_inputs(data[cfg.obs][idx], data["instruction"][idx],
                                          data["agent"][idx], cfg.device)
    actions = torch.as_tensor(data["actions"][idx], device=cfg.device)
    return x, ids, mask, agent, actions, \
        None if others is None else torch.as_tensor(others[idx], device=cfg.device)


def clip_gradients(training: TrainingState, losses: dict, device: torch.device) -> dict:
    """Clip the gradient to norm 1 (under FSDP2 the norm over every shard); the logged terms, each
    the mean over the whole global batch, the same on every rank. A loss or a norm that is not
    finite stops the run here, before the optimizer step: NaN weights would fail far from their
    cause."""
    means = distributed.mean_over_ranks(torch.stack([v.detach().float().to(device)
                                                     for v in losses.values()]))
    terms = dict(zip(losses, means.unbind()))
    check_finite("loss", terms["total"], training, terms)
    grad_norm = torch.nn.utils.clip_grad_norm_(training.model.parameters(), 1.0)
    if hasattr(grad_norm, "full_tensor"):  # FSDP2: a replicated DTensor
        grad_norm = grad_norm.full_tensor()
    check_finite("gradient norm", grad_norm, training, terms)
    return terms


def after_step(training: TrainingState, terms: dict, out_dir: str, device: torch.device,
               log_every: int, ckpt_every: int, stop_after: int | None, t0: float) -> None:
    """What follows an optimizer step: the EMA, the logged sums, a log line (with a curve point
    every cfg.eval_every steps), the checkpoint, and Ctrl-C, which keeps every step done so far."""
    cfg, ckpt_path = training.cfg, os.path.join(out_dir, "checkpoint.pt")
    if training.ema is not None:
        update_ema(training.ema, training.model, training.step, cfg.ema)
    for k, v in terms.items():
        training.sums[k] = training.sums.get(k, 0.0) + v.item()
    on_curve = cfg.eval_every and training.step % cfg.eval_every == 0
    if training.step % log_every == 0 or training.step == cfg.steps or on_curve:
        n = training.step - (training.log[-1]["step"] if training.log else 0)
        training.log.append(dict(step=training.step,
                                 **{k: v / n for k, v in training.sums.items()}))
        training.sums = {}
        if on_curve:  # the learning curve
            training.log[-1]["id_success"] = curve_point(training, device)
        if training.step % (log_every * 20) == 0 and distributed.current().main:
            now = " ".join(f"{k} {v:.3f}" for k, v in training.log[-1].items() if k != "step")
            print(f"  {cfg.name} step {training.step}/{cfg.steps} {now} ({time.time() - t0:.0f}s)",
                  flush=True)
    if training.step % ckpt_every == 0 or training.step == cfg.steps or training.step == stop_after:
        save_checkpoint(training, ckpt_path, device)
    if pool.stop_requested() and training.step < min(cfg.steps, stop_after or cfg.steps):
        save_checkpoint(training, ckpt_path, device)
        raise pool.Interrupted(f"{cfg.name} at step {training.step} of {cfg.steps} ({ckpt_path})")


def train_policy(cfg: RunConfig, out_dir: str, resume: bool = False, stop_after: int | None = None,
                 log_every: int = 25, ckpt_every: int = 250) -> LangForcePolicy | None:
    """Post-train one policy, from pretrain.py's backbone where cfg.pretrain says so (pretrained
    once per backbone and cached). Checkpoints atomically; `resume` continues from the last one and
    ends exactly where an uninterrupted run ends. `stop_after` stops (and checkpoints) after that
    many steps, as an interruption would.

    Under torchrun (distributed.py) every rank calls this: each trains on its share of every global
    batch of cfg.batch_size, rank 0 alone writes and evaluates the curve points, and it alone gets
    the trained policy (with full weights under FSDP2); the other ranks get None."""
    device = torch.device(cfg.device)
    data = training_data(cfg)
    # the contrast's words
    others = other_instructions(data["instruction"], cfg) if cfg.cf_weight else None
    training, t0 = start(cfg, out_dir, resume, device), time.time()
    training.model.train()
    while training.step < min(cfg.steps, stop_after or cfg.steps):
        for g in training.opt.param_groups:
            g["lr"] = lr_at(training.step, cfg, g["peak"])
        x, ids, mask, agent, actions, other_ids = get_batch(data, others, training)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            losses = training.model(x, ids, mask, actions, state=agent, other_ids=other_ids)
        training.opt.zero_grad(set_to_none=True)
        losses["total"].backward()  # DDP and FSDP2 average the gradients over the ranks here
        terms = clip_gradients(training, losses, device)
        training.opt.step()
        training.step += 1
        after_step(training, terms, out_dir, device, log_every, ckpt_every, stop_after, t0)
    training.model.eval()
    trained = policy_to_evaluate(training, device)
    return None if trained is None else trained.eval()


# -----------------------------------------------------------------------------
# one run, and all the runs of a command

def run_one(job: tuple) -> dict | None:
    """Train (or resume) and evaluate one config (job: cfg, out_dir, resume) in its own directory;
    returns its metrics."""
    cfg, out_dir, resume = job
    torch.set_num_threads(1)
    metrics_path = os.path.join(out_dir, "metrics.json")
    if resume and os.path.exists(metrics_path):
        return folders.load_stored(metrics_path, cfg.saved())
    t0 = time.time()
    with distributed.rank0_first():  # rank 0 fills the data cache, the others read it
        training_data(cfg)  # generated (or read from the cache) here, to time it apart
    t_data = time.time()
    policy = train_policy(cfg, out_dir, resume=resume)
    t_train = time.time()
    # a rank other than 0 under torchrun: rank 0 evaluates and writes, whatever the world size
    if policy is None:
        distributed.barrier()
        return None
    log = torch.load(os.path.join(out_dir, "checkpoint.pt"), weights_only=True)["log"]
    # what kept_measures compares to
    pretrained = pretrain.pretrain_backbone(cfg) if pretrains(cfg) else None
    metrics = dict(config=cfg.saved(), log=log, **evaluate.all_measures(policy, cfg, pretrained),
                   fm_post_final=float(np.mean([e["fm_post"] for e in log[-4:]])))
    folders.save_json(metrics, metrics_path)
    # wall times apart from the metrics, which stay bit-identical for the same seed
    folders.save_json(dict(data=t_data - t0, train=t_train - t_data,
                           evaluate=time.time() - t_train), os.path.join(out_dir, "seconds.json"))
    why = report.divergence(metrics)
    print(f"  done {cfg.name} ({cfg.regime}, rho {cfg.rho:g}"
          f"{', pretrained' if cfg.pretrain else ''}) in "
          f"{time.time() - t0:.0f}s: ID choice {metrics['choice_train_words']:.2f}, words score "
          f"{metrics['words_score']:.2f} (the task choice with no cue and against the cue, "
          f"chance 0.5), ID success {metrics['id_success']:.2f}"
          + (f"; DIVERGED ({why}): left out of the means" if why else ""), flush=True)
    distributed.barrier()
    return metrics


def run_all(cfgs: list[RunConfig], out_dir: str, resume: bool, workers: int = 2,
            deadline: float | None = None) -> list[dict]:
    """Every config in its run folder, in parallel one-thread processes (pool.run_parallel), after
    the pretraining they share. Under torchrun (workers 1) all ranks train each run together, one
    run after the other; rank 0 gets the results, the others Nones. A run that diverged is None in
    the results (it was reported); after Ctrl-C, pool.Interrupted says what each run saved."""
    # rank 0 pretrains (or finds the cache), the others read its checkpoint; one backbone a
    # pretrain_seed (-1: all)
    with distributed.rank0_first():
        for seed in {c.pretrain_seed for c in cfgs if pretrains(c)}:
            pretrain.pretrain_backbone(next(c for c in cfgs
                                            if c.pretrain_seed == seed and pretrains(c)))
    d = distributed.current()
    if d.main:
        ranks = f" x {d.world} ranks" if d.world > 1 else ""
        print(f"{len(cfgs)} runs on {workers} worker(s){ranks}", flush=True)
    jobs = [(c, folders.run_folder(c, out_dir), resume) for c in cfgs]
    return pool.run_guarded(run_one, jobs, workers, deadline)


# -----------------------------------------------------------------------------
# the command

def main(argv=None):
    args = parse_args(argv, __doc__.split("\n\n")[0])
    data_dir = os.environ.get(toy_data.DATA_DIR)
    os.environ[toy_data.DATA_DIR] = args.data_dir  # read here and by the spawned workers
    try:
        with distributed.joined(args.base.device):  # the torchrun job, if any
            return main_rank(args, argv)
    finally:
        if data_dir is None:
            os.environ.pop(toy_data.DATA_DIR, None)
        else:
            os.environ[toy_data.DATA_DIR] = data_dir


def main_rank(args, argv) -> int | None:
    """The command on this rank: rank 0 holds the results folder's lock while the runs go."""
    if not distributed.current().main:
        return run_main(args)
    # the folder is this command's until it ends; checked again under the lock (a command may
    # have written it since the flags were read)
    try:
        with folders.Lock(args.out):
            if not args.resume:
                jobs = [(c.saved(), folders.run_folder(c, args.out)) for c in args.cfgs]
                folders.refuse_other_results(jobs, overwrite=args.overwrite)
            return run_main(args)
    except (folders.FolderError, pool.RunFault) as e:
        sys.exit(f"train.py: error: {e}")
    except pool.Interrupted as e:  # the lock is released: the --resume line can run at once
        given = [a for a in (sys.argv[1:] if argv is None else argv)
                 if a not in ("--resume", "--overwrite")]
        print(f"interrupted: {e}\n"
              f"to continue: python train.py {shlex.join(given + ['--resume'])}",
              file=sys.stderr, flush=True)
        return 130


def run_main(args) -> int | None:
    """Every run of the command line, then (on rank 0) the report, the plots and the filmstrip; 1 if
    a run diverged (the report holds the others)."""
    torch.set_num_threads(1)
    base, methods, out, t0 = args.base, args.methods.split(","), args.out, time.time()
    results = run_all(args.cfgs, out, args.resume, workers=args.workers)
    if not distributed.current().main:
        return
    # each reported as it stopped
    diverged = [c.name for c, r in zip(args.cfgs, results) if r is None]
    kept = [(c, r) for c, r in zip(args.cfgs, results) if r is not None]
    if not kept:
        print(f"every run diverged ({', '.join(diverged)}): nothing to report", file=sys.stderr)
        return 1
    cfgs, results = [c for c, _ in kept], [r for _, r in kept]
    # the filmstrip's
    methods = [m for m in methods if any(c.mode == m and c.seed == args.seed_list[0] for c in cfgs)]
    table = report.report(results, [folders.run_folder(c, out) for c in cfgs], out,
                          f"LangForce on the toy world: {args.name} data",
                          f"Regime {base.regime} (rho {base.rho})",
                          f"{base.steps} steps, {base.eval_episodes} episodes per split",
                          time.time() - t0)
    videos.show_episodes(base, methods, args.seed_list[0], out, args.video, load_policy)
    print(f"\n{table}\n\nwrote {out}/metrics.json, {out}/results.md and plots "
          f"({time.time() - t0:.0f} s)")
    if diverged:
        print(f"{len(diverged)} of {len(diverged) + len(results)} runs diverged and are left out: "
              f"{', '.join(diverged)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
