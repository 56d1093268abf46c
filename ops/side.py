"""The one rule for the side of a square image that the networks take (object-model reference views, query
crops, SfM images): a multiple of 8, the coarse grid's stride, and at least 64 (an 8 x 8 coarse grid).

Every config and command that takes a side checks it here; the command line reports the flag's name
(`cli._args.check_side`).
"""

from __future__ import annotations

#: the coarse grid's stride (the networks' 1/8 maps)
SIDE_MULTIPLE = 8
#: the smallest side (an 8 x 8 coarse grid)
MIN_SIDE = 64


def check_side(side: int, what: str = "side", minimum: int = MIN_SIDE) -> int:
    """`side` as an int, or ValueError naming `what` where it is not a multiple of 8 of at least `minimum`
    (64; the training crops' configs allow 16)."""
    ok = not isinstance(side, bool) and isinstance(side, int | float) and float(side).is_integer()
    if not ok or side < minimum or side % SIDE_MULTIPLE:
        raise ValueError(f"{what} must be a multiple of {SIDE_MULTIPLE} and >= {minimum}, got {side}")
    return int(side)
