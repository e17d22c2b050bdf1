"""A small linear-regression ``loop.Task`` for the multi-device loop checks (compiles in a blink)."""

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.train import loop


def make_task() -> loop.Task:
  """Linear regression with a 64 x 64 weight (4096 elements: large enough for FSDP), batches of 16."""
  w_true = np.random.default_rng(0).normal(size=(64, 64)).astype(np.float32) / 8

  def batch(step):
    x = np.random.default_rng((3, step)).normal(size=(16, 64)).astype(np.float32)
    return {"x": x, "y": x @ w_true}

  def loss(params, extra, b, rng):
    mse = jnp.mean((b["x"] @ params["w"] + params["b"] - b["y"]) ** 2)
    return mse, {"metrics": {"loss/mse": mse}}

  return loop.Task(init=lambda rng: ({"w": 0.1 * jax.random.normal(rng, (64, 64)), "b": jnp.zeros(64)}, {}),
                   loss=loss, batch=batch, local_batch=lambda s, rows: {k: v[rows] for k, v in batch(s).items()},
                   loss_terms=("loss/mse",))
