"""`onepose train loftr|matcher|export`: train our networks with the one trainer; export a run's checkpoint.

    onepose train loftr   [--workdir DIR] [--task.captures DIR ...] [--task.val-captures DIR ...] [--batch-size N]
                          [--max-steps N] [--optim.lr LR] [...]
    onepose train matcher [--workdir DIR] [--task.captures DIR ...] [...]
    onepose train export  --workdir DIR --out DIR [--step best|last|N]

Options come from the config dataclasses (`train.loftr_task.LoftrTaskConfig`, `train.matcher_task.
MatcherTaskConfig`, `train.config.TrainConfig`) through tyro. Running the same command again resumes from the
newest checkpoint in --workdir (a different configuration there is refused by the trainer).
"""


import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from onepose_jax.train.config import OptimConfig, TrainConfig

COMMAND = "train"
HELP = "train the LoFTR (2D-2D) or the OnePose++ (2D-3D) matcher with the one trainer; export a checkpoint"

#: the TINY LoFTR run's schedule on a CPU: lr 1e-3 (AdamW) after 200 warm-up steps from 0.1 lr, halved at
#: 20k and 30k steps; LoFTR's own recipe (lr 8e-3 at batch 64, 1875 warm-up steps) is `train.config.LOFTR_OPTIM`.
LOFTR_TINY_TRAIN = TrainConfig(
    optim=OptimConfig(lr=1e-3, weight_decay=0.1, schedule="multistep", milestones_steps=(20_000, 30_000),
                      gamma=0.5, warmup_steps=200, warmup_ratio=0.1, clip_norm=0.5),
    batch_size=4, max_steps=40_000, seed=12345, workdir="runs/loftr_sfm_tiny", log_every=10, ckpt_every=50,
    keep_last=3, val_every=200, best_metric="rendered_correct_per_pair", best_mode="max", progress=False,
)
#: the matcher's smoke-level schedule (SPEC 3's optimiser at lr 8e-4, accumulate 2; short run).
MATCHER_TINY_TRAIN = TrainConfig(
    optim=OptimConfig(lr=8e-4, weight_decay=0.1, schedule="multistep", milestones_steps=(3000, 6000),
                      gamma=0.5, clip_norm=0.5, accum_steps=2),
    batch_size=2, max_steps=10_000, seed=12345, workdir="runs/matcher_tiny", log_every=10, ckpt_every=100,
    keep_last=3, progress=False,
)


def arg_classes():
    """The tyro argument dataclasses (LoftrArgs, MatcherArgs, ExportArgs), built on first use so that
    `onepose --help` does not import JAX."""
    import tyro
    from onepose_jax.train.loftr_task import LoftrTaskConfig
    from onepose_jax.train.matcher_task import MatcherTaskConfig

    @dataclass(frozen=True)
    class LoftrArgs:
        """Train the 2D-2D LoFTR. preset: network size (`nets.configs`); init: a saved model folder
        (`nets.checkpoint.save_model`) to start from instead of random weights (ignored on resume)."""

        preset: Literal["loftr_sfm_tiny", "loftr_sfm"] = "loftr_sfm_tiny"
        init: str | None = None
        task: LoftrTaskConfig = LoftrTaskConfig()
        train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = LOFTR_TINY_TRAIN


    @dataclass(frozen=True)
    class MatcherArgs:
        """Train the 2D-3D OnePose++ matcher. preset: network size; the point features come from the LoFTR
        named by `task.loftr` (a shipped name or a saved model folder)."""

        preset: Literal["matcher_tiny", "matcher"] = "matcher_tiny"
        task: MatcherTaskConfig = MatcherTaskConfig()
        train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = MATCHER_TINY_TRAIN


    @dataclass(frozen=True)
    class ExportArgs:
        """Export a training run's checkpoint as a model folder (`nets.checkpoint.save_model`).
        step: "best" (by the run's best_metric), "last", or a step number."""

        workdir: str
        out: str
        step: str = "best"
        overwrite: bool = False

    return LoftrArgs, MatcherArgs, ExportArgs


