"""Fixtures shared by the test modules.

`data_cache`: one synthetic-data cache for the session. A data root is keyed by the hash of its
SyntheticConfig, so tests that generate the same small preset share one generation and a test with another
preset gets its own root; while it is active NEBP_DATA_CACHE points at it (subprocesses inherit it).

Lightning is imported here, at collection, as a run imports it: with a handler on the root logger (Hydra's),
so that only its `lightning` console handler is added (lightning.pytorch and lightning.fabric add their own
when the root has none). That handler binds the sys.stderr of the moment: imported first inside a test that
captures stderr (capsys), it kept that test's stream, closed afterwards, and a later test's Lightning message
ended in a "--- Logging error ---" traceback on stderr (test_eval_cli.py then test_user_errors.py alone
showed it).
"""

import logging
import os

import pytest


def _import_lightning_as_a_run_does() -> None:
    root, placeholder = logging.getLogger(), logging.NullHandler()
    root.addHandler(placeholder)
    try:
        import lightning.pytorch  # noqa: F401
    finally:
        root.removeHandler(placeholder)


_import_lightning_as_a_run_does()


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
