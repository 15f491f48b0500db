"""The command line of train.py / eval.py composed and checked before Hydra starts the run.

Hydra writes the run directory (OUT/.hydra/, OUT/train.log) before it calls the task, and reports its own
composition errors (an unknown key, a missing group option, an override it cannot parse) in several lines
with exit code 1. `check_command_line` composes the command line's config once with Hydra's compose API,
checks it against the schema (`nebp_lightning.schema`), and ends a bad one with one `Error: ...` line naming
the key, the value and what is allowed, and exit code 2, before anything is read or written. A sweep (-m,
or an hparams_search config's hydra.mode=MULTIRUN) is checked for every value of each discrete sweep
(`a=1,2`, `range`, `glob`), the others at their first value; values the sweeper draws (`interval`) are
checked by the task when it gets them.
"""

from __future__ import annotations

import difflib
import os
import sys
from typing import Any, NoReturn

from omegaconf import OmegaConf

from nebp_lightning.configs import config_dir
from nebp_lightning.errors import UserError

NOT_RUNS = {"-h", "--help", "--hydra-help", "--version", "-c", "--cfg", "-p", "--package", "-i", "--info",
            "-sc", "--shell-completion", "-cp", "--config-path", "-cd", "--config-dir", "-cn", "--config-name"}
MAX_SWEEP_JOBS = 16  # compositions checked for one sweep (each takes a fraction of a second)


def check_command_line(config_name: str, argv: list[str]) -> None:
    """Compose and check the config of `argv` (the arguments after the script); a problem ends the process
    with one line and exit code 2 (HYDRA_FULL_ERROR=1: the exception propagates). Help, --cfg, --info and a
    command line naming another config are left to Hydra."""
    if any(arg.split("=")[0] in NOT_RUNS for arg in argv):
        return
    try:
        problem = command_line_problem(config_name, argv)
    except Exception:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        return  # not a problem of the command line: Hydra reports it as it would have
    if problem is not None:
        exit_with(problem)


def exit_with(message: str) -> NoReturn:
    sys.stderr.write(f"Error: {' '.join(message.split())}\n")
    sys.stderr.flush()
    raise SystemExit(2)


