"""One process of a data-parallel training run on a small regression task, for tests/train/test_multiprocess.py.

    python -m tests.train._multiprocess_worker WORKDIR STEPS

Multi-process when the JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID variables are set
(`train.parallel.maybe_initialize_distributed`), otherwise one process over its local devices. The run
validates every 2 steps and checkpoints every 2 steps; the global batch is 4.
"""

import sys

import jax.numpy as jnp
import numpy as np
from flax import nnx
from onepose_jax.train.parallel import maybe_initialize_distributed


class Net(nnx.Module):
    def __init__(self, rngs):
        self.bn = nnx.BatchNorm(3, momentum=0.8, rngs=rngs)  # state beside the parameters
        self.a = nnx.Linear(3, 16, rngs=rngs)
        self.b = nnx.Linear(16, 1, rngs=rngs)

    def __call__(self, x):
        return self.b(nnx.tanh(self.a(self.bn(x))))[:, 0]


class Data:
    def __init__(self, n=64):
        rng = np.random.default_rng(0)
        self.x = rng.normal(size=(n, 3)).astype(np.float32)
        self.y = np.sin(self.x @ np.array([0.7, -1.3, 0.4], np.float32))

    def __len__(self):
        return len(self.x)

    def load(self, indices, seeds):
        noise = np.stack([np.random.default_rng(s.tolist()).normal(size=3) for s in seeds]).astype(np.float32)
        return {"x": self.x[indices] + 0.01 * noise, "y": self.y[indices]}


def loss_fn(model, batch, key):
    err = jnp.mean((model(batch["x"]) - batch["y"]) ** 2)
    return err, {"mse": err}


def validate(model, step):
    data = Data()
    return {"val_mse": float(jnp.mean((model(jnp.asarray(data.x[:16])) - data.y[:16]) ** 2))}


def main(workdir: str, steps: int) -> None:
    maybe_initialize_distributed()
    from onepose_jax.train.config import OptimConfig, TrainConfig
    from onepose_jax.train.loop import Task, train

    cfg = TrainConfig(optim=OptimConfig(lr=3e-2, schedule="constant"), batch_size=4, max_steps=steps,
                      workdir=workdir, log_every=1, ckpt_every=2, val_every=2, best_metric="val_mse",
                      best_mode="min", progress=False, tensorboard=False, async_checkpointing=False, seed=5)
    train(Net(nnx.Rngs(0)), Task(loss_fn, Data(), validate), cfg)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
