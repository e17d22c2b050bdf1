"""Planning metrics of the synthetic world: NAVSIM v1's PDM Score (the paper's benchmark figure and GRPO
reward, seeds/000_4e724676378177d8.txt) and the open-loop driving metrics reported beside it.

Modules: ``geometry`` (Pacifica ego constants, oriented boxes), ``tracking`` (LQR + kinematic bicycle
simulation), ``comfort`` (Savitzky-Golay bounds), ``pdm`` (NC, DAC, TTC, C, EP, PDMS), ``driving`` (ADE,
FDE, collision within 3 s, red-light compliance), ``export`` (plain-numpy export for re-checks),
``baselines`` (reference planners, ``evaluate``) and ``scenes`` (hand-built scenes for checks).
"""

from dynvla_jax.metrics.driving import DrivingMetrics, driving_metrics
from dynvla_jax.metrics.pdm import PDMResult, pdm_score, pdm_score_group, reference_progress, score_states
from dynvla_jax.metrics.tracking import simulate

__all__ = ["DrivingMetrics", "PDMResult", "driving_metrics", "pdm_score", "pdm_score_group",
           "reference_progress", "score_states", "simulate"]
