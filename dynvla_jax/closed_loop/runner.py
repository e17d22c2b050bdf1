"""Closed-loop evaluation of planners on the held-out routes: rollouts, Bench2Drive table, GIFs.

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 4) reports Bench2Drive's Driving Score, Success Rate and
multi-ability success (Jia et al. 2024). ``run`` drives every route with every planner -- the
privileged expert, constant velocity, and optionally a trained policy (an SFT / RFT workdir, or the
ego-status MLP) -- and writes ``summary.json``, ``table.md`` and one animated GIF per planner.

Each replanning step is: the planner is called once for all routes (the expert and constant velocity
inside one jit-compiled call vmapped over routes; a learned policy as one batched ``Planner.plan`` call
on the rendered camera frames O_(t - frame_dt), O_t, the instruction and the ego state), then one
jit-compiled, vmapped ``sim.advance`` drives every route for ``replan_s``.
"""

from __future__ import annotations

import collections
import functools
import json
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax import files
from dynvla_jax.closed_loop import animation
from dynvla_jax.closed_loop import sim
from dynvla_jax.closed_loop.config import ClosedLoopConfig, get_config
from dynvla_jax.metrics import bench2drive
from dynvla_jax.world import config as wconfig

BASELINES: tuple[str, ...] = ("expert", "constant_velocity")
ROW_NAMES = {"expert": "Expert (privileged)", "constant_velocity": "Constant velocity"}
# Families whose routes are animated first (the scenario-driven ones).
GIF_ORDER = ("emergency_brake", "overtaking", "give_way", "traffic_light", "turn_left", "cut_in",
             "turn_right", "lane_follow")


# Compiled, route-vmapped functions (the config is static) -------------------------------------------
def init_batch(keys, families, cfg: ClosedLoopConfig):
  """(Route, SimState, prefix) of the routes of ``keys`` [N, 2] and ``families`` [N], batched [N]."""
  return _init_routes(sim.sample_scenarios(keys, np.asarray(families), cfg), cfg)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _init_routes(scenarios, cfg: ClosedLoopConfig):
  return jax.vmap(lambda sc: sim.init_route(sc, cfg))(scenarios)


@functools.partial(jax.jit, static_argnames=("cfg",))
def advance_batch(routes, state, plans, cfg: ClosedLoopConfig):
  return jax.vmap(lambda r, s, p: sim.advance(r, s, p, cfg))(routes, state, plans)


@functools.partial(jax.jit, static_argnames=("cfg",))
def expert_batch(routes, state, memory, cfg: ClosedLoopConfig):
  return jax.vmap(lambda r, s, m: sim.expert_plan(r, s, m, cfg))(routes, state, memory)


@functools.partial(jax.jit, static_argnames=("cfg",))
def constant_velocity_batch(routes, state, cfg: ClosedLoopConfig):
  return jax.vmap(lambda r, s: sim.constant_velocity_plan(r, s, cfg))(routes, state)


@functools.partial(jax.jit, static_argnames=("cfg",))
def observe_at_batch(routes, poses, logs, times, cfg: ClosedLoopConfig):
  """Camera frames [R, H, W, 3] from rear-axle poses [R, 3] with agents ``logs`` [R, A] at ``times`` [R]."""
  return jax.vmap(lambda r, p, lg, t: sim.observe_at(r, p, lg, t, cfg))(routes, poses, logs, times)


def observe_batch(routes, state, cfg: ClosedLoopConfig):
  """The camera frames [R, H, W, 3] of the current states."""
  return observe_at_batch(routes, state.ego[:, :3], state.agents, state.t, cfg)


@functools.partial(jax.jit, static_argnames=("cfg",))
def bev_batch(routes, state, cfg: ClosedLoopConfig):
  return jax.vmap(lambda r, s: sim.bev(r, s, cfg))(routes, state)


def prefix_images(routes, prefix, cfg: ClosedLoopConfig) -> np.ndarray:
  """Camera frames [R, frames_back, H, W, 3] of the scripted prefix (the same compiled renderer as
  ``observe_batch``)."""
  poses, logs = prefix
  n = poses.shape[0]
  frames = []
  for j in range(cfg.frames_back):
    t = jnp.full((n,), -cfg.world_config().frame_dt + j * cfg.replan_s, jnp.float32)
    frames.append(np.asarray(observe_at_batch(routes, poses[:, j], jax.tree.map(lambda x: x[:, j], logs), t,
                                              cfg)))
  return np.stack(frames, axis=1)


@functools.partial(jax.jit, static_argnames=("cfg",))
def ego_state_batch(state, cfg: ClosedLoopConfig):
  del cfg
  return jax.vmap(sim.ego_state)(state)


