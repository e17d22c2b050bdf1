"""dynvla_jax: a JAX/Flax functional reimplementation of DynVLA.

DynVLA ("Learning World Dynamics for Action Reasoning in Autonomous Driving") predicts compact
dynamics tokens before FAST action tokens. This package holds the built-in procedural driving
world (``dynvla_jax.world``), and the stages that train and score on it.
"""

__version__ = "0.1.0"
