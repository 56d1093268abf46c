"""Build the torch reference models beside ours, for side-by-side benchmarks and end-to-end parity.

Two references:
- the OnePose++ 2D-3D matcher (`OnePosePlus_model`) from a checkout of zju3dv/OnePose_Plus_Plus that the user
  gives (`--reference-repo`); we import its model code unmodified, with stand-ins for three imports the model
  never uses at inference (loguru's logger, timm's model registry decorator, the pytorch-lightning profiler, and kornia's
  old `create_meshgrid` location, which kornia >= 0.8 moved);
- LoFTR from kornia (`kornia.feature.LoFTR`), which has the official state_dict layout (SPEC 8).
torch and kornia are the optional `parity` extra; nothing here is imported by the library itself.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import logging
import sys
import types
from pathlib import Path

# The reference's default inference config (SPEC 1.1, configs/experiment/inference_onepose.yaml: model.OnePosePlus).
ONEPOSE_DEFAULT_CONFIG = {
    "loftr_backbone": {
        "type": "ResNetFPN",
        "resolution": [8, 2],
        "resnetfpn": {"block_type": "BasicBlock", "initial_dim": 128, "block_dims": [128, 196, 256],
                      "output_layers": [3, 1]},
        "pretrained": None,
        "pretrained_fix": False,
    },
    "interpol_type": "bilinear",
    "keypoints_encoding": {"enable": True, "type": "mlp_linear", "descriptor_dim": 256,
                           "keypoints_encoder": [32, 64, 128], "norm_method": "instancenorm"},
    "positional_encoding": {"enable": True, "pos_emb_shape": [256, 256]},
    "loftr_coarse": {"type": "LoFTR", "d_model": 256, "d_ffm": 128, "nhead": 8, "layer_names": ["self", "cross"],
                     "layer_iter_n": 3, "dropout": 0.0, "attention": "linear", "norm_method": "layernorm",
                     "kernel_fn": "elu + 1", "d_kernel": 16, "redraw_interval": 2, "rezero": None,
                     "final_proj": False},
    "coarse_matching": {"type": "dual-softmax", "thr": 0.1, "feat_norm_method": "sqrt_feat_dim", "border_rm": 2,
                        "dual_softmax": {"temperature": 0.08},
                        "train": {"train_padding": True, "train_coarse_percent": 0.3,
                                  "train_pad_num_gt_min": 200}},
    "loftr_fine": {"enable": True, "window_size": 5, "coarse_layer_norm": False, "type": "LoFTR", "d_model": 128,
                   "nhead": 8, "layer_names": ["self", "cross"], "layer_iter_n": 1, "dropout": 0.0,
                   "attention": "linear", "norm_method": "layernorm", "kernel_fn": "elu + 1", "d_kernel": 16,
                   "redraw_interval": 2, "rezero": None, "final_proj": False},
    "fine_matching": {"enable": True, "type": "s2d", "s2d": {"type": "heatmap"}},
}


def reference_matcher_config(config) -> dict:
    """The reference's `model.OnePosePlus` config dict of a `nets.configs.MatcherConfig` (the inverse of
    `nets.configs.matcher_config_from_reference`, which is checked here): builds the reference model at our
    sizes, e.g. to run our trained weights in it (`nets.convert.to_torch_state_dict`)."""
    from onepose_jax.nets.configs import matcher_config_from_reference

    def layers(t) -> tuple[list[str], int]:
        names = list(t.layer_names)
        if len(names) % 2 == 0 and names == ["self", "cross"] * (len(names) // 2):
            return ["self", "cross"], len(names) // 2
        return names, 1

    cfg = copy.deepcopy(ONEPOSE_DEFAULT_CONFIG)
    cfg["loftr_backbone"]["resnetfpn"].update(initial_dim=config.backbone.initial_dim,
                                              block_dims=list(config.backbone.block_dims))
    cfg["keypoints_encoding"].update(descriptor_dim=config.coarse.d_model,
                                     keypoints_encoder=list(config.keypoints_encoder))
    names, n = layers(config.coarse)
    cfg["loftr_coarse"].update(d_model=config.coarse.d_model, nhead=config.coarse.nhead, layer_names=names,
                               layer_iter_n=n, attention=config.coarse.attention)
    mc = config.match_coarse
    cfg["coarse_matching"].update(thr=mc.thr, border_rm=mc.border_rm)
    cfg["coarse_matching"]["dual_softmax"]["temperature"] = mc.temperature - 1e-4  # the reference adds 1e-4
    names, n = layers(config.fine)
    cfg["loftr_fine"].update(window_size=config.fine_window_size, d_model=config.fine.d_model,
                             nhead=config.fine.nhead, layer_names=names, layer_iter_n=n,
                             attention=config.fine.attention)
    back = matcher_config_from_reference(cfg, max_matches=mc.max_matches)
    if back != config:
        raise ValueError(f"the reference cannot express this matcher config: {config} (back: {back})")
    return cfg


def _install_import_shims() -> None:
    """Provide stand-ins for imports the reference model code names but does not need at inference."""
    try:
        importlib.import_module("loguru")
    except ImportError:
        shim = types.ModuleType("loguru")
        shim.logger = logging.getLogger("onepose_reference")
        sys.modules["loguru"] = shim
    try:
        importlib.import_module("timm.models.registry")
    except ImportError:
        timm = types.ModuleType("timm")
        models = types.ModuleType("timm.models")
        registry = types.ModuleType("timm.models.registry")
        registry.register_model = lambda fn: fn
        timm.models, models.registry = models, registry
        sys.modules.update({"timm": timm, "timm.models": models, "timm.models.registry": registry})
    if "src.utils.profiler" not in sys.modules:
        # The reference's profiler module needs pytorch-lightning 1.5; the model only calls a no-op profiler.
        prof = types.ModuleType("src.utils.profiler")

        class PassThroughProfiler:
            @contextlib.contextmanager
            def profile(self, name):
                yield

            record_function = profile

        prof.PassThroughProfiler = PassThroughProfiler
        sys.modules["src.utils.profiler"] = prof
    try:
        importlib.import_module("kornia.utils.grid")
    except ImportError:
        from kornia.geometry.grid import create_meshgrid

        grid = types.ModuleType("kornia.utils.grid")
        grid.create_meshgrid = create_meshgrid
        sys.modules["kornia.utils.grid"] = grid


def load_onepose_reference(repo: str | Path, config: dict | None = None):
    """Import `OnePosePlus_model` from a reference checkout and build it (eval mode, random init).

    repo: a checkout of zju3dv/OnePose_Plus_Plus (the folder holding `src/`).
    config: the model config dict; the reference default (SPEC 1.1) when None.
    """
    repo = Path(repo).resolve()
    model_file = repo / "src" / "models" / "OnePosePlus" / "OnePosePlusModel.py"
    if not model_file.is_file():
        raise FileNotFoundError(f"{repo} is not a OnePose_Plus_Plus checkout: {model_file} is missing")
    _install_import_shims()
    if str(repo) not in sys.path:
        sys.path.insert(0, str(repo))
    module = importlib.import_module("src.models.OnePosePlus.OnePosePlusModel")
    model = module.OnePosePlus_model(copy.deepcopy(config or ONEPOSE_DEFAULT_CONFIG))
    return model.eval()


def kornia_loftr_config(*, d_model: int = 256, nhead: int = 8, d_fine: int = 128, fine_nhead: int = 8,
                        initial_dim: int = 128, block_dims=(128, 196, 256), n_coarse_layers: int = 8,
                        window: int = 5, concat_coarse: bool = True, temp_bug_fix: bool = True,
                        thr: float = 0.2) -> dict:
    """kornia LoFTR config dict with the official layout (SPEC 2.0); defaults = official outdoor."""
    from kornia.feature.loftr.loftr import default_cfg

    cfg = copy.deepcopy(default_cfg)
    cfg["resnetfpn"] = {"initial_dim": initial_dim, "block_dims": list(block_dims)}
    cfg["coarse"].update(d_model=d_model, d_ffn=d_model, nhead=nhead,
                         layer_names=["self", "cross"] * (n_coarse_layers // 2), temp_bug_fix=temp_bug_fix)
    cfg["fine"].update(d_model=d_fine, d_ffn=d_fine, nhead=fine_nhead)
    cfg["fine_window_size"] = window
    cfg["fine_concat_coarse_feat"] = concat_coarse
    cfg["match_coarse"]["thr"] = thr
    return cfg


def load_kornia_loftr(config: dict):
    """kornia's LoFTR with random weights (eval mode)."""
    from kornia.feature import LoFTR

    return LoFTR(pretrained=None, config=config).eval()
