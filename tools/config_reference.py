"""Write docs/config.md, the reference page of every recipe's settings (metarl.config_reference).

python tools/config_reference.py            # writes docs/config.md
python tools/config_reference.py --check    # exit 1 when docs/config.md differs from the code
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "config.md"


def page_text() -> str:
    """docs/config.md as the code makes it: every recipe of recipes/ imported (each stores its config class)."""
    from metarl.analysis.sweeps import RECIPES
    from metarl.config_reference import config_page

    sys.path.insert(0, str(ROOT / "recipes"))
    try:
        for script in sorted((ROOT / "recipes").glob("*.py")):
            importlib.import_module(script.stem)
    finally:
        sys.path.remove(str(ROOT / "recipes"))
    return config_page(RECIPES)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    args = parser.parse_args()
    text = page_text()
    if args.check:
        if not PAGE.is_file() or PAGE.read_text() != text:
            sys.exit(f"{PAGE} differs from the code: run python tools/config_reference.py")
        return
    PAGE.write_text(text)
    print(f"wrote {PAGE} ({len(text.splitlines())} lines)")


if __name__ == "__main__":
    main()
