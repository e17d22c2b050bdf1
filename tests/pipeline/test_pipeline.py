"""The pipeline runner (skip finished stages, resume a failed one, rerun on a changed config), its
override parsing and time estimate, and the report's tables and findings on hand-made rows."""

import dataclasses
import json
import os

import pytest

from dynvla_jax.stages import ablate, evaluate, pipeline, report
from dynvla_jax.train import config as config_lib
from dynvla_jax.world import dataset


def _fake_stages(calls, fail=(), knob=None):
  """Three stages that record their calls; the second raises while its name is in ``fail``."""
  knob = knob if knob is not None else {"a": 1}

  def make(name):
    def run(ctx):
      calls.append(name)
      if name in fail:
        raise RuntimeError(f"{name} interrupted")
      return {"ran": name}
    return run

  return (pipeline.Stage("a", "first", make("a"), lambda c: dict(knob)),
          pipeline.Stage("b", "second", make("b"), lambda c: {"b": 0}),
          pipeline.Stage("c", "depends on all", make("c"), None))


def test_runner_skips_finished_resumes_failed_and_reruns_changed(tmp_path, monkeypatch):
  calls, lines = [], []
  wd = str(tmp_path / "run")
  monkeypatch.setattr(pipeline, "STAGES", _fake_stages(calls, fail={"b"}))
  with pytest.raises(RuntimeError, match="b interrupted"):
    pipeline.run("tiny", wd, log=lines.append)
  state = pipeline.read_state(wd)
  assert state["stages"]["a"]["status"] == "done" and state["stages"]["b"]["status"] == "running"
  assert calls == ["a", "b"]

  calls.clear()
  monkeypatch.setattr(pipeline, "STAGES", _fake_stages(calls))
  pipeline.run("tiny", wd, log=lines.append)
  assert calls == ["b", "c"]  # a is skipped; the interrupted b runs again, then c
  assert any("a: done" in line and "skipped" in line for line in lines)

  calls.clear()
  pipeline.run("tiny", wd, log=lines.append)
  assert calls == []  # everything finished

  # A finished stage whose output is gone (its folder moved aside to train it afresh) runs again.
  calls.clear()
  a, b, c = _fake_stages(calls)
  b = pipeline.Stage("b", b.title, b.run, b.config, outputs=("b/out.txt",))
  monkeypatch.setattr(pipeline, "STAGES", (a, b, c))
  ticks = iter(range(10 ** 6))  # distinct finish times (the real ones have 1 s steps): c sees b finish again
  monkeypatch.setattr(pipeline, "_now", lambda: f"2026-12-20T00:00:00+00:00#{next(ticks)}")
  pipeline.run("tiny", wd, log=lines.append)
  assert calls == ["b", "c"]
  os.makedirs(os.path.join(wd, "b"))
  open(os.path.join(wd, "b", "out.txt"), "w").close()
  calls.clear()
  pipeline.run("tiny", wd, log=lines.append)
  assert calls == []

  calls.clear()
  monkeypatch.setattr(pipeline, "STAGES", _fake_stages(calls, knob={"a": 2}))
  pipeline.run("tiny", wd, log=lines.append)
  assert calls == ["a", "c"]  # a's config changed; c depends on everything before it
  state = pipeline.read_state(wd)
  assert all(state["stages"][s]["status"] == "done" for s in "abc")
  assert state["stages"]["a"]["result"] == {"ran": "a"} and state["preset"] == "tiny"


def test_runner_refuses_another_preset_and_bad_names(tmp_path, monkeypatch):
  calls = []
  monkeypatch.setattr(pipeline, "STAGES", _fake_stages(calls))
  wd = str(tmp_path / "run")
  pipeline.run("tiny", wd, log=lambda _: None)
  with pytest.raises(ValueError, match="preset 'tiny' lives here"):
    pipeline.run("small", wd, log=lambda _: None)
  with pytest.raises(ValueError, match="--preset"):
    pipeline.run("huge", wd, log=lambda _: None)
  with pytest.raises(ValueError, match="unknown"):
    pipeline.run("tiny", wd, stages=["nope"], log=lambda _: None)


