"""`onepose train loftr|matcher|export|curve`: train our networks with the one trainer; export a run's
checkpoint; plot a run's curves.

    onepose train loftr   [--workdir DIR] [--task.captures DIR ...] [--task.val-captures DIR ...] [--batch-size N]
                          [--max-steps N] [--lr LR] [...]
    onepose train matcher [--workdir DIR] [--task.captures DIR ...] [...]
    onepose train export  --workdir DIR --out DIR [--step best|last|N]
    onepose train curve   --workdir DIR --out PNG [--window 50]

Options come from the config dataclasses (`train.loftr_task.LoftrTaskConfig`, `train.matcher_task.
MatcherTaskConfig`, `train.config.TrainConfig`) through tyro. Running the same command again resumes from the
newest checkpoint in --workdir (a different configuration there is refused by the trainer). The defaults
are the presets `train.config.LOFTR_TINY_TRAIN` / `MATCHER_TINY_TRAIN` (`TRAIN_PRESETS`) and the network
presets of `nets.configs.PRESETS`. TrainConfig's fields (and its optimiser's) are flat: --workdir, --lr, ...
"""

# no `from __future__ import annotations`: tyro resolves the annotations of the classes `arg_classes` builds
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from onepose_jax.cli._args import UsageError, parse
from onepose_jax.train.config import LOFTR_TINY_TRAIN, MATCHER_TINY_TRAIN, TrainConfig

COMMAND = "train"
HELP = "train the LoFTR (2D-2D) or the OnePose++ (2D-3D) matcher with the one trainer; export a checkpoint"
NETWORKS = ("loftr", "matcher", "export", "curve")


def arg_classes():
    """The tyro argument dataclasses (LoftrArgs, MatcherArgs, ExportArgs, CurveArgs), built on first use so that
    `onepose --help` does not import JAX."""
    import tyro
    from onepose_jax.train.loftr_task import LoftrTaskConfig
    from onepose_jax.train.matcher_task import MatcherTaskConfig

    @dataclass(frozen=True)
    class LoftrArgs:
        """Train the 2D-2D LoFTR (SfM LoFTR sizes) with the one trainer; the same command resumes."""

        preset: Literal["loftr_sfm_tiny", "loftr_sfm"] = "loftr_sfm_tiny"
        """network size (nets.configs.PRESETS)"""
        init: str | None = None
        """saved model folder (nets.checkpoint.save_model) to start from, not random weights (not on resume)"""
        task: LoftrTaskConfig = LoftrTaskConfig()
        train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = LOFTR_TINY_TRAIN

    @dataclass(frozen=True)
    class MatcherArgs:
        """Train the 2D-3D OnePose++ matcher with the one trainer; the point features come from the LoFTR
        named by --task.loftr (a shipped name, a saved model folder or "random")."""

        preset: Literal["matcher_tiny", "matcher"] = "matcher_tiny"
        """network size (nets.configs.PRESETS)"""
        init: str | None = None
        """saved matcher folder to start every parameter from (not on resume; --task.init-backbone is then
        ignored)"""
        task: MatcherTaskConfig = MatcherTaskConfig()
        train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = MATCHER_TINY_TRAIN

    @dataclass(frozen=True)
    class ExportArgs:
        """Export a training run's checkpoint as a model folder (`nets.checkpoint.save_model`); reads only."""

        workdir: str
        """the run folder (--workdir of onepose train)"""
        out: str
        """model folder to write"""
        step: str = "best"
        """best (by the run's best_metric), last, or a step number"""
        overwrite: bool = False
        """replace --out if it exists"""

    @dataclass(frozen=True)
    class CurveArgs:
        """Plot a training run's loss and validation metrics (`metrics.jsonl`) as a PNG; reads only."""

        workdir: str
        """the run folder (--workdir of onepose train)"""
        out: str
        """PNG file to write"""
        window: int = 50
        """the loss is the running mean over this many updates"""

    return LoftrArgs, MatcherArgs, ExportArgs, CurveArgs


def _preset(name: str):
    from onepose_jax.nets import configs

    return configs.preset(name)


def _build_loftr(args):
    from flax import nnx
    from onepose_jax.nets.loftr import LoFTR
    from onepose_jax.ops.files import encode_config
    from onepose_jax.train.loftr_task import (
        default_best_metric,
        make_loftr_data,
        make_loftr_loss,
        make_loftr_validate,
    )
    from onepose_jax.train.loop import Task

    config = _preset(args.preset)
    data = make_loftr_data(args.task)  # reads and checks every capture: bad input fails before any compile
    init = _load_init(args.init, config, args.preset, "LoFTR")
    model = LoFTR(config, rngs=nnx.Rngs(args.train.seed))
    if init is not None:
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
    task = Task(make_loftr_loss(args.task), data, validate)
    extra = {"network": "loftr", "preset": args.preset, "model_config": encode_config(config),
             "task": encode_config(args.task), "init": args.init}
    return model, task, cfg, extra


def _load_init(path: str | None, config, preset: str, what: str):
    """The saved model `--init` names (None without one), checked to have the preset's config."""
    if path is None:
        return None
    from onepose_jax.nets.checkpoint import load_model

    init, init_cfg = load_model(path)
    if init_cfg != config:
        raise ValueError(f"--init {path} holds a different {what} config than --preset {preset}")
    return init


