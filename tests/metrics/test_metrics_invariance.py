"""Property: the PDM sub-scores do not depend on the world frame or on the order of agent slots.

What is invariant: plans and ``Sample.ego_state`` live in the ego frame at t, so moving only the scene
changes the problem. The scoring itself (``score_states``) reads the simulated ego states and the scene
together; applying one rigid motion to both -- ego poses, agent boxes and velocities, the road map
(``roads.transform``), the route -- leaves every geometric relation (overlaps, lanes, angles, arc lengths)
unchanged, so every sub-score must be unchanged (the discrete ones exactly, EP / PDMS / progress up to
float32 rounding). Body-frame quantities in the states (velocities, accelerations) do not move.
Permuting agent slots must not matter either. The base scenes are the hand-built cases of
``scenes.catalogue()``, whose decisions have margins far above float32 rounding.
"""

from __future__ import annotations

import functools

from hypothesis import given, settings, strategies as st
import jax
import numpy as np

from dynvla_jax.metrics import pdm, scenes
from dynvla_jax.world import roads

@functools.lru_cache(maxsize=1)
def _base():
  # Same batch as test_metrics_pdm (all catalogue cases), so the compiled scorer is reused.
  cases = scenes.catalogue()
  names = list(cases)
  sc, plans, egos, refs = (scenes.stack([cases[n][i] for n in names]) for i in range(4))
  _, states = pdm.pdm_score(plans, egos, sc, refs, return_states=True)
  states = np.asarray(states)
  ref_p = np.asarray(pdm.reference_progress(refs, egos, sc))
  scores = {k: np.asarray(v) for k, v in pdm.score_states(states, sc, ref_p).to_dict().items()}
  return jax.tree.map(np.asarray, sc), states, ref_p, scores


def _move(pose, x, y):
  """Apply the rigid motion ``pose`` = (px, py, ptheta) to points (x, y)."""
  c, s = np.cos(pose[2]), np.sin(pose[2])
  return pose[0] + c * x - s * y, pose[1] + s * x + c * y


def _move_poses(pose, arr):
  out = np.array(arr, np.float64)
  out[..., 0], out[..., 1] = _move(pose, out[..., 0], out[..., 1])
  out[..., 2] = np.arctan2(np.sin(out[..., 2] + pose[2]), np.cos(out[..., 2] + pose[2]))
  return out.astype(np.float32)


_transform_roads = jax.jit(jax.vmap(roads.transform, in_axes=(0, None)))


def _transform(sc, states, pose, perm):
  c, s = np.cos(pose[2]), np.sin(pose[2])
  vel = sc.agent_vel[..., perm, :]
  vel = np.stack([c * vel[..., 0] - s * vel[..., 1], s * vel[..., 0] + c * vel[..., 1]], -1)
  # roads.transform(road, origin) re-expresses the map in the frame of ``origin``; moving the map by
  # ``pose`` is re-expressing it in the frame of pose^-1.
  inv_xy = np.array([-(c * pose[0] + s * pose[1]), -(-s * pose[0] + c * pose[1])])
  origin = np.array([inv_xy[0], inv_xy[1], -pose[2]], np.float32)
  road = _transform_roads(sc.road, origin)
  moved = sc.replace(agent_box=np.concatenate([_move_poses(pose, sc.agent_box[..., perm, :3]),
                                               sc.agent_box[..., perm, 3:]], -1),
                     agent_vel=vel.astype(np.float32), agent_valid=sc.agent_valid[..., perm],
                     agent_type=sc.agent_type[..., perm], road=road,
                     route=_move_poses(pose, sc.route))
  st_moved = states.copy()
  st_moved[..., :3] = _move_poses(pose, states[..., :3])
  return moved, st_moved


@settings(max_examples=20, deadline=None)
@given(px=st.floats(-500.0, 500.0), py=st.floats(-500.0, 500.0), theta=st.floats(-np.pi, np.pi),
       perm=st.permutations(range(4)))
def test_scores_invariant_under_rigid_motion_and_agent_order(px, py, theta, perm):
  sc, states, ref_p, want = _base()
  moved, st_moved = _transform(sc, states, np.array([px, py, theta]), np.asarray(perm))
  got = {k: np.asarray(v) for k, v in pdm.score_states(st_moved, moved, ref_p).to_dict().items()}
  for k in ("nc", "dac", "ttc", "comfort", "invalid"):
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  for k in ("ep", "pdms"):
    np.testing.assert_allclose(got[k], want[k], atol=1e-3, err_msg=k)
  np.testing.assert_allclose(got["progress"], want["progress"], atol=5e-3)


def test_base_scenes_cover_every_outcome():
  *_, want = _base()
  assert set(np.unique(want["nc"])) == {0.0, 0.5, 1.0}
  for k in ("dac", "ttc", "comfort"):
    assert set(np.unique(want[k])) == {0.0, 1.0}, k