def command_line_problem(config_name: str, argv: list[str]) -> str | None:
    """The one-line description of what is wrong with the command line `argv` of `config_name`, or None."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    overrides = [arg for arg in argv if not arg.startswith("-")]
    multirun = any(arg in ("-m", "--multirun") for arg in argv)
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3", job_name=config_name):
        loader = GlobalHydra.instance().config_loader()
        try:
            parsed = OverridesParser.create(config_loader=loader).parse_overrides(overrides)
        except HydraException as error:
            return hydra_problem(error, config_name, overrides)
        problem = next(filter(None, (glob_problem(o, group_options(loader, o)) for o in parsed)), None)
        if problem is not None:
            return problem
        fixed = [o.input_line for o in parsed if not o.is_sweep_override()]
        sweeps = [[f"{o.get_key_element()}={value}" for value in sweep_values(o, group_options(loader, o))]
                  for o in parsed if o.is_sweep_override() and o.is_discrete_sweep()]
        sweep = next((o.input_line for o in parsed if o.is_sweep_override()), None)
        for index, job in enumerate(sweep_jobs(fixed, sweeps)):
            problem, cfg = job_problem(config_name, job)
            if problem is not None:
                return problem
            mode = OmegaConf.select(cfg, "hydra.mode", default=None)
            if index == 0 and sweep is not None and not multirun and getattr(mode, "name", mode) != "MULTIRUN":
                return (f"{sweep}: a sweep over several values runs with -m (--multirun); a list is key=[a,b], "
                        f"a string key='a,b'")
        mixed = next((o for o in parsed if list_globs(o)), None)
        if mixed is not None:
            return mixed_glob_problem(mixed)
    return None


def group_options(loader: Any, override: Any) -> list[str]:
    """The options of the config group an override sets (conf/<group>/*.yaml), [] for a config key."""
    from hydra.core.object_type import ObjectType

    return list(loader.get_group_options(override.key_or_group, results_filter=ObjectType.CONFIG))


def list_globs(override: Any) -> list[Any]:
    """The glob() sweeps inside a list sweep (`experiment=nebp,glob(ablation_*)`)."""
    from hydra.core.override_parser.types import ChoiceSweep, Glob

    value = override.value() if override.is_sweep_override() else None
    return [item for item in value.list if isinstance(item, Glob)] if isinstance(value, ChoiceSweep) else []


def sweep_values(override: Any, options: list[str]) -> list[str]:
    """The values of a discrete sweep, a glob() inside a list expanded over the group's options."""
    from hydra.core.override_parser.types import Glob, Override

    if not list_globs(override):
        return list(override.sweep_string_iterator())
    values: list[str] = []
    for item in override.value().list:
        values += item.filter(options) if isinstance(item, Glob) else [Override._get_value_element_as_str(item)]
    return values


def glob_problem(override: Any, options: list[str]) -> str | None:
    """A glob() pattern that matches no option of its group (Hydra sweeps nothing for it, silently); a plain
    name there gets the closest option."""
    import fnmatch

    from hydra.core.override_parser.types import Glob

    value = override.value() if override.is_sweep_override() else None
    for glob in [value] if isinstance(value, Glob) else list_globs(override):
        for pattern in glob.include:
            if options and not fnmatch.filter(options, pattern):
                group = override.get_key_element()
                close = [] if set(pattern) & set("*?[") else difflib.get_close_matches(pattern, options, n=1,
                                                                                       cutoff=0.6)
                hint = f"did you mean {close[0]}? " if close else ""
                return (f"{override.input_line}: {pattern} matches no option of {group}; {hint}"
                        f"({group}: {', '.join(options)})")
    return None


def mixed_glob_problem(override: Any) -> str:
    """A list sweep holding a glob(): Hydra's basic sweeper passes the glob on as a value (`{include:...}`)
    and fails; one glob() of every value and pattern is the sweep meant."""
    from hydra.core.override_parser.types import Glob, Override

    include, exclude = [], []
    for item in override.value().list:
        if isinstance(item, Glob):
            include += item.include
            exclude += item.exclude
        else:
            include.append(Override._get_value_element_as_str(item))
    excluded = f",exclude=[{','.join(exclude)}]" if exclude else ""
    return (f"{override.input_line}: Hydra's sweeper does not expand a glob() inside a list of values; one glob "
            f"takes them all: '{override.get_key_element()}=glob([{','.join(include)}]{excluded})'")


def sweep_jobs(fixed: list[str], sweeps: list[list[str]]) -> list[list[str]]:
    """The jobs whose configs are checked: every sweep at its first value, then each value of each sweep with
    the others at their first (not the whole product), at most MAX_SWEEP_JOBS."""
    first = [values[0] for values in sweeps if values]
    jobs = [fixed + first]
    for index, values in enumerate(sweeps):
        for value in values[1:]:
            jobs.append(fixed + first[:index] + [value] + first[index + 1:])
    return jobs[:MAX_SWEEP_JOBS]


def job_problem(config_name: str, overrides: list[str]) -> tuple[str | None, Any]:
    """(the problem of one job's config composed from `overrides` or None, the config or None)."""
    from hydra import compose
    from hydra.errors import HydraException

    from nebp_lightning.schema import check_config

    try:
        cfg = compose(config_name, overrides=overrides, return_hydra_config=True)
        check_config(cfg, config_name)
    except HydraException as error:
        return hydra_problem(error, config_name, overrides), None
    except UserError as error:
        return str(error), None
    return None, cfg


def hydra_problem(error: Exception, config_name: str, overrides: list[str]) -> str:
    """One line for a composition error of Hydra's: an unknown key (with the closest known one), a missing
    group option (with the closest one), an override it cannot parse; else its message on one line."""
    from hydra.errors import MissingConfigException, OverrideParseException
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    cause = error.__cause__
    if isinstance(cause, (ConfigKeyError, ConfigAttributeError)) and getattr(cause, "full_key", None):
        return missing_key_problem(str(cause.full_key), config_name, overrides)
    if isinstance(error, MissingConfigException) and error.missing_cfg_file:
        group, _, option = str(error.missing_cfg_file).rpartition("/")
        options = list(error.options or [])
        if not group:
            return f"there is no config {option!r}"
        close = difflib.get_close_matches(option, options, n=1, cutoff=0.6)
        hint = f"did you mean {group}={close[0]}? " if close else ""
        return f"{group}={option}: no such option of {group}; {hint}({group}: {', '.join(options)})"
    if isinstance(error, OverrideParseException):
        key, _, value = str(error.override).partition("=")
        if "/" in value and ("=" in value or "," in value) and not any(quote in value for quote in "'\""):
            return (f"{error.override}: Hydra reads = and , in a path only inside quotes, and the shell takes "
                    f"off the outer ones: type \"{key}='{value}'\"")
        reason = str(error.message).splitlines()[0] if error.message else "cannot be parsed"
        return (f"{error.override}: not an override Hydra can parse ({reason}); a value holding spaces, = or , "
                f"is quoted: key='value'")
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    lines = lines[:next((i for i, line in enumerate(lines) if line.startswith("Config search path")), len(lines))]
    return "; ".join(lines)


def missing_key_problem(key: str, config_name: str, overrides: list[str]) -> str:
    """An override of a key the composed config does not have: the schema's closest key, or how to add a key
    that its group accepts but the config file does not list (a leading +)."""
    from hydra import compose
    from hydra.core.global_hydra import GlobalHydra

    from nebp_lightning.schema import UNSET, context, node_at, plain, unknown_key

    given = [o for o in overrides if (o.lstrip("+~").split("=")[0] + ".").startswith(key + ".")]
    rest = [o for o in overrides if o not in given]
    typed, _, value = given[0].lstrip("+~").partition("=") if given else (key, "", None)
    below = typed[len(key):]  # tracker.paramz.gate_sigma: the unknown key is tracker.paramz
    shown = f"{typed}={value}" if value is not None else typed
    try:
        cfg = compose(config_name, overrides=rest, return_hydra_config=True)
    except Exception:
        return f"{shown}: unknown key"
    parent, _, leaf = key.rpartition(".")
    root = plain(cfg)
    root.pop("hydra", None)
    ctx = context(root, config_name)
    null = null_node(ctx, typed) if not key.startswith("hydra.") else None
    if null is not None:
        group = null.replace(".", "/")
        options = GlobalHydra.instance().config_loader().get_group_options(group)
        how = f"switch it on with {group}={'|'.join(options)}" if options else f"give the whole node: {null}={{...}}"
        return f"{shown}: {null} is null in the composed config (off), so it has no {typed[len(null) + 1:]}; {how}"
    node = node_at(ctx, parent) if not key.startswith("hydra.") else None
    if node is not None:
        if (leaf in node.settings or node.open) and not below:
            return (f"{shown}: {leaf} is a setting of {node.reader} that the composed config does not list: "
                    f"add it with a leading +: +{shown}")
        return unknown_key(key, UNSET if value is None else value, node, ctx, below)
    parent_node = OmegaConf.select(cfg, parent) if parent else cfg
    known = [str(k) for k in parent_node] if hasattr(parent_node, "keys") else []
    close = difflib.get_close_matches(leaf, known, n=1, cutoff=0.6)
    return f"{shown}: unknown key" + (f"; did you mean {parent + '.' if parent else ''}{close[0]}{below}?" if close
                                      else "")


def null_node(ctx, typed: str) -> str | None:
    """The first node along the typed key ('model.networks.clutter' of model.networks.clutter.cross) that the
    composed config leaves null or out while its parent's node declares it; None if there is none."""
    from nebp_lightning.schema import node_at

    parts, values = typed.split("."), ctx.root
    for index, part in enumerate(parts[:-1]):
        value = values.get(part) if isinstance(values, dict) else None
        if value is None:
            node = node_at(ctx, ".".join(parts[:index]))
            return ".".join(parts[:index + 1]) if node is not None and part in node.settings else None
        values = value
    return None