def test_a_workdir_of_another_world_version_is_refused(tmp_path, monkeypatch):
  calls = []
  monkeypatch.setattr(pipeline, "STAGES", _fake_stages(calls))
  wd = str(tmp_path / "run")
  pipeline.run("tiny", wd, log=lambda _: None)
  assert pipeline.read_state(wd)["world_version"] == dataset.WORLD_VERSION
  pipeline.run("tiny", wd, log=lambda _: None)  # the same world: a rerun
  monkeypatch.setattr(dataset, "WORLD_VERSION", dataset.WORLD_VERSION + 1)
  ran = len(calls)
  with pytest.raises(ValueError, match=f"world version {dataset.WORLD_VERSION - 1}, this code's world is version"):
    pipeline.run("tiny", wd, log=lambda _: None)
  with pytest.raises(ValueError, match="move the workdir aside"):
    ablate.run("horizon", "tiny", wd, log=lambda _: None)
  assert len(calls) == ran  # refused before any stage ran
  pipeline.run("tiny", str(tmp_path / "fresh"), log=lambda _: None)  # a new workdir is fine


def test_a_corrupt_state_file_is_a_clear_error(tmp_path):
  (tmp_path / pipeline.STATE_FILE).write_text("{not json")
  with pytest.raises(ValueError, match="not valid JSON"):
    pipeline.read_state(str(tmp_path))


def test_override_parsing():
  assert pipeline.parse_overrides(["sft.optim.peak_lr=2e-3", "rft_none.grpo.group=4", "sft.loop.steps=5"]) == {
      "sft": {"optim.peak_lr": "2e-3", "loop.steps": "5"}, "rft_none": {"grpo.group": "4"}}
  with pytest.raises(ValueError, match="unknown stage 'soft'"):
    pipeline.parse_overrides(["soft.loop.steps=3"])
  with pytest.raises(ValueError, match="stage.key=value"):
    pipeline.parse_overrides(["steps=3"])


def test_stage_overrides_reach_the_stage_configs(tmp_path):
  ctx = pipeline.Context("tiny", str(tmp_path), pipeline.parse_overrides(
      ["sft.loop.steps=7", "sft_dynamics.horizon=1", "rft.grpo.group=2", "tokenizer.loop.steps=3"]))
  none, dyn = pipeline.sft_config(ctx, "none"), pipeline.sft_config(ctx, "dynamics")
  assert none.loop.steps == dyn.loop.steps == 7 and dyn.horizon == 1 and none.cot == "none"
  assert dyn.data.tokenizer_dir == os.path.join(str(tmp_path), "tokenizer")
  assert dyn.data.fast_dir == none.data.fast_dir == os.path.join(str(tmp_path), "fast")
  assert pipeline.rft_config(ctx, "dynamics").grpo.group == 2
  assert pipeline.rft_config(ctx, "none").data.sft_dir == os.path.join(str(tmp_path), "sft_none")
  assert pipeline.tokenizer_config(ctx).loop.steps == 3
  assert pipeline.ego_mlp_config(ctx).data.num_test == none.data.num_test  # scored on the same scenes
  # Without a CoT the tokenizer is read only to initialise the vision from its encoder.
  assert none.data.tokenizer_dir == ""
  enc = pipeline.Context("tiny", str(tmp_path), pipeline.parse_overrides(["sft.encoder_init=true"]))
  assert pipeline.sft_config(enc, "none").data.tokenizer_dir == dyn.data.tokenizer_dir


def test_time_estimate_scales_with_the_measured_speed():
  table = pipeline.EXPECTED_SECONDS["small"]
  assert pipeline.estimate_remaining("small", ["sft_none"], {}) == pytest.approx(table["sft_none"])
  # The machine ran the tokenizer twice as slowly as expected: the rest is estimated twice as long.
  got = pipeline.estimate_remaining("small", ["sft_none", "rft_none"], {"tokenizer": 2 * table["tokenizer"]})
  assert got == pytest.approx(2 * (table["sft_none"] + table["rft_none"]))
  assert pipeline.estimate_remaining("paper", ["sft_none"], {}) is None


