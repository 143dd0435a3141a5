"""`ghost train` in several processes: torchrun's environment -> a process group, and who does what.

Under ``torchrun --nproc-per-node N`` (WORLD_SIZE > 1) every process joins one process group; alone,
nothing is initialised and the run is the single-process one. The backend is gloo: the stages train on
the CPU (their batches, upstream networks and autocast are CPU tensors), and gloo is torch's CPU
backend; nccl reduces CUDA tensors only, so it is the backend once the stages run on GPUs.

Rank 0 is the main process: it alone logs, validates, writes the CSV, the checkpoints and the exported
weights. The others wait for it where they read what it writes (``barrier``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

BACKEND = "gloo"


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


ALONE = Ranks()  # one process: the default everywhere


def join_from_environment() -> Ranks:
    """Join torchrun's process group (RANK, WORLD_SIZE, MASTER_ADDR/PORT in the environment), if any."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks()
    if not dist.is_initialized():
        dist.init_process_group(backend=BACKEND)
    return Ranks(dist.get_rank(), dist.get_world_size())


def barrier(ranks: Ranks) -> None:
    if ranks.world > 1:
        dist.barrier()


def mean_over_ranks(value: float, ranks: Ranks) -> float:
    """The mean of one number over the processes (the logged loss of a step's whole batch)."""
    if ranks.world == 1:
        return value
    total = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(total)
    return float(total) / ranks.world


def gather_rng_states(ranks: Ranks) -> list[torch.Tensor]:
    """Every process's torch RNG state, in rank order (rank 0 saves them all in the checkpoint)."""
    state = torch.get_rng_state()
    if ranks.world == 1:
        return [state]
    states = [torch.empty_like(state) for _ in range(ranks.world)]
    dist.all_gather(states, state)
    return states


def leave(ranks: Ranks) -> None:
    """Leave the process group once every process is done with it (none is torn down mid-collective)."""
    if ranks.world > 1 and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
