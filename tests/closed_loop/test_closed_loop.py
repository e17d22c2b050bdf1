"""The closed-loop simulator and runner on a few tiny routes: completion, infractions, vmapped step,
the policy interface and the command line (baselines only: a trained policy is too slow to build here).
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax import closed_loop as cl
from dynvla_jax.closed_loop import runner, sim
from dynvla_jax.metrics import bench2drive
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset
from dynvla_jax.world import roads
from dynvla_jax.world import scenario
from dynvla_jax.world import schema

# One route per family below; every test uses this config, so every compiled function is built once.
FAMILIES = ("lane_follow", "emergency_brake", "give_way")
# The animation shows every route, so that its renderer is the one the camera-policy test compiles.
CFG_ARGS = dict(families=FAMILIES, routes_per_family=1, duration_s=6.0, route_length_m=30.0, gif_routes=3)
CLI_ARGS = ["families=lane_follow,emergency_brake,give_way", "routes_per_family=1", "duration_s=6.0",
            "route_length_m=30.0", "gif_routes=3"]


@pytest.fixture(scope="module")
def cfg():
  return cl.get_config("tiny", **CFG_ARGS)


@pytest.fixture(scope="module")
def world(cfg):
  keys, fams = sim.route_keys(cfg)
  return runner.init_batch(keys, jnp.asarray(fams), cfg)


@pytest.fixture(scope="module")
def expert_run(cfg, world):
  routes, state0, prefix = world
  state, _ = runner.rollout(cfg, routes, state0, prefix, runner.baseline("expert", cfg))
  return jax.device_get(runner.finalize_batch(state, cfg))


@pytest.mark.parametrize("field, value", [("replan_s", 0.25), ("replan_s", 0.3), ("duration_s", 7.25),
                                          ("routes_per_family", 0), ("families", ("flying",)),
                                          ("route_length_m", 500.0), ("world_preset", "huge")])
def test_config_validation_names_the_field(field, value):
  with pytest.raises(ValueError, match=field):
    cl.get_config("tiny", **{field: value})


def test_route_keys_are_not_world_keys(cfg):
  keys, fams = sim.route_keys(cfg.replace(routes_per_family=20))
  assert [wconfig.FAMILIES[f] for f in fams[:3]] == list(FAMILIES)
  world_keys = np.concatenate([np.asarray(dataset.scene_keys(cfg.world_config(), s, 0, 512)[0])
                               for s in wconfig.SPLITS])
  assert not (set(map(tuple, np.asarray(keys).tolist())) & set(map(tuple, world_keys.tolist())))


def test_takeover_state(cfg, world):
  routes, state, prefix = world
  n = cfg.num_routes
  assert state.ego.shape == (n, 11) and prefix[0].shape == (n, cfg.frames_back, 3)
  assert np.all(np.asarray(state.t) == 0.0) and not np.any(np.asarray(state.done))
  assert np.all(np.asarray(state.counts) == 0)
  # The takeover is frame_dt into the scenario: the ego has driven its scripted prefix along the route.
  assert np.all(np.asarray(routes.start_u) > float(scenario.EGO_START_S - scenario.ROUTE_BACK))


def test_expert_completes_with_no_infraction(cfg, expert_run):
  lane_follow = FAMILIES.index("lane_follow")
  assert expert_run["completed"][lane_follow]
  assert expert_run["completion"][lane_follow] == 1.0
  assert np.all(expert_run["counts"] == 0), expert_run["counts"]
  assert np.all(expert_run["outside_share"] == 0.0)
  out = bench2drive.summarize(expert_run["completion"], expert_run["counts"], expert_run["outside_share"],
                              list(FAMILIES))
  assert out["driving_score"] == 100.0 and out["success_rate"] == 100.0


def test_completion_and_timeout(cfg, world):
  """Standing still: the ego brakes to a stop, then nothing happens until the timeout."""
  routes, state0, prefix = world
  still = runner.Method("still", lambda r, s, f: np.zeros((cfg.num_routes, 8, 3), np.float32))
  state, _ = runner.rollout(cfg, routes, state0, prefix, still)
  rec = jax.device_get(runner.finalize_batch(state, cfg))
  assert np.all(rec["completion"] < 0.6)  # braking from speed to a stop: about 10 m
  np.testing.assert_allclose(rec["completion"], np.asarray(state.progress) / cfg.route_length_m)
  assert np.all(rec["timed_out"]) and not np.any(rec["completed"])
  timeout = bench2drive.INFRACTIONS.index("timeout")
  assert np.all(rec["counts"][:, timeout] == 1)
  assert np.all(np.delete(rec["counts"], timeout, axis=1) == 0)


def test_deliberate_collision_is_penalised(cfg, world):
  """A parked car in the ego's lane 25 m ahead: constant velocity drives into it, the expert stops."""
  routes, state0, prefix = world
  i = FAMILIES.index("lane_follow")
  slot = scenario.SLOT_LEADER
  sc = jax.tree.map(lambda x: x[i], routes.scenario)
  ego = state0.ego[i]
  s_ego, d_ego = roads.frenet(sc.road.pose[0], sc.road.curvature[0], ego[:2])
  plan = routes.scenario.plan
  put = lambda a, v: a.at[i, slot].set(v)  # noqa: E731
  plan = plan.replace(valid=put(plan.valid, True), kind=put(plan.kind, schema.VEHICLE),
                      road=put(plan.road, 0), direction=put(plan.direction, 1.0), moving=put(plan.moving, False),
                      v0=put(plan.v0, 0.0), v_des=put(plan.v_des, 0.0), d0=put(plan.d0, d_ego),
                      lc_start=put(plan.lc_start, jnp.inf), brake_time=put(plan.brake_time, jnp.inf),
                      length=put(plan.length, 4.6), width=put(plan.width, 1.9))
  routes = routes.replace(scenario=routes.scenario.replace(plan=plan))
  state0 = state0.replace(agent_s=state0.agent_s.at[i, slot].set(s_ego + 25.0),
                          agent_v=state0.agent_v.at[i, slot].set(0.0))
  recs = {}
  for name in ("constant_velocity", "expert"):
    state, _ = runner.rollout(cfg, routes, state0, prefix, runner.baseline(name, cfg))
    recs[name] = jax.device_get(runner.finalize_batch(state, cfg))
  veh = bench2drive.INFRACTIONS.index("collision_vehicle")
  cv = recs["constant_velocity"]
  assert cv["counts"][i, veh] == 1  # one contact, counted once
  score = bench2drive.route_score(cv["completion"][i], cv["counts"][i], cv["outside_share"][i])
  assert score <= 60.0
  assert recs["expert"]["counts"][i, veh] == 0