def test_the_estimate_counts_the_later_stages_that_will_run_again(tmp_path, monkeypatch):
  calls = []
  wd = str(tmp_path / "run")
  monkeypatch.setattr(pipeline, "STAGES", _fake_stages(calls))
  pipeline.run("tiny", wd, log=lambda _: None)
  state = pipeline.read_state(wd)
  ctx = pipeline.Context(preset="tiny", workdir=wd, overrides=pipeline.parse_overrides([]), mesh="")
  _, b, c = _fake_stages(calls)
  assert not pipeline._will_rerun(ctx, b, state)  # done with this config: skipped
  assert pipeline._will_rerun(ctx, c, state)  # config-less: reruns after the stage running now
  # Done, but with another config (a preset changed since): it runs again, so the estimate counts it.
  assert pipeline._will_rerun(ctx, pipeline.Stage("b", "second", b.run, lambda _: {"b": 1}), state)
  state["stages"]["b"]["status"] = "running"
  assert pipeline._will_rerun(ctx, b, state)


def _row(method, pdms, **extra):
  metrics = {"nc": 0.9, "dac": 0.95, "ttc": 0.85, "comfort": 1.0, "ep": 0.7, "pdms": pdms, "ade": 1.5,
             "collision_3s": 0.02}
  return {"method": method, "name": evaluate.row_name(method), "overall": metrics, "count": 16,
          "per_family": {"lane_follow": {"pdms": pdms}, "cut_in": {"pdms": pdms / 2}}, **extra}


def test_findings_say_where_the_papers_order_fails():
  rows = {m: _row(m, p) for m, p in (("ego_mlp", 0.78), ("sft_none", 0.74), ("sft_dynamics", 0.766),
                                     ("rft_none", 0.755), ("rft_dynamics", 0.775))}
  found = report.order_findings(rows)
  assert "- Dynamics CoT helps SFT: 76.6 vs 74.0 PDMS (holds; the paper: it helps)." in found
  assert any("RFT helps with Dynamics CoT: 77.5 vs 76.6" in f and "(holds" in f for f in found)
  assert found[-1] == ("- Dynamics CoT + RFT (77.5) is NOT the best trained row in this run: ego_mlp scores "
                       "78.0.")
  rows["rft_dynamics"] = _row("rft_dynamics", 0.79)
  assert report.order_findings(rows)[-1] == "- Dynamics CoT + RFT has the highest PDMS of the trained rows (79.0)."
  rows["sft_dynamics"] = _row("sft_dynamics", 0.70)
  assert "does NOT hold in this run" in report.order_findings(rows)[0]
  # A near tie prints the digits that tell the two apart (the df645a1 run: 78.196 against 78.199).
  rows.update(rft_dynamics=_row("rft_dynamics", 0.78196), rft_none=_row("rft_none", 0.78199))
  found = report.order_findings(rows)
  assert "- Dynamics CoT helps after RFT: 78.196 vs 78.199 PDMS (does NOT hold in this run; the paper: it helps)." in found
  assert found[-1] == "- Dynamics CoT + RFT (78.196) is NOT the best trained row in this run: rft_none scores 78.199."
  # Closed loop: DynVLA against the no-CoT RFT on the same routes, by the table's row names.
  closed = {"Expert (privileged)": {"driving_score": 99.0, "success_rate": 97.5},
            evaluate.row_name("rft_dynamics"): {"driving_score": 53.5, "success_rate": 31.25},
            evaluate.row_name("rft_none"): {"driving_score": 37.7, "success_rate": 20.0}}
  assert report.closed_loop_findings(closed) == [
      "- Dynamics CoT helps after RFT, closed loop: Driving Score 53.5 vs 37.7 (Success Rate 31.2% vs 20.0%; "
      "holds; the paper: it helps)."]
  closed[evaluate.row_name("rft_none")]["driving_score"] = 60.0
  assert "does NOT hold in this run" in report.closed_loop_findings(closed)[0]
  del closed[evaluate.row_name("rft_none")]
  assert report.closed_loop_findings(closed) == []  # only DynVLA drove: nothing to compare