@functools.partial(jax.jit, static_argnames=("cfg",))
def finalize_batch(state, cfg: ClosedLoopConfig):
  return jax.vmap(lambda s: sim.finalize(s, cfg))(state)


@functools.partial(jax.jit, static_argnames=("cfg",))
def plans_to_world(state, plans, cfg: ClosedLoopConfig):
  del cfg
  return jax.vmap(sim.plan_to_world)(state, plans)


def _take(tree, idx):
  return jax.tree.map(lambda x: x[np.asarray(idx)], tree)


# Planners -------------------------------------------------------------------------------------------
class Method:
  """A planner in the closed loop: ``plan(routes, state, frames) -> plans [R, 8, 3]`` (ego frames).

  ``frames`` is (O_(t - frame_dt), O_t), each uint8 [R, H, W, 3], when ``needs_images`` (else None).
  ``reset(num_routes)`` is called before every rollout.
  """

  def __init__(self, name: str, fn: Callable | None, needs_images: bool = False):
    self.name, self._fn, self.needs_images = name, fn, needs_images
    self.valid: list[np.ndarray] = []

  def reset(self, num_routes: int) -> None:
    del num_routes
    self.valid = []

  def plan(self, routes, state, frames) -> np.ndarray:
    return self._fn(routes, state, frames)


class ExpertMethod(Method):
  """The privileged expert, with its one piece of memory: the lateral move it chose at its previous call."""

  def __init__(self, cfg: ClosedLoopConfig):
    super().__init__("expert", None)
    self.cfg = cfg
    self.memory = None

  def reset(self, num_routes: int) -> None:
    super().reset(num_routes)
    self.memory = jnp.tile(jnp.asarray(sim.EXPERT_MEMORY0, jnp.float32), (num_routes, 1))

  def plan(self, routes, state, frames):
    del frames
    plans, self.memory = expert_batch(routes, state, self.memory, self.cfg)
    return plans


def baseline(name: str, cfg: ClosedLoopConfig) -> Method:
  """The expert or constant-velocity planner."""
  if name == "expert":
    return ExpertMethod(cfg)
  if name == "constant_velocity":
    return Method(name, lambda r, s, f: constant_velocity_batch(r, s, cfg))
  raise ValueError(f"method: expected one of {BASELINES}, got {name!r}")


def planner_method(planner, cfg: ClosedLoopConfig, name: str = "policy") -> Method:
  """A ``policy.planner.Planner`` (camera frames, instruction, ego state) as a closed-loop ``Method``.

  Raises:
    ValueError: the planner reads another camera resolution than the routes' world preset renders, or
      not two frames.
  """
  from dynvla_jax.policy import planner as planner_lib

  w = cfg.world_config()
  if tuple(planner.config.image_size) != (w.image_height, w.image_width):
    raise ValueError(f"policy: reads {tuple(planner.config.image_size)} images but world preset "
                     f"{cfg.world_preset!r} renders {(w.image_height, w.image_width)}; run the closed loop "
                     f"with the preset the policy was trained on")
  if planner.config.num_frames != 2:
    raise ValueError(f"policy: expected a policy reading 2 camera frames, got {planner.config.num_frames}")
  method = Method(name, None, needs_images=True)

  def fn(routes, state, frames):
    obs = planner_lib.Observation(images=np.stack(frames, axis=1),
                                  instruction=np.asarray(routes.instruction, np.int32),
                                  ego_state=np.asarray(ego_state_batch(state, cfg)))
    out = planner.plan(obs)
    method.valid.append(np.asarray(out.valid))
    return out.trajectory

  method._fn = fn
  return method


def ego_mlp_method(mlp, cfg: ClosedLoopConfig, name: str = "policy") -> Method:
  """A ``stages.ego_mlp.EgoMLPPlanner`` (ego state and command only) as a closed-loop ``Method``."""

  def fn(routes, state, frames):
    del frames
    return mlp.plan(np.asarray(ego_state_batch(state, cfg)), np.asarray(routes.scenario.command))

  return Method(name, fn)


