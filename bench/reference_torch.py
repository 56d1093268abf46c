"""Build the torch reference models beside ours, for side-by-side benchmarks and end-to-end parity.

Three references:
- the OnePose++ 2D-3D matcher (`OnePosePlus_model`) from a checkout of zju3dv/OnePose_Plus_Plus that the user
  gives (`--reference-repo`); we import its model code unmodified, with stand-ins for three imports the model
  never uses at inference (loguru's logger, timm's model registry decorator, the pytorch-lightning profiler, and kornia's
  old `create_meshgrid` location, which kornia >= 0.8 moved);
- LoFTR from kornia (`kornia.feature.LoFTR`), which has the official state_dict layout (SPEC 8);
- the keypoint-free SfM's own pieces from the same checkout (`onepose bench sfm`): its `LoFTR_for_OnePose_Plus`
  in coarse-only and refine modes (which imports zju3dv/LoFTR from the checkout's `submodules/LoFTR/src`, as the
  reference does; yacs builds its config, replaced here by a dict when absent) and its first-order depth
  optimiser (`FirstOrderSolve` on `depth_residual`; pytorch3d's two SO(3) maps replaced by Rodrigues' formulas).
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

import numpy as np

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


# ------------------------------------------------------------------------------------------------ SfM pieces


def _bare_packages(repo: Path, names: tuple[str, ...]) -> None:
    """Register the reference's packages without running their `__init__` (which imports the whole GPU pipeline)."""
    for pkg in names:
        if pkg not in sys.modules:
            mod = types.ModuleType(pkg)
            mod.__path__ = [str(repo / pkg.replace(".", "/"))]
            sys.modules[pkg] = mod


def _install_sfm_shims() -> None:
    """yacs (config nodes: a dict with attribute writes) and pytorch3d's SO(3) maps, where they are absent."""
    try:
        importlib.import_module("yacs.config")
    except ImportError:
        class CfgNode(dict):
            def __setattr__(self, key, value):
                self[key] = value

            def __getattr__(self, key):
                try:
                    return self[key]
                except KeyError:
                    raise AttributeError(key) from None

        yacs, config = types.ModuleType("yacs"), types.ModuleType("yacs.config")
        config.CfgNode = CfgNode
        yacs.config = config
        sys.modules.update({"yacs": yacs, "yacs.config": config})
    try:
        importlib.import_module("pytorch3d.transforms")
    except ImportError:
        import torch

        def exp_map(w):  # [N, 3] axis-angle -> [N, 3, 3]
            theta = w.norm(dim=-1, keepdim=True).clamp_min(1e-12)[..., None]
            k = w / theta[..., 0]
            zero = torch.zeros_like(k[:, 0])
            kx = torch.stack([zero, -k[:, 2], k[:, 1], k[:, 2], zero, -k[:, 0], -k[:, 1], k[:, 0], zero], -1).view(-1, 3, 3)
            eye = torch.eye(3, dtype=w.dtype).expand_as(kx)
            return eye + torch.sin(theta) * kx + (1 - torch.cos(theta)) * kx @ kx

        def log_map(R):  # [N, 3, 3] -> [N, 3] (angles below pi)
            cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
            theta = torch.acos(cos)
            v = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
            scale = torch.where(theta > 1e-8, theta / (2 * torch.sin(theta).clamp_min(1e-12)), 0.5 + theta ** 2 / 12)
            return v * scale[:, None]

        p3d, transforms = types.ModuleType("pytorch3d"), types.ModuleType("pytorch3d.transforms")
        transforms.so3_exponential_map = exp_map
        transforms.so3_exp_map = exp_map
        transforms.so3_log_map = log_map
        p3d.transforms = transforms
        sys.modules.update({"pytorch3d": p3d, "pytorch3d.transforms": transforms})


