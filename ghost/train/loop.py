"""The generic training loop shared by every stage: cosine LR, AdamW, bf16 autocast, CSV, checkpoints, resume.

Reproducibility without pickled RNG objects: the order of frames in epoch e is a permutation drawn
from a generator seeded with (seed, e), and the augmentation of step s from one seeded with
(seed, s). A run resumed at step s therefore sees exactly the batches the uninterrupted run would
have seen; with the model, optimizer and torch RNG state restored, it continues bit-exactly.

Checkpoints (``OUT/checkpoint/``): ``state-<step>.safetensors`` holds every tensor
(``model.<module>.<key>``, ``optim.<param index>.<key>``, ``rng.torch``, on a GPU also ``rng.cuda``,
and under torchrun ``rng.torch.<rank>`` and ``rng.cuda.<rank>``), ``state.json`` every scalar (step,
epoch, optimizer hyper-parameters, the running loss, the training config) and the name of that
tensor file. state.json is replaced last and atomically, so a run killed at any moment leaves a
complete checkpoint. Nothing is pickled.

Under ``torchrun --nproc-per-node N`` (``ghost.train.distributed``) the same loop runs in N processes:
``--batch-size`` stays the whole step's batch, ``EpochSampler`` (a DistributedSampler over the epoch
order above) gives rank r every N-th frame of it, DistributedDataParallel averages the gradients, and
rank r draws its augmentation and torch RNG from seed + r. So N processes take the steps one process
takes, on the same frames; only the random augmentation and BatchNorm's batch statistics (over each
process's share of the batch) differ.

The networks train on ``ranks.device`` (a GPU, or the CPU): the task puts its networks and its
batches there (``Task.to``); augmentation and the frame order are drawn on the CPU either way, so a
GPU run sees the same batches as a CPU run. Checkpoints hold CPU tensors and load onto either.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DistributedSampler

from ghost.train.distributed import ALONE, Ranks, gather_rng_states, mean_over_ranks, restore_rng_states

CHECKPOINT_DIR = "checkpoint"
METRICS_CSV = "metrics.csv"


@dataclass
class TrainConfig:
    """The paper's optimisation by default: cosine decay from 1e-3 to 1e-4, batch 8."""

    epochs: int = 10
    batch_size: int = 8
    lr: float = 1e-3
    lr_min: float = 1e-4
    weight_decay: float = 1e-4
    seed: int = 0
    bf16: bool = True
    checkpoint_every: int = 200
    max_steps: int | None = None  # stop early (e.g. tests); the schedule still spans all epochs
    grad_clip: float | None = 1.0


class Task(Protocol):
    """What a stage gives the loop.

    trainable: the modules the optimizer updates (name -> module); checkpointed.
    frozen: modules used but not updated (e.g. the frozen backbone); not checkpointed.
    num_items: frames (or images) in the training set.
    to(device): put the networks (trainable and frozen) and the batches ``loss`` and ``validate``
        build on ``device``; called once, before the optimizer is made.
    loss(indices, generator) -> (loss, logs): one batch's loss; draws augmentation from ``generator``
        (a CPU generator; ``indices`` a CPU tensor).
    validate() -> metrics: run on the validation data in eval mode.
    """

    trainable: dict[str, nn.Module]
    num_items: int

    def to(self, device: torch.device) -> None: ...

    def loss(self, indices: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]: ...

    def validate(self) -> dict[str, float]: ...


def cosine_lr(step: int, total: int, lr: float, lr_min: float) -> float:
    progress = min(step / max(total, 1), 1.0)
    return lr_min + 0.5 * (lr - lr_min) * (1 + math.cos(math.pi * progress))


def _generator(*seed: int) -> torch.Generator:
    g = torch.Generator()
    value = 0
    for s in seed:
        value = (value * 1_000_003 + int(s) + 1) % (2**63 - 1)
    g.manual_seed(value)
    return g


def epoch_order(seed: int, epoch: int, n: int) -> torch.Tensor:
    return torch.randperm(n, generator=_generator(seed, epoch, 7))


class EpochSampler(DistributedSampler):
    """``epoch_order`` shared among the processes: rank r takes frames r, r + N, r + 2N, ... of it.

    The ranks' k-th batches of b frames are then together frames kNb .. (k+1)Nb - 1 of the order: the
    k-th batch of one process with batch Nb. With one process this is ``epoch_order`` itself.
    """

    def __init__(self, num_items: int, ranks: Ranks, seed: int) -> None:
        super().__init__(range(num_items), num_replicas=ranks.world, rank=ranks.rank, shuffle=True, seed=seed,
                         drop_last=True)  # fmt: skip

    def __iter__(self):
        order = epoch_order(self.seed, self.epoch, len(self.dataset))[: self.total_size]
        return iter(order[self.rank :: self.num_replicas].tolist())