def test_report_from_stage_outputs(tmp_path):
  wd = tmp_path
  rows = [_row("expert", 0.95), _row("constant_velocity", 0.45), _row("ego_mlp", 0.78),
          _row("sft_none", 0.74, validity=0.9, format_validity=0.92, latency_ms_batch1=6.5),
          _row("sft_dynamics", 0.766, validity=0.89, format_validity=1.0, latency_ms_batch1=15.0),
          _row("rft_none", 0.755), _row("rft_dynamics", 0.781)]
  (wd / "evaluation").mkdir()
  oracle = {m: {"overall": {"pdms": p}, "cot_accuracy": a} for m, p, a in
            (("own", 0.766, 0.47), ("true", 0.770, 1.0), ("other_scene", 0.765, 0.02))}
  (wd / "evaluation" / "summary.json").write_text(json.dumps(
      {"rows": rows, "cot_oracle": {"sft_dynamics": {"method": "sft_dynamics", "name": "SFT + Dynamics CoT",
                                                     **oracle}}}))
  state = {"preset": "small", "commit": "abc123", "stages": {
      "tokenizer": {"status": "done", "seconds": 464.0, "commit": "abc123",
                    "started": "2026-12-21T10:00:00+00:00", "finished": "2026-12-21T10:07:44+00:00"},
      # Beside the tokenizer (the parallel runner): the span is less than the sum of the stage times.
      "sft_none": {"status": "done", "seconds": 300.0, "commit": "abc123",
                   "started": "2026-12-21T10:05:00+00:00", "finished": "2026-12-21T10:10:00+00:00"},
      "rft_none": {"status": "running"}}}
  path = report.write(str(wd), state)
  text = open(path).read()
  assert "| SFT w/o CoT " in text and "| DynVLA (Dynamics CoT + RFT) |" in text
  assert "| yes | yes | yes | 90.0 | 95.0 | 85.0 | 100.0 | 70.0 | 78.1 |" in text  # training-stage table
  assert "highest PDMS of the trained rows (78.1)" in text
  stages = text.split("## Stages")[1]
  assert "| tokenizer | 2026-12-21 10:00:00 | 7:44 |" in stages and "rft_none |" not in stages
  assert "sum of the stages' wall times** | | 12:44 |" in stages and "last finish** (stages" in stages
  assert "| 10:00 |" in stages  # 10:00:00 to 10:10:00
  assert "15.0" in text and "Commit `abc123`" in text
  cot = text.split("## Does the CoT inform the actions?")[1]
  assert "| SFT + Dynamics CoT | 76.6 (47%) | 77.0 (100%) | 76.5 (2%) |" in cot
  assert "the true dynamics tokens give PDMS 77.0, +0.4 over its own CoT (76.6); another scene's give 76.5 (-0.1)" in cot
  summary = json.load(open(wd / "summary.json"))
  assert summary["pdms"]["rft_dynamics"] == pytest.approx(0.781) and len(summary["pdms"]) == 7
  assert summary["stage_seconds"]["tokenizer"] == 464.0
  assert summary["total_seconds"] == 764.0 and summary["span_seconds"] == 600.0
  assert summary["cot_oracle"]["sft_dynamics"]["true"] == pytest.approx(0.770)


