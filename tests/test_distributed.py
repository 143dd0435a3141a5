"""`ghost train` under torchrun: two gloo processes take the step one process takes, and a killed run resumes.

A small task without BatchNorm or augmentation (BatchNorm's statistics over each process's share of the
batch, and each rank's own augmentation, are the two ways N processes differ from one by design) runs in
a script under ``python -m torch.distributed.run --standalone``; the real CLI runs a stage the same way.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import REQUIRE_SHARED_DATA, SHARED_DATA

from ghost.train.distributed import Ranks, backend_for, training_device
from ghost.train.loop import read_checkpoint, train

pytestmark = pytest.mark.slow
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
SYNTH = SHARED_DATA / "synth-v1"

SCRIPT = '''
import sys, time
from pathlib import Path
import torch
from torch import nn
from ghost.train.distributed import join_from_environment, leave
from ghost.train.loop import TrainConfig, train


class LineTask:
    """Fit y = conv(x): 16 fixed frames, no augmentation, no BatchNorm."""

    def __init__(self, pause: float = 0.0) -> None:
        g = torch.Generator().manual_seed(5)
        self.x = torch.randn(16, 3, 8, 8, generator=g)
        self.y = torch.randn(16, 2, 6, 6, generator=g)
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.Tanh(), nn.Conv2d(4, 2, 1))
        self.trainable = {"net": self.net}
        self.num_items = 16
        self.pause = pause

    def to(self, device):
        self.net.to(device)
        self.x, self.y = self.x.to(device), self.y.to(device)

    def loss(self, indices, generator):
        time.sleep(self.pause)
        loss = ((self.net(self.x[indices]) - self.y[indices]) ** 2).mean()
        return loss, {"mse": float(loss.detach())}

    def validate(self):
        return {}


def config(steps: int) -> TrainConfig:
    return TrainConfig(epochs=4, batch_size=4, lr=1e-2, lr_min=1e-3, bf16=False, checkpoint_every=1, max_steps=steps)


if __name__ == "__main__":
    out, steps, pause, resume = Path(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4] == "resume"
    ranks = join_from_environment()
    train(LineTask(pause), config(steps), out, resume=resume, progress=False, ranks=ranks)
    leave(ranks)
'''


@pytest.fixture(scope="module")
def script(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("script") / "line_task.py"
    path.write_text(SCRIPT)
    return path


def _torchrun(script: Path, out: Path, steps: int, *, pause: float = 0.0, resume: bool = False) -> subprocess.Popen:
    args = [*TORCHRUN, str(script), str(out), str(steps), str(pause), "resume" if resume else "fresh"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                            start_new_session=True)  # fmt: skip


def _finish(run: subprocess.Popen) -> None:
    output, _ = run.communicate(timeout=300)
    assert run.returncode == 0, output[-3000:]


def _line_task_module(script: Path):
    spec = importlib.util.spec_from_file_location("line_task", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _weights(out: Path) -> dict[str, torch.Tensor]:
    scalars, tensors = read_checkpoint(out / "checkpoint")
    return {k: v for k, v in tensors.items() if k.startswith("model.")} | {"step": torch.tensor(scalars["step"])}


def test_two_processes_take_the_step_of_one_process_on_the_combined_batch(script, tmp_path):
    _finish(_torchrun(script, tmp_path / "two", 3))
    module = _line_task_module(script)
    task = module.LineTask()
    train(task, module.config(3), tmp_path / "one", progress=False, log=lambda _: None)
    two, one = _weights(tmp_path / "two"), _weights(tmp_path / "one")
    assert two.keys() == one.keys() and int(two["step"]) == 3
    for key in one:
        assert torch.allclose(two[key].float(), one[key].float(), atol=1e-6, rtol=1e-5), key
    # Rank 0 alone wrote: one checkpoint, one metrics line per epoch boundary reached.
    assert len(list((tmp_path / "two" / "checkpoint").glob("state-*.safetensors"))) == 1
    assert len((tmp_path / "two" / "metrics.csv").read_text().splitlines()) == 2  # header + the last step


def test_a_killed_run_resumes_to_the_weights_of_an_unbroken_one(script, tmp_path):
    _finish(_torchrun(script, tmp_path / "unbroken", 8))
    run = _torchrun(script, tmp_path / "killed", 8, pause=0.3)
    state = tmp_path / "killed" / "checkpoint" / "state.json"
    deadline = time.time() + 120
    while time.time() < deadline and not (state.is_file() and '"step": 3' in state.read_text()):
        time.sleep(0.05)
    os.killpg(run.pid, signal.SIGKILL)  # torchrun and both workers, at once
    run.wait()
    stopped = int(_weights(tmp_path / "killed")["step"])
    assert 3 <= stopped < 8
    _finish(_torchrun(script, tmp_path / "killed", 8, resume=True))
    resumed, unbroken = _weights(tmp_path / "killed"), _weights(tmp_path / "unbroken")
    for key in unbroken:
        assert torch.equal(resumed[key], unbroken[key]), key


@pytest.mark.skipif(not SYNTH.is_dir() and not REQUIRE_SHARED_DATA, reason=f"needs synth-v1 at {SYNTH}")
def test_ghost_train_runs_unchanged_under_torchrun(tmp_path):
    """The real command, a real stage on four synth-v1 frames, in two processes."""
    for split in ("train", "val"):
        for folder in (SYNTH / split).iterdir():
            if folder.is_dir():
                (tmp_path / split / folder.name).mkdir(parents=True)
                for path in sorted(folder.iterdir())[:4]:
                    shutil.copy(path, tmp_path / split / folder.name / path.name)
    out = tmp_path / "run"
    command = [*TORCHRUN, "-m", "ghost.cli", "train", "transdino", "--data", str(tmp_path / "train"),
               "--val", str(tmp_path / "val"), "--out", str(out), "--resolution", "32x32", "--epochs", "1",
               "--batch-size", "4", "--cache", str(tmp_path / "cache"), "--no-bf16"]  # fmt: skip
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    log = (out / "train.log").read_text()
    assert "2 processes (torchrun), backend gloo" in log and log.count("ghost train") == 1  # rank 0 alone logs
    assert (out / "transdino.safetensors").is_file() and '"processes": 2' in (out / "transdino.json").read_text()
    assert len((out / "metrics.csv").read_text().splitlines()) == 2


@pytest.mark.skipif(not SYNTH.is_dir() and not REQUIRE_SHARED_DATA, reason=f"needs synth-v1 at {SYNTH}")
def test_eval_shards_under_torchrun_merge_to_one_run(tmp_path):
    """The docs' recipe: `torchrun ... ghost eval --shard env`, then `ghost eval merge`, equals one run."""
    from test_evaluate import write_maps

    from ghost.data import open_dataset

    write_maps(tmp_path / "depth", [open_dataset(SYNTH / "val")[i] for i in range(3)])
    common = ["eval", "--data", str(SYNTH / "val"), "--limit", "3", "--depth", f"file:{tmp_path / 'depth'}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    sharded = subprocess.run([*TORCHRUN, "-m", "ghost.cli", *common, "--shard", "env", "--out", str(tmp_path / "s")],
                             capture_output=True, text=True, timeout=600, env=env)  # fmt: skip
    assert sharded.returncode == 0, sharded.stdout[-2000:] + sharded.stderr[-2000:]
    shards = sorted((tmp_path / "s").glob("shard-*-of-2"))
    assert [p.name for p in shards] == ["shard-0-of-2", "shard-1-of-2"]
    ghost = [sys.executable, "-m", "ghost.cli"]
    merged = subprocess.run([*ghost, "eval", "merge", *map(str, shards), "--out", str(tmp_path / "merged")],
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    assert merged.returncode == 0, merged.stderr
    one = subprocess.run([*ghost, *common, "--out", str(tmp_path / "one")], capture_output=True, timeout=600)
    assert one.returncode == 0
    for name in ("frames.csv", "stages.csv", "summary.json", "summary.md"):
        assert (tmp_path / "merged" / name).read_text() == (tmp_path / "one" / name).read_text(), name


def test_the_backend_follows_the_device():
    assert backend_for(torch.device("cpu")) == "gloo"
    assert backend_for(torch.device("cuda", 1)) == "nccl"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only machine's answers")
def test_without_cuda_auto_trains_on_the_cpu_and_cuda_is_refused_clearly(tmp_path, capsys):
    assert training_device("auto") == torch.device("cpu") == training_device("cpu")
    with pytest.raises(ValueError, match="sees no CUDA GPU"):
        training_device("cuda")
    with pytest.raises(ValueError, match="--device must be one of"):
        training_device("tpu")
    # The command says so before it reads any data.
    from ghost.cli import main

    code = main(["train", "transdino", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "run"),
                 "--device", "cuda"])  # fmt: skip
    assert code == 2 and "sees no CUDA GPU" in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_a_gpu_run_takes_the_steps_of_a_cpu_run(script, tmp_path, monkeypatch):
    """On a GPU the loop draws the same batches and makes the same updates, within float error, and
    its checkpoint holds CPU tensors."""
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # full fp32 convolutions, as on the CPU
    module = _line_task_module(script)
    weights = {}
    for device in ("cpu", "cuda"):
        train(module.LineTask(), module.config(3), tmp_path / device, progress=False, log=lambda _: None,
              ranks=Ranks(device=torch.device(device)))  # fmt: skip
        weights[device] = _weights(tmp_path / device)
    for key, value in weights["cpu"].items():
        assert weights["cuda"][key].device.type == "cpu"
        assert torch.allclose(weights["cuda"][key].float(), value.float(), atol=1e-5), key
