"""`ghost train STAGE` and `ghost train assemble`: the command lines that made the shipped weights.

Every run writes ``OUT/metrics.csv`` (validation after each epoch), ``OUT/checkpoint/`` (every
``--checkpoint-every`` steps; ``--resume`` continues from it), ``OUT/train.log`` and the stage's
final weights (``OUT/<stage>.safetensors`` + ``OUT/<stage>.json``, or the mono-lite directory).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

DEFAULT_CACHE = Path(".cache") / "ghost-train"
STAGES = ("transdino", "transdecomp", "dafnet", "geosemtransnet", "mono")


def _size(text: str) -> tuple[int, int]:
    """'WxH' -> (H, W)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 256x192, got {text!r}") from error
    if w % 32 or h % 32:
        raise argparse.ArgumentTypeError(f"width and height must be multiples of 32, got {text!r}")
    return h, w


def _config_item(text: str) -> tuple[str, object]:
    """'field=JSON' -> (field, value); a bare word that is not JSON stays a string."""
    field, sep, value = text.partition("=")
    if not sep or not field:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE such as decoder_convs=2, got {text!r}")
    try:
        return field, json.loads(value)
    except json.JSONDecodeError:
        return field, value


def add_train_arguments(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser("train", help="train one GHOST stage or mono-lite; assemble the weights")
    stages = train.add_subparsers(dest="stage", required=True)
    for stage in STAGES:
        p = stages.add_parser(stage, help=f"train {stage}")
        _add_run_arguments(p)
        _add_start_arguments(p, stage)
        _add_augmentation_arguments(p, stage)
        p.set_defaults(handler=cmd_train)
    _add_tool_commands(stages)


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    """Data, schedule and bookkeeping, the same for every stage."""
    p.add_argument(
        "--data",
        type=Path,
        action="append",
        required=True,
        help="training split (repeatable: e.g. synth-v1/train and synth-v1/train-env)",
    )
    p.add_argument("--val", type=Path, help="validation split (default: DATA/../val)")
    p.add_argument("--every", type=int, default=1, metavar="N",
                   help="ClearPose: keep every N-th frame of each scene (the paper's subset: 500)")  # fmt: skip
    p.add_argument("--out", type=Path, help="the run's folder (or give it to --resume)")
    p.add_argument("--size", choices=("lite", "full"), default="lite")
    p.add_argument(
        "--resolution", type=_size, default=(256, 256), metavar="WxH", help="training input size (paper: 256x256)"
    )
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-min", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=200)
    p.add_argument("--max-steps", type=int, help="stop after this many steps (the schedule still spans --epochs)")
    p.add_argument("--resume", nargs="?", const=True, default=False, type=Path, metavar="RUN_DIR",
                   help="continue from the last checkpoint of RUN_DIR (default: --out)")  # fmt: skip
    p.add_argument("--no-bf16", dest="bf16", action="store_false", help="train in fp32 (default: bf16 autocast)")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="where the networks train; auto: this process's GPU if there is one, else the CPU")  # fmt: skip
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="decoded-dataset cache folder")
    p.add_argument("--val-limit", type=int, help="validate on the first N frames only")
    p.add_argument("--rerun", type=Path, help="also log the validation curves to this .rrd recording")


def _add_start_arguments(p: argparse.ArgumentParser, stage: str) -> None:
    """What a run starts from: earlier runs, initial weights, the inputs' source and the config."""
    if stage == "mono":
        p.add_argument("--init", type=Path, help="start from this mono-lite weights directory (fine-tuning)")
        p.add_argument(
            "--object-weight",
            type=float,
            default=1.0,
            help="loss weight of the painted objects' pixels relative to the rest",
        )
        p.add_argument(
            "--normal-weight",
            type=float,
            default=0.0,
            help="weight of the normal term: 1 - cos between the normals of the predicted and the true "
            "depth (default 0: off)",
        )
        p.add_argument(
            "--scale-weight",
            type=float,
            default=0.0,
            help="weight of the scale term: each frame's mean log depth error, in absolute value (default 0: off)",
        )
    if stage != "mono":
        p.add_argument(
            "--backbone",
            type=Path,
            help="a trained transdino run folder or weights directory: its frozen backbone (and, for --inputs "
            "predicted, its masks); or a `ghost convert`-ed EfficientNet-Lite file: ImageNet's, frozen, in "
            "DINOv3's role",
        )
        p.add_argument(
            "--inputs",
            choices=("gt", "predicted"),
            default="gt",
            help="train on ground-truth inputs (default) or on the predictions of --weights' earlier stages",
        )
        p.add_argument("--transdecomp-run", type=Path, help="a trained transdecomp run folder (alpha and F inputs)")
        p.add_argument("--dafnet-run", type=Path, help="a trained dafnet run folder (normals, for --inputs predicted)")
        p.add_argument(
            "--init", type=Path, help="start from this run folder's or weights directory's weights (fine-tuning)"
        )
        p.add_argument(
            "--min-crop",
            type=float,
            default=0.75,
            help="smallest random crop side, as a fraction of the frame (1 = no cropping)",
        )
    p.add_argument(
        "--config",
        type=_config_item,
        action="append",
        metavar="FIELD=JSON",
        help="override one field of the stage's preset config, e.g. resnet_depths=[2,2,2,2] (repeatable)",
    )


