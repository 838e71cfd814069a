"""The executor: units run locally or as Ray tasks give the same ordered results; a failing unit is
retried, and one that fails after its retries is reported with every other unit's result."""

import argparse
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guardian.executor import ExecutorConfig, UnitFailures, add_executor_arguments, executor_from_args, map_units


def square_plus_seed(unit):
    """A unit (seed, value) -> a plain result that depends on both."""
    seed, value = unit
    return {"seed": seed, "value": value * value + seed}


def flaky(unit):
    """Fails until the counter file `unit[0]` records `unit[1]` earlier attempts, then returns unit[2]."""
    counter, failures_before_success, value = unit
    path = Path(counter)
    attempts = int(path.read_text()) if path.exists() else 0
    path.write_text(str(attempts + 1))
    if attempts < failures_before_success:
        raise RuntimeError(f"planted failure on attempt {attempts + 1}")
    return value


def units(num=7):
    return [(seed, value) for seed, value in zip(range(num), range(10, 10 + num))]


def test_local_runs_the_units_in_order():
    assert map_units(square_plus_seed, units()) == [square_plus_seed(u) for u in units()]
    assert map_units(square_plus_seed, []) == []


def test_local_retries_a_failing_unit_until_it_succeeds(tmp_path):
    work = [(str(tmp_path / "a"), 2, "a"), (str(tmp_path / "b"), 0, "b")]
    assert map_units(flaky, work, ExecutorConfig(retries=2)) == ["a", "b"]
    assert (tmp_path / "a").read_text() == "3" and (tmp_path / "b").read_text() == "1"


def test_local_reports_a_unit_that_fails_after_its_retries(tmp_path):
    work = [(str(tmp_path / "ok"), 0, "ok"), (str(tmp_path / "bad"), 3, "bad"), (str(tmp_path / "late"), 1, "late")]
    with pytest.raises(UnitFailures) as caught:
        map_units(flaky, work, ExecutorConfig(retries=2))
    (index, unit, trace), = caught.value.failures
    assert index == 1 and unit == work[1] and "planted failure on attempt 3" in trace
    assert caught.value.results == ["ok", None, "late"]  # the other units still ran
    assert (tmp_path / "bad").read_text() == "3"  # 1 + 2 retries


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 4), max_size=6), st.integers(0, 3))
def test_local_keeps_exactly_the_units_that_succeed_within_their_retries(failures_before_success, retries):
    """Unit i fails its first k_i attempts: with r retries its result is kept iff k_i <= r, every
    other unit is reported once, in index order, and each unit ran min(k_i, r) + 1 times."""
    with tempfile.TemporaryDirectory() as folder:
        work = [(f"{folder}/{i}", k, f"value {i}") for i, k in enumerate(failures_before_success)]
        expected = [value if k <= retries else None for _, k, value in work]
        try:
            results = map_units(flaky, work, ExecutorConfig(retries=retries))
            assert all(k <= retries for k in failures_before_success)
        except UnitFailures as caught:
            assert [index for index, _, _ in caught.failures] == \
                [i for i, k in enumerate(failures_before_success) if k > retries]
            results = caught.results
        assert results == expected
        assert [int(Path(path).read_text()) for path, _, _ in work] == [min(k, retries) + 1 for _, k, _ in work]


def test_config_refuses_unknown_executors_and_negative_retries():
    with pytest.raises(ValueError, match="executor kind"):
        ExecutorConfig(kind="dask")
    with pytest.raises(ValueError, match="retries"):
        ExecutorConfig(retries=-1)


def test_command_line_arguments_make_the_config():
    parser = argparse.ArgumentParser()
    add_executor_arguments(parser)
    assert executor_from_args(parser.parse_args([])) == ExecutorConfig()
    args = parser.parse_args(["--executor", "ray", "--address", "auto", "--retries", "5"])
    assert executor_from_args(args) == ExecutorConfig(kind="ray", address="auto", retries=5)
    with pytest.raises(SystemExit):
        parser.parse_args(["--executor", "dask"])


def test_ray_gives_the_local_results_in_order(ray_executor):
    assert map_units(square_plus_seed, units(9), ray_executor) == map_units(square_plus_seed, units(9))


def test_ray_retries_a_failing_unit_and_reports_one_that_always_fails(ray_executor, tmp_path):
    work = [(str(tmp_path / "retried"), 2, "retried"), (str(tmp_path / "bad"), 10, "bad"),
            (str(tmp_path / "ok"), 0, "ok")]
    with pytest.raises(UnitFailures) as caught:
        map_units(flaky, work, ray_executor)
    (index, unit, trace), = caught.value.failures
    assert index == 1 and unit == work[1] and "planted failure on attempt 3" in trace
    assert caught.value.results == ["retried", None, "ok"]
    assert (tmp_path / "retried").read_text() == "3" and (tmp_path / "bad").read_text() == "3"


@pytest.mark.slow
def test_a_sweep_on_ray_gives_the_local_rows(ray_executor, tmp_path):
    """`guardian sweep`'s points as Ray tasks (a small scalar sweep, 2 ε) merge to the local rows,
    every column but the wall-clock latencies."""
    import dataclasses

    from guardian import sweep
    from guardian.scenarios import scalar

    tiny = dataclasses.replace(scalar.ScalarConfig(), duration=1.0, grid_nodes=101)
    rows = [sweep.run_sweep("scalar", tiny, [0.05, 0.2], tmp_path / kind, executor=executor)["rows"]
            for kind, executor in (("local", None), ("ray", ray_executor))]
    untimed = lambda row: {k: v for k, v in row.items() if "time" not in k}
    assert [untimed(r) for r in rows[0]] == [untimed(r) for r in rows[1]]
    assert [r["eps"] for r in rows[1]] == [0.05, 0.2] and len(untimed(rows[1][0])) > 5
