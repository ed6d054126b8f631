import os
import pathlib

import pytest

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(pathlib.Path(__file__).resolve().parents[1] / ".jax_cache"))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

FIXTURES = pathlib.Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "maqc"


@pytest.fixture(scope="session")
def fixtures_dir() -> pathlib.Path:
    if not FIXTURES.is_dir():
        pytest.fail(f"reference fixtures not found at {FIXTURES} (CI keeps shared/ beside the clone)")
    return FIXTURES
