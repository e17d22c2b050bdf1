"""Scene generation: a PRNG key and a family index -> one ``Sample``, jit-compiled and vmapped.

Pipeline per scene: scenario layout (``scenario``) -> agents simulated at 10 Hz (``agents``) -> the
expert plans and drives (``expert``) -> camera images and BEV maps at the frame times (``render``) ->
everything expressed in the ego frame at t (``schema``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.world import agents
from dynvla_jax.world import boxes
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import expert
from dynvla_jax.world import render
from dynvla_jax.world import roads
from dynvla_jax.world import route as route_lib
from dynvla_jax.world import scenario
from dynvla_jax.world import schema
from dynvla_jax.world import text
from dynvla_jax.world.vehicle import EGO_REAR_AXLE_TO_CENTER

_FAR = 1e4


def _relative(a: jax.Array, b: jax.Array) -> jax.Array:
  """Pose b [..., 3] in the frame of pose a [..., 3]."""
  c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
  dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
  return jnp.stack([c * dx + s * dy, -s * dx + c * dy, roads.wrap_angle(b[..., 2] - a[..., 2])], -1)


def _objects(sc: scenario.Scenario, log: agents.AgentLog, steps: jax.Array, nf_width: jax.Array):
  """Render boxes [F, 7, K] with kinds/colours/lamps [F, K] for the given steps (agents + light)."""
  p = sc.plan
  x, y, h = log.x[steps], log.y[steps], log.heading[steps]  # [F, A]
  F = x.shape[0]
  shp = x.shape
  agent = jnp.stack([x, y, h, jnp.broadcast_to(p.length, shp), jnp.broadcast_to(p.width, shp),
                     jnp.zeros(shp), jnp.broadcast_to(p.height, shp)], axis=1)  # [F, 7, A]
  lp = sc.light.pose
  far = jnp.where(sc.light.present, 0.0, _FAR)
  pole = jnp.stack([lp[0] + far, lp[1], 0.0, 0.25, 0.25, 0.0, render.SIGNAL_BOTTOM + 1.6])
  head = jnp.stack([lp[0] + far, -0.5 * nf_width, jnp.pi, 0.4, nf_width, render.SIGNAL_BOTTOM,
                    render.SIGNAL_BOTTOM + 3 * render.SIGNAL_BAND])
  extra = jnp.broadcast_to(jnp.stack([pole, head], axis=1)[None], (F, 7, 2))
  obj = jnp.concatenate([agent, extra], axis=2)
  kind = jnp.concatenate([p.kind, jnp.array([render.KIND_POLE, render.KIND_SIGNAL])])
  color = jnp.concatenate([p.color, jnp.zeros(2, jnp.int32)])
  brake = jnp.concatenate([log.brake[steps], jnp.zeros((F, 2), bool)], axis=1)
  signal = jnp.concatenate([log.signal[steps], jnp.zeros((F, 2), jnp.int32)], axis=1)
  return obj, kind, color, brake, signal


def world_scene(sc: scenario.Scenario, log: agents.AgentLog, light: jax.Array, start: int, steps: int,
                route_points: int) -> schema.Scene:
  """The scoring view (``schema.Scene``) of states start .. start + steps - 1, in the world frame."""
  sl = slice(start, start + steps)
  shp = log.x[sl].shape
  box = jnp.stack([log.x[sl], log.y[sl], log.heading[sl], jnp.broadcast_to(sc.plan.length, shp),
                   jnp.broadcast_to(sc.plan.width, shp)], -1)
  valid = log.valid[sl]
  box = jnp.where(valid[..., None], box, jnp.array([_FAR, _FAR, 0.0, 0.0, 0.0]))
  ridx = np.round(np.linspace(0, route_lib.ROUTE_DENSE - 1, route_points)).astype(np.int32)
  return schema.Scene(
      agent_box=box, agent_vel=jnp.stack([log.vx[sl], log.vy[sl]], -1), agent_valid=valid,
      agent_type=sc.plan.kind.astype(jnp.int32), agent_brake=log.brake[sl], agent_signal=log.signal[sl],
      road=sc.road, route=sc.route[ridx], light=light[sl], ego_speed_limit=sc.speed_limit.astype(jnp.float32))


def scene_in_frame(scene: schema.Scene, origin: jax.Array) -> schema.Scene:
  """``scene`` expressed in the frame of ``origin`` = (x, y, heading)."""
  c, s = jnp.cos(origin[2]), jnp.sin(origin[2])
  vx, vy = scene.agent_vel[..., 0], scene.agent_vel[..., 1]
  box = boxes.transform_boxes(scene.agent_box, origin)
  box = jnp.where(scene.agent_valid[..., None], box, jnp.array([_FAR, _FAR, 0.0, 0.0, 0.0]))
  return scene.replace(agent_box=box.astype(jnp.float32),
                       agent_vel=jnp.stack([c * vx + s * vy, -s * vx + c * vy], -1).astype(jnp.float32),
                       road=roads.transform(scene.road, origin),
                       route=_relative(origin, scene.route).astype(jnp.float32))


def generate_scene(key: jax.Array, family: jax.Array, cfg: wconfig.WorldConfig) -> schema.Sample:
  """One sample (no batch axis). ``family`` indexes ``config.FAMILIES``."""
  dt = wconfig.SIM_DT
  hist, fut = cfg.history_steps, cfg.future_steps
  n = hist + fut + 1
  T = cfg.scene_steps
  t0 = -hist * dt
  sc = scenario.sample(key, family, cfg)
  times = t0 + dt * jnp.arange(n, dtype=jnp.float32)
  light = sc.light.state(times)
  log = agents.simulate(sc.plan, sc.road, sc.stop_s, light, t0, dt, n)
  ego, _ = expert.drive(sc.route, sc.road, log, sc.plan.length, sc.plan.width, light, sc.stop_u,
                        sc.speed_limit, sc.ego_u0, sc.ego_v0, sc.lane_change_left, sc.lane_change_right,
                        sc.road.lane_width[0], hist, fut, world_scene(sc, log, light, hist, T, cfg.route_points))
  pose = jnp.stack([ego.x, ego.y, ego.heading], -1)  # [n, 3]
  # Second pass: the agents react to the planned ego (followers slow down behind it). The expert's
  # plan stays valid: only road users that have the ego ahead of them change their motion.
  centre = pose[:, :2] + EGO_REAR_AXLE_TO_CENTER * jnp.stack([jnp.cos(pose[:, 2]), jnp.sin(pose[:, 2])], -1)
  vel = ego.speed[:, None] * jnp.stack([jnp.cos(pose[:, 2]), jnp.sin(pose[:, 2])], -1)
  log = agents.simulate(sc.plan, sc.road, sc.stop_s, light, t0, dt, n, ego=(centre, vel))

  # Frames.
  spf = cfg.steps_per_frame
  img_steps = hist + (jnp.arange(cfg.num_images) - 1) * spf
  bev_steps = hist + jnp.arange(cfg.num_bev) * spf
  nf_width = sc.road.lanes_fwd[0] * sc.road.lane_width[0]
  rays = jnp.asarray(render.camera_rays(cfg))
  obj, kind, color, brake, signal = _objects(sc, log, img_steps, nf_width)
  images = jax.vmap(render.render_camera, in_axes=(None, None, 0, 0, None, None, 0, 0, None, 0))(
      cfg, rays, pose[img_steps], obj, kind, color, brake, signal, sc.road, light[img_steps])
  cells = jnp.asarray(render.bev_cells(cfg))
  agent_box_w = jnp.stack([log.x, log.y, log.heading, jnp.broadcast_to(sc.plan.length, log.x.shape),
                           jnp.broadcast_to(sc.plan.width, log.x.shape)], -1)  # [n, A, 5]
  bev = jax.vmap(render.render_bev, in_axes=(None, None, 0, 0, None, 0, None))(
      cfg, cells, pose[bev_steps], agent_box_w[bev_steps], sc.plan.kind, log.valid[bev_steps], sc.road)

  # Ego quantities in the ego frame at t.
  origin = pose[hist]
  ego_motion = _relative(pose[img_steps[:-1]], pose[img_steps[1:]])
  traj_steps = hist + jnp.arange(1, wconfig.TRAJ_LEN + 1) * int(round(wconfig.TRAJ_DT / dt))
  trajectory = _relative(origin, pose[traj_steps])
  v, a, yr = ego.speed[hist], ego.accel[hist], ego.yaw_rate[hist]
  ego_state = jnp.stack([v, 0.0, a, v * yr, yr]).astype(jnp.float32)
  scene = scene_in_frame(world_scene(sc, log, light, hist, T, cfg.route_points), origin)
  instr = text.instruction(sc.command, sc.speed_limit, sc.road.has_junction)
  return schema.Sample(images=images, bev=bev, ego_motion=ego_motion.astype(jnp.float32),
                       ego_state=ego_state, command=sc.command, instruction=instr,
                       trajectory=trajectory.astype(jnp.float32), family=family.astype(jnp.int32),
                       scene=scene)


@functools.lru_cache(maxsize=16)
def batch_generator(cfg: wconfig.WorldConfig):
  """A jit-compiled function (keys [B, 2], families [B]) -> Sample batch, cached per config.

  With several local devices (e.g. ``--xla_force_host_platform_device_count`` on a CPU host, where
  XLA runs each device's program on its own thread) and ``gen_batch`` divisible by their number, the
  scene axis is sharded across them. Scenes are independent, so the samples are the same (images
  exactly; floats up to the rounding of the per-device program, which XLA compiles for its own shape).
  """
  fn = jax.vmap(functools.partial(generate_scene, cfg=cfg))
  devices = jax.local_devices()
  if len(devices) > 1 and cfg.gen_batch % len(devices) == 0:
    mesh = jax.sharding.Mesh(np.array(devices), ("scenes",))
    shard = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("scenes"))
    return jax.jit(fn, in_shardings=(shard, shard), out_shardings=shard)
  return jax.jit(fn)
