"""Fixtures of the gcs suite (on top of tests/conftest.py): a factory for sim + gcs pairs."""

import pytest

import gcstools as gt


@pytest.fixture
def flight(processes, sim_bin, gcs_bin, port_scheme, tmp_path):
    """`flight(**kw)` starts a vehicle-sim + `gcs run` pair (see gcstools.start_flight); both are
    stopped (SIGINT, then SIGKILL) when the test ends, pass or fail."""

    def start(**kw) -> gt.Flight:
        return gt.start_flight(processes, sim_bin, gcs_bin, port_scheme, tmp_path, **kw)

    return start