def _add_augmentation_arguments(p: argparse.ArgumentParser, stage: str) -> None:
    """How the training frames are shown, and the stage-specific extra loss terms."""
    p.add_argument(
        "--max-aspect",
        type=float,
        metavar="W/H",
        help="draw each crop's aspect between the resolution's and this one (1.78: 16:9 photos "
        "squeezed to the model size, as the pipeline does) (default: the resolution's)",
    )
    p.add_argument(
        "--camera",
        action="store_true",
        help="pass every training image through a camera model (blur, sensor noise, JPEG) applied "
        "to every pixel alike (ghost.train.augment.CameraModel)",
    )
    p.add_argument(
        "--camera-white-balance",
        type=float,
        default=0.0,
        metavar="W",
        help="with --camera: scale each frame's red and blue by gains in [1 - W, 1 + W], as auto white "
        "balance leaves a photo (0 = off)",
    )
    p.add_argument(
        "--camera-exposure",
        type=float,
        default=0.0,
        metavar="STOPS",
        help="with --camera: scale each frame by 2**u, u in [-STOPS, STOPS], as auto exposure leaves a photo (0 = off)",
    )
    if stage == "mono":
        p.add_argument(
            "--letterbox",
            action="store_true",
            help="keep each crop's aspect (with --max-aspect), resized to the resolution's width and "
            "padded at the bottom, as the adapter runs a photo wider than 4:3 (default: squeezed)",
        )
    if stage != "mono":
        p.add_argument(
            "--denoise",
            type=float,
            default=0.0,
            metavar="H",
            help="denoise the training frames once by non-local means of this strength in 8-bit levels "
            "(0 = off), taking out the renders' Monte Carlo grain",
        )
        p.add_argument(
            "--render-grain",
            type=float,
            default=0.0,
            metavar="P",
            help="with --denoise: give this fraction of the training frames the grain the denoiser took "
            "out of the glass, on every pixel alike (0 = off), so that grain is no cue either way",
        )
    if stage == "transdino":
        p.add_argument(
            "--bce-weight",
            type=float,
            default=0.0,
            help="weight of an extra binary cross-entropy term (0 = the paper's Dice + IoU)",
        )
        p.add_argument(
            "--background-negatives",
            type=float,
            default=0.0,
            metavar="FRACTION",
            help="show this fraction of the frames as their glass-free background with an empty mask "
            "(0 = the paper's recipe)",
        )
        p.add_argument(
            "--blur-sigma",
            type=float,
            default=0.0,
            metavar="PIXELS",
            help="blur each training frame by a Gaussian of sigma drawn from [0, PIXELS], so that the "
            "renders' Monte Carlo noise is no cue for glass (0 = no blur)",
        )
    if stage == "geosemtransnet":
        p.add_argument(
            "--opaque-weight",
            type=float,
            default=0.0,
            help="weight of the extra L1 term towards opaque-rgb-imgs (0 = the paper's objective; "
            "the embedded GHOST-lite uses 30, see its model card)",
        )