def test_tables_and_scene_count_check():
  rows = [_row("expert", 0.95), _row("sft_dynamics", 0.766, validity=0.89, latency_ms_batch1=15.04)]
  text = evaluate.main_table(rows)
  assert "|  95.0 |" in text and "15.0 |" in text and "89.0" in text
  assert evaluate.check_same_scenes(rows) == 16
  assert evaluate.risk_table(rows) == ""  # no row was scored with the risk-averse readout
  risky = {"quantile": 0.05, "overall": {"pdms": 0.861, "nc": 0.983, "ep": 0.76}}
  slowed = {"factor": 0.6, "overall": {"pdms": 0.822, "nc": 0.949, "ep": 0.761}}
  risk = evaluate.risk_table([rows[0], {**rows[1], "risk_averse": risky}, {**_row("ego_mlp", 0.775), "slowed": slowed}])
  assert "| SFT + Dynamics CoT | 76.6 | 86.1 | 98.3 | 76.0 | speed id at quantile 0.05 |" in risk
  assert "| Ego status MLP | 77.5 | 82.2 | 94.9 | 76.1 | plans slowed to 0.6 of their speed |" in risk
  assert "Human" not in risk
  rows[1] = {**rows[1], "count": 8}
  with pytest.raises(ValueError, match="different test sets"):
    evaluate.check_same_scenes(rows)


def test_policy_and_baseline_inputs_are_checked(tmp_path):
  with pytest.raises(ValueError, match="expected a finished SFT or RFT workdir"):
    evaluate.policy_kind(str(tmp_path))
  with pytest.raises(ValueError, match="no summary.json"):
    evaluate.ego_mlp_row(str(tmp_path))
  (tmp_path / "summary.json").write_text(json.dumps({"method": "sft_none"}))
  with pytest.raises(ValueError, match="expected method 'ego_status_mlp'"):
    evaluate.ego_mlp_row(str(tmp_path))


def test_ablation_studies_rows_and_tables(tmp_path):
  assert [r.label["K"] for r in ablate.runs("horizon")] == [0, 1, 2, 3, 4]
  assert [(r.label["N_ego"], r.label["N_env"]) for r in ablate.runs("tokens")] == [
      (4, 4), (2, 6), (6, 2), (2, 2), (8, 8)]
  assert [r.cot for r in ablate.runs("cot")] == ["none", "meta", "bev", "dynamics"]
  assert ablate.runs("tokenizer")[0].tokenizer_overrides == {"model.decouple": False}
  with pytest.raises(ValueError, match="--study"):
    ablate.runs("depth")
  # A study never trains into the pipeline's own directories when overrides are in play.
  ctx = pipeline.Context("tiny", str(tmp_path), pipeline.parse_overrides(["sft.loop.steps=3"]))
  path, cfg = ablate.sft_dir(ctx, ablate.runs("horizon")[2])
  assert path == str(tmp_path / "ablations" / "sft" / "sft_dynamics") and cfg.loop.steps == 3
  plain = pipeline.Context("tiny", str(tmp_path), {})
  assert ablate.sft_dir(plain, ablate.runs("horizon")[2])[0] == str(tmp_path / "sft_dynamics")
  rows = [{**_row("sft_none", 0.74), "label": {"CoT": "none"}, "cot_tokens": 0, "validity": 0.9,
           "latency_ms_batch1": 6.5},
          {**_row("sft_dynamics", 0.766), "label": {"CoT": "Dynamics CoT"}, "cot_tokens": 16, "validity": 0.89,
           "latency_ms_batch1": 15.0}]
  text = ablate.study_table("cot", rows)
  assert "| Dynamics CoT | 16 | 15.0 | 90.0 | 95.0 | 85.0 | 100.0 | 70.0 | 76.6 | 89.0 |" in text


def test_study_finding_says_whether_the_default_tops_the_study():
  def row(name, label, pdms):
    return {"name": name, "label": {"CoT": label}, "overall": {"pdms": pdms}}

  study = {"rows": [row("sft_none", "none", 0.75), row("sft_meta", "textual", 0.79), row("sft_dynamics", "Dynamics CoT", 0.77)]}
  text = report.study_finding(study)
  assert "Dynamics CoT" in text and "77.0" in text and "textual at 79.0" in text and "differs" in text
  study["rows"][1]["overall"]["pdms"] = 0.70
  assert "holds" in report.study_finding(study) and "77.0" in report.study_finding(study)
  assert report.study_finding({"rows": study["rows"][:2]}) == ""  # no default row: nothing to compare


