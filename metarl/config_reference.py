"""The reference page of every setting (docs/config.md), made from the config dataclasses' attribute docstrings.

Each recipe's fields with their types, defaults and meanings, then every config class a recipe holds, once, with its own
fields; a field whose default differs from its class's own default says how (``n_samples=40000``). ``python
tools/config_reference.py`` writes the page; tests/test_config_reference.py fails when the page and the code differ.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap


def attribute_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass and its bases: the string literal right after each annotated field."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):  # pragma: no cover - a class without source
            continue
        body = tree.body[0].body
        for node, after in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def summary(cls: type) -> str:
    """The first paragraph of a class's docstring, on one line."""
    return " ".join((inspect.getdoc(cls) or "").split("\n\n")[0].split())


def _fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.name != "defaults"]  # Hydra's defaults list is not a setting


def _text(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def differences(value, default, prefix: str = "") -> list[str]:
    """``field=value`` for every leaf where the dataclass ``value`` differs from ``default`` (nested fields dotted)."""
    out = []
    for f in _fields(type(value)):
        mine, theirs = getattr(value, f.name), getattr(default, f.name)
        if dataclasses.is_dataclass(mine) and type(mine) is type(theirs):
            out += differences(mine, theirs, f"{prefix}{f.name}.")
        elif mine != theirs:
            out.append(f"{prefix}{f.name}={_text(mine)}")
    return out


def _key(cls: type, classes: dict[str, type]) -> str:
    """The class's heading: its name, or module.name where another class of that name came first."""
    return cls.__name__ if classes.get(cls.__name__, cls) is cls else f"{cls.__module__}.{cls.__name__}"


def _table(instance, classes: dict[str, type]) -> list[str]:
    """The fields of a dataclass instance as markdown rows; the dataclasses it holds are added to ``classes``."""
    cls = type(instance)
    docs = attribute_docs(cls)
    rows = ["| field | type | default | meaning |", "|---|---|---|---|"]
    for f in _fields(cls):
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value):
            sub = type(value)
            key = _key(sub, classes)
            classes.setdefault(key, sub)
            diff = differences(value, sub())
            default = f"[`{key}`](#{key.lower().replace('.', '')})" + (
                f" with {', '.join(f'`{d}`' for d in diff)}" if diff else ""
            )
        else:
            default = f"`{_text(value)}`"
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        cells = (f"`{f.name}`", f"`{kind}`", default, docs.get(f.name, ""))
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")  # a | inside a cell escaped
    return rows


def config_page(recipes: dict[str, type]) -> str:
    """The markdown of docs/config.md for the recipe config classes ``recipes`` (name -> class)."""
    lines = [
        "# Every setting",
        "",
        "Made by `python tools/config_reference.py` from the config dataclasses' attribute docstrings "
        "(tests/test_config_reference.py",
        "fails when this page and the code differ). A recipe's field is set on its command line as `python "
        "recipes/<recipe>.py",
        "<field>=<value>`, a nested one by its dotted path (`gains.rise.k=30`); `-m` sweeps take the same names.",
        "",
        "## Recipes",
        "",
    ]
    classes: dict[str, type] = {}
    for name in sorted(recipes):
        cls = recipes[name]
        lines += [f"### `{name}`", "", summary(cls), "", *_table(cls(), classes), ""]
    lines += ["## Config classes", ""]
    done: set[str] = set()
    while len(done) < len(classes):
        for name in sorted(set(classes) - done):
            cls = classes[name]
            lines += [
                f"### {name}",
                "",
                summary(cls),
                f"(`{cls.__module__}`)",
                "",
                *_table(cls(), classes),
                "",
            ]
            done.add(name)
    return "\n".join(lines).rstrip() + "\n"
