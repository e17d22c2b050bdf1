"""Typed, frozen configs shared by every training stage, plus the override / preset / CLI machinery.

Pattern (openpi ``training/config.py``, big_vision ``config.json``): each stage defines one frozen
dataclass that nests the shared ``OptimConfig`` and ``LoopConfig`` with its own model / loss / data
configs; named presets live in a ``Presets`` registry (unique names, close-name suggestions); any leaf
field can be overridden from the command line as ``key=value`` (dotted path ``optim.peak_lr=3e-4`` or,
when unambiguous, the bare leaf name ``peak_lr=3e-4``); an unknown key is a ValueError that lists the
valid ones. The resolved config is written to ``WORKDIR/config.json`` and read back with ``from_dict``.

A new stage (SFT, RFT) defines::

    @dataclasses.dataclass(frozen=True)
    class SFTConfig:
      name: str = "sft"
      model: PolicyConfig = PolicyConfig()
      optim: OptimConfig = OptimConfig(peak_lr=1e-4, warmup_steps=100)
      loop: LoopConfig = LoopConfig(steps=4000, batch_size=6)

    PRESETS = Presets("sft")
    PRESETS.register("tiny", lambda: SFTConfig(...))

and calls ``parse_cli(argv, PRESETS)`` in its thin ``experiments/<stage>.py``.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import json
import os
import typing
from typing import Any, Callable, Mapping, Sequence

from dynvla_jax import checks


_check = checks.check


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  """AdamW with linear warm-up then cosine decay, and global-norm gradient clipping (Appendix B)."""

  peak_lr: float = 1e-4  # maximum learning rate (paper: 1e-4 for the tokenizer and SFT)
  warmup_steps: int = 1000  # linear warm-up from 0 (paper: 1k for the tokenizer)
  decay_steps: int = 0  # length of the whole schedule; 0 = the run's ``loop.steps``
  end_lr_ratio: float = 0.0  # the cosine ends at peak_lr * end_lr_ratio
  b1: float = 0.9  # Adam beta1 (paper: 0.9)
  b2: float = 0.95  # Adam beta2 (paper: 0.95)
  eps: float = 1e-8  # Adam epsilon
  weight_decay: float = 0.01  # decoupled weight decay (PyTorch's AdamW default; the paper gives none)
  # Params whose "/"-joined path matches one of these regexes get no weight decay (1-D params never do).
  # Codebooks are excluded: decay would pull unused codes towards 0, away from the encoder outputs.
  no_decay: tuple[str, ...] = ("codebook", "pos_embedding")
  grad_clip: float = 1.0  # clip the global gradient norm to this (0 disables)
  # Params whose path matches one of these regexes are frozen (zero updates), e.g. the tokenizer in SFT.
  freeze: tuple[str, ...] = ()
  # Average the gradients of this many consecutive steps before one update (optax.MultiSteps); the
  # learning-rate schedule then counts updates, i.e. steps / grad_accum (paper RFT: 6).
  grad_accum: int = 1
  # Keep an exponential moving average of the params with this decay (0 = off; not in the paper) and
  # save it as the checkpoint's weights, the ones evaluation and later stages load (``train.state``).
  ema_decay: float = 0.0

  def __post_init__(self):
    n = "OptimConfig"
    _check(isinstance(self.grad_accum, int) and self.grad_accum >= 1, n, "grad_accum", "an int >= 1",
           self.grad_accum)
    _check(0.0 < self.peak_lr < 1.0, n, "peak_lr", "a float in (0, 1)", self.peak_lr)
    _check(isinstance(self.warmup_steps, int) and self.warmup_steps >= 0, n, "warmup_steps", "an int >= 0",
           self.warmup_steps)
    _check(isinstance(self.decay_steps, int) and self.decay_steps >= 0, n, "decay_steps", "an int >= 0",
           self.decay_steps)
    _check(0.0 <= self.end_lr_ratio <= 1.0, n, "end_lr_ratio", "a float in [0, 1]", self.end_lr_ratio)
    _check(0.0 <= self.b1 < 1.0 and 0.0 <= self.b2 < 1.0, n, "b1/b2", "floats in [0, 1)", (self.b1, self.b2))
    _check(self.weight_decay >= 0.0, n, "weight_decay", "a float >= 0", self.weight_decay)
    _check(self.grad_clip >= 0.0, n, "grad_clip", "a float >= 0", self.grad_clip)
    _check(0.0 <= self.ema_decay < 1.0, n, "ema_decay", "a float in [0, 1)", self.ema_decay)

  def create(self, total_steps: int):
    """The optax transformation (see ``train.optimizer.make``)."""
    from dynvla_jax.train import optimizer  # local import: optimizer imports this module

    return optimizer.make(self, total_steps)


@dataclasses.dataclass(frozen=True)
class LoopConfig:
  """The train loop: length, batch, logging and checkpointing."""

  steps: int = 1000  # total optimizer steps of the run (a rerun with more steps resumes and continues)
  batch_size: int = 32  # examples per step (paper: 32 for the tokenizer)
  seed: int = 0  # seeds the init and the per-step RNG (fold_in(rng, step)) and the data order
  log_every: int = 50  # steps between metrics.jsonl lines / progress-bar updates (host syncs)
  ckpt_every: int = 500  # steps between checkpoints (the last step is always saved)
  keep_checkpoints: int = 2  # keep the last N checkpoints
  async_checkpoints: bool = True  # write checkpoints in the background
  progress: bool = True  # show a tqdm progress bar
  tensorboard: bool = False  # also write TensorBoard events (needs the tensorboard package)

  def __post_init__(self):
    n = "LoopConfig"
    for f in ("steps", "batch_size", "log_every", "ckpt_every", "keep_checkpoints"):
      v = getattr(self, f)
      _check(isinstance(v, int) and v >= 1, n, f, "an int >= 1", v)
    _check(isinstance(self.seed, int) and 0 <= self.seed < 2**31, n, "seed", "an int in [0, 2**31)",
           self.seed)


# Override machinery -----------------------------------------------------------------------------------
def flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
  """Leaf fields of a (nested) config dataclass as {dotted path: value}."""
  out = {}
  for f in dataclasses.fields(cfg):
    v = getattr(cfg, f.name)
    if dataclasses.is_dataclass(v):
      out.update(flatten(v, f"{prefix}{f.name}."))
    else:
      out[f"{prefix}{f.name}"] = v
  return out


def _resolve_key(cfg: Any, key: str) -> str:
  leaves = flatten(cfg)
  if key in leaves:
    return key
  matches = [k for k in leaves if k.rsplit(".", 1)[-1] == key]
  if len(matches) == 1:
    return matches[0]
  if len(matches) > 1:
    raise ValueError(f"override key {key!r} is ambiguous: expected one of {matches}")
  close = difflib.get_close_matches(key, list(leaves) + [k.rsplit(".", 1)[-1] for k in leaves], n=3)
  hint = f" (did you mean {close}?)" if close else ""
  raise ValueError(f"unknown config key {key!r}{hint}; valid keys: {sorted(leaves)}")


def _parse_value(text: str, current: Any, key: str) -> Any:
  """Parse a command-line string to the type of the field's current value."""
  try:
    if isinstance(current, bool):
      low = text.strip().lower()
      if low in ("1", "true", "yes", "on"):
        return True
      if low in ("0", "false", "no", "off"):
        return False
      raise ValueError(text)
    if isinstance(current, int):
      return int(text)
    if isinstance(current, float):
      return float(text)
    if isinstance(current, str):
      return text
    if isinstance(current, tuple):
      if text.strip() in ("", "()"):
        return ()
      try:
        value = ast.literal_eval(text)
      except (ValueError, SyntaxError):
        value = tuple(s.strip() for s in text.split(","))
      value = tuple(value) if isinstance(value, (list, tuple)) else (value,)
      if current and not isinstance(current[0], str):
        value = tuple(type(current[0])(v) for v in value)
      return value
    return ast.literal_eval(text)
  except (ValueError, SyntaxError, TypeError) as e:
    raise ValueError(f"override {key}: expected a value of type {type(current).__name__}, "
                     f"got {text!r}") from e