def _build_matcher(args):
    from flax import nnx
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.views import RenderedViews
    from onepose_jax.nets.matcher import OnePosePlusMatcher
    from onepose_jax.ops.files import encode_config
    from onepose_jax.train.loop import Task
    from onepose_jax.train.matcher_task import (
        init_backbone_from,
        load_feature_loftr,
        make_matcher_data,
        make_matcher_loss,
        make_matcher_validate,
    )

    config = _preset(args.preset)
    # the captures first (every frame decoded and checked): bad input fails before a network is built
    if not args.task.captures:
        raise UsageError("onepose train matcher needs --task.captures (rendered object folders)")
    for capture in (*args.task.captures, *args.task.val_captures):
        RenderedViews(read_object(capture).sequence_dirs)
    init = _load_init(args.init, config, args.preset, "matcher")
    loftr = load_feature_loftr(args.task.loftr, args.task.loftr_preset, args.train.seed)
    data = make_matcher_data(args.task, loftr)
    model = OnePosePlusMatcher(config, rngs=nnx.Rngs(args.train.seed))
    if init is not None:  # every parameter from a trained matcher (e.g. to go on with more data)
        nnx.update(model, nnx.state(init, nnx.Any(nnx.Param, nnx.BatchStat)))
    elif args.task.init_backbone:
        init_backbone_from(model, loftr)  # OnePose++ starts its backbone from the SfM LoFTR (SPEC 3)
    validate, cfg = None, args.train
    if args.task.val_captures and cfg.val_every:
        validate = make_matcher_validate(args.task, loftr)
    else:
        cfg = dataclasses.replace(cfg, val_every=0, best_metric=None)
    task = Task(make_matcher_loss(args.task), data, validate)
    extra = {"network": "matcher", "preset": args.preset, "model_config": encode_config(config),
             "task": encode_config(args.task), "init": args.init}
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
    from onepose_jax.nets.checkpoint import save_model
    from onepose_jax.nets.loftr import LoFTR
    from onepose_jax.nets.matcher import OnePosePlusMatcher
    from onepose_jax.ops.files import ConfigError, decode_config
    from onepose_jax.train.optim import make_optimizer, make_schedule
    from onepose_jax.train.step import merge_model, split_model

    workdir = Path(workdir)
    cfg_file = workdir / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{cfg_file}: not a `onepose train` run folder (no config.json)")
    full = json.loads(cfg_file.read_text())
    try:
        train_cfg = decode_config(full["train"])
        extra = full["extra"]
        model_cfg = decode_config(extra["model_config"])
    except (KeyError, TypeError, ConfigError) as err:
        raise ConfigError(f"{cfg_file}: not a config written by `onepose train` ({type(err).__name__}: {err})") from None
    if not isinstance(train_cfg, TrainConfig):
        raise ConfigError(f"{cfg_file}: its 'train' entry is a {type(train_cfg).__name__}, not a TrainConfig")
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
            "samples_seen": metas[chosen].get("samples_seen"), "side": _trained_side(extra), **(metadata or {})}
    path = save_model(out, trained, model_cfg, metadata=json.loads(json.dumps(meta, default=float)),
                      overwrite=overwrite)
    return path, chosen


def _trained_side(extra: dict) -> int | None:
    """The side of the square crops a run trained at (its task config's `size`), recorded in the exported
    checkpoint (`nets.pretrained.trained_side`); None where the run's config does not say."""
    from onepose_jax.ops.files import ConfigError, decode_config

    try:
        side = getattr(decode_config(extra["task"]), "size", None)
    except (KeyError, TypeError, ConfigError):
        return None
    return None if side is None else int(side)


def _plot_curve(args) -> int:
    from onepose_jax.eval.pictures import plot_training_curves, training_curves
    from onepose_jax.train.logging import read_jsonl

    log = Path(args.workdir) / "metrics.jsonl"
    if not log.is_file():
        raise UsageError(f"{log} not found: --workdir must be a run folder of onepose train")
    records = [rec for _, rec in read_jsonl(log)]  # safe on a running run: a half-written line is skipped
    curves = training_curves(records, args.window)
    if "loss" not in curves:
        raise UsageError(f"{log} holds no training loss yet")
    plot_training_curves(args.out, curves, title=Path(args.workdir).name)
    last = {k: float(v[-1]) for k, (_, v) in curves.items()}
    print(f"wrote {args.out} ({len(curves['loss'][0])} logged steps; last: "
          + ", ".join(f"{k} {v:.4g}" for k, v in last.items()) + ")")
    return 0


def parse_args(argv: list[str]):
    """(subcommand, its parsed dataclass: LoftrArgs, MatcherArgs, ExportArgs or CurveArgs) of `onepose train`
    argv."""
    if not argv or argv[0] not in NETWORKS:
        what = argv[0] if argv else ""
        raise UsageError(f"unknown network {what!r}; use loftr, matcher, export or curve (see onepose train --help)")
    what, rest = argv[0], argv[1:]
    cls = dict(zip(NETWORKS, arg_classes(), strict=True))[what]
    return what, parse(cls, rest, prog=f"onepose train {what}")


def run(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    what, args = parse_args(argv)
    if what == "export":
        path, step = export_checkpoint(args.workdir, args.out, args.step, overwrite=args.overwrite)
        from onepose_jax.nets.checkpoint import checkpoint_sha256

        print(f"exported step {step} of {args.workdir} to {path} (sha256 {checkpoint_sha256(path)})")
        return 0
    if what == "curve":
        return _plot_curve(args)
    from onepose_jax.train.parallel import maybe_initialize_distributed

    maybe_initialize_distributed()  # before any JAX computation (multi-host runs)
    return _run_training(*(_build_loftr if what == "loftr" else _build_matcher)(args))