def load_policy(workdir: str, cfg: ClosedLoopConfig, *, fallback: str = "stand_still", decode=None) -> Method:
  """A trained policy workdir as a closed-loop ``Method``: SFT / RFT (camera, instruction, ego state) or
  the ego-status MLP (ego state and command).

  Raises:
    ValueError: ``workdir`` is missing, holds no checkpoint, is another stage's run, or the policy was
      trained on another camera resolution than the routes' world preset renders.
  """
  from dynvla_jax.train import checkpoints

  if not os.path.isdir(workdir):
    raise ValueError(f"--policy {workdir!r}: expected a trained SFT, RFT or ego_mlp workdir, but the "
                     f"directory does not exist")
  try:
    assets, _ = checkpoints.load_assets(workdir)
  except (FileNotFoundError, ValueError, OSError) as e:
    raise ValueError(f"--policy {workdir!r}: expected a trained SFT, RFT or ego_mlp workdir, found no "
                     f"checkpoint ({e})") from e
  stage = assets.get("stage") if isinstance(assets, dict) else None
  if stage == "ego_mlp":
    from dynvla_jax.stages import ego_mlp

    return ego_mlp_method(ego_mlp.load(workdir), cfg)
  if stage not in ("sft", "rft"):
    raise ValueError(f"--policy {workdir!r}: expected an SFT, RFT or ego_mlp run, got a checkpoint of stage "
                     f"{stage!r}")
  from dynvla_jax.stages import sft

  planner, _ = sft.load(workdir, decode=decode, fallback=fallback)
  try:
    return planner_method(planner, cfg)
  except ValueError as e:
    raise ValueError(f"--policy {workdir!r}: {e}") from e


def as_method(policy, cfg: ClosedLoopConfig, *, fallback: str = "stand_still", decode=None) -> Method:
  """A policy given as a workdir, a ``Planner``, an ``EgoMLPPlanner`` or a ``Method``."""
  if isinstance(policy, Method):
    return policy
  if isinstance(policy, (str, os.PathLike)):
    return load_policy(os.fspath(policy), cfg, fallback=fallback, decode=decode)
  if hasattr(policy, "vocab") and hasattr(policy, "config"):  # policy.planner.Planner
    return planner_method(policy, cfg)
  if hasattr(policy, "norm") and hasattr(policy, "plan"):  # stages.ego_mlp.EgoMLPPlanner
    return ego_mlp_method(policy, cfg)
  raise ValueError(f"policy: expected a workdir, a Planner, an EgoMLPPlanner or a Method, got "
                   f"{type(policy).__name__}")


# Rollout --------------------------------------------------------------------------------------------
def gif_indices(cfg: ClosedLoopConfig) -> list[int]:
  """Routes animated: the first route of each family, scenario-driven families first."""
  fams = [cfg.families.index(f) for f in GIF_ORDER if f in cfg.families]
  return fams[:min(cfg.gif_routes, cfg.num_routes)]


