"""The keyword arguments a class takes, with their annotations, for the config check (`nebp_lightning.schema`).

A config node with a `_target_` accepts the arguments of that class's constructor (a dataclass: its fields), so a
class added later needs no schema of its own; keyword-only arguments are the values the code passes at run time
(a component's factory is called with them, `nebp_lightning.nn.base`), not config keys. A class whose
module is already imported is inspected; any other is read from its source file with `ast`, without
importing it: importing Lightning (lightning.Trainer, the data module, the LightningModule) takes seconds,
and the command line is checked before any of that is paid. Annotations read from source are evaluated
with the builtins, `typing` and `pathlib.Path`; a name outside those (a Lightning class, a type alias) is
`Any`, so such an argument takes any value.
"""

from __future__ import annotations

import ast
import importlib.util
import inspect
import pathlib
import sys
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Parameters:
    """A constructor's keyword arguments (name -> annotation; `Any` where it has none), whether it also
    takes any other keyword (**kwargs), and which of them are keyword-only (`run_time`)."""

    annotations: dict[str, Any]
    open: bool = False
    run_time: frozenset[str] = frozenset()


def class_parameters(target: str) -> Parameters | None:
    """The keyword arguments of the class (or function) `target` ("package.module.Name"), None when it
    cannot be found."""
    module_name, _, name = target.rpartition(".")
    module = sys.modules.get(module_name)
    if module is not None and hasattr(module, name):
        return parameters_of(getattr(module, name))
    return _from_source(module_name, name, depth=0)


def parameters_of(obj: Any) -> Parameters | None:
    """The keyword arguments of an imported class (its constructor's) or function."""
    function = obj.__init__ if inspect.isclass(obj) else obj
    try:
        signature = inspect.signature(function, eval_str=True)
    except Exception:  # an annotation that does not evaluate: read them as text
        try:
            signature = inspect.signature(function)
        except (TypeError, ValueError):
            return None
    annotations, open_, run_time = {}, False, set()
    for parameter in list(signature.parameters.values())[1 if inspect.isclass(obj) else 0:]:
        if parameter.kind is parameter.VAR_KEYWORD:
            open_ = True
        elif parameter.kind is not parameter.VAR_POSITIONAL:
            annotation = parameter.annotation
            if annotation is parameter.empty:
                annotation = Any
            elif isinstance(annotation, str):
                annotation = evaluate_annotation(annotation)
            annotations[parameter.name] = annotation
            if parameter.kind is parameter.KEYWORD_ONLY:
                run_time.add(parameter.name)
    return Parameters(annotations, open_, frozenset(run_time))


def module_constant(module_name: str, name: str) -> Any:
    """A module-level constant (a literal: dict, tuple, number, string) of a module, read from its source when
    the module is not imported; None when there is none."""
    module = sys.modules.get(module_name)
    if module is not None:
        return getattr(module, name, None)
    path = module_file(module_name)
    if path is None:
        return None
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) \
            else []
        if any(isinstance(target, ast.Name) and target.id == name for target in targets) and node.value is not None:
            try:
                return ast.literal_eval(node.value)
            except ValueError:
                return None
    return None


def module_file(module_name: str) -> Path | None:
    """The source file of a module, found without importing it or its packages."""
    top, *rest = module_name.split(".")
    try:
        spec = importlib.util.find_spec(top) if top not in sys.modules else sys.modules[top].__spec__
    except (ImportError, ValueError):  # not a module name ('' of a target without a dot)
        return None
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin)
    if not rest:
        return path
    base = path.parent.joinpath(*rest)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _from_source(module_name: str, name: str, depth: int) -> Parameters | None:
    path = module_file(module_name)
    if path is None or depth > 3:
        return None
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)) and node.name == name:
            return _class_source_parameters(node, module_name, tree, depth)
    imported = _imported_from(tree, name, module_name, path.name == "__init__.py")
    return _from_source(imported[0], imported[1], depth + 1) if imported else None


def _imported_from(tree: ast.Module, name: str, module_name: str, is_package: bool) -> tuple[str, str] | None:
    """(module, name) that `from module import name` in `tree` brings `name` from (re-exports)."""
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            for alias in node.names:
                if (alias.asname or alias.name) == name:
                    if node.level == 0:
                        return node.module or "", alias.name
                    package = module_name.split(".")
                    package = package[:len(package) - node.level + (1 if is_package else 0)]
                    return ".".join([*package, *([node.module] if node.module else [])]), alias.name
    return None


def _class_source_parameters(node: ast.ClassDef | ast.FunctionDef, module_name: str, tree: ast.Module,
                             depth: int) -> Parameters | None:
    function = node
    if isinstance(node, ast.ClassDef):
        function = next((item for item in node.body if isinstance(item, ast.FunctionDef) and item.name == "__init__"),
                        None)
        if function is None and any("dataclass" in ast.unparse(decorator) for decorator in node.decorator_list):
            return Parameters({item.target.id: evaluate_annotation(ast.unparse(item.annotation)) for item in node.body
                               if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)
                               and "ClassVar" not in ast.unparse(item.annotation)})
        if function is None:  # the constructor of its first base class
            base = node.bases[0] if node.bases else None
            if isinstance(base, ast.Name):
                if any(isinstance(item, ast.ClassDef) and item.name == base.id for item in tree.body):
                    return _from_source(module_name, base.id, depth + 1)
                imported = _imported_from(tree, base.id, module_name, False)
                return _from_source(imported[0], imported[1], depth + 1) if imported else None
            return Parameters({}, open=True)
    args = function.args
    positional = [*args.posonlyargs, *args.args][1 if isinstance(node, ast.ClassDef) else 0:]
    annotations = {arg.arg: evaluate_annotation(ast.unparse(arg.annotation)) if arg.annotation else Any
                   for arg in [*positional, *args.kwonlyargs]}
    return Parameters(annotations, open=args.kwarg is not None, run_time=frozenset(arg.arg for arg in args.kwonlyargs))


class _Names(dict):
    """The names an annotation read from source may use; any other name is Any."""

    def __missing__(self, key: str) -> Any:
        return Any


_NAMESPACE = {name: getattr(typing, name) for name in typing.__all__}
_NAMESPACE.update(int=int, float=float, bool=bool, str=str, bytes=bytes, list=list, dict=dict, tuple=tuple,
                  set=set, type=type, object=object, Path=pathlib.Path, PurePath=pathlib.PurePath,
                  typing=typing)


def evaluate_annotation(text: str) -> Any:
    """An annotation from source text (`int | None`, `Optional[Union[int, float]]`); Any where a name is not
    one of the builtins, `typing`'s or Path."""
    try:
        return eval(text, {"__builtins__": {}}, _Names(_NAMESPACE))
    except Exception:
        return Any