def test_vmapped_step_equals_per_route_step(cfg, world):
  routes, state0, _ = world
  plans = runner.constant_velocity_batch(routes, state0, cfg)
  batched, egos = runner.advance_batch(routes, state0, plans, cfg)
  one = jax.jit(lambda r, s, p: sim.advance(r, s, p, cfg))
  for i in range(cfg.num_routes):
    take = lambda x, i=i: x[i]  # noqa: E731
    single, ego_i = one(jax.tree.map(take, routes), jax.tree.map(take, state0), plans[i])
    np.testing.assert_allclose(np.asarray(ego_i), np.asarray(egos[i]), rtol=1e-5, atol=1e-4)
    for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(jax.tree.map(take, batched))):
      np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=1e-4)


def test_policy_interface_sees_two_frames(cfg, world):
  """A camera policy gets (O_(t - frame_dt), O_t), frames_back replans apart, plus its instruction."""
  routes, state0, prefix = world
  seen = []
  w = cfg.world_config()

  def fn(r, s, frames):
    prev, now = frames
    assert prev.shape == now.shape == (cfg.num_routes, w.image_height, w.image_width, 3)
    assert prev.dtype == np.uint8
    seen.append((prev, now))
    return runner.constant_velocity_batch(r, s, cfg)

  method = runner.Method("camera", fn, needs_images=True)
  cfg_short = cfg.replace(duration_s=2.0)
  runner.rollout(cfg_short, routes, state0, prefix, method)
  k = cfg.frames_back
  assert len(seen) == cfg_short.num_replans and k == 2
  for r in range(k, len(seen)):
    np.testing.assert_array_equal(seen[r][0], seen[r - k][1])
  # The first previous frame is the scripted prefix at -frame_dt, rendered from the prefix state.
  first = runner.prefix_images(routes, prefix, cfg)[:, 0]
  np.testing.assert_array_equal(seen[0][0], first)
  assert np.any(seen[0][0] != seen[0][1])  # the ego moved between the two frames


