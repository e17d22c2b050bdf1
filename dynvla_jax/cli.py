"""Command-line helpers shared by the experiments: ``field=value`` overrides of frozen dataclasses."""

from __future__ import annotations

import ast
import dataclasses
import typing
from typing import Any


def _coerce(value: str, annotation: Any, name: str) -> Any:
  text = value.strip()
  ann = annotation
  if ann in (bool, "bool"):
    if text.lower() in ("1", "true", "yes", "on"):
      return True
    if text.lower() in ("0", "false", "no", "off"):
      return False
    raise ValueError(f"override {name}: expected a boolean (true/false), got {value!r}")
  if ann in (str, "str"):
    return text
  try:
    parsed = ast.literal_eval(text)
  except (ValueError, SyntaxError):
    parsed = text
  if ann in (int, "int"):
    if isinstance(parsed, bool) or not isinstance(parsed, int):
      raise ValueError(f"override {name}: expected an int, got {value!r}")
  if ann in (float, "float"):
    if isinstance(parsed, bool) or not isinstance(parsed, (int, float)):
      raise ValueError(f"override {name}: expected a number, got {value!r}")
    parsed = float(parsed)
  if isinstance(parsed, list):
    parsed = tuple(parsed)
  is_tuple = typing.get_origin(ann) is tuple or (isinstance(ann, str) and ann.startswith("tuple"))
  if is_tuple and isinstance(parsed, str):
    parsed = tuple(p.strip() for p in parsed.split(",") if p.strip())
  if is_tuple and not isinstance(parsed, tuple):
    parsed = (parsed,)
  return parsed


def parse_overrides(items: list[str], cls: type) -> dict[str, Any]:
  """``["k_max=2", "image_height=96"]`` -> {"k_max": 2, "image_height": 96} for dataclass ``cls``.

  An unknown key raises ValueError listing the valid ones; values are parsed by the field's type.
  """
  fields = {f.name: f for f in dataclasses.fields(cls)}
  try:
    hints = typing.get_type_hints(cls)
  except Exception:  # forward references that cannot be resolved: fall back to the raw annotations
    hints = {n: f.type for n, f in fields.items()}
  out = {}
  for item in items:
    if "=" not in item:
      raise ValueError(f"override {item!r}: expected field=value")
    key, value = item.split("=", 1)
    key = key.strip().lstrip("-").replace("-", "_")
    if key not in fields:
      raise ValueError(f"unknown {cls.__name__} field {key!r}; valid fields: {sorted(fields)}")
    out[key] = _coerce(value, hints.get(key, str), key)
  return out


def add_world_arguments(ap, num_samples_help: str = "default: the whole split") -> None:
  """The options every world-reading experiment shares: preset, workdir, sample count, cache, overrides."""
  from dynvla_jax.world import config as wconfig

  ap.add_argument("--preset", default="small", choices=wconfig.PRESETS)
  ap.add_argument("--workdir", required=True)
  ap.add_argument("--num-samples", type=int, default=None, help=num_samples_help)
  ap.add_argument("--cache-dir", default=None, help="on-disk cache of generated shards")
  ap.add_argument("overrides", nargs="*", help="WorldConfig field=value")


def world_config(args):
  """The WorldConfig of parsed ``add_world_arguments`` options."""
  from dynvla_jax.world import config as wconfig

  return wconfig.get_world_config(args.preset, **parse_overrides(args.overrides, wconfig.WorldConfig))
