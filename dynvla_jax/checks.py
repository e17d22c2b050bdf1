"""The one config-field validator every frozen config's ``__post_init__`` uses.

A bad field is a ValueError that names the class, the field, what was expected and what it got::

    _check = checks.checker("WorldConfig")
    _check(self.dt > 0, "dt", "a positive float (s)", self.dt)
    # ValueError: WorldConfig.dt: expected a positive float (s), got -1.0
"""

from __future__ import annotations

from typing import Any, Callable


def check(cond: bool, cls: str, field: str, allowed: str, got: Any) -> None:
  """Raise ``ValueError("cls.field: expected allowed, got got")`` unless ``cond``."""
  if not cond:
    raise ValueError(f"{cls}.{field}: expected {allowed}, got {got!r}")


def checker(cls: str) -> Callable[[bool, str, str, Any], None]:
  """``check`` bound to one class name: ``checker(cls)(cond, field, allowed, got)``."""

  def _check(cond: bool, field: str, allowed: str, got: Any) -> None:
    check(cond, cls, field, allowed, got)

  return _check
