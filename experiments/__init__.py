"""The command-line runs, ``python -m experiments.<name>`` (README). Importing the package first
re-executes such a run once with glibc's malloc tunables (``dynvla_jax.hostenv``), before JAX starts."""

from dynvla_jax import hostenv

hostenv.reexec(__name__)
