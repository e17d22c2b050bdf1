"""A toy regression ``Task`` for the train-loop tests (fast: a [4, 2] linear model)."""

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.train import loop


def make_task(poison_from: int | None = None) -> loop.Task:
  """Linear regression; from step ``poison_from`` on, the batch carries a NaN into the "loss/mse" term."""
  w_true = np.arange(8, dtype=np.float32).reshape(4, 2) / 8.0

  def init(rng):
    return {"w": jax.random.normal(rng, (4, 2)) * 0.1, "b": jnp.zeros(2)}, {"seen": jnp.zeros((), jnp.int32)}

  def batch(step):
    rs = np.random.default_rng((7, step))
    x = rs.normal(size=(8, 4)).astype(np.float32)
    bad = poison_from is not None and step + 1 >= poison_from
    return {"x": x, "y": x @ w_true, "scale": np.float32(np.nan if bad else 1.0)}

  def loss_fn(params, extra, batch, rng):
    noise = 0.01 * jax.random.normal(rng, batch["y"].shape)  # uses the step key: tests fold_in
    pred = batch["x"] @ params["w"] + params["b"]
    mse = jnp.mean((pred - batch["y"] - noise) ** 2) * batch["scale"]
    reg = 1e-3 * jnp.sum(params["w"] ** 2)
    return mse + reg, {"metrics": {"loss/mse": mse, "loss/reg": reg}, "extra": {"seen": extra["seen"] + 1}}

  return loop.Task(init=init, loss=loss_fn, batch=batch, loss_terms=("loss/mse", "loss/reg"),
                   progress_keys=("loss",), assets={"name": "toy"})