def _preset(name: str):
    from onepose_jax.nets import configs

    return getattr(configs, name.upper())


def _build_loftr(args):
    from flax import nnx
    from onepose_jax.nets.checkpoint import encode_config, load_model
    from onepose_jax.nets.loftr import LoFTR
    from onepose_jax.train.config import config_to_dict
    from onepose_jax.train.loftr_task import (
        default_best_metric,
        make_loftr_data,
        make_loftr_loss,
        make_loftr_validate,
    )
    from onepose_jax.train.loop import Task

    config = _preset(args.preset)
    model = LoFTR(config, rngs=nnx.Rngs(args.train.seed))
    if args.init is not None:
        init, init_cfg = load_model(args.init)
        if init_cfg != config:
            raise ValueError(f"--init {args.init} holds a different LoFTR config than --preset {args.preset}")
        nnx.update(model, nnx.state(init, nnx.Any(nnx.Param, nnx.BatchStat)))
    cfg = args.train
    validate = None
    if cfg.val_every:
        validate = make_loftr_validate(args.task)
        if cfg.best_metric == "rendered_correct_per_pair" and not args.task.val_captures:
            # no held-out renders: rank by the homography pairs instead
            cfg = dataclasses.replace(cfg, best_metric=default_best_metric(args.task))
    else:
        cfg = dataclasses.replace(cfg, best_metric=None)
    task = Task(make_loftr_loss(args.task), make_loftr_data(args.task), validate)
    extra = {"network": "loftr", "preset": args.preset, "model_config": encode_config(config),
             "task": config_to_dict(args.task), "init": args.init}
    return model, task, cfg, extra


def _build_matcher(args):
    from flax import nnx
    from onepose_jax.nets.checkpoint import encode_config
    from onepose_jax.nets.matcher import OnePosePlusMatcher
    from onepose_jax.train.config import config_to_dict
    from onepose_jax.train.loop import Task
    from onepose_jax.train.matcher_task import (
        init_backbone_from,
        load_feature_loftr,
        make_matcher_data,
        make_matcher_loss,
    )

    config = _preset(args.preset)
    model = OnePosePlusMatcher(config, rngs=nnx.Rngs(args.train.seed))
    loftr = load_feature_loftr(args.task.loftr, args.task.loftr_preset, args.train.seed)
    if args.task.init_backbone:
        init_backbone_from(model, loftr)  # OnePose++ starts its backbone from the SfM LoFTR (SPEC 3)
    task = Task(make_matcher_loss(args.task), make_matcher_data(args.task, loftr), None)
    cfg = dataclasses.replace(args.train, val_every=0, best_metric=None)
    extra = {"network": "matcher", "preset": args.preset, "model_config": encode_config(config),
             "task": config_to_dict(args.task)}
    return model, task, cfg, extra


def _run_training(model, task, cfg, extra) -> int:
    from onepose_jax.train.loop import TrainingInterrupted, train

    try:
        result = train(model, task, cfg, extra_config=extra)
    except TrainingInterrupted as stop:
        print(f"onepose train: {stop}; run the same command to resume", file=sys.stderr)
        return 130
    print(f"trained {result.step - result.start_step} steps (from step {result.start_step}) in {cfg.workdir}; "
          f"last metrics {json.dumps(result.last_metrics, sort_keys=True)}")
    return 0