def reference_sfm_loftr_config(config) -> dict:
    """The reference SfM LoFTR's lower-cased config dict (`loftr_for_sfm.default_cfg` layout) of a
    `nets.configs.LoFTRConfig` (the inverse of `nets.configs.loftr_config_from_reference`, checked here)."""
    from onepose_jax.nets.configs import loftr_config_from_reference

    mc = config.match_coarse
    cfg = {"backbone_type": "ResNetFPN", "resolution": (8, 2), "fine_window_size": config.fine_window_size,
           "fine_concat_coarse_feat": config.fine_concat_coarse_feat,
           "resnetfpn": {"initial_dim": config.backbone.initial_dim, "block_dims": list(config.backbone.block_dims)},
           "coarse": {"d_model": config.coarse.d_model, "d_ffn": config.coarse.d_model, "nhead": config.coarse.nhead,
                      "layer_names": list(config.coarse.layer_names), "attention": config.coarse.attention,
                      "temp_bug_fix": config.temp_bug_fix},
           "match_coarse": {"thr": mc.thr, "border_rm": mc.border_rm, "match_type": "dual_softmax",
                            "dsmax_temperature": mc.temperature, "skh_iters": 3, "skh_init_bin_score": 1.0,
                            "skh_prefilter": True, "train_coarse_percent": 0.4, "train_pad_num_gt_min": 200},
           "fine": {"d_model": config.fine.d_model, "d_ffn": config.fine.d_model, "nhead": config.fine.nhead,
                    "layer_names": list(config.fine.layer_names), "attention": config.fine.attention}}
    back = loftr_config_from_reference(cfg, max_matches=mc.max_matches)
    if back != config:
        raise ValueError(f"the reference SfM LoFTR cannot express this config: {config} (back: {back})")
    return cfg


def _sfm_repo(repo: str | Path) -> Path:
    repo = Path(repo).resolve()
    need = [repo / "src" / "KeypointFreeSfM" / "loftr_for_sfm" / "loftr.py",
            repo / "submodules" / "LoFTR" / "src" / "loftr" / "loftr.py"]
    missing = [str(p) for p in need if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{repo} is not a OnePose_Plus_Plus checkout with its LoFTR submodule "
                                f"(git submodule update --init): missing {', '.join(missing)}")
    return repo


def load_sfm_loftr_reference(repo: str | Path, loftr, *, fine: bool):
    """The reference's `LoFTR_for_OnePose_Plus` at the sizes of our `nets.loftr.LoFTR` `loftr`, holding its
    weights (eval mode): `fine=False` is the coarse-only mode of its coarse matching, `fine=True` the refine
    mode of its track refinement (given mkpts0_c / mkpts1_c)."""
    import torch
    from onepose_jax.nets.convert import to_torch_state_dict

    repo = _sfm_repo(repo)
    _install_import_shims()
    _install_sfm_shims()
    for path in (repo / "submodules" / "LoFTR" / "src", repo):  # the reference appends the former itself
        if str(path) not in sys.path:
            sys.path.insert(0, str(path))
    _bare_packages(repo, ("src", "src.KeypointFreeSfM", "src.KeypointFreeSfM.loftr_for_sfm"))
    module = importlib.import_module("src.KeypointFreeSfM.loftr_for_sfm.loftr")
    model = module.LoFTR_for_OnePose_Plus(copy.deepcopy(reference_sfm_loftr_config(loftr.config)),
                                          enable_fine_matching=fine)
    sd = {k: torch.from_numpy(np.array(v)) for k, v in to_torch_state_dict(loftr).items()}
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if unexpected or missing:
        raise ValueError(f"our LoFTR's parameters do not fit the reference SfM LoFTR: missing {missing}, "
                         f"unexpected {unexpected}")
    return model.eval()


def reference_depth_optimiser(repo: str | Path):
    """(FirstOrderSolve, depth_residual) of the reference's post-optimisation (its CPU path: Adam)."""
    repo = _sfm_repo(repo)
    _install_sfm_shims()
    if str(repo) not in sys.path:
        sys.path.insert(0, str(repo))
    _bare_packages(repo, ("src", "src.KeypointFreeSfM", "src.KeypointFreeSfM.post_optimization",
                          "src.KeypointFreeSfM.post_optimization.optimizer"))
    solver = importlib.import_module("src.KeypointFreeSfM.post_optimization.optimizer.first_order_solver")
    residual = importlib.import_module("src.KeypointFreeSfM.post_optimization.optimizer.residual")
    return solver.FirstOrderSolve, residual.depth_residual
