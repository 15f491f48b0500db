"""Fixtures shared by the test modules.

`data_cache`: one synthetic-data cache for the session. A data root is keyed by the hash of its
SyntheticConfig, so tests that generate the same small preset share one generation and a test with another
preset gets its own root; while it is active NEBP_DATA_CACHE points at it (subprocesses inherit it).

Lightning is imported here, at collection: its import puts a console handler on the `lightning` logger bound to
the sys.stderr of that moment. Imported first inside a test that captures stderr (capsys), the handler keeps
that test's stream, closed afterwards, and a later test's Lightning message ends in a "--- Logging error ---"
traceback on stderr (test_eval_cli.py then test_user_errors.py alone showed it).
"""

import os

import lightning  # noqa: F401  (see the module docstring)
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
