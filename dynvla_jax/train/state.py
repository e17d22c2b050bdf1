"""Train state, abstract initialisation and the pure train step shared by all stages.

* ``init_train_state``: ``jax.eval_shape`` of the init -> ``sharding.state_shardings`` -> ``jax.jit(init,
  out_shardings=...)``, so parameters are created where they will live (big_vision ``train.py``,
  openpi ``init_train_state``) and a device mesh is a change in ``sharding`` only.
* ``make_train_step``: ``(state, batch, rng) -> (state, metrics)``, pure; the per-step key is
  ``fold_in(rng, state.step)``, so a resumed run draws the same randomness as an uninterrupted one.
  The caller jits it with ``donate_argnums=0`` (``jit_train_step``).
* ``optim.ema_decay`` > 0 keeps an exponential moving average of the params in ``TrainState.ema``
  (Polyak averaging, with the warm-up decay ``min(decay, (1 + t) / (10 + t))`` of TensorFlow's
  ``ExponentialMovingAverage``, so a short run does not average in its random init); the train loop
  then saves the average as the checkpoint's ``params`` item, the weights every later reader loads.

A stage provides a loss function ``loss_fn(params, extra, batch, rng) -> (loss, aux)`` where ``aux``
holds ``"metrics"`` (a dict of arrays: scalars are averaged between log steps, arrays such as code
counts are summed) and optionally ``"extra"``, the new value of the stage's non-gradient state
(e.g. the VQ usage EMA). An optional ``post_update(state, aux, rng) -> (state, metrics)`` runs after
the optimizer update (e.g. dead-code restarts).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh

from dynvla_jax.train import sharding

Params = Any
LossFn = Callable[[Params, Any, Any, jax.Array], tuple[jax.Array, dict[str, Any]]]
PostUpdateFn = Callable[["TrainState", dict[str, Any], jax.Array], tuple["TrainState", dict[str, Any]]]


@struct.dataclass
class TrainState:
  step: jax.Array  # int32 [] optimizer steps taken
  params: Params
  opt_state: optax.OptState
  extra: Any  # stage-owned state that is not trained by gradients ({} if none)
  ema: Params = None  # moving average of ``params`` (None unless ``optim.ema_decay`` > 0)


def init_train_state(init_fn: Callable[..., tuple[Params, Any]], tx: optax.GradientTransformation,
                     rng: jax.Array, mesh: Mesh, *init_args: Any,
                     materialize: bool = True, ema: bool = False) -> tuple[Any, Any]:
  """Build the state abstractly, derive shardings, then initialise under jit with ``out_shardings``.

  Args:
    init_fn: (rng, *init_args) -> (params, extra).
    tx: the optimizer.
    rng: init key.
    mesh: from ``sharding.make_mesh``.
    *init_args: extra jit arguments of ``init_fn`` (e.g. a data batch for a data-dependent init),
      passed as arguments rather than closed over so that they never become compile-time constants.
    materialize: False returns the abstract state (ShapeDtypeStructs with shardings) without
      allocating anything, which is all a checkpoint restore needs.
    ema: also hold a moving average of the params (``TrainState.ema``), starting at the init.

  Returns:
    (state, state shardings pytree).
  """

  def init(rng, *args):
    params, extra = init_fn(rng, *args)
    average = jax.tree.map(jnp.copy, params) if ema else None
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), extra=extra,
                      ema=average)

  abstract = jax.eval_shape(init, rng, *init_args)
  shardings = sharding.state_shardings(abstract, mesh)
  if not materialize:
    return abstract_state(abstract, shardings), shardings
  return jax.jit(init, out_shardings=shardings)(rng, *init_args), shardings


def abstract_state(state_or_shape: Any, shardings: Any) -> Any:
  """ShapeDtypeStructs carrying shardings (what a checkpoint restore needs)."""
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state_or_shape,
                      shardings)


def _global_norm(tree: Any) -> jax.Array:
  leaves = jax.tree.leaves(tree)
  if not leaves:
    return jnp.zeros((), jnp.float32)
  return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def ema_decay_at(decay: float, step: jax.Array) -> jax.Array:
  """The averaging weight of the old average at update ``step`` (0-based): ``min(decay, (1+t)/(10+t))``."""
  t = jnp.asarray(step, jnp.float32)
  return jnp.minimum(decay, (1.0 + t) / (10.0 + t))


def update_ema(ema: Params, params: Params, decay: float, step: jax.Array) -> Params:
  """``d * ema + (1 - d) * params`` leaf by leaf, with ``d = ema_decay_at(decay, step)``."""
  d = ema_decay_at(decay, step)
  return jax.tree.map(lambda e, p: (d * e + (1.0 - d) * p).astype(e.dtype), ema, params)


def inference_params(state: TrainState) -> Params:
  """The weights a finished run is evaluated and reloaded with: the moving average when kept."""
  return state.params if state.ema is None else state.ema


def make_train_step(loss_fn: LossFn, tx: optax.GradientTransformation,
                    lr_schedule: optax.Schedule | None = None,
                    post_update: PostUpdateFn | None = None, ema_decay: float = 0.0
                    ) -> Callable[[TrainState, Any, jax.Array], tuple[TrainState, dict]]:
  """The pure train step ``(state, batch, rng) -> (new state, metrics)``.

  ``metrics`` holds the loss function's metrics plus ``loss``, ``grad_norm``, ``param_norm``,
  ``update_norm`` and (given a schedule) ``lr`` (big_vision ``update_fn``). With ``ema_decay`` > 0
  the state must hold an average (``init_train_state(..., ema=True)``), updated after each step.
  """
  if not 0.0 <= ema_decay < 1.0:
    raise ValueError(f"make_train_step: expected ema_decay in [0, 1), got {ema_decay!r}")

  def train_step(state: TrainState, batch: Any, rng: jax.Array) -> tuple[TrainState, dict[str, Any]]:
    rng = jax.random.fold_in(rng, state.step)
    k_loss, k_post = jax.random.split(rng)
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state.extra, batch, k_loss)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                              extra=aux.get("extra", state.extra))
    if ema_decay > 0:
      if state.ema is None:
        raise ValueError("make_train_step: ema_decay > 0 needs a state built with init_train_state(..., "
                         "ema=True)")
      new_state = new_state.replace(ema=update_ema(state.ema, params, ema_decay, state.step))
    metrics = dict(aux.get("metrics", {}))
    if post_update is not None:
      new_state, more = post_update(new_state, aux, k_post)
      metrics.update(more)
    metrics.update(loss=loss, grad_norm=_global_norm(grads), param_norm=_global_norm(params),
                   update_norm=_global_norm(updates))
    if lr_schedule is not None:
      metrics["lr"] = lr_schedule(state.step)
    return new_state, metrics

  return train_step


def jit_train_step(train_step: Callable, state_shardings: Any, mesh: Mesh) -> Callable:
  """jit with the state donated and explicit out_shardings (state as given, metrics replicated)."""
  return jax.jit(train_step, donate_argnums=(0,), out_shardings=(state_shardings, sharding.replicated(mesh)))
