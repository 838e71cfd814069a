"""Shared test fixtures: a per-run artefact cache, the path to ../shared, the scalar system's V, a local Ray instance."""

import os
from pathlib import Path

import pytest
from hypothesis import settings

# CI runs a fixed set of examples (no flaky new finds there); local runs explore afresh.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"

# Most of the run is XLA compiling (two thirds of it, measured with jax.monitoring), and XLA:CPU's classic loop
# emitters compile the large programs (filter steps, rollouts) about 30 % faster than its default MLIR fusion
# emitters. They may order float32 operations differently: on the networks and filters compared, forward passes,
# CROWN and IBP boxes, V and the filter's controls are the same bit for bit, and α-CROWN's and bab's optimized
# bounds differ in rounding (each sound; the tests compare bits only between runs under one setting).
# GUARDIAN_TEST_XLA_DEFAULTS=1 runs the tests on XLA's own defaults. Set before jax starts a backend; workers and
# subprocesses inherit it.
if os.environ.get("GUARDIAN_TEST_XLA_DEFAULTS") != "1" and "fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_cpu_use_fusion_emitters=false".strip()


@pytest.fixture(scope="session", autouse=True)
def isolated_cache(tmp_path_factory):
    """Points GUARDIAN_CACHE_DIR at a fresh directory for the whole run, one for all xdist workers
    (their temporary directories share a parent per run; the cache's writes are atomic, so a worker
    loads what another built, or builds it too)."""
    root = tmp_path_factory.getbasetemp()
    shared = (root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root) / "guardian-cache"
    shared.mkdir(exist_ok=True)
    mp = pytest.MonkeyPatch()
    mp.setenv("GUARDIAN_CACHE_DIR", str(shared))
    if os.environ.get("GUARDIAN_TEST_JAX_CACHE", "1") == "1":
        # XLA programs too: many tests compile the same ones (a filter step, CROWN on one network)
        # from their own closures; the persistent cache keys them by their HLO, for all workers.
        import jax

        jax.config.update("jax_compilation_cache_dir", str(shared / "jax"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    yield
    mp.undo()


@pytest.fixture(scope="session")
def shared_dir():
    """Returns ../shared, or skips the test where it is absent."""
    if not SHARED.is_dir():
        pytest.skip("../shared is not present")
    return SHARED


@pytest.fixture(scope="session")
def scalar_value_fn():
    """V of the paper's scalar system on 301 nodes over [-1.5, 1.5] (the default SolverConfig), solved once per
    worker for the scalar filter tests; not at import, so a worker solves it only when it runs one of them."""
    from guardian.reach import Grid, SolverConfig, solve_discrete
    from guardian.systems import scalar_system

    return solve_discrete(scalar_system(), Grid((-1.5,), (1.5,), (301,)), SolverConfig())[0]


@pytest.fixture(scope="session")
def ray_executor(isolated_cache):
    """Returns the ExecutorConfig of a local Ray instance with 2 CPUs started here (no outside
    service; skips where Ray is not installed); its workers import guardian and the test modules."""
    ray = pytest.importorskip("ray")
    from guardian.executor import ExecutorConfig

    tests = str(Path(__file__).resolve().parent)
    mp = pytest.MonkeyPatch()
    mp.setenv("PYTHONPATH", os.pathsep.join(p for p in (tests, os.environ.get("PYTHONPATH")) if p))
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ExecutorConfig(kind="ray", retries=2)
    ray.shutdown()
    mp.undo()


# The longest test files (measured: 45-120 s each on 2 cores), scheduled first. Files stay whole on one
# xdist worker (--dist loadfile) and are handed out in collection order, so a long file collected
# last (alphabetically, test_verify_tight.py) kept one worker busy alone for up to two minutes.
LONGEST_FIRST = ("test_verify_tight.py", "test_audit.py", "test_scenario_landmarks.py", "test_filters_vector_controls.py",
                 "test_verify_graphs.py", "test_refinement.py")


def pytest_collection_modifyitems(config, items):
    """Moves the files of LONGEST_FIRST to the front of the run, in that order (a stable sort)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
