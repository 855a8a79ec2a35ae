"""docs/config.md, the page of every setting, is what the code makes (metarl.config_reference), and what it reads is
the code's."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("config_reference_tool", ROOT / "tools" / "config_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_page_is_what_the_code_makes():
    text = _tool().page_text()
    assert (ROOT / "docs" / "config.md").read_text() == text, (
        "docs/config.md differs from the code: run python tools/config_reference.py"
    )


def test_every_recipe_and_every_field_with_its_meaning_is_on_the_page():
    from metarl.analysis.sweeps import RECIPES

    text = _tool().page_text()
    for name, cls in RECIPES.items():
        assert f"### `{name}`" in text
        for f in dataclasses.fields(cls):
            if f.name != "defaults":
                assert f"| `{f.name}` |" in text, (name, f.name)
    assert "|  |" not in text  # no field without its docstring


def test_attribute_docs_and_differences_against_a_hand_made_class(tmp_path, monkeypatch):
    from metarl.config_reference import attribute_docs, differences

    source = tmp_path / "_config_reference_example.py"
    source.write_text(
        'from dataclasses import dataclass, field\n\n\n@dataclass\nclass Inner:\n    """An inner block."""\n\n    a: '
        "int = 1\n"
        '    """the a"""\n    b: str = "x"\n\n\n@dataclass\nclass Outer:\n    """An outer block."""\n\n'
        '    inner: Inner = field(default_factory=lambda: Inner(a=2))\n    """the inner | with a bar"""\n'
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    import _config_reference_example as example

    assert attribute_docs(example.Inner) == {"a": "the a"}  # b has none
    assert attribute_docs(example.Outer) == {"inner": "the inner | with a bar"}
    assert differences(example.Outer(), example.Outer(inner=example.Inner())) == ["inner.a=2"]
