"""Orbax checkpoints with three items (openpi ``training/checkpoints.py``) and a validated params loader.

Layout::

    WORKDIR/checkpoints/<step>/train_state/   TrainState (step, params, opt_state, extra): for resuming
    WORKDIR/checkpoints/<step>/params/        inference params only: what the next stage loads
    WORKDIR/checkpoints/<step>/assets/        JSON: the resolved config and anything a loader needs

Saves are periodic, keep the last N and are asynchronous (the device-to-host copy happens before
``save`` returns, so the next, donating, train step cannot corrupt a pending write). Resuming reads
the latest complete step; a partially written step is never "latest" because Orbax commits a step
atomically. ``load_params`` is the hand-off between stages: it restores the inference params and
checks their tree structure, shapes and dtypes against what the caller's model expects
(``check_tree_match``), so a partial or mismatched load raises instead of passing silently.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from dynvla_jax.train import optimizer as optimizer_lib

ITEMS = ("train_state", "params", "assets")
# Readers never call save; (read_only=True would log a warning on every open.)
_READ_ONLY = ocp.CheckpointManagerOptions(create=False)
CHECKPOINT_DIR = "checkpoints"


def _handlers() -> dict[str, ocp.CheckpointHandler]:
  return {"train_state": ocp.StandardCheckpointHandler(), "params": ocp.StandardCheckpointHandler(),
          "assets": ocp.JsonCheckpointHandler()}


class Checkpointer:
  """Thin wrapper over ``ocp.CheckpointManager`` for one workdir."""

  def __init__(self, workdir: str, *, keep: int = 2, async_save: bool = True):
    self.directory = os.path.abspath(os.path.join(workdir, CHECKPOINT_DIR))
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=async_save,
                                           create=True)
    self.manager = ocp.CheckpointManager(self.directory, item_handlers=_handlers(), options=options)

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def save(self, step: int, state: Any, params: Any, assets: dict[str, Any]) -> None:
    self.manager.save(step, args=ocp.args.Composite(
        train_state=ocp.args.StandardSave(state),
        params=ocp.args.StandardSave(params),
        assets=ocp.args.JsonSave(assets)), force=True)

  def restore_state(self, step: int, abstract: Any) -> Any:
    """The train state at ``step``; ``abstract`` is a ShapeDtypeStruct tree carrying shardings."""
    out = self.manager.restore(step, args=ocp.args.Composite(train_state=ocp.args.StandardRestore(abstract)))
    return out.train_state

  def restore_assets(self, step: int) -> dict[str, Any]:
    return self.manager.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore())).assets

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def check_tree_match(expected: Any, got: Any, what: str = "params") -> None:
  """Raise ValueError listing every key path whose presence, shape or dtype differs."""
  exp = {optimizer_lib.path_str(p): x for p, x in jax.tree_util.tree_leaves_with_path(expected)}
  act = {optimizer_lib.path_str(p): x for p, x in jax.tree_util.tree_leaves_with_path(got)}
  problems = [f"missing {k}" for k in sorted(set(exp) - set(act))]
  problems += [f"unexpected {k}" for k in sorted(set(act) - set(exp))]
  for k in sorted(set(exp) & set(act)):
    e, a = exp[k], act[k]
    if tuple(e.shape) != tuple(a.shape) or np.dtype(e.dtype) != np.dtype(a.dtype):
      problems.append(f"{k}: expected {tuple(e.shape)} {np.dtype(e.dtype)}, got {tuple(a.shape)} "
                      f"{np.dtype(a.dtype)}")
  if problems:
    shown = "; ".join(problems[:20]) + (f"; ... ({len(problems)} in all)" if len(problems) > 20 else "")
    raise ValueError(f"{what} do not match the model: {shown}")


@contextlib.contextmanager
def _open_for_reading(workdir: str, step: int | None):
  """A read-only manager over ``workdir``'s checkpoints and the step to read (default: the latest)."""
  directory = os.path.abspath(os.path.join(workdir, CHECKPOINT_DIR))
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"no checkpoints under {directory}")
  with ocp.CheckpointManager(directory, item_handlers=_handlers(), options=_READ_ONLY) as manager:
    step = manager.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no complete checkpoint under {directory}")
    yield manager, step, directory


def load_assets(workdir: str, step: int | None = None) -> tuple[dict[str, Any], int]:
  """The JSON assets of a checkpoint (default: the latest): ``(assets, step)``."""
  with _open_for_reading(workdir, step) as (manager, step, directory):
    return manager.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore())).assets, step


def load_params(workdir: str, expected: Any | None = None, step: int | None = None
                ) -> tuple[Any, dict[str, Any], int]:
  """Inference params and assets of a finished run: ``(params, assets, step)``.

  Args:
    workdir: the run directory (holding ``checkpoints/``).
    expected: optional abstract params (e.g. ``jax.eval_shape`` of the model init) to restore into and
      validate against; without it the stored tree is returned as is.
    step: which checkpoint (default: the latest).
  """
  with _open_for_reading(workdir, step) as (manager, step, directory):
    stored = manager.item_metadata(step)["params"]
    stored = getattr(stored, "tree", stored)
    if expected is not None:
      check_tree_match(expected, stored, what=f"params of {directory}/{step}")
    # Restore onto this process's first device whatever the saving run's sharding was, so that a
    # checkpoint written on an accelerator loads on a CPU and vice versa.
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                          stored if expected is None else expected)
    out = manager.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(target),
                                                        assets=ocp.args.JsonRestore()))
  return out.params, out.assets, step