def test_bad_policy_workdir_raises(cfg, tmp_path):
  with pytest.raises(ValueError, match="does not exist"):
    runner.load_policy(str(tmp_path / "missing"), cfg)
  with pytest.raises(ValueError, match="no checkpoint"):
    runner.load_policy(str(tmp_path), cfg)


def test_command_line_baselines(tmp_path, capsys):
  from experiments import closed_loop as cli

  workdir = str(tmp_path / "cl")
  assert cli.main(["--preset", "tiny", "--workdir", workdir, *CLI_ARGS]) == 0
  with open(os.path.join(workdir, "summary.json")) as f:
    summary = json.load(f)
  assert set(summary["methods"].values()) == {"expert", "constant_velocity"}
  for row in summary["rows"].values():
    assert 0.0 <= row["driving_score"] <= 100.0 and 0.0 <= row["success_rate"] <= 100.0
    assert set(row["abilities"]) == {"Emergency Brake", "Give Way"}
    assert set(row["per_family"]) == set(FAMILIES) and len(row["per_route"]) == len(FAMILIES)
  assert summary["rows"]["Expert (privileged)"]["driving_score"] == 100.0
  for name in ("table.md", "routes_expert.gif", "routes_constant_velocity.gif"):
    assert os.path.getsize(os.path.join(workdir, name)) > 0
  assert "Expert (privileged)" in capsys.readouterr().out
  assert cli.main(["--preset", "tiny", "--workdir", workdir, "--policy", str(tmp_path / "nope"),
                   *CLI_ARGS]) == 2


def test_rows_driven_apart_merge_into_the_table_of_one_run(cfg, tmp_path):
  # The pipeline drives the baselines and DynVLA in two processes and merges their summaries: a row
  # driven alone is the row driven beside the others, and the merged table is that of one run.
  both = cl.run(cfg, None, gif=False, log=None)
  cl.run(cfg, str(tmp_path / "cv"), methods=("constant_velocity",), gif=False, log=None)
  with open(tmp_path / "cv" / "summary.json") as f:
    cv = json.load(f)  # as the pipeline reads it back
  name = "Expert (privileged)"
  expert = {**both, "rows": {name: both["rows"][name]}, "methods": {name: "expert"}}
  merged = cl.merge([expert, cv], str(tmp_path / "merged"))
  assert list(merged["rows"]) == list(both["rows"]) and merged["methods"] == both["methods"]
  drop = lambda row: {k: v for k, v in row.items() if k != "seconds"}  # noqa: E731
  plain = json.loads(json.dumps(both, default=list))
  assert all(drop(merged["rows"][n]) == drop(plain["rows"][n]) for n in both["rows"])
  with open(tmp_path / "merged" / "summary.json") as f:
    assert list(json.load(f)["rows"]) == list(both["rows"])
  assert (tmp_path / "merged" / "table.md").read_text() == cl.table_markdown(merged) + "\n"
  other = {**cv, "config": {**cv["config"], "duration_s": 9.0}}
  with pytest.raises(ValueError, match=r"drove other routes than summary 0 \(config differs: \['duration_s'\]\)"):
    cl.merge([expert, other])
  with pytest.raises(ValueError, match=r"row 'Expert \(privileged\)' is in two summaries"):
    cl.merge([expert, expert])
