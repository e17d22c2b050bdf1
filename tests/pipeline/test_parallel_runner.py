"""The parallel pipeline runner (``--jobs N``): stages start once what they need has finished, run side
by side in processes of their own, the parent records them in pipeline.json, a failing stage is named
with the end of its log and resumes on the next run; the schedule model behind its time estimate; and
the progress read from a stage's log.

The stage processes here are small Python scripts (``stage_command`` is replaced), so the runner itself
is what is tested, in seconds."""

import json
import os
import sys

import pytest
from tqdm import tqdm

from dynvla_jax.stages import pipeline

# A stand-in for one stage's process: records start and end in the workdir's "events" file, shows a
# progress bar as the training loop does, waits (when asked) until a sibling stage has started, so that
# running two stages one after the other fails, and exits with the code the test asked for.
_CHILD = r"""
import json, os, sys, time
from tqdm import tqdm
name, result, workdir = sys.argv[1:4]
spec = json.load(open(os.path.join(workdir, "spec.json"))).get(name, {})
events = os.path.join(workdir, "events")
def note(what):
  with open(events, "a") as f:
    f.write(f"{what} {name}\n")
note("start")
for _ in tqdm(range(3), desc=name, mininterval=0):
  time.sleep(0.01)
sibling = spec.get("wait_for")
if sibling:
  deadline = time.time() + 30
  while f"start {sibling}" not in open(events).read().split("\n"):
    if time.time() > deadline:
      print(f"{sibling} never started beside {name}")
      sys.exit(4)
    time.sleep(0.05)
if spec.get("exit"):
  print(f"{name}: something broke")
  sys.exit(spec["exit"])
note("end")
json.dump({"ran": name}, open(result, "w"))
"""


def _stages(b_knob=0):
  never = lambda ctx: (_ for _ in ()).throw(AssertionError("runs in its own process"))  # noqa: E731
  return (pipeline.Stage("a", "first", never, lambda c: {"a": 0}, needs=()),
          pipeline.Stage("b", "second", never, lambda c: {"b": b_knob}, needs=()),
          pipeline.Stage("c", "after a", never, lambda c: {"c": 0}, needs=("a",)),
          pipeline.Stage("d", "after c only", never, None, needs=("c",)),
          pipeline.Stage("e", "after everything", never, None))


@pytest.fixture
def fake(tmp_path, monkeypatch):
  wd = str(tmp_path / "run")
  os.makedirs(wd)
  monkeypatch.setattr(pipeline, "STAGES", _stages())
  monkeypatch.setattr(pipeline, "STAGE_NAMES", tuple("abcde"))
  monkeypatch.setattr(pipeline, "POLL_SECONDS", 0.02)
  monkeypatch.setattr(pipeline, "stage_command",
                      lambda ctx, stage, result, overrides: [sys.executable, "-c", _CHILD, stage, result, wd])

  def run(spec=None, **kw):
    with open(os.path.join(wd, "spec.json"), "w") as f:
      json.dump(spec or {}, f)
    if os.path.exists(os.path.join(wd, "events")):
      os.remove(os.path.join(wd, "events"))
    lines = []
    try:
      pipeline.run("tiny", wd, jobs=2, log=lines.append, **kw)
    finally:
      events = os.path.join(wd, "events")
      run.events = open(events).read().split() if os.path.exists(events) else []
      run.lines = lines
    return pipeline.read_state(wd)

  run.wd = wd
  return run


def _order(events):
  """[("start", "a"), ("end", "a"), ...] from the events file's words."""
  return list(zip(events[::2], events[1::2]))


def test_ready_stages_run_side_by_side_and_in_dependency_order(fake):
  # a and b each wait until the other has started: run one after the other, they would fail.
  state = fake({"a": {"wait_for": "b"}, "b": {"wait_for": "a"}})
  assert all(state["stages"][n]["status"] == "done" and state["stages"][n]["result"] == {"ran": n}
             for n in "abcde")
  order = _order(fake.events)
  at = {event: i for i, event in enumerate(order)}
  assert at[("start", "c")] > at[("end", "a")]  # c needs a
  assert at[("start", "d")] > at[("end", "c")]
  assert at[("start", "e")] > max(at[("end", n)] for n in "abcd")  # needs=None: everything before it
  for n in "abcde":
    log = open(os.path.join(fake.wd, "logs", f"{n}.log")).read()
    assert f"=== {n} started" in log and "3/3" in log  # the stage's own output goes to its log
    assert state["stages"][n]["log"] == f"logs/{n}.log"
  assert any("] a: finished in" in line for line in fake.lines)

  fake()
  assert fake.events == []  # everything finished: nothing starts
  assert sum("skipped" in line for line in fake.lines) == 5