def _add_tool_commands(stages: argparse._SubParsersAction) -> None:
    """``ghost train export``, ``assemble`` and ``average``."""
    exp = stages.add_parser(
        "export", help="write a run's stage weights from its latest checkpoint (e.g. an interrupted run)"
    )
    exp.add_argument("stage", choices=STAGES)
    exp.add_argument("--run", type=Path, required=True, help="the run folder (holding checkpoint/)")
    exp.add_argument(
        "--resolution",
        type=_size,
        default=(96, 128),
        metavar="WxH",
        help="for checkpoints without saved configs: the run's training resolution "
        "(mono-lite's input width; default 128x96)",
    )
    exp.set_defaults(handler=cmd_export)
    asm = stages.add_parser("assemble", help="build a GHOST weights directory from per-stage run folders")
    for stage in STAGES[:4]:
        asm.add_argument(f"--{stage}", type=Path, required=True, help=f"the {stage} run folder")
    asm.add_argument("--out", type=Path, required=True)
    asm.add_argument("--fp16", action="store_true", help="store the weights as float16")
    asm.add_argument(
        "--mask-size",
        type=_size,
        metavar="WxH",
        help="the size TransDINO runs at in the pipeline (default: its run's training resolution)",
    )
    asm.add_argument(
        "--mirror-mask",
        action="store_true",
        help="record in the manifest that the pipeline averages TransDINO with its run on the mirrored image",
    )
    asm.add_argument(
        "--mask-threshold", type=float, help="TransDINO's probability above which a pixel is glass (default 0.5)"
    )
    asm.add_argument(
        "--grey-texture",
        action="store_true",
        help="record in the manifest that the composite takes GeoSemTransNet's texture as its luma (grey)",
    )
    asm.set_defaults(handler=cmd_assemble)
    avg = stages.add_parser("average", help="a run folder whose network is the mean of several runs' weights")
    avg.add_argument("--stage", choices=STAGES, required=True)
    avg.add_argument(
        "runs", type=Path, nargs="+", help="run folders (or weights directories) fine-tuned from one start"
    )
    avg.add_argument("--out", type=Path, required=True)
    avg.set_defaults(handler=cmd_average)


def _setup_error(error: Exception) -> int:
    """The library's message for runs or options that cannot work together, as the command's error."""
    print(f"ghost train: {error}", file=sys.stderr)
    return 2


def _load_caches(paths: list[Path], size: tuple[int, int], cache: Path, every: int = 1):
    from ghost.train.cache import build_cache, concat_caches

    return concat_caches([build_cache(p, size, cache, every=every) for p in paths])


def _main_log(out: Path, main: bool):
    """A log function that prints and appends to OUT/train.log in the main process, and is silent elsewhere."""
    if not main:
        return lambda message: None
    log_file = (out / "train.log").open("a")

    def log(message: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        print(line, flush=True)
        log_file.write(line + "\n")
        log_file.flush()

    return log


def cmd_train(args: argparse.Namespace) -> int:
    import torch

    from ghost.train.distributed import backend_for, barrier, join_from_environment, leave
    from ghost.train.loop import TrainConfig, train

    if args.threads:
        torch.set_num_threads(args.threads)
    if isinstance(args.resume, Path):
        if args.out is not None and args.out.resolve() != args.resume.resolve():
            return _setup_error(ValueError(f"--resume {args.resume} and --out {args.out} name different runs"))
        args.out = args.resume
    if args.out is None:
        return _setup_error(ValueError("give the run's folder: --out DIR (or --resume DIR)"))
    try:
        ranks = join_from_environment(args.device)  # under torchrun: this process's rank among WORLD_SIZE
    except ValueError as error:
        return _setup_error(error)
    args.out.mkdir(parents=True, exist_ok=True)
    log = _main_log(args.out, ranks.main)
    log("ghost train " + " ".join(sys.argv[3:] if sys.argv[1:3] == ["train", args.stage] else sys.argv[1:]))
    if ranks.world > 1:
        log(
            f"{ranks.world} processes (torchrun), backend {backend_for(ranks.device)}; "
            f"batch {args.batch_size} split over them"
        )
    log(f"training on {ranks.device}" + (" (rank 0; each process on its own)" if ranks.world > 1 else ""))
    val_path = args.val or args.data[0].parent / "val"
    native = (192, 256)  # synth-v1's frames; augmentation crops from these
    t0 = time.time()
    if not ranks.main:
        barrier(ranks)  # rank 0 builds the caches first; the others then read them
    train_cache = _load_caches(args.data, native, args.cache, args.every)
    val_cache = _load_caches([val_path], native, args.cache, args.every)
    if ranks.main:
        barrier(ranks)
    log(
        f"data: {train_cache['rgb'].shape[0]} training frames, {val_cache['rgb'].shape[0]} validation frames "
        f"({time.time() - t0:.1f} s to load)"
    )
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        lr_min=args.lr_min,
        seed=args.seed,
        bf16=args.bf16,
        checkpoint_every=args.checkpoint_every,
        max_steps=args.max_steps,
    )
    torch.manual_seed(args.seed)
    try:
        task = _make_task(args, train_cache, val_cache)
    except ValueError as error:
        return _setup_error(error)
    params = [p for m in task.trainable.values() for p in m.parameters()]
    trainable = sum(p.numel() for p in params if p.requires_grad)  # frozen encoder layers excluded
    log(
        f"stage {args.stage}: {sum(p.numel() for p in params) / 1e6:.3f} M parameters, "
        f"{trainable / 1e6:.3f} M trainable, resolution {args.resolution[1]}x{args.resolution[0]}"
    )
    recorder = _rerun_recorder(args.rerun, args.stage) if args.rerun and ranks.main else None
    summary = train(task, config, args.out, resume=bool(args.resume), log=log, on_epoch_end=recorder, ranks=ranks)
    if ranks.main:
        provenance = {**_provenance(args, summary, val_path), "processes": ranks.world, "device": ranks.device.type}
        task.export(args.out, provenance)
        log(f"done: {summary['step']} steps in {summary['wall_time_s']:.0f} s; weights in {args.out}")
    leave(ranks)
    return 0


