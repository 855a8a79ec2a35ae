"""How much bad input each recipe refuses before any work: every leaf field of every recipe's config tried with
values that are wrong for its type, through the command line's own path (Hydra's compose of the override, the
configs' checks, and the recipe's check where it has one), counted, and written to docs/validation.md.

    python tools/validation_audit.py                      # every recipe (~10 min)
    python tools/validation_audit.py --recipes train_agent spine

Bad values per leaf (its default decides the type): a number: nan, and inf unless the default is inf (a field
where inf means "never"); an integer also -1; a string: "no_such_value"; a list: one entry more than the default
(a wrong length) and a nan entry for a list of numbers; a dict: an unknown key. A value counts as refused when
composing or checking raises, as *named* when the message names the field (its last part), and as *named by its path*
when it names the setting as the command line spells it (e.g. ``gains.direct_paper.eta_v``). A refused value
costs no work: the checks run before any simulation or training (a CGAN the check needs is passed as a cached
checkpoint). Accepted values are listed: some are legitimately fine (a free-text string, a path, a seed of -1).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import math
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # recipe_config: the recipe's config from overrides, in this process
os.environ.setdefault("MUJOCO_GL", "disable")

from omegaconf import OmegaConf  # noqa: E402
from recipe_config import recipe_config, recipe_module  # noqa: E402

from metarl.config_check import check_config_values  # noqa: E402

CGAN = (
    ROOT / "checkpoints" / "cgan_ecfcff51b5d6.pt"
)  # the default CGAN (python recipes/manipulator.py trains and caches it)
SPINE_CGAN = ROOT / "checkpoints" / "cgan_236f70a10b0f.pt"
SWEEP = Path(
    tempfile.mkdtemp(prefix="audit_sweep_")
)  # a multirun folder with one finished job, for latent_size's check
(SWEEP / "0").mkdir()
(SWEEP / "0" / "metrics.json").write_text("{}")


def _manipulator_check(cfg):
    from metarl.benchmark.paper import check_paper_runs

    return check_paper_runs(cfg)


def _benchmark_check(cfg):
    from metarl.benchmark.plan import plan_study

    return plan_study(cfg)


def _module_check(script):
    return lambda cfg: recipe_module(script).check(cfg)


# script, config name, the check run before any work, overrides that keep the check cheap (a cached CGAN, few plants)
RECIPES = {
    "manipulator": (
        "manipulator.py",
        "manipulator",
        _manipulator_check,
        [
            f"gains.cgan_checkpoint={CGAN}",
            "population.n_plants=2",
            "controllers=[rise,oracle,baseline,cgan_z0,indirect,direct_paper,direct]",
        ],
    ),
    "benchmark": (
        "benchmark.py",
        "benchmark",
        _benchmark_check,
        [f"gains.cgan_checkpoint={CGAN}", "n_plants=2", "scenarios=[paper_sim1,sensor_noise]"],
    ),
    "spine": ("spine.py", "spine", _module_check("spine.py"), [f"gains.cgan_checkpoint={SPINE_CGAN}"]),
    "fault_detection": (
        "fault_detection.py",
        "fault_detection",
        _module_check("fault_detection.py"),
        [f"gains.cgan_checkpoint={CGAN}", "study.n_healthy=2", "study.n_per_fault=1"],
    ),
    "train_agent": ("train_agent.py", "train_agent", _module_check("train_agent.py"), []),
    "train_cgan": ("train_cgan.py", "train_cgan", _module_check("train_cgan.py"), []),
    "latent_size": ("latent_size.py", "latent_size", _module_check("latent_size.py"), [f"sweep={SWEEP}"]),
    "cgan_latent_study": ("cgan_latent_study.py", "cgan_latent_study", _module_check("cgan_latent_study.py"), []),
    "direct_paper_analysis": (
        "direct_paper_analysis.py",
        "direct_paper_analysis",
        _module_check("direct_paper_analysis.py"),
        [f"gains.cgan_checkpoint={CGAN}"],
    ),
    "spine_p2p": ("spine_p2p.py", "spine_p2p", _module_check("spine_p2p.py"), []),
}


def leaves(node, prefix=""):
    """(dotted path, default) of every leaf of a composed config (lists and dicts of numbers are leaves)."""
    if node is None or (
        hasattr(node, "_is_none") and node._is_none()
    ):  # an optional block left unset (e.g. cgan_data.point_to_point): nothing to try
        return
    if OmegaConf.is_dict(node):
        items = list(node.items_ex(resolve=False)) if hasattr(node, "items_ex") else list(node.items())
        if (
            prefix
            and items
            and all(not (OmegaConf.is_dict(v) or OmegaConf.is_list(v)) for _, v in items)
            and prefix.endswith("params")
        ):
            yield prefix, OmegaConf.to_container(node)
            return
        for key, value in items:
            if key in ("defaults", "hydra"):
                continue
            yield from leaves(value, f"{prefix}.{key}" if prefix else str(key))
    elif OmegaConf.is_list(node):
        yield prefix, OmegaConf.to_container(node)
    else:
        yield prefix, node


def bad_values(default) -> list[str]:
    """The override values tried for a leaf with this default."""
    if isinstance(default, bool) or default is None:
        return []
    if isinstance(default, int):
        return ["nan", "-1"]
    if isinstance(default, float):
        return ["nan"] + ([] if math.isinf(default) else ["inf"])
    if isinstance(default, str):
        return ["no_such_value"]
    if isinstance(default, list):
        out = []
        if default:
            out.append("[" + ",".join(map(_text, [*default, default[-1]])) + "]")
            if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in default):
                out.append("[" + ",".join(["nan", *map(_text, default[1:])]) + "]")
        return out
    if isinstance(default, dict):
        return ["{no_such_key: 1.0}"]
    return []


def _text(v):
    return str(v) if not isinstance(v, (list, dict)) else OmegaConf.to_yaml(v).strip()


def audit(name: str) -> dict:
    script, config_name, check, base = RECIPES[name]
    recipe_module(script)
    defaults = recipe_config(script, config_name, base)
    tree = OmegaConf.structured(defaults)
    trials = []
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # a check that writes a cache writes it here
        try:
            for path, default in leaves(tree):
                if path.split(".")[0] in {"gains"} and path.endswith("cgan_checkpoint"):
                    continue
                for value in bad_values(default):
                    override = f"{path}={value}" if value != "{no_such_key: 1.0}" else f"+{path}.no_such_key=1.0"
                    overrides = [o for o in base if not o.startswith(path + "=")] + [override]
                    outcome, message = "accepted", ""
                    try:
                        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                            cfg = recipe_config(script, config_name, overrides)
                            check_config_values(
                                cfg
                            )  # what every recipe's main runs first (metarl.config_check.recipe_config)
                            check(cfg)
                    except Exception as e:  # noqa: BLE001 - every refusal counts; its message is checked below
                        outcome, message = "refused", f"{type(e).__name__}: {e}".splitlines()[0][:200]
                    field = path.split(".")[-1]
                    refused = outcome == "refused"
                    trials.append(
                        {
                            "field": path,
                            "value": value,
                            "outcome": outcome,
                            "named": refused and field in message,
                            "named_path": refused and path in message,
                            "message": message,
                        }
                    )
        finally:
            os.chdir(cwd)
    return {"recipe": name, "trials": trials}


def markdown(results: list[dict], seconds: float) -> str:
    lines = [
        "# Bad input: what the recipes refuse before any work",
        "",
        "Measured by `python tools/validation_audit.py` (its docstring says which values are tried). Refused: "
        "composing the override "
        "or the recipe's check raised; named: the message names the field; by its path: as the command line spells it.",
        "",
        "| recipe | values tried | refused | refused, naming the field | naming its path | accepted |",
        "|---|---|---|---|---|---|",
    ]
    total = [0, 0, 0, 0]
    for r in results:
        t = r["trials"]
        refused = sum(x["outcome"] == "refused" for x in t)
        named, named_path = sum(x["named"] for x in t), sum(x.get("named_path", False) for x in t)
        total = [total[0] + len(t), total[1] + refused, total[2] + named, total[3] + named_path]
        lines.append(f"| {r['recipe']} | {len(t)} | {refused} | {named} | {named_path} | {len(t) - refused} |")
    lines.append(
        f"| **all** | **{total[0]}** | **{total[1]}** | **{total[2]}** | **{total[3]}** | **{total[0] - total[1]}** |"
    )
    note = (
        ""
        if SPINE_CGAN.exists()
        else (
            f" The spine's CGAN was not cached here (`checkpoints/{SPINE_CGAN.name}`, which the spine recipe's check "
            "loads): its values "
            'that are fine are refused for the missing checkpoint (below, under "Refused without naming the field"); '
            "with it cached they "
            "are accepted."
        )
    )
    lines += ["", f"({seconds:.0f} s, {time.strftime('%Y-%m-%d')}.){note}", "", "## Accepted values", ""]
    for r in results:
        acc = [x for x in r["trials"] if x["outcome"] == "accepted"]
        if acc:
            lines.append(f"- **{r['recipe']}**: " + ", ".join(f"`{x['field']}={x['value']}`" for x in acc))
    lines += ["", "## Refused without naming the field", ""]
    for r in results:
        for x in r["trials"]:
            if x["outcome"] == "refused" and not x["named"]:
                lines.append(f"- {r['recipe']} `{x['field']}={x['value']}`: {x['message']}")
    lines += [
        "",
        "## Named, not by its path",
        "",
        "Each setting once (the recipes that have it), with its first such message: mostly a rule over several fields, "
        "named "
        "as the node's path and the fields' names (`data.trajectories: trajectories.offset_low, offset_high and "
        "amplitude "
        "need ...`), and names checked by a registry (`unknown plant ...`).",
        "",
    ]
    seen: dict[str, list] = {}
    for r in results:
        for x in r["trials"]:
            if x["named"] and not x.get("named_path", False):
                entry = seen.setdefault(x["field"], [[], x["message"]])
                if r["recipe"] not in entry[0]:
                    entry[0].append(r["recipe"])
    for field, (recipes, message) in seen.items():
        lines.append(f"- `{field}` ({', '.join(recipes)}): {message}")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipes", nargs="*", default=list(RECIPES), choices=list(RECIPES))
    parser.add_argument("--out", default=str(ROOT / "docs" / "validation.md"))
    args = parser.parse_args()
    logging.disable(logging.WARNING)
    t0 = time.perf_counter()
    results = []
    for (
        name
    ) in args.recipes:  # the table rewritten after each recipe: a long audit stopped half way keeps what it measured
        results.append(audit(name))
        text = markdown(results, time.perf_counter() - t0)
        out = Path(args.out)
        tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
        tmp.write_text(text)
        os.replace(tmp, out)  # never half-written
    print(text)


if __name__ == "__main__":
    main()
