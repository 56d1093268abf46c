"""`onepose convert`: a reference PyTorch checkpoint (.ckpt / .pth) -> our orbax checkpoint directory.

Reads the file without torch, detects (or takes) the model kind, maps the state_dict onto the model by the
naming rule with exact key and shape checks, and writes the arrays plus the config with `save_model`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from onepose_jax.cli._args import UsageError, parse
from onepose_jax.nets.configs import PresetName

COMMAND = "convert"
HELP = "convert a reference PyTorch checkpoint (LoFTR, SfM LoFTR, OnePose++ matcher) to our weights"


@dataclass(frozen=True)
class ConvertArgs:
    """Convert a reference PyTorch checkpoint (.ckpt / .pth, read without torch) to an onepose checkpoint
    directory (orbax arrays + config JSON), with exact key and shape checks.

    Kinds: loftr_outdoor = official LoFTR outdoor (preset loftr_outdoor), loftr_sfm = OnePose++'s SfM LoFTR,
    LoFTR_wsize9.ckpt (loftr_sfm), matcher = OnePose++ 2D-3D matcher (matcher). 'auto' tells them apart by
    their keys; it cannot see LoFTR's positional-encoding fix (no parameters), so a buggy-PE outdoor checkpoint
    needs --temp-bug-fix false.
    """

    input: Path
    """torch checkpoint (.ckpt Lightning or .pth state_dict)"""
    output: Path
    """directory to write (must not exist, see --overwrite)"""
    model: Literal["auto", "loftr_outdoor", "loftr_sfm", "matcher"] = "auto"
    """model kind (auto: detect from the keys)"""
    preset: PresetName | None = None
    """config preset (nets.configs.PRESETS) instead of the kind's reference size"""
    reference_config: Path | None = None
    """JSON of the reference's config for other sizes: LoFTR's lower-case cfg.LOFTR, the matcher's OnePosePlus"""
    strip_prefix: str = "matcher."
    """key prefix to remove (the Lightning attribute; '' for none)"""
    temp_bug_fix: Literal["preset", "true", "false"] = "preset"
    """positional-encoding variant (SPEC 1.4): the preset's, fixed (true) or buggy (false)"""
    overwrite: bool = False
    """replace --output if it exists"""


def parse_args(argv: list[str]) -> ConvertArgs:
    return parse(ConvertArgs, argv, prog="onepose convert")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _config_for(kind: str, preset: str | None, reference_config: Path | None):
    import json

    from onepose_jax.nets import configs
    from onepose_jax.nets.convert import model_class_and_preset

    cls, config = model_class_and_preset(kind)
    if preset is not None and reference_config is not None:
        raise UsageError("give --preset or --reference-config, not both")
    if reference_config is not None:
        try:
            ref = json.loads(reference_config.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{reference_config}: cannot read the reference config ({err})") from err
        build = configs.matcher_config_from_reference if kind == "matcher" else configs.loftr_config_from_reference
        try:
            return cls, build(ref), None
        except (KeyError, TypeError) as err:
            raise ValueError(f"{reference_config}: not a reference {kind} config (missing or bad {err})") from err
    if preset is None:
        return cls, config, None
    try:
        return cls, configs.preset(preset, type(config)), preset
    except ValueError as err:
        raise UsageError(f"--preset {preset} does not fit a {kind} checkpoint: {err}") from None


def convert(args: ConvertArgs, argv: list[str] | tuple[str, ...] = ()) -> str:
    """Run the conversion; returns the summary text (raises the library's errors on bad input). `argv` is
    recorded in the metadata as the command."""
    from flax import nnx
    from onepose_jax.nets.checkpoint import save_model
    from onepose_jax.nets.convert import MODEL_KINDS, abstract_model, convert_state_dict, detect_model_kind
    from onepose_jax.nets.torch_reader import load_torch_checkpoint

    if args.output.exists() and not args.overwrite:
        raise FileExistsError(f"{args.output}: already exists (pass --overwrite to replace it)")
    ckpt = load_torch_checkpoint(args.input)
    strip = args.strip_prefix or None
    kind = detect_model_kind(ckpt.state_dict, strip=strip) if args.model == "auto" else args.model
    cls, config, preset = _config_for(kind, args.preset, args.reference_config)
    if args.temp_bug_fix != "preset":
        config = dataclasses.replace(config, temp_bug_fix=args.temp_bug_fix == "true")
    # Shapes only: the converted arrays replace every Param/BatchStat, so no random init is needed.
    model = abstract_model(cls, config)
    state, report = convert_state_dict(model, ckpt.state_dict, strip=strip)
    nnx.update(model, state)
    preset = preset or (f"from {args.reference_config}" if args.reference_config else MODEL_KINDS[kind][2])
    metadata = {
        "converted_from": str(args.input.resolve()), "source_sha256": _sha256(args.input),
        "source_format": ckpt.format, "source_container": ckpt.container, "model_kind": kind, "preset": preset,
        "temp_bug_fix": config.temp_bug_fix,
        "reference": MODEL_KINDS[kind][3], "n_tensors": report.n_tensors, "n_values": report.n_values,
        "n_params": report.n_params,
        "dropped_keys": list(report.dropped),
        "command": shlex.join(["onepose", "convert", *argv]),
    }
    for key in ("epoch", "global_step"):
        if isinstance(ckpt.extras.get(key), int):
            metadata[f"source_{key}"] = ckpt.extras[key]
    out = save_model(args.output, model, config, metadata=metadata, overwrite=args.overwrite)
    extra = f", epoch {metadata['source_epoch']}" if "source_epoch" in metadata else ""
    return "\n".join([
        f"read    {args.input} ({ckpt.format} format, {ckpt.container}{extra}): {len(ckpt.state_dict)} tensors",
        f"model   {kind} -> {cls.__name__}, config {preset} ({MODEL_KINDS[kind][3]})"
        + (" [detected from the keys]" if args.model == "auto" else ""),
        f"loaded  {report.n_tensors} tensors, {report.n_params:,} parameters + "
        f"{report.n_values - report.n_params:,} BatchNorm statistics; "
        f"dropped {len(report.dropped)} BatchNorm num_batches_tracked",
        f"wrote   {out}",
    ])


def run(argv: list[str]) -> int:
    # errors (ConversionError lists every missing / unexpected / mis-shaped key) are reported by cli.main
    print(convert(parse_args(argv), argv))
    return 0