def export_checkpoint(workdir: str | Path, out: str | Path, step: str = "best", *, overwrite: bool = False,
                      metadata: dict | None = None) -> tuple[Path, int]:
    """Save checkpoint `step` ("best", "last" or a number) of a `onepose train` run as a model folder.

    Reads only (safe while the run goes on). Returns (path of the model folder, step exported).
    """
    import jax
    import orbax.checkpoint as ocp
    from flax import nnx
    from onepose_jax.nets.checkpoint import decode_config, save_model
    from onepose_jax.nets.loftr import LoFTR
    from onepose_jax.nets.matcher import OnePosePlusMatcher
    from onepose_jax.train.config import config_from_dict
    from onepose_jax.train.optim import make_optimizer, make_schedule
    from onepose_jax.train.step import merge_model, split_model

    workdir = Path(workdir)
    cfg_file = workdir / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{cfg_file}: not a `onepose train` run folder (no config.json)")
    full = json.loads(cfg_file.read_text())
    train_cfg = config_from_dict(TrainConfig, full["train"])
    extra = full["extra"]
    model_cfg = decode_config(extra["model_config"])
    cls = {"loftr": LoFTR, "matcher": OnePosePlusMatcher}[extra["network"]]
    ckdir = workdir / "checkpoints"
    metas = {}
    for d in ckdir.iterdir() if ckdir.is_dir() else ():
        meta = d / "meta" / "metadata"
        if d.name.isdigit() and meta.is_file() and (d / "state").is_dir():
            metas[int(d.name)] = json.loads(meta.read_text())
    if not metas:
        raise FileNotFoundError(f"{ckdir}: no complete checkpoint")
    if step == "last":
        chosen = max(metas)
    elif step == "best":
        key, mode = train_cfg.best_metric, train_cfg.best_mode
        scored = [((metas[s].get("metrics") or {}).get(key), s) for s in metas]
        scored = [(v, s) for v, s in scored if v is not None]
        if not scored:
            raise ValueError(f"{ckdir}: no validated checkpoint to pick the best by {key!r}; use --step last")
        chosen = (max if mode == "max" else min)(scored)[1]
    else:
        chosen = int(step)
        if chosen not in metas:
            raise ValueError(f"{ckdir}: no checkpoint {chosen}; kept: {sorted(metas)}")
    model = cls(model_cfg, rngs=nnx.Rngs(0))
    model.train() if train_cfg.train_mode else model.eval()
    graphdef, params, rest = split_model(model)
    optimizer = make_optimizer(train_cfg.optim, make_schedule(train_cfg.optim, steps_per_epoch=1, total_steps=1))
    abstract = {"params": params, "rest": rest, "opt_state": optimizer.init(params),
                "key": jax.random.key_data(jax.random.key(train_cfg.seed))}
    target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract)
    state = ocp.StandardCheckpointer().restore((ckdir / str(chosen) / "state").absolute(), target)
    trained = merge_model(graphdef, state["params"], state["rest"], train=False)
    meta = {"source_run": str(workdir), "step": chosen, "validation": metas[chosen].get("metrics"),
            "samples_seen": metas[chosen].get("samples_seen"), **(metadata or {})}
    path = save_model(out, trained, model_cfg, metadata=json.loads(json.dumps(meta, default=float)),
                      overwrite=overwrite)
    return path, chosen


def run(argv: list[str]) -> int:
    import tyro

    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    what, rest = argv[0], argv[1:]
    LoftrArgs, MatcherArgs, ExportArgs = arg_classes()
    if what == "export":
        args = tyro.cli(ExportArgs, args=rest, prog="onepose train export")
        path, step = export_checkpoint(args.workdir, args.out, args.step, overwrite=args.overwrite)
        from onepose_jax.nets.checkpoint import checkpoint_sha256

        print(f"exported step {step} of {args.workdir} to {path} (sha256 {checkpoint_sha256(path)})")
        return 0
    if what not in ("loftr", "matcher"):
        print(f"onepose train: unknown network {what!r}; use loftr, matcher or export", file=sys.stderr)
        return 2
    from onepose_jax.train.parallel import maybe_initialize_distributed

    maybe_initialize_distributed()  # before any JAX computation (multi-host runs)
    if what == "loftr":
        args = tyro.cli(LoftrArgs, args=rest, prog="onepose train loftr", default=LoftrArgs())
        return _run_training(*_build_loftr(args))
    args = tyro.cli(MatcherArgs, args=rest, prog="onepose train matcher", default=MatcherArgs())
    return _run_training(*_build_matcher(args))

