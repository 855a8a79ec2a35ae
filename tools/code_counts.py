"""Counts a maintainer reads the tree by (issue 28): wide signatures, tuple-unpacked state, the main recipe's config
size.

    python tools/code_counts.py

- functions of metarl/ (public: no leading underscore, methods included, self/cls not counted) taking more than 8
  parameters;
- tuple-unpacked state: assignments in metarl/ unpacking a tuple into 8 or more names, and returns of a tuple of 8 or
  more;
- the main recipe's (recipes/manipulator.py) top-level fields and leaf fields (dataclass fields that are not
  dataclasses).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WIDE = 8


def _params(fn: ast.FunctionDef) -> int:
    a = fn.args
    names = [p.arg for p in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
    return len([n for n in names if n not in ("self", "cls")]) + (a.vararg is not None) + (a.kwarg is not None)


def wide_functions() -> list[tuple[str, int]]:
    out = []
    for path in sorted((ROOT / "metarl").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
                and not node.name.startswith("_")
                and _params(node) > WIDE
            ):
                out.append((f"{path.relative_to(ROOT)}:{node.name}", _params(node)))
    return sorted(out, key=lambda x: -x[1])


def tuple_unpacks() -> list[tuple[str, int]]:
    out = []
    for path in sorted((ROOT / "metarl").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Assign):
                for t in node.targets:
                    if isinstance(t, ast.Tuple) and len(t.elts) >= WIDE:
                        out.append((f"{path.relative_to(ROOT)}:{node.lineno} unpack", len(t.elts)))
            elif isinstance(node, ast.Return) and isinstance(node.value, ast.Tuple) and len(node.value.elts) >= WIDE:
                out.append((f"{path.relative_to(ROOT)}:{node.lineno} return", len(node.value.elts)))
    return sorted(out, key=lambda x: -x[1])


def recipe_fields(name: str = "manipulator") -> tuple[int, int]:
    spec = importlib.util.spec_from_file_location(f"_recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    root = next(v for v in vars(module).values() if dataclasses.is_dataclass(v) and v.__module__ == spec.name)

    def leaves(obj) -> int:
        n = 0
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            n += leaves(v) if dataclasses.is_dataclass(v) else 1
        return n

    inst = root()
    return len([f for f in dataclasses.fields(inst) if f.name != "defaults"]), leaves(inst)


def main() -> None:
    wide, unpacks = wide_functions(), tuple_unpacks()
    top, leaf = recipe_fields()
    print(f"public functions with more than {WIDE} parameters: {len(wide)}")
    for name, n in wide:
        print(f"  {n:3d}  {name}")
    print(f"tuple unpacks / returns of {WIDE} or more names: {len(unpacks)}")
    for name, n in unpacks:
        print(f"  {n:3d}  {name}")
    print(f"main recipe: {top} top-level fields (Hydra's defaults list not counted), {leaf} leaf fields")


if __name__ == "__main__":
    main()
