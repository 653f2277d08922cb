"""Test configuration: CPU only, and small shared fixtures built once per session."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def toy_parts():
    """A small toy data set at 100 Hz (12 parts of 4 s) with known hidden lag state."""
    from helijax.data.toy import make_toy_parts

    return make_toy_parts(seed=0, num_parts=12, part_s=4.0, rate_hz=100.0)
