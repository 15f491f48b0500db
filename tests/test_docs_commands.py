"""The commands of README.md and docs/interfaces.md (the user contract) compose and pass the config check as
written: a renamed key, group option or experiment in the code fails here before a user types the command.

A command is a `python train.py` / `python eval.py` line of a ```bash block (continuation lines joined, the
comment cut; `$H` is the block's `H="..."`). Placeholders stay placeholders: an upper-case word (DIR, CKPT,
SPLIT.json) stands for the user's path or name and is given one here; an optional `[...]` part is left out;
`...` (more of the same) is dropped. A command both documents hold is checked once, as the first names it. Only what this machine cannot run is skipped: a GPU trainer
without a CUDA device.
"""

import re
import shlex
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/interfaces.md")
PLACEHOLDER = re.compile(r"\b[A-Z][A-Z0-9_]+\b")  # DIR, CKPT, TRAIN_SPLIT, VERSION, N


def commands(path: Path) -> list[tuple[str, list[str]]]:
    """(script, arguments) of each command line in the bash blocks of `path`."""
    found = []
    for block in re.findall(r"```bash\n(.*?)```", path.read_text(encoding="utf-8"), re.S):
        variables: dict[str, str] = {}  # H="..."; T="..." lines of the block
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].split(" # ")[0].strip()
            for name, value in re.findall(r'(?:^|;)\s*([A-Z]+)="([^"]*)"', line):
                variables[name] = value
            match = re.match(r"(?:\.venv/bin/)?python (train|eval)\.py (.*)", line)
            if match:
                args = re.sub(r"\$([A-Z]+)", lambda m: variables[m.group(1)], match.group(2))
                args = re.sub(r"\[[^\]]*\]", " ", args).replace("...", " ")
                found.append((match.group(1), shlex.split(args)))
    return found


def filled(argument: str) -> str:
    """A placeholder given a value of its kind: a path for files and directories, a name otherwise."""
    key, _, value = argument.partition("=")
    if not PLACEHOLDER.search(value):
        return argument
    if key in ("hydra.sweeper.n_trials",):
        return f"{key}=2"
    return f"{key}={PLACEHOLDER.sub('x', value)}"


ALL = [(doc, script, args) for doc in DOCS for script, args in commands(ROOT / doc)]
FIRST: dict[tuple, tuple] = {}  # a command -> where it first stands
for case in ALL:
    FIRST.setdefault((case[1], tuple(case[2])), case)
CASES = list(FIRST.values())


def test_the_documents_hold_the_contracts_commands():
    scripts = {(doc, script) for doc, script, _ in ALL}
    assert {(doc, s) for doc in DOCS for s in ("train", "eval")} <= scripts
    assert len(ALL) >= 40 and len(CASES) >= 25  # the README's commands and quick start, the interfaces' blocks


@pytest.mark.parametrize("doc,script,args", CASES, ids=[f"{d}:{s} {' '.join(a)}" for d, s, a in CASES])
def test_a_documented_command_composes_and_passes_the_check(doc, script, args):
    from nebp_lightning.preflight import command_line_problem

    if any(arg in ("trainer=gpu", "eval.device=cuda") for arg in args) and not torch.cuda.is_available():
        pytest.skip("a GPU command on a machine without CUDA")
    argv = [filled(arg) for arg in args]
    assert command_line_problem(script, argv) is None, f"{doc}: python {script}.py {' '.join(args)}"
