import os
import pathlib

import pytest

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(pathlib.Path(__file__).resolve().parents[1] / ".jax_cache"))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# Every compile into the cache, not only those over JAX's default 1 s: the suite's many processes
# (two workers, train.py, verify, the notebook) compile many of the same small programs.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

FIXTURES = pathlib.Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "maqc"

# Files handed to the two pytest-xdist workers first (pyproject: ``--dist loadfile
# --no-loadscope-reorder``), longest first by their cold-cache time on the 2-core CPU
# (docs/benchmarks.md, "The fast test suite"): a file whose one test takes minutes, started last,
# would leave the other worker idle at the end. The other files follow in collection order.
FIRST = ("test_env.py", "test_trainer.py", "test_verify.py", "test_camera.py", "test_parallel.py", "test_mat.py",
         "test_run.py", "test_cli.py", "test_contacts.py", "test_bench.py", "test_networks.py", "test_notebook.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(FIRST)))  # stable: each file keeps its order


@pytest.fixture(scope="session")
def fixtures_dir() -> pathlib.Path:
    if not FIXTURES.is_dir():
        pytest.fail(f"reference fixtures not found at {FIXTURES} (CI keeps shared/ beside the clone)")
    return FIXTURES