class _StepModule(nn.Module):
    """A task's trainable networks as one module whose forward is the task's loss: what DDP wraps, so
    that it sees every step's forward and averages the gradients of every network the task trains."""

    def __init__(self, task: Task) -> None:
        super().__init__()
        self.networks = nn.ModuleDict(task.trainable)
        self.task = task

    def forward(self, indices: torch.Tensor, generator: torch.Generator):
        return self.task.loss(indices, generator)


def _parameters(task: Task) -> list[nn.Parameter]:
    return [p for name in sorted(task.trainable) for p in task.trainable[name].parameters() if p.requires_grad]


def save_checkpoint(
    folder: Path,
    task: Task,
    optimizer: torch.optim.Optimizer,
    scalars: dict[str, Any],
    rng_states: list[dict[str, torch.Tensor]] | None = None,
) -> None:
    """Write the checkpoint (see the module docstring); ``rng_states``: every rank's
    (``distributed.rng_states``), rank 0 first; by default this process's CPU generator."""
    folder.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    for name, module in task.trainable.items():
        for key, value in module.state_dict().items():
            tensors[f"model.{name}.{key}"] = value.detach().cpu().contiguous().clone()
    state = optimizer.state_dict()
    for index, entry in state["state"].items():
        for key, value in entry.items():
            tensors[f"optim.{index}.{key}"] = torch.as_tensor(value).detach().cpu().contiguous().clone()
    for rank, states in enumerate(rng_states or [{"torch": torch.get_rng_state()}]):
        for kind, rng in states.items():
            tensors[f"rng.{kind}" if rank == 0 else f"rng.{kind}.{rank}"] = rng
    groups = [{k: v for k, v in g.items()} for g in state["param_groups"]]
    name = f"state-{scalars['step']:08d}.safetensors"
    save_file(tensors, str(folder / name))
    # The networks' configs, so `ghost train export` rebuilds the same shapes (presets may be overridden).
    configs = {
        name: dataclasses.asdict(m.config)
        for name, m in task.trainable.items()
        if dataclasses.is_dataclass(getattr(m, "config", None))
    }
    record = {**scalars, "tensors": name, "param_groups": groups, "networks": configs}
    (folder / "state.json.tmp").write_text(json.dumps(record, indent=2))
    (folder / "state.json.tmp").replace(folder / "state.json")  # from here on the checkpoint is this one
    for old in folder.glob("state*.safetensors"):
        if old.name != name:
            old.unlink()


