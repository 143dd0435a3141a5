"""`ghost train` in several processes: torchrun's environment -> a process group, and who does what.

Under ``torchrun --nproc-per-node N`` (WORLD_SIZE > 1) every process joins one process group; alone,
nothing is initialised and the run is the single-process one. Each process trains on one device
(``training_device``): its own GPU (``cuda:LOCAL_RANK``) when CUDA is there, else the CPU. The backend
follows the device (``backend_for``): nccl for GPUs, gloo, torch's CPU backend, for the CPU.

Rank 0 is the main process: it alone logs, validates, writes the CSV, the checkpoints and the exported
weights. The others wait for it where they read what it writes (``barrier``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import torch
import torch.distributed as dist

DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes, and the device it trains on."""

    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


ALONE = Ranks()  # one process on the CPU: the default everywhere


def training_device(requested: str = "auto") -> torch.device:
    """The device ``--device`` names for this process: ``auto`` is this process's GPU when CUDA is
    available (torchrun's LOCAL_RANK picks which), else the CPU."""
    if requested not in DEVICES:
        raise ValueError(f"--device must be one of {', '.join(DEVICES)}, not {requested!r}")
    if requested == "cpu" or (requested == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError("--device cuda: this torch sees no CUDA GPU (a CPU build, or no driver); use --device cpu")
    index = int(os.environ.get("LOCAL_RANK", "0"))
    if index >= torch.cuda.device_count():
        raise ValueError(f"process {index} on this node has no GPU of its own: {torch.cuda.device_count()} visible")
    return torch.device("cuda", index)


def backend_for(device: torch.device) -> str:
    """nccl reduces CUDA tensors, gloo CPU ones."""
    return "nccl" if device.type == "cuda" else "gloo"


def join_from_environment(requested: str = "auto") -> Ranks:
    """Join torchrun's process group (RANK, WORLD_SIZE, MASTER_ADDR/PORT in the environment), if any,
    on the device ``requested`` resolves to (``training_device``)."""
    device = training_device(requested)
    if device.type == "cuda":
        torch.cuda.set_device(device)  # before the group: nccl binds each process to its current GPU
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks(device=device)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend_for(device))
    return Ranks(dist.get_rank(), dist.get_world_size(), device)


def barrier(ranks: Ranks) -> None:
    if ranks.world > 1:
        dist.barrier()


def mean_over_ranks(value: float, ranks: Ranks) -> float:
    """The mean of one number over the processes (the logged loss of a step's whole batch)."""
    if ranks.world == 1:
        return value
    total = torch.tensor([value], dtype=torch.float64, device=ranks.device)
    dist.all_reduce(total)
    return float(total) / ranks.world


def rng_states(device: torch.device) -> dict[str, torch.Tensor]:
    """This process's RNG states: torch's CPU generator and, on a GPU, its CUDA generator."""
    states = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        states["cuda"] = torch.cuda.get_rng_state(device)
    return states


def gather_rng_states(ranks: Ranks) -> list[dict[str, torch.Tensor]]:
    """Every process's ``rng_states``, in rank order (rank 0 saves them all in the checkpoint)."""
    mine = rng_states(ranks.device)
    if ranks.world == 1:
        return [mine]
    gathered: list[dict[str, torch.Tensor]] = [{} for _ in range(ranks.world)]
    for name, state in mine.items():
        # Collectives run on the backend's device (nccl: the GPU); the states are uint8 byte tensors.
        local = state.to(ranks.device)
        parts = [torch.empty_like(local) for _ in range(ranks.world)]
        dist.all_gather(parts, local)
        for rank, part in enumerate(parts):
            gathered[rank][name] = part.cpu()
    return gathered


def restore_rng_states(states: dict[str, torch.Tensor], device: torch.device) -> None:
    torch.set_rng_state(states["torch"])
    if device.type == "cuda" and "cuda" in states:
        torch.cuda.set_rng_state(states["cuda"], device)


def leave(ranks: Ranks) -> None:
    """Leave the process group once every process is done with it (none is torn down mid-collective)."""
    if ranks.world > 1 and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
