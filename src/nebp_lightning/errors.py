"""User errors: bad data, bad config, a bad checkpoint. `train.py` and `eval.py` end on one with its message
and exit code 2, without a traceback (`HYDRA_FULL_ERROR=1` shows it); any other exception is an internal error
and keeps its traceback.

Every error class of the project that describes the user's input derives from `UserError` (and from the
built-in class it refines, so `except ValueError` keeps working): `DetectionsFormatError`,
`NuScenesFormatError`, `BevMapError`, `SubmissionError`, `DevkitEvaluationError`, and the three below.
"""

from __future__ import annotations

import functools
import os
import sys
from typing import Any, Callable


class UserError(Exception):
    """A mistake in what the user gave (a file, a config value, a checkpoint); the message names it."""


class ConfigError(UserError, ValueError):
    """A config value that cannot work; the message names the key (e.g. `data.split`)."""


class MissingFileError(UserError, FileNotFoundError):
    """A file or directory the config names does not exist."""


class CheckpointError(UserError, ValueError):
    """`ckpt_path` names a file that is not a checkpoint written by train.py."""


def user_error_in(error: BaseException) -> UserError | None:
    """`error` or the first UserError it was raised from (`raise ... from`: Hydra's instantiate wraps the
    errors of a target so); an error raised while handling a UserError (its implicit context) is not one."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, UserError):
            return error
        seen.add(id(error))
        error = error.__cause__
    return None


def exit_on_user_error(task: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a Hydra task function (under `@hydra.main`): a UserError ends the process with `Error: message`
    on stderr and exit code 2; with HYDRA_FULL_ERROR=1 it propagates like any other exception (traceback)."""

    @functools.wraps(task)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return task(*args, **kwargs)
        except Exception as error:
            user_error = user_error_in(error)
            if user_error is None or os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            sys.stderr.write(f"Error: {user_error}\n(set HYDRA_FULL_ERROR=1 for the traceback)\n")
            sys.stderr.flush()
            raise SystemExit(2) from None

    return run