def test_an_exclusive_stage_runs_with_nothing_beside_it(fake, monkeypatch):
  never = lambda ctx: None  # noqa: E731
  monkeypatch.setattr(pipeline, "STAGES", (
      pipeline.Stage("a", "first", never, lambda c: {}, needs=()),
      pipeline.Stage("b", "alone", never, lambda c: {}, needs=(), exclusive=True),
      pipeline.Stage("c", "ready at once", never, lambda c: {}, needs=()),
      pipeline.Stage("d", "after a", never, lambda c: {}, needs=("a",)),
      pipeline.Stage("e", "last", never, None)))
  # c and d each wait until the other has started: they must run side by side after b.
  fake({"c": {"wait_for": "d"}, "d": {"wait_for": "c"}})
  order = _order(fake.events)
  at = {event: i for i, event in enumerate(order)}
  assert at[("start", "b")] > at[("end", "a")]  # b waits for a, which was running, to end
  assert at[("end", "b")] == at[("start", "b")] + 1  # nothing starts or ends while b runs
  assert at[("start", "c")] > at[("end", "b")]  # c, ready from the start, did not start before b


def test_after_orders_the_schedule_without_joining_the_fingerprints(fake, monkeypatch):
  never = lambda ctx: None  # noqa: E731
  monkeypatch.setattr(pipeline, "STAGES", (
      pipeline.Stage("a", "first", never, lambda c: {}, needs=()),
      pipeline.Stage("b", "after a", never, lambda c: {}, needs=(), after=("a",)),
      pipeline.Stage("c", "reads b", never, None, needs=("b",))))
  monkeypatch.setattr(pipeline, "STAGE_NAMES", tuple("abc"))
  fake()
  at = {event: i for i, event in enumerate(_order(fake.events))}
  assert at[("start", "b")] > at[("end", "a")]
  ctx = pipeline.Context(preset="tiny", workdir=fake.wd, overrides={})
  assert pipeline.upstream(ctx, "c") == ["b"]  # a is no input of c's


def test_a_config_less_stage_follows_only_what_it_needs(fake, monkeypatch):
  fake()
  first = pipeline.read_state(fake.wd)["stages"]
  monkeypatch.setattr(pipeline, "STAGES", _stages(b_knob=1))  # b's config changed
  fake()
  # d needs c, which needs a: b's rerun leaves it alone; e (every stage before it) follows b.
  assert sorted(n for kind, n in _order(fake.events) if kind == "start") == ["b", "e"]
  again = pipeline.read_state(fake.wd)["stages"]
  assert all(again[n] == first[n] for n in "acd")


def test_a_failing_stage_is_named_with_its_log_and_resumes_next_time(fake):
  with pytest.raises(RuntimeError, match=r"stage c failed \(exit code 3\)") as err:
    fake({"c": {"exit": 3}})
  assert "c: something broke" in str(err.value)  # the end of its log
  state = pipeline.read_state(fake.wd)
  assert state["stages"]["c"]["status"] == "failed" and state["stages"]["c"]["exit_code"] == 3
  assert "d" not in state["stages"] and "e" not in state["stages"]  # nothing after a failure starts
  assert state["stages"]["a"]["status"] == state["stages"]["b"]["status"] == "done"

  state = fake()
  assert sorted(n for kind, n in _order(fake.events) if kind == "start") == ["c", "d", "e"]
  assert all(state["stages"][n]["status"] == "done" for n in "abcde")


def test_jobs_must_be_a_positive_whole_number(fake):
  with pytest.raises(ValueError, match="--jobs: expected a whole number >= 1, got 0"):
    pipeline.run("tiny", fake.wd, jobs=0, log=lambda _: None)