def read_checkpoint(folder: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(state.json's scalars, the tensors of the file it names) of a checkpoint folder."""
    scalars = json.loads((folder / "state.json").read_text())
    return scalars, load_file(str(folder / scalars.pop("tensors", "state.safetensors")))


def load_checkpoint(folder: Path, task: Task, optimizer: torch.optim.Optimizer, ranks: Ranks = ALONE) -> dict[str, Any]:
    scalars, tensors = read_checkpoint(folder)
    for name, module in task.trainable.items():
        prefix = f"model.{name}."
        module.load_state_dict({k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}, strict=True)
    optim_state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, index, name = key.split(".", 2)
            optim_state.setdefault(int(index), {})[name] = value
    # The optimizer moves its state onto its parameters' device.
    optimizer.load_state_dict({"state": optim_state, "param_groups": scalars.pop("param_groups")})
    scalars.pop("networks", None)
    states = {}
    for kind in ("torch", "cuda"):
        state = tensors.get(f"rng.{kind}.{ranks.rank}", tensors.get(f"rng.{kind}"))
        if state is not None:
            states[kind] = state
    restore_rng_states(states, ranks.device)
    return scalars


def _resume(ckpt: Path, task: Task, optimizer, log: Callable[[str], None], total: int, ranks: Ranks):
    """(step, wall time so far, running loss) of the checkpoint in ``ckpt``, loaded into task and
    optimizer; a fresh start when there is none."""
    if not (ckpt / "state.json").is_file():
        log(f"nothing to resume in {ckpt}; starting from scratch")
        return 0, 0.0, None
    scalars = load_checkpoint(ckpt, task, optimizer, ranks)
    log(f"resumed from {ckpt} at step {scalars['step']}/{total}")
    return scalars["step"], scalars["wall_time_s"], scalars.get("running_loss")


def _optimisation_step(step_module: nn.Module, optimizer, params, config: TrainConfig, indices, lr: float,
                       step: int, ranks: Ranks):  # fmt: skip
    """One AdamW step on the batch ``indices`` at learning rate ``lr``; returns (loss, the loss terms)."""
    for group in optimizer.param_groups:
        group["lr"] = lr
    with torch.autocast(ranks.device.type, dtype=torch.bfloat16, enabled=config.bf16):
        loss, logs = step_module(indices, _generator(config.seed + ranks.rank, step, 11))
    optimizer.zero_grad(set_to_none=True)
    loss.float().backward()
    if config.grad_clip:
        nn.utils.clip_grad_norm_(params, config.grad_clip)
    optimizer.step()
    return float(loss.detach()), logs


def _validate(task: Task) -> dict[str, float]:
    """The task's validation metrics, its networks in eval mode meanwhile."""
    for module in task.trainable.values():
        module.eval()
    with torch.inference_mode():
        metrics = task.validate()
    for module in task.trainable.values():
        module.train()
    return metrics


def _progress_bar(stop: int, step: int):
    from tqdm import tqdm

    return tqdm(total=stop, initial=step, dynamic_ncols=True, mininterval=1.0 if sys.stderr.isatty() else 30.0)


def _end_epoch(task: Task, row: dict[str, Any], csv_path: Path, log: Callable[[str], None], on_epoch_end) -> None:
    """Validate, and put the epoch's line in metrics.csv, the log and ``on_epoch_end``."""
    row = {**row, **_validate(task)}
    _append_row(csv_path, row)
    log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    if on_epoch_end is not None:
        on_epoch_end(row["step"], row)


def _append_row(csv_path: Path, row: dict[str, Any]) -> None:
    new = not csv_path.is_file()
    with csv_path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def train(
    task: Task,
    config: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    log: Callable[[str], None] = print,
    on_epoch_end: Callable[[int, dict[str, float]], None] | None = None,
    progress: bool = True,
    ranks: Ranks = ALONE,
) -> dict[str, Any]:
    """Train ``task`` and write ``OUT/metrics.csv`` and ``OUT/checkpoint/``; returns a summary.

    ``ranks``: this process's place under torchrun (``ghost.train.distributed``); only rank 0 logs,
    validates and writes.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if config.batch_size % ranks.world:
        raise ValueError(f"--batch-size {config.batch_size} does not split over {ranks.world} processes")
    local_batch = config.batch_size // ranks.world
    log = log if ranks.main else (lambda _: None)
    torch.manual_seed(config.seed + ranks.rank)  # seeds the CUDA generators too
    task.to(ranks.device)
    params = _parameters(task)
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = task.num_items // config.batch_size
    total = steps_per_epoch * config.epochs
    ckpt = out / CHECKPOINT_DIR
    step, wall_before, running = _resume(ckpt, task, optimizer, log, total, ranks) if resume else (0, 0.0, None)
    step_module = _StepModule(task)
    if ranks.world > 1:  # after the resume: DDP starts every rank from rank 0's weights
        # Some stages hold parameters their loss does not reach (TransDINO does): DDP must look for them
        # each step rather than wait for gradients that never come. No device_ids, also on a GPU: the
        # module is already there, and DDP would otherwise move the CPU frame indices onto it.
        step_module = DistributedDataParallel(step_module, find_unused_parameters=True)
    sampler = EpochSampler(task.num_items, ranks, config.seed)
    csv_path = out / METRICS_CSV
    start = time.time()
    stop = total if config.max_steps is None else min(total, config.max_steps)
    bar = _progress_bar(stop, step) if progress and ranks.main else None

    def scalars_now() -> dict[str, Any]:
        wall = wall_before + time.time() - start
        return {"step": step, "epoch": step // max(steps_per_epoch, 1), "wall_time_s": wall,
                "running_loss": running, "config": dataclasses.asdict(config)}  # fmt: skip

    for module in task.trainable.values():
        module.train()
    order, order_epoch = None, None
    while step < stop:
        epoch, within = divmod(step, steps_per_epoch)
        if epoch != order_epoch:
            sampler.set_epoch(epoch)
            order, order_epoch = torch.tensor(list(sampler)), epoch
        indices = order[within * local_batch : (within + 1) * local_batch]
        lr = cosine_lr(step, total, config.lr, config.lr_min)
        value, logs = _optimisation_step(step_module, optimizer, params, config, indices, lr, step, ranks)
        value = mean_over_ranks(value, ranks)
        step += 1
        running = value if running is None or not math.isfinite(running) else 0.98 * running + 0.02 * value
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{running:.4f}", lr=f"{lr:.2e}", refresh=False)
        if step % config.checkpoint_every == 0 or step == stop:
            rng_states = gather_rng_states(ranks)  # every rank takes part; rank 0 writes
            if ranks.main:
                save_checkpoint(ckpt, task, optimizer, scalars_now(), rng_states)
        if ranks.main and (step % steps_per_epoch == 0 or step == stop):
            row = {"epoch": step / steps_per_epoch, "step": step, "lr": lr, "train_loss": running,
                   "wall_time_s": round(wall_before + time.time() - start, 1), **logs}  # fmt: skip
            _end_epoch(task, row, csv_path, log, on_epoch_end)
    if bar is not None:
        bar.close()
    return scalars_now()
