"""Closed-loop driving in the procedural world, scored as Bench2Drive (Jia et al. 2024).

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 4) reports the closed-loop Bench2Drive benchmark beside
NAVSIM's open-loop PDMS. ``run(cfg, workdir, policy)`` drives held-out routes with the privileged
expert, constant velocity and optionally a trained policy, and returns (and writes) the Driving Score,
Success Rate and per-ability success; ``table_markdown(summary)`` formats the paper-style table.
"""

from dynvla_jax.closed_loop.config import PRESETS, ClosedLoopConfig, get_config
from dynvla_jax.closed_loop.runner import BASELINES, merge, run, table_markdown

__all__ = ["BASELINES", "PRESETS", "ClosedLoopConfig", "get_config", "merge", "run", "table_markdown"]
