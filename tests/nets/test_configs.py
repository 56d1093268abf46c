"""nets/configs.py: the matcher configs refuse widths the backbone cannot feed and even fine windows."""

import pytest
from onepose_jax.nets.configs import BackboneConfig, LoFTRConfig, MatcherConfig, TransformerConfig


@pytest.mark.parametrize("cls", [LoFTRConfig, MatcherConfig])
def test_widths_and_window_are_checked(cls):
    small = BackboneConfig(32, (32, 48, 64))
    ok = cls(backbone=small, coarse=TransformerConfig(64, 4, ("self", "cross")), fine=TransformerConfig(32, 4))
    assert ok.coarse.d_model == small.coarse_dim and ok.fine.d_model == small.fine_dim
    with pytest.raises(ValueError, match=r"coarse.d_model \(256\) must equal backbone.block_dims\[2\] \(64\)"):
        cls(backbone=small, fine=TransformerConfig(32, 4))
    with pytest.raises(ValueError, match=r"fine.d_model \(128\) must equal backbone.block_dims\[0\] \(32\)"):
        cls(backbone=small, coarse=TransformerConfig(64, 4))
    with pytest.raises(ValueError, match="fine_window_size must be odd, got 4"):
        cls(fine_window_size=4)
