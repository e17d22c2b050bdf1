import hypothesis
from hypothesis import strategies as st
import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.world import boxes
from dynvla_jax.world import roads
from dynvla_jax.world import route as route_lib

# The map queries compiled whole: op by op each query compiled ~50 kernels on its own (about 20 s of this
# file's time, most of it compilation).
drivable, lane_id, transform = jax.jit(roads.drivable), jax.jit(roads.lane_id), jax.jit(roads.transform)


def straight_map(lanes_fwd=2, lanes_back=1, width=3.5, length=200.0, junction=False):
  return roads.RoadMap(
      pose=jnp.array([[0.0, 0.0, 0.0], [100.0, 100.0, -jnp.pi / 2]]), curvature=jnp.zeros(2),
      length=jnp.array([length, 200.0]), lanes_fwd=jnp.array([lanes_fwd, 1]),
      lanes_back=jnp.array([lanes_back, 1]), lane_width=jnp.array([width, width]),
      valid=jnp.array([True, junction]), junction=jnp.array([100.0, 0.0, 0.0, 6.0, 8.0]),
      has_junction=jnp.bool_(junction), stop_line=jnp.zeros((2, 2)), has_stop_line=jnp.bool_(False),
      crosswalk=jnp.zeros(5), has_crosswalk=jnp.bool_(False), parking=jnp.zeros(5),
      has_parking=jnp.bool_(False))


@hypothesis.settings(max_examples=40, deadline=None)
@hypothesis.given(st.one_of(st.floats(-0.02, 0.02), st.sampled_from([0.0, 1e-6, -1e-6, 9.9e-5, 1e-4, -1e-4])),
                  st.floats(-20, 150), st.floats(-8, 8), st.floats(-3.0, 3.0))
def test_frenet_round_trip(kappa, s, d, heading):
  pose = jnp.array([5.0, -3.0, heading])
  xy = roads.frenet_to_xy(pose, jnp.float32(kappa), jnp.float32(s), jnp.float32(d))
  s2, d2 = roads.frenet(pose, jnp.float32(kappa), xy[:2])
  np.testing.assert_allclose([s2, d2], [s, d], atol=2e-3)


def test_drivable_and_lanes_on_a_hand_built_map():
  road = straight_map()
  pts = jnp.array([[10.0, -1.0], [10.0, -5.0], [10.0, 2.0], [10.0, -7.5], [10.0, 4.0], [-1.0, -1.0]])
  np.testing.assert_array_equal(drivable(road, pts), [True, True, True, False, False, False])
  ids = np.asarray(lane_id(road, pts))
  assert ids[0] == 0 and ids[1] == 1 and ids[2] == roads.LANE_SLOTS and (ids[3:] == roads.NO_LANE).all()
  np.testing.assert_array_equal(roads.lane_is_forward(jnp.asarray(ids[:3])), [True, True, False])
  j = straight_map(junction=True)
  assert int(lane_id(j, jnp.array([100.0, 0.0]))) == roads.JUNCTION_LANE
  assert bool(drivable(j, jnp.array([100.0, 7.5])))  # the junction plaza is drivable


def test_transform_preserves_queries():
  road = straight_map(junction=True)
  origin = jnp.array([30.0, -2.0, 0.7])
  moved = transform(road, origin)
  pts = jnp.array([[10.0, -1.0], [100.0, 7.5], [10.0, -7.5], [50.0, 3.0]])
  c, s = np.cos(0.7), np.sin(0.7)
  rel = np.asarray(pts) - np.array([30.0, -2.0])
  local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)
  np.testing.assert_array_equal(drivable(road, pts), drivable(moved, jnp.asarray(local)))
  np.testing.assert_array_equal(lane_id(road, pts), lane_id(moved, jnp.asarray(local)))


def test_polygons_cover_the_drivable_area():
  polys = roads.polygons(straight_map(lanes_fwd=2, lanes_back=1), spacing=5.0)
  (area,) = polys["drivable"]
  assert area[:, 1].min() == -7.0 and area[:, 1].max() == 3.5
  assert len(polys["lanes"]) == 3


def test_box_overlap():
  a = jnp.array([0.0, 0.0, 0.0, 4.0, 2.0])
  cases = {(3.9, 0.0, 0.0): True, (4.1, 0.0, 0.0): False, (0.0, 2.1, 0.0): False, (2.9, 2.9, jnp.pi / 4): True,
           (3.6, 3.6, jnp.pi / 4): False}
  for (x, y, h), want in cases.items():
    b = jnp.array([x, y, h, 4.0, 2.0])
    assert bool(boxes.overlap(a, b)) == want, (x, y, h)
    assert bool(boxes.overlap(b, a)) == want


def test_route_turn_displacement_matches_effective_radius():
  r = jax.jit(route_lib.build)(jnp.array([0.0, 0.0, 0.0]), jnp.float32(30.0), jnp.float32(0.0),
                               jnp.float32(-1.0), jnp.float32(12.0))
  end = int(np.ceil(30.0 + 12.0 / route_lib.TURN_SHAPE)) + 1
  np.testing.assert_allclose(r[end, 0], 42.0, atol=0.05)
  np.testing.assert_allclose(r[end, 2], -np.pi / 2, atol=1e-3)
  u, d, _ = jax.jit(route_lib.project)(r, jnp.array([[20.0, 1.5], [42.0 + 1.0, -30.0]]))
  np.testing.assert_allclose(u[0], 20.0, atol=1e-3)
  np.testing.assert_allclose(d, [1.5, 1.0], atol=0.05)  # heading south, east is to the left
