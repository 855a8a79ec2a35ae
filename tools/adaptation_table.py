"""The side-by-side table of direct's laws (docs/adaptation.md) from benchmark leaderboards.

    python tools/adaptation_table.py --reference base/leaderboard.json \\
        realized=base/leaderboard.json tracking=tracking/leaderboard.json "tracking,
        meta=tracking_meta/leaderboard.json" ...

Each ``label=path`` is the leaderboard.json of a study (``python recipes/benchmark.py out=...``) whose ``direct`` row is
the variant ``label``; a label naming another controller (``indirect=path:indirect``) takes that controller's row.
``--reference`` holds the rows the ratios are taken against: ``slotine_li``'s IAE and the oracle's IAR (``oracle``, else
``oracle_nod``). Per scenario: eta median [95 % CI], settle_s, and the ratios of the medians IAE / slotine_li's and IAR
/ the oracle's, over the plants the oracle holds (the leaderboard's own medians). Prints markdown.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def _num(x: float, digits: int = 2) -> str:
    if x is None or x != x:
        return "–"
    return "∞" if x == math.inf else f"{x:.{digits}f}"


def cell(row: dict, ref: dict) -> tuple[str, str, str, str]:
    """(eta [CI], settle_s, IAE / slotine_li's, IAR / the oracle's) of a leaderboard row."""
    eta, settle = row["eta"], row["settle_s"]["median"]
    oracle = ref.get("oracle") or ref["oracle_nod"]
    return (
        f"{_num(eta['median'])} [{_num(eta['lo'])}, {_num(eta['hi'])}]",
        _num(settle, 2),
        _num(row["IAE"]["median"] / ref["slotine_li"]["IAE"]["median"]),
        _num(row["IAR"]["median"] / oracle["IAR"]["median"]),
    )


def table(variants: dict[str, tuple[dict, str]], reference: dict, scenarios: list[str] | None = None) -> str:
    scenarios = scenarios or list(reference)
    lines = []
    for title, i in (
        ("η, median [95 % CI]", 0),
        ("settle_s (s after the payload until Gen(z) stays within 1.5× the loaded best's)", 1),
        ("median IAE ÷ slotine_li's", 2),
        ("median IAR ÷ the oracle's", 3),
    ):
        lines += [
            f"**{title}**",
            "",
            "| row | " + " | ".join(f"`{s}`" for s in scenarios) + " |",
            "|---|" + "---|" * len(scenarios),
        ]
        for label, (board, controller) in variants.items():
            cells = [
                cell(board[s][controller], reference[s])[i] if s in board and controller in board[s] else "–"
                for s in scenarios
            ]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--reference", required=True, type=Path, help="leaderboard.json with slotine_li and the oracle's rows"
    )
    parser.add_argument("--scenarios", default=None, help="comma-separated scenarios (default: the reference's)")
    parser.add_argument("variants", nargs="+", help="label=path[:controller] (controller: direct by default)")
    args = parser.parse_args()
    variants = {}
    for item in args.variants:
        label, _, spec = item.rpartition("=")
        path, _, controller = spec.partition(":")
        variants[label] = (json.loads(Path(path).read_text()), controller or "direct")
    print(
        table(variants, json.loads(args.reference.read_text()), args.scenarios.split(",") if args.scenarios else None)
    )


if __name__ == "__main__":
    main()