def rollout(cfg: ClosedLoopConfig, routes, state, prefix, method: Method, *, record: list[int] = (),
            log: Callable[[str], None] | None = None) -> tuple[Any, list[dict]]:
  """Drive every route with ``method`` for the time budget: (final state, frames of the ``record`` routes).

  The loop stops early once every route has ended.
  """
  record = list(record)
  method.reset(int(np.asarray(routes.family).shape[0]))
  frames: list[dict] = []
  images = collections.deque(maxlen=cfg.frames_back + 1)
  if method.needs_images:
    pre = np.asarray(prefix_images(routes, prefix, cfg))
    for j in range(cfg.frames_back):
      images.append(pre[:, j])
  sub = _take(routes, record) if record else None
  t0 = time.perf_counter()
  for r in range(cfg.num_replans):
    if method.needs_images:
      images.append(np.asarray(observe_batch(routes, state, cfg)))
      plans = method.plan(routes, state, (images[0], images[-1]))
    else:
      plans = method.plan(routes, state, None)
    plans = jnp.asarray(plans, jnp.float32)
    if record:
      s_sub = _take(state, record)
      cam = images[-1][np.asarray(record)] if method.needs_images else observe_batch(sub, s_sub, cfg)
      frames.append(jax.device_get({
          "t": float(r * cfg.replan_s), "camera": cam, "bev": bev_batch(sub, s_sub, cfg),
          "ego": s_sub.ego[:, :3], "agent_box": sim.agent_boxes_of(sub.scenario, s_sub.agents),
          "agent_valid": s_sub.agents.valid, "plan": plans_to_world(s_sub, plans[np.asarray(record)], cfg),
          "light": jax.vmap(lambda lp, t: lp.state(t))(sub.scenario.light, s_sub.t),
          "counts": s_sub.counts, "done": s_sub.done}))
    state, _ = advance_batch(routes, state, plans, cfg)
    done = np.asarray(state.done)
    if log is not None and (r + 1) % max(1, cfg.num_replans // 5) == 0:
      log(f"  {method.name}: t={(r + 1) * cfg.replan_s:.1f}s, {int(done.sum())}/{done.size} routes ended, "
          f"{time.perf_counter() - t0:.1f}s")
    if done.all():
      break
  return state, frames


def _outcome(rec: dict, i: int) -> str:
  if rec["completed"][i]:
    return "completed"
  if rec["deviated"][i]:
    return "left the route"
  if rec["blocked"][i]:
    return "blocked"
  return "timeout"


def evaluate(cfg: ClosedLoopConfig, method: Method, routes, state0, prefix, *, gif_path: str | None = None,
             log: Callable[[str], None] | None = None) -> dict:
  """Score one planner on the routes: ``bench2drive.summarize`` plus how routes ended and timings."""
  t0 = time.perf_counter()
  record = gif_indices(cfg) if gif_path else []
  state, frames = rollout(cfg, routes, state0, prefix, method, record=record, log=log)
  rec = jax.device_get(finalize_batch(state, cfg))
  seconds = time.perf_counter() - t0
  fam = [wconfig.FAMILIES[int(f)] for f in np.asarray(routes.family)]
  out = bench2drive.summarize(rec["completion"], rec["counts"], rec["outside_share"], fam)
  out["ended"] = {k: float(100 * np.mean(rec[k])) for k in ("completed", "deviated", "blocked", "timed_out")}
  out["per_route"] = [{"family": f, "completion": float(rec["completion"][i]),
                       "counts": {k: int(n) for k, n in zip(bench2drive.INFRACTIONS, rec["counts"][i])},
                       "outside_share": float(rec["outside_share"][i]), "outcome": _outcome(rec, i),
                       "end_t": float(rec["end_t"][i]), "score": out["scores"][i]} for i, f in enumerate(fam)]
  del out["scores"], out["successes"]
  out["seconds"] = seconds
  if method.valid:
    out["valid_plans"] = float(100 * np.mean(np.concatenate(method.valid)))
  if gif_path and frames:
    routes_np = jax.device_get(routes)
    info = [animation.route_info(jax.tree.map(lambda x, i=i: x[i], routes_np), routes_np.family[i],
                                 _outcome(rec, i)) for i in record]
    animation.write_gif(gif_path, frames, info, title=f"{method.name}: closed loop, preset {cfg.world_preset}")
  return out


def run(cfg: ClosedLoopConfig | str = "small", workdir: str | None = None, policy: Any = None, *,
        methods: tuple[str, ...] = BASELINES, policy_name: str | None = None, fallback: str = "stand_still",
        decode=None, gif: bool = True, log: Callable[[str], None] | None = print) -> dict:
  """Closed-loop evaluation of the baselines (and a policy) on the held-out routes.

  Args:
    cfg: a ``ClosedLoopConfig`` or a preset name ("tiny", "small", ...).
    workdir: where summary.json, table.md and routes_<method>.gif go (None: nothing is written).
    policy: the policy that drives beside the baselines: a trained SFT / RFT / ego_mlp workdir, a
      ``policy.planner.Planner``, a ``stages.ego_mlp.EgoMLPPlanner`` or a ``Method``.
    methods: the baseline rows (subset of ``BASELINES``).
    policy_name: the policy row's name in the table (default "Policy (<workdir basename>)").
    fallback: plan of an invalid policy output (``policy.planner.FALLBACKS``).
    decode: a ``policy.decoding.DecodeConfig`` (default greedy).
    gif: write the animations.
    log: progress messages (None: silent).

  Returns:
    {"rows": {row name: {"driving_score", "success_rate", "abilities", "mean_ability", "per_family",
     "completion", "infractions", "ended", "per_route", ...}}, "methods": {row name: method key},
     "num_routes", "config", "seconds"}; DS, SR and success rates in percent.
  """
  if isinstance(cfg, str):
    cfg = get_config(cfg)
  for m in methods:
    if m not in BASELINES:
      raise ValueError(f"methods: expected names from {BASELINES}, got {m!r}")
  say = log or (lambda s: None)
  planners = [(ROW_NAMES[m], m, baseline(m, cfg)) for m in methods]
  if policy is not None:
    label = os.path.basename(os.path.normpath(policy)) if isinstance(policy, (str, os.PathLike)) else "policy"
    name = policy_name or f"Policy ({label})"
    planners.append((name, "policy", as_method(policy, cfg, fallback=fallback, decode=decode)))
  if not planners:
    raise ValueError("run: expected at least one method or a policy")
  if workdir:
    os.makedirs(workdir, exist_ok=True)
  t0 = time.perf_counter()
  keys, fams = sim.route_keys(cfg)
  routes, state0, prefix = init_batch(keys, jnp.asarray(fams), cfg)
  jax.block_until_ready(state0)
  t_init = time.perf_counter() - t0
  say(f"closed loop: {cfg.num_routes} routes ({cfg.routes_per_family} per family), {cfg.duration_s:.0f}s "
      f"budget, {cfg.route_length_m:.0f} m, preset {cfg.world_preset} ({t_init:.1f}s to build)")
  rows, keys_of = {}, {}
  for name, key, method in planners:
    gif_path = os.path.join(workdir, f"routes_{key}.gif") if (workdir and gif and cfg.gif_routes) else None
    rows[name] = evaluate(cfg, method, routes, state0, prefix, gif_path=gif_path, log=log)
    keys_of[name] = key
    r = rows[name]
    say(f"{name}: DS {r['driving_score']:.1f}, SR {r['success_rate']:.1f}%, RC {r['completion']:.1f}% "
        f"({r['seconds']:.1f}s)")
  summary = {"rows": rows, "methods": keys_of, "num_routes": cfg.num_routes, "config": cfg.to_dict(),
             "policy": policy if isinstance(policy, (str, type(None))) else type(policy).__name__, "seconds": {"init": t_init, **{n: r["seconds"] for n, r in rows.items()},
                                           "total": time.perf_counter() - t0}}
  if workdir:
    _write(summary, workdir)
  return summary


def _write(summary: dict, workdir: str) -> None:
  """summary.json (whole or not at all) and table.md of a run's summary into ``workdir``."""
  os.makedirs(workdir, exist_ok=True)
  files.atomic_write_text(os.path.join(workdir, "summary.json"), json.dumps(summary, indent=2, default=list))
  files.atomic_write_text(os.path.join(workdir, "table.md"), table_markdown(summary) + "\n")


def merge(summaries: list[dict], workdir: str | None = None) -> dict:
  """One summary (and table) of several ``run`` summaries on the same routes, e.g. the baselines driven
  by one process and a policy by another: their rows in order; written to ``workdir`` when given.

  Raises:
    ValueError: the runs drove different routes (another config or route count), or share a row name.
  """
  if not summaries:
    raise ValueError("merge: expected at least one closed-loop summary")
  # As summary.json holds them (tuples become lists), so a summary read back from a file merges with one
  # just returned by ``run``.
  summaries = [json.loads(json.dumps(s, default=list)) for s in summaries]
  first = summaries[0]
  rows, methods, seconds = {}, {}, {"init": 0.0, "total": 0.0}
  for i, s in enumerate(summaries):
    for key in ("config", "num_routes"):
      if s[key] != first[key]:
        differ = sorted(k for k in set(s[key]) | set(first[key]) if s[key].get(k) != first[key].get(k)) \
            if isinstance(s[key], dict) else [key]
        raise ValueError(f"merge: summary {i} drove other routes than summary 0 ({key} differs: {differ}); "
                         "expected runs of one closed-loop config")
    clash = sorted(set(rows) & set(s["rows"]))
    if clash:
      raise ValueError(f"merge: row {clash[0]!r} is in two summaries; expected each row once")
    rows.update(s["rows"])
    methods.update(s["methods"])
    for k, v in s["seconds"].items():
      seconds[k] = seconds.get(k, 0.0) + v
  policies = [s["policy"] for s in summaries if s.get("policy") is not None]
  merged = {"rows": rows, "methods": methods, "num_routes": first["num_routes"], "config": first["config"],
            "policy": policies[0] if policies else None, "seconds": seconds}
  if workdir:
    _write(merged, workdir)
  return merged


def table_markdown(summary: dict) -> str:
  """The paper-style Bench2Drive table of a ``run`` summary, then route completion and infractions."""
  rows = summary["rows"]
  cfg = summary.get("config", {})
  title = (f"Closed loop (Bench2Drive-style), {summary.get('num_routes', '?')} routes, preset "
           f"{cfg.get('world_preset', '?')}: Driving Score, Success Rate and success per ability (%)")
  fam_names = list(next(iter(rows.values()))["per_family"])
  fam_head = "| Family | " + " | ".join(rows) + " |"
  fam_rule = "|---|" + "|".join("---" for _ in rows) + "|"
  fam_lines = [fam_head, fam_rule] + [
      f"| {f} | " + " | ".join(f"{r['per_family'][f]['driving_score']:.1f} / "
                               f"{r['per_family'][f]['success_rate']:.0f}" for r in rows.values()) + " |"
      for f in fam_names]
  return "\n".join([bench2drive.table_markdown(rows, title), "",
                    "Route completion (%), infractions per route, distance outside the route lanes (%)", "",
                    bench2drive.infraction_table(rows), "", "Driving Score / Success Rate (%) per family", "",
                    *fam_lines])
