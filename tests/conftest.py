"""Test configuration: CPU only, and small shared fixtures built once per session."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# JAX's persistent compilation cache, shared by the xdist workers and kept between runs (.pytest_cache is
# ignored by git; make clean removes it): a warm suite compiles almost nothing again
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__))), ".pytest_cache", "jax-compilation"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def toy_parts():
    """A small toy data set at 100 Hz (12 parts of 4 s) with known hidden lag state."""
    from helijax.data.toy import make_toy_parts

    return make_toy_parts(seed=0, num_parts=12, part_s=4.0, rate_hz=100.0)


@pytest.fixture(scope="session", autouse=True)
def _stage_store(tmp_path_factory):
    """The command line's stage store (helijax.store) in a temporary directory: no test writes store/ into the
    working tree, and no test reuses a stage another session stored."""
    os.environ["HELIJAX_STORE"] = str(tmp_path_factory.mktemp("store"))