def test_seeds_study_places_runs_and_summarises_the_orderings_over_seeds(tmp_path):
  ctx = pipeline.Context("tiny", str(tmp_path), {})
  zero, one = ablate.seed_runs(ctx, 0), ablate.seed_runs(ctx, 1)
  assert list(zero) == list(ablate.SEED_METHODS)
  # Seed 0 is the pipeline's own configuration and directories; other seeds never touch them, and each
  # seed's RFT starts from that seed's SFT run.
  assert zero["rft_dynamics"][0] == str(tmp_path / "rft_dynamics")
  assert zero["sft_none"][1] == pipeline.sft_config(ctx, "none")
  assert one["sft_dynamics"][0] == str(tmp_path / "ablations" / "seeds" / "sft_dynamics_seed1")
  assert one["sft_dynamics"][1].loop.seed == 1 and one["ego_mlp"][1].loop.seed == 1
  assert one["rft_dynamics"][1].data.sft_dir == one["sft_dynamics"][0] and one["rft_dynamics"][1].loop.seed == 1
  # A finished pipeline RFT run records its config resolved for its policy (``rft.main``: the rollout
  # temperature without CoT); seed 0 finds it there instead of training it again under ablations/.
  ctx2 = pipeline.Context("tiny", str(tmp_path / "o"), pipeline.parse_overrides(["rft.grpo.temperature_without_cot=2.0"]))

  def finish(d, cfg):
    config_lib.save(cfg, d)
    with open(os.path.join(d, "summary.json"), "w") as f:
      json.dump({"overall": {"pdms": 0.8}}, f)

  for cot in ("none", "dynamics"):
    sft_cfg = pipeline.sft_config(ctx2, cot)
    finish(ctx2.path(f"sft_{cot}"), sft_cfg)
    rft_cfg = config_lib.override(pipeline.rft_config(ctx2, cot), {"data.sft_dir": ctx2.path(f"sft_{cot}")})
    finish(ctx2.path(f"rft_{cot}"), dataclasses.replace(rft_cfg, grpo=rft_cfg.grpo.for_policy(sft_cfg.k)))
  placed = ablate.seed_runs(ctx2, 0)
  for m in ("sft_none", "sft_dynamics", "rft_none", "rft_dynamics"):
    assert placed[m][0] == ctx2.path(m), m
  assert placed["rft_none"][1].grpo.temperature == 2.0 and placed["rft_dynamics"][1].grpo.temperature == 1.0
  with pytest.raises(ValueError, match="--seeds"):
    ablate.seed_runs(ctx, -1)
  with pytest.raises(ValueError, match="--seeds"):
    ablate.run("cot", "tiny", str(tmp_path), seeds=[0, 1])

  pdms = {"sft_none": (0.74, 0.75), "sft_dynamics": (0.76, 0.74), "rft_none": (0.77, 0.76),
          "rft_dynamics": (0.78, 0.79), "ego_mlp": (0.775, 0.775)}
  rows = {m: {s: {"overall": _row(m, p[s])["overall"], "validity": 0.9 if m != "ego_mlp" else None}
              for s in (0, 1)} for m, p in pdms.items()}
  text = ablate.seeds_table(rows)
  assert "| DynVLA (Dynamics CoT + RFT) | 78.0 | 79.0 | 78.5 +- 0.7 | 90.0 | 95.0 | 85.0 | 100.0 | 70.0 | 90.0 |" in text
  assert "| Ego status MLP | 77.5 | 77.5 | 77.5 +- 0.0 |" in text and text.rstrip().endswith("| - |")
  found = ablate.seeds_findings(rows)
  # A mean paired difference within one standard error of 0 decides nothing.
  assert ("- Dynamics CoT helps SFT: +0.5 +- 2.1 PDMS over 2 seeds, better in 1 of 2 (undecided: within one "
          "standard error of 0).") in found
  assert any(f.startswith("- RFT helps without CoT: +2.0 +- 1.4 PDMS over 2 seeds, better in 2 of 2 (holds on average")
             for f in found)
  # The ego-status MLP counts as a trained row (as in the report).
  assert found[-1] == ("- Dynamics CoT + RFT has the highest mean PDMS of the trained rows (78.5); against the next "
                       "row, Ego status MLP (77.5): +1.0 +- 0.7 (holds on average); DynVLA is the best row in 2 of 2 "
                       "seeds.")
  # Per scenario family: each method's mean over the seeds, then the untrained rows for scale.
  rows["sft_none"][0]["per_family"] = {"lane_follow": 0.80, "emergency_brake": 0.20}
  rows["sft_none"][1]["per_family"] = {"lane_follow": 0.90, "emergency_brake": 0.30}
  fams = ablate.seeds_family_table({"sft_none": rows["sft_none"]}, {"constant_brake": {"lane_follow": 0.6}})
  assert fams.splitlines()[0] == "| Family | SFT w/o CoT | Constant brake (3 m/s^2) |"
  assert fams.splitlines()[2:] == ["| lane_follow | 85.0 | 60.0 |", "| emergency_brake | 25.0 | - |"]
  rows["rft_none"][1]["overall"] = _row("rft_none", 0.82)["overall"]
  assert ablate.seeds_findings(rows)[-1] == (
      "- Dynamics CoT + RFT (78.5 mean) is NOT the best trained row on average; against the next row, SFT w/o CoT "
      "+ RFT (79.5): -1.0 +- 2.8 (undecided: within one standard error of 0); DynVLA is the best row in 1 of 2 seeds.")


