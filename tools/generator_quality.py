"""The best-z error and the regressor's conditioning of saved generators, side by side
(metarl.analysis.generator_quality).

    python tools/generator_quality.py checkpoints/cgan_ecfcff51b5d6.pt checkpoints/cgan_<affine>.pt --plants 200
    --references 5

Each checkpoint is judged on the family of its own training data (its stored data config), over ``--plants`` plants
(seed 2000, as recipes/meta_generator.py) on the paper's reference and on ``--references`` references within its ranges.
Prints markdown.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from metarl.analysis.generator_quality import generator_quality
from metarl.training.cgan import load_cgan, stored_data_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="CGAN checkpoints (.pt)")
    parser.add_argument("--plants", type=int, default=200, help="plants per checkpoint")
    parser.add_argument(
        "--references", type=int, default=5, help="references off the paper's, the plants split over them"
    )
    parser.add_argument("--seed", type=int, default=2000, help="the plants' and references' seed")
    args = parser.parse_args()
    if args.plants < args.references or args.references < 1:
        parser.error(f"--plants must be >= --references >= 1, got {args.plants}, {args.references}")
    missing = [str(p) for p in args.checkpoints if not p.is_file()]
    if missing:
        parser.error(f"no checkpoint at {missing}")
    print(
        "| generator | form | best-z error on / off the reference | λ_min / λ_max on / off | λ_min on / off "
        "|\n|---|---|---|---|---|"
    )
    for path in args.checkpoints:
        cgan, meta = load_cgan(path)
        q = generator_quality(cgan, stored_data_config(meta), args.plants, args.references, args.seed)
        on, off = q["on"], q["off"]
        print(
            f"| `{path.name}` | {cgan.cfg.generator_form} | {on['best_z_error']:.3f} / {off['best_z_error']:.3f} | "
            f"{on['conditioning']:.2f} / {off['conditioning']:.2f} | {on['lambda_min']:.0f} / {off['lambda_min']:.0f} |"
        )


if __name__ == "__main__":
    main()
