"""Learning-rate schedules and the optax optimiser of the reference (AdamW + clipping).

Step t counts optimiser updates from 0; the lr used by update t is `schedule(t)`, as in the
reference where Lightning's `global_step` is read before the update (SPEC 2.0, 3).
"""

from __future__ import annotations

import jax.numpy as jnp
import optax
from onepose_jax.train.config import OptimConfig


def milestones_in_steps(cfg: OptimConfig, steps_per_epoch: int) -> tuple[int, ...]:
    """MultiStep milestones in update steps: explicit steps, or epochs * steps_per_epoch."""
    if cfg.milestones_steps is not None:
        return tuple(int(m) for m in cfg.milestones_steps)
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch must be >= 1 to convert epoch milestones, got {steps_per_epoch}")
    return tuple(int(m) * steps_per_epoch for m in cfg.milestones_epochs)


def make_schedule(cfg: OptimConfig, *, steps_per_epoch: int, total_steps: int) -> optax.Schedule:
    """lr(t): linear warm-up (if any), then MultiStep / cosine / constant.

    Warm-up (LoFTR optimizer_step): lr(t) = r*lr + t/W * (lr - r*lr) for t < W, so it starts at
    r*lr and reaches lr at t = W. MultiStep (torch MultiStepLR stepped per epoch): lr * gamma^k with
    k = number of milestones <= t. During the warm-up the warm-up value overrides the decay, as
    the reference overwrites the param-group lr in optimizer_step.
    Cosine: from lr at t = W down to cosine_final_ratio*lr at t = total_steps.
    """
    lr, warm, ratio = float(cfg.lr), int(cfg.warmup_steps), float(cfg.warmup_ratio)
    if cfg.schedule == "multistep":
        steps = sorted(milestones_in_steps(cfg, steps_per_epoch))
        bounds = jnp.asarray(steps, jnp.float32) if steps else None

        def after(t):
            if bounds is None:
                return jnp.asarray(lr)
            return lr * jnp.power(cfg.gamma, jnp.sum(t >= bounds))
    elif cfg.schedule == "cosine":
        span = max(total_steps - warm, 1)

        def after(t):
            frac = jnp.clip((t - warm) / span, 0.0, 1.0)
            low = cfg.cosine_final_ratio * lr
            return low + 0.5 * (lr - low) * (1.0 + jnp.cos(jnp.pi * frac))
    else:

        def after(t):
            return jnp.asarray(lr)

    def schedule(count):
        t = jnp.asarray(count, jnp.float32)
        out = after(t)
        if warm > 0:
            base = ratio * lr
            out = jnp.where(t < warm, base + (t / warm) * abs(lr - base), out)
        return jnp.asarray(out, jnp.float32)

    return schedule


def make_optimizer(cfg: OptimConfig, schedule: optax.Schedule) -> optax.GradientTransformation:
    """clip_by_global_norm (optional) then AdamW with decoupled weight decay on every parameter.

    optax.adamw multiplies the decay by the lr, as torch.optim.AdamW does (p -= lr*wd*p), and adds
    eps outside the square root (eps_root 0), as torch does. The reference decays all parameters
    (biases and norm scales too), so no mask. Accumulation is done by the train step (micro-batch
    scan), so this transformation always sees the averaged gradient of one update.
    """
    parts = []
    if cfg.clip_norm is not None:
        parts.append(optax.clip_by_global_norm(cfg.clip_norm))
    parts.append(
        optax.adamw(schedule, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay)
    )
    return optax.chain(*parts)