def test_a_config_less_stage_run_alone_follows_earlier_runs_and_its_inputs(tmp_path, monkeypatch):
  """`--stages c` alone: skipped while nothing changed, rerun after an earlier stage ran in another
  invocation, and rerun when the files its ``inputs`` digest change (the report and the ablations)."""
  calls, log = [], lambda _: None
  wd = str(tmp_path / "run")
  extra = tmp_path / "study.json"

  def stages(knob):
    a, b, c = _fake_stages(calls, knob=knob)
    digest = lambda ctx: {"study": extra.read_text()} if extra.exists() else {}  # noqa: E731
    return a, b, pipeline.Stage(c.name, c.title, c.run, None, inputs=digest)

  monkeypatch.setattr(pipeline, "STAGES", stages({"a": 1}))
  monkeypatch.setattr(pipeline, "STAGE_NAMES", ("a", "b", "c"))
  pipeline.run("tiny", wd, log=log)
  assert calls == ["a", "b", "c"]
  calls.clear()
  pipeline.run("tiny", wd, stages=["c"], log=log)
  assert calls == []  # nothing before it changed
  monkeypatch.setattr(pipeline, "STAGES", stages({"a": 2}))
  pipeline.run("tiny", wd, stages=["a"], log=log)
  pipeline.run("tiny", wd, stages=["c"], log=log)
  assert calls == ["a", "c"]  # a ran in another invocation: c, run alone, follows
  calls.clear()
  extra.write_text("v1")
  pipeline.run("tiny", wd, stages=["c"], log=log)
  pipeline.run("tiny", wd, stages=["c"], log=log)
  assert calls == ["c"]  # its input changed once
  calls.clear()
  pipeline.run("tiny", wd, log=log)
  assert calls == []  # the full run agrees with the lone runs' fingerprints


def test_report_fingerprint_follows_the_ablation_tables(tmp_path):
  wd = tmp_path / "w"
  assert pipeline._ablation_digests(str(wd)) == {}
  (wd / "ablations").mkdir(parents=True)
  (wd / "ablations" / "cot.json").write_text("{}")
  first = pipeline._ablation_digests(str(wd))
  (wd / "ablations" / "cot.json").write_text('{"rows": []}')
  assert set(first) == {"cot"} and pipeline._ablation_digests(str(wd))["cot"] != first["cot"]


