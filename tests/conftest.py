import gc
import os
import pathlib
import tempfile

import jax
import matplotlib
import pytest

matplotlib.use("Agg")
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects
def pytest_collection_modifyitems(config, items):
    """A `manual` test is also `slow`: the default run (`-m 'not slow'`) leaves it
    out, CI (`-m 'not manual'`) too, and `-m manual` runs it
    (docs/development/testing.md)."""
    for item in items:
        if item.get_closest_marker("manual") is not None:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop JAX's in-memory compiled programs after each test module: a worker that
    runs hundreds of modules would otherwise keep every program it compiled (several
    GB on the slow cases, two workers on a 24 GB machine). The persistent cache on disk
    keeps recompiles cheap."""
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture
def shared_data():
    """Path of ../shared/data (real flight logs); skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real flight logs not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def repo_root():
    return ROOT


os.environ.setdefault("MPLBACKEND", "Agg")
# In-process CLI calls use JAX's persistent compilation cache: keep it out of the
# user's ~/.cache during tests (one fresh folder per test process).
os.environ.setdefault("KITEJAX_CACHE_DIR", tempfile.mkdtemp(prefix="kitejax-test-cache-"))
