import pytest

from dynvla_jax.cli import parse_overrides
from dynvla_jax.world import config as wconfig


@pytest.mark.parametrize("preset", wconfig.PRESETS)
def test_presets_are_valid(preset):
  cfg = wconfig.get_world_config(preset)
  assert cfg.num_images == cfg.k_max + 2 and cfg.num_bev == cfg.k_max + 1
  assert cfg.scene_steps == 51


def test_small_test_split_is_a_balanced_navtest():
  cfg = wconfig.get_world_config("small")
  assert cfg.num_test >= 1000 and cfg.num_test % len(cfg.families) == 0


@pytest.mark.parametrize("field,value", [
    ("image_height", -8), ("image_width", 0), ("bev_height", 4), ("k_max", 0), ("k_max", -1),
    ("frame_dt", 0.15), ("frame_dt", 0.0), ("camera_hfov_deg", 200.0), ("num_test", 0),
    ("families", ("lane_follow", "flying")), ("families", ()), ("max_agents", 3), ("image_height", 30),
])
def test_invalid_values_raise_naming_the_field(field, value):
  with pytest.raises(ValueError, match=field.split("_")[0]):
    wconfig.get_world_config("tiny", **{field: value})


def test_unknown_preset_and_field():
  with pytest.raises(ValueError, match="preset"):
    wconfig.get_world_config("huge")
  with pytest.raises(ValueError, match="valid fields"):
    wconfig.get_world_config("tiny", resolution=3)


def test_overrides_parse_by_type_and_reject_unknown_keys():
  out = parse_overrides(["k_max=2", "frame_dt=0.5", "families=lane_follow,give_way"], wconfig.WorldConfig)
  assert out == {"k_max": 2, "frame_dt": 0.5, "families": ("lane_follow", "give_way")}
  with pytest.raises(ValueError, match="valid fields"):
    parse_overrides(["kmax=2"], wconfig.WorldConfig)
  with pytest.raises(ValueError, match="expected an int"):
    parse_overrides(["k_max=two"], wconfig.WorldConfig)