def _replace_path(cfg: Any, path: Sequence[str], value: Any) -> Any:
  head, *rest = path
  if not rest:
    return dataclasses.replace(cfg, **{head: value})
  return dataclasses.replace(cfg, **{head: _replace_path(getattr(cfg, head), rest, value)})


def override(cfg: Any, overrides: Mapping[str, Any]) -> Any:
  """A copy of ``cfg`` with leaf fields replaced; string values are parsed to the field's type.

  Keys are dotted paths or unambiguous leaf names. Unknown keys raise ValueError listing the valid
  ones; every ``__post_init__`` runs again, so invalid values raise too.
  """
  for key, value in overrides.items():
    path = _resolve_key(cfg, key)
    current = flatten(cfg)[path]
    if isinstance(value, str) and not isinstance(current, str):
      value = _parse_value(value, current, path)
    cfg = _replace_path(cfg, path.split("."), value)
  return cfg


def parse_overrides(items: Sequence[str]) -> dict[str, str]:
  """["a.b=1", "c=x"] -> {"a.b": "1", "c": "x"}."""
  out = {}
  for item in items:
    if "=" not in item:
      raise ValueError(f"override: expected key=value, got {item!r}")
    k, v = item.split("=", 1)
    out[k.strip()] = v
  return out


def to_dict(cfg: Any) -> dict[str, Any]:
  return dataclasses.asdict(cfg)