def test_a_rerun_with_the_same_result_keeps_the_record_of_the_run_that_made_it(tmp_path, monkeypatch):
  """A finished stage rerun (its config changed) that returns the same result keeps the first run's
  wall time and start as its record, with the rerun noted beside it; a different result replaces it."""
  wd, log = str(tmp_path / "run"), lambda _: None
  calls = []

  def stages(knob, result):
    def run_a(ctx):
      calls.append("a")
      return dict(result)
    _, b, c = _fake_stages(calls)
    return pipeline.Stage("a", "first", run_a, lambda ctx: dict(knob)), b, c

  monkeypatch.setattr(pipeline, "STAGES", stages({"k": 1}, {"pdms": 0.5}))
  pipeline.run("tiny", wd, log=log)
  first = pipeline.read_state(wd)["stages"]["a"]
  calls.clear()
  monkeypatch.setattr(pipeline, "STAGES", stages({"k": 2}, {"pdms": 0.5}))  # e.g. a new config field
  pipeline.run("tiny", wd, log=log)
  assert calls == ["a", "c"]  # the stages after it still rerun
  again = pipeline.read_state(wd)["stages"]["a"]
  assert again["fingerprint"] != first["fingerprint"] and again["status"] == "done"
  assert (again["seconds"], again["started"], again["commit"]) == (first["seconds"], first["started"], first["commit"])
  assert set(again["rerun"]) == {"commit", "seconds"}
  assert "rerun" not in pipeline.read_state(wd)["stages"]["c"]  # a config-less stage's rerun is its record
  monkeypatch.setattr(pipeline, "STAGES", stages({"k": 3}, {"pdms": 0.6}))
  pipeline.run("tiny", wd, log=log)
  new = pipeline.read_state(wd)["stages"]["a"]
  assert new["result"] == {"pdms": 0.6} and "rerun" not in new  # a new result: the rerun is its record


def test_the_shared_fast_tokenizer_is_refitted_when_its_settings_change(tmp_path, monkeypatch):
  """WORKDIR/fast is loaded while it holds the configured FAST settings and refitted when they differ
  (a stale tokenizer would otherwise train every policy with the old action ids)."""
  import types

  from dynvla_jax.actions import fast, synthetic
  from dynvla_jax.stages import sft
  fits = []
  monkeypatch.setattr(sft, "world_dataset", lambda cfg: None)
  monkeypatch.setattr(sft, "load_samples", lambda ds, split, n: fits.append(n) or types.SimpleNamespace(
      trajectory=synthetic.trajectories(256, seed=0)))
  ctx = pipeline.Context("tiny", str(tmp_path), {})
  first = pipeline.fit_fast(ctx)
  assert len(fits) == 1 and pipeline.fit_fast(ctx) == first and len(fits) == 1  # loaded, not refitted
  finer = pipeline.Context("tiny", str(tmp_path), pipeline.parse_overrides(["sft.fast.scale=20"]))
  second = pipeline.fit_fast(finer)
  assert len(fits) == 2 and second["fingerprint"] != first["fingerprint"]
  assert fast.load(os.path.join(str(tmp_path), "fast")).config.scale == 20.0


def test_stages_share_a_compilation_cache_unless_the_environment_names_one(tmp_path, monkeypatch):
  import jax

  # The test session names its own (tests/conftest.py): the pipeline keeps it and changes nothing.
  assert os.environ.get("JAX_COMPILATION_CACHE_DIR")
  session = jax.config.jax_compilation_cache_dir
  assert pipeline.use_compilation_cache(str(tmp_path)) is None
  assert jax.config.jax_compilation_cache_dir == session
  keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
          "jax_compilation_cache_max_size")
  saved = {k: getattr(jax.config, k) for k in keys}
  for k in keys:
    monkeypatch.delenv(k.upper(), raising=False)  # monkeypatch puts the session's environment back
  try:
    want = str(tmp_path / "cache" / "jax")
    assert pipeline.use_compilation_cache(str(tmp_path)) == want
    # This process and the stage processes it starts (they inherit the environment) use the workdir's.
    assert jax.config.jax_compilation_cache_dir == want and os.environ["JAX_COMPILATION_CACHE_DIR"] == want
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 1.0
    assert int(os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"]) > 0  # a size limit: JAX's file lock is on
  finally:
    for k, v in saved.items():
      jax.config.update(k, v)