def test_the_schedule_model_of_the_estimate():
  rate2 = pipeline.stage_rate(2)
  assert pipeline.stage_rate(1) == 1.0 and rate2 == pytest.approx(pipeline.PARALLEL_THROUGHPUT / 2)
  # Two independent stages of 10 s: side by side at the two-stage rate, or one after the other.
  assert pipeline.simulate({"a": 10, "b": 10}, {}, jobs=2) == pytest.approx(10 / rate2)
  assert pipeline.simulate({"a": 10, "b": 10}, {}, jobs=1) == pytest.approx(20)
  # An exclusive stage runs alone; a stage already running keeps its place before higher priorities.
  assert pipeline.simulate({"a": 10, "b": 10}, {}, jobs=2, exclusive=["a"]) == pytest.approx(20)
  assert pipeline.simulate({"a": 10, "b": 10}, {}, jobs=2, priority={"a": 9}, exclusive=["a"],
                           running=["b"]) == pytest.approx(20)
  # A chain runs one stage at a time whatever the jobs.
  assert pipeline.simulate({"a": 10, "b": 5}, {"b": ["a"]}, jobs=2) == pytest.approx(15)
  # a (10 s) and b (4 s) together until b ends, then a alone; c after b starts as soon as b ends.
  got = pipeline.simulate({"a": 10, "b": 4, "c": 6}, {"c": ["b"]}, jobs=2)
  t_b = 4 / rate2  # b's end; a has 10 - 4 = 6 s left, as much as c: they end together
  assert got == pytest.approx(t_b + 6 / rate2)
  # The longest remaining chain goes first.
  paths = pipeline.critical_paths({"a": 10, "b": 4, "c": 6}, {"a": [], "b": [], "c": ["b"]})
  assert paths == {"a": 10, "b": 10, "c": 6}
  table = pipeline.EXPECTED_SECONDS["small"]
  ctx = pipeline.Context(preset="small", workdir="/nowhere", overrides={})
  needs = {s.name: list(pipeline.stage_needs(ctx, s)) for s in pipeline.STAGES}
  alone = pipeline.estimate_remaining("small", list(table), {})
  two = pipeline.estimate_remaining("small", list(table), {}, needs=needs, jobs=2)
  assert alone == pytest.approx(sum(table.values())) and two < alone


def test_the_real_stages_need_what_they_read():
  ctx = pipeline.Context(preset="small", workdir="/nowhere", overrides={})
  up = {s.name: pipeline.upstream(ctx, s.name) for s in pipeline.STAGES}
  assert up["tokenizer"] == ["world"] and "fast" in {s.name: s for s in pipeline.STAGES}["tokenizer"].after
  assert "tokenizer" not in up["sft_none"] and "tokenizer" not in up["ego_mlp"]
  assert "tokenizer" not in up["rft_none"] and "tokens" in up["sft_dynamics"]
  assert up["closed_loop"] == ["world", "tokenizer", "fast", "tokens", "sft_none", "sft_dynamics", "rft_none",
                               "rft_dynamics", "closed_loop_baselines", "closed_loop_none"]
  assert up["closed_loop_none"] == ["world", "fast", "sft_none", "rft_none"]  # not DynVLA's chain
  assert up["closed_loop_baselines"] == []  # it waits for FAST (``after``) but reads nothing trained
  assert set(up["evaluation"]) == set(pipeline.STAGE_NAMES[:pipeline.STAGE_NAMES.index("evaluation")])
  assert set(up["report"]) == set(pipeline.STAGE_NAMES) - {"report"}
  # With the tokenizer's encoder as its initial vision, the no-CoT run waits for the tokenizer too.
  enc = pipeline.Context(preset="small", workdir="/nowhere",
                         overrides=pipeline.parse_overrides(["sft_none.encoder_init=true"]))
  assert "tokenizer" in pipeline.upstream(enc, "sft_none")


def test_progress_is_read_from_the_last_bar_in_a_stage_log(tmp_path):
  path = str(tmp_path / "stage.log")
  assert pipeline.read_progress(path) is None  # no log yet
  with open(path, "w") as f:
    f.write("loading\n")
    for _ in tqdm(range(5), desc="data train", file=f, mininterval=0):
      pass
    bar = tqdm(total=1500, desc="sft_none", file=f, mininterval=0)
    bar.update(420)
    bar.refresh()
  assert pipeline.read_progress(path) == ("sft_none", 420, 1500)
  with open(path, "a") as f:
    f.write("evaluating\n")
    f.write("\r  7%|7         | 1/14 [00:01<00:13,  1.00it/s]")  # a bar without a description
  assert pipeline.read_progress(path) == ("", 1, 14)