def from_dict(cls: type, data: Mapping[str, Any]) -> Any:
  """Rebuild a (nested) config dataclass from ``to_dict`` output (JSON lists become tuples)."""
  hints = typing.get_type_hints(cls)
  kwargs = {}
  names = {f.name for f in dataclasses.fields(cls)}
  unknown = sorted(set(data) - names)
  if unknown:
    raise ValueError(f"{cls.__name__}: unknown field(s) {unknown}; valid fields: {sorted(names)}")
  for f in dataclasses.fields(cls):
    if f.name not in data:
      continue
    v, t = data[f.name], hints[f.name]
    if dataclasses.is_dataclass(t):
      v = from_dict(t, v)
    elif isinstance(v, list):
      v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
    kwargs[f.name] = v
  return cls(**kwargs)


def save(cfg: Any, workdir: str, name: str = "config.json") -> str:
  """Write the resolved config as JSON to ``workdir/name`` and return the path."""
  os.makedirs(workdir, exist_ok=True)
  path = os.path.join(workdir, name)
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(to_dict(cfg), f, indent=2, sort_keys=True)
  os.replace(tmp, path)
  return path


def load(cls: type, workdir: str, name: str = "config.json") -> Any:
  with open(os.path.join(workdir, name)) as f:
    return from_dict(cls, json.load(f))


def diff(a: Any, b: Any) -> dict[str, tuple[Any, Any]]:
  """Leaf fields that differ between two configs of one type: {path: (a value, b value)}."""
  fa, fb = flatten(a), flatten(b)
  return {k: (fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)}


# Presets ------------------------------------------------------------------------------------------------
class Presets:
  """Named config factories of one stage, with a uniqueness check and close-name suggestions."""

  def __init__(self, stage: str):
    self.stage = stage
    self._factories: dict[str, Callable[[], Any]] = {}

  def register(self, name: str, factory: Callable[[], Any]) -> None:
    if name in self._factories:
      raise ValueError(f"{self.stage} preset {name!r} registered twice")
    self._factories[name] = factory

  @property
  def names(self) -> tuple[str, ...]:
    return tuple(self._factories)

  def get(self, name: str, **overrides: Any) -> Any:
    if name not in self._factories:
      close = difflib.get_close_matches(name, self.names, n=2)
      hint = f" (did you mean {close}?)" if close else ""
      raise ValueError(f"{self.stage} preset: expected one of {self.names}, got {name!r}{hint}")
    cfg = self._factories[name]()
    return override(cfg, overrides) if overrides else cfg


