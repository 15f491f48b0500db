"""Fixtures shared by the test modules.

`data_cache`: one synthetic-data cache for the session. A data root is keyed by the hash of its
SyntheticConfig, so tests that generate the same small preset share one generation and a test with another
preset gets its own root; while it is active NEBP_DATA_CACHE points at it (subprocesses inherit it).
"""

import os

import pytest


@pytest.fixture(scope="session")
def data_cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("synthetic-cache")
    old = os.environ.get("NEBP_DATA_CACHE")
    os.environ["NEBP_DATA_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("NEBP_DATA_CACHE")
    else:
        os.environ["NEBP_DATA_CACHE"] = old