def _provenance(args: argparse.Namespace, summary: dict, val_path: Path) -> dict:
    """What the exported weights record about the run that made them."""
    provenance = {
        "trained": True,
        "stage": args.stage,
        "data": [str(p) for p in args.data],
        "val": str(val_path),
        "steps": summary["step"],
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "resolution": [args.resolution[0], args.resolution[1]],
        "seed": args.seed,
        "wall_time_s": round(summary["wall_time_s"], 1),
        "lr": [args.lr, args.lr_min],
        "bf16": args.bf16,
    }
    # The options that make this run differ from the paper's recipe, so the weights say how they were made.
    for option in (
        "inputs",
        "bce_weight",
        "background_negatives",
        "blur_sigma",
        "denoise",
        "render_grain",
        "camera",
        "camera_white_balance",
        "camera_exposure",
        "opaque_weight",
        "object_weight",
        "normal_weight",
        "scale_weight",
        "min_crop",
        "max_aspect",
        "letterbox",
    ):
        if hasattr(args, option):
            provenance[option] = getattr(args, option)
    if getattr(args, "config", None):
        provenance["config_overrides"] = dict(args.config)
    if getattr(args, "every", 1) != 1:
        provenance["every"] = args.every
    for option in ("init", "backbone", "transdecomp_run", "dafnet_run"):
        if getattr(args, option, None) is not None:
            provenance[option] = str(getattr(args, option))
    return provenance


def camera_model(args):
    """The camera model ``--camera`` and its options describe, or None without ``--camera``."""
    from ghost.train.augment import CameraModel

    gains = {"max_white_balance": args.camera_white_balance, "max_exposure": args.camera_exposure}
    if not args.camera:
        if any(gains.values()):
            raise SystemExit("--camera-white-balance and --camera-exposure change the camera model: give --camera too")
        return None
    return CameraModel(**gains)


def _make_task(args, train_cache, val_cache):
    if args.stage == "mono":
        import dataclasses

        from ghost.downstream.mono import MonoLiteConfig
        from ghost.train.mono_task import MonoTask

        overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in dict(args.config or []).items()}
        initial = None
        if args.init is not None:  # fine-tuning keeps the architecture of the weights it starts from
            from ghost.downstream.mono import load_mono

            initial = load_mono(args.init)[0]
        base = initial.config if initial is not None else MonoLiteConfig()
        # The network is fully convolutional; the width it runs at in the app is the width it was
        # trained at, so a fine-tune at another --resolution records its own.
        config = dataclasses.replace(base, **{"input_width": args.resolution[1], **overrides})
        task = MonoTask(
            train_cache,
            val_cache,
            args.resolution,
            config,
            val_limit=args.val_limit,
            object_weight=args.object_weight,
            max_aspect=args.max_aspect,
            letterbox=args.letterbox,
            camera=camera_model(args),
            normal_weight=args.normal_weight,
            scale_weight=args.scale_weight,
        )
        if initial is not None:
            task.model.load_state_dict(initial.state_dict())
        return task
    from ghost.train import stages

    return stages.make_task(args, train_cache, val_cache)


