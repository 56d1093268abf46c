"""The one choice of nonlinear least-squares solver, shared by the pose refinement (`ops.pnp.refine_pose`) and
the SfM's depth solve (`sfm.depth_solve`): both configs name it "lm" (Levenberg-Marquardt) or "gauss-newton"
(Gauss-Newton) with the same tolerances."""

from __future__ import annotations

SOLVERS = ("lm", "gauss-newton")


def least_squares_solver(name: str, rtol: float, atol: float):
    """The optimistix solver `name` ("lm" or "gauss-newton") with relative and absolute tolerances `rtol`, `atol`."""
    import optimistix as optx

    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gauss-newton":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    raise ValueError(f"solver must be one of {SOLVERS}, got {name!r}")