@dataclasses.dataclass(frozen=True)
class CliArgs:
  """What ``parse_cli`` returns: the resolved config and the run options that are not config fields."""

  config: Any
  preset: str
  workdir: str
  overwrite: bool
  extra: dict[str, Any]
  mesh: Any = None  # the jax.sharding.Mesh of --mesh (None: the stages' default, every device on data)


def parse_cli(argv: Sequence[str] | None, presets: Presets, *, description: str = "",
              add_arguments: Callable[[argparse.ArgumentParser], None] | None = None) -> CliArgs:
  """``--preset P --workdir DIR [--steps N] [--seed S] [--overwrite] [--mesh data=4,fsdp=2] [--cpu-devices N]
  [key=value ...]``.

  ``--steps`` and ``--seed`` are shorthands for ``loop.steps=`` and ``loop.seed=``; ``add_arguments``
  lets a stage add its own options (they come back in ``CliArgs.extra``). ``--mesh`` is a run option,
  not a config field (a run saved on one mesh resumes on another): with several hosts
  ``jax.distributed`` is initialised first from the environment (``train.sharding``), then the mesh is
  built over every device and returned in ``CliArgs.mesh``. ``--cpu-devices N`` first splits the CPU into
  N devices (``sharding.set_cpu_devices``), so it must come before anything touches a device: no module
  of the package makes a jax array at import.
  """
  parser = argparse.ArgumentParser(description=description)
  parser.add_argument("--preset", default=presets.names[0], help=f"one of {presets.names}")
  parser.add_argument("--workdir", required=True, help="run directory (an existing one is resumed)")
  parser.add_argument("--steps", type=int, default=None, help="total train steps (loop.steps)")
  parser.add_argument("--seed", type=int, default=None, help="loop.seed")
  parser.add_argument("--overwrite", action="store_true", help="delete the workdir's run and start afresh")
  parser.add_argument("--mesh", default=None,
                      help="device mesh, e.g. data=4,fsdp=2 (default: every device on data; see train.sharding)")
  parser.add_argument("--cpu-devices", type=int, default=None,
                      help="split this host's CPU into N XLA devices, data-parallel under the default mesh "
                           "(train.sharding.set_cpu_devices; on a 2-core host 2 makes the SFT step 6-16%% faster)")
  parser.add_argument("overrides", nargs="*", help="config overrides key=value (dotted or leaf names)")
  if add_arguments is not None:
    add_arguments(parser)
  args = parser.parse_args(argv)
  overrides = parse_overrides(args.overrides)
  if args.steps is not None:
    overrides["loop.steps"] = args.steps
  if args.seed is not None:
    overrides["loop.seed"] = args.seed
  cfg = presets.get(args.preset, **overrides)
  known = {"preset", "workdir", "steps", "seed", "overwrite", "overrides", "mesh", "cpu_devices"}
  extra = {k: v for k, v in vars(args).items() if k not in known}
  from dynvla_jax.train import sharding  # local import: sharding -> optimizer -> this module

  if args.cpu_devices is not None:
    sharding.set_cpu_devices(args.cpu_devices)
  sharding.parse_mesh_spec(args.mesh)  # a malformed spec fails before any device is touched
  sharding.initialize_distributed()
  mesh = sharding.make_mesh(args.mesh)
  return CliArgs(config=cfg, preset=args.preset, workdir=args.workdir, overwrite=args.overwrite, extra=extra,
                 mesh=mesh)