def _rerun_recorder(path: Path, stage: str):
    import rerun as rr

    rec = rr.RecordingStream(f"ghost-train-{stage}")
    rec.save(str(path))

    def on_epoch_end(step: int, row: dict) -> None:
        rec.set_time("step", sequence=step)
        for key, value in row.items():
            if isinstance(value, (int, float)) and value is not None:
                rec.log(f"{stage}/{key}", rr.Scalars(float(value)))

    return on_epoch_end


def cmd_assemble(args: argparse.Namespace) -> int:
    from ghost.train.stages import assemble

    try:
        root = assemble(
            {s: getattr(args, s) for s in STAGES[:4]},
            args.out,
            fp16=args.fp16,
            mask_size=args.mask_size,
            mirror_mask=args.mirror_mask,
            mask_threshold=args.mask_threshold,
            grey_texture=args.grey_texture,
        )
    except ValueError as error:
        return _setup_error(error)
    print(f"wrote {root}")
    print(json.dumps(json.loads((root / "manifest.json").read_text())["provenance"], indent=2))
    return 0


def cmd_average(args: argparse.Namespace) -> int:
    try:
        if args.stage == "mono":
            from ghost.train.mono_task import average_mono

            out = average_mono(args.runs, args.out)
        else:
            from ghost.train.stages import average_runs

            out = average_runs(args.runs, args.stage, args.out)
    except (FileNotFoundError, ValueError) as error:  # a folder without the weights; runs that cannot mix
        return _setup_error(error)
    print(f"wrote {out}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export OUT/checkpoint as if the run had ended there (its provenance says so)."""
    from ghost.train.loop import read_checkpoint
    from ghost.train.stages import save_run_stage

    folder = args.run / "checkpoint"
    scalars, tensors = read_checkpoint(folder)
    names = sorted({k.split(".")[1] for k in tensors if k.startswith("model.")})
    for name in names:
        prefix = f"model.{name}."
        state = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        saved = scalars.get("networks", {}).get(name)  # None in checkpoints older than the saved configs
        if name == "backbone":
            from ghost.backbones import LiteBackbone

            # Stage i starts with conv_bn_act(c_in, widths[i]): its first weight's out-channels are the width.
            n_stages = len({k.split(".")[1] for k in state if k.startswith("stages.")})
            widths = tuple(state[f"stages.{i}.0.0.weight"].shape[0] for i in range(n_stages))
            module = LiteBackbone(dim=state["heads.0.weight"].shape[0], widths=widths)
            config = module.spec()
        elif name == "mono":
            from ghost.downstream.mono import MonoLite, MonoLiteConfig, save_mono

            module = MonoLite(MonoLiteConfig(**saved) if saved else MonoLiteConfig(input_width=args.resolution[1]))
            module.load_state_dict(state)
            save_mono(
                args.run / "mono-lite",
                module,
                {
                    "trained": True,
                    "steps": scalars["step"],
                    "wall_time_s": scalars["wall_time_s"],
                    "seed": scalars["config"]["seed"],
                    "note": "exported from a checkpoint",
                },
            )
            continue
        else:
            from ghost.checkpoint import LITE_BACKBONE_DIM
            from ghost.models.registry import build_network, preset_config

            module = build_network(name, saved if saved is not None else preset_config(name, "lite", LITE_BACKBONE_DIM))
            config = module.config
        module.load_state_dict(state)
        provenance = {
            "trained": True,
            "stage": args.stage,
            "steps": scalars["step"],
            "wall_time_s": round(scalars["wall_time_s"], 1),
            "seed": scalars["config"]["seed"],
            "epochs": scalars["config"]["epochs"],
            "note": f"exported from {folder} at step {scalars['step']}",
        }
        save_run_stage(args.run, name, module, provenance, config)
        print(f"wrote {args.run / (name + '.safetensors')} (step {scalars['step']})")
    return 0
