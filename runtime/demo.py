"""``make demo``: what the compiler produced, and a short run of every registered study."""

from __future__ import annotations

from pathlib import Path

from .model import GeneratedModel, available_models, load


def section(title: str) -> None:
    """Print a section rule with ``title``."""
    print(f"\n== {title} " + "=" * max(0, 74 - len(title)))


def summary(model: GeneratedModel) -> None:
    """Functions and signatures from the manifest, and the cross-check residuals."""
    man = model.manifest
    section(f"{model.name}: {man['doc']}")
    if man.get("options"):
        print("options: " + ", ".join(f"{k}={v!r}" for k, v in man["options"].items()))
    print(f"coordinates q = {man['coordinates']}, independent speeds {man['independent_speeds']}, "
          f"constraints {man['constraints']}")
    if man.get("configuration"):
        print(f"speeds v = {man['speeds']}")
        for g in man["configuration"]:
            print(f"  joint {g['joint']}: {g['kind']} (q[{g['q'][0]}:{g['q'][-1] + 1}], v[{g['v'][0]}:{g['v'][-1] + 1}])")
    print("inputs: " + "; ".join(f"{k} {v}" for k, v in man["inputs"].items()))
    print(f"backend: {model.backend}; CasADi {man['versions']['casadi']}, SymPy {man['versions']['sympy']}")
    print("methods run: " + ", ".join(man["methods"]))
    for method, why in man.get("methods_skipped", {}).items():
        print(f"method skipped: {method}: {why}")
    tree = man.get("kinematic_tree")
    if tree is not None:
        if tree["modes"]:
            print(f"kinematic tree: {tree['bodies']} bodies, depth {tree['depth']} (recursive algorithms, "
                  f"modes {', '.join(tree['modes'])})")
        for mode, why in tree["skipped"].items():
            print(f"recursive algorithms skipped ({mode}): {why}")
    for f in man["functions"]:
        ins = ", ".join(i["name"] for i in f["inputs"])
        outs = ", ".join(f"{o['name']}{tuple(o['shape'])}" for o in f["outputs"])
        route = f"  [{f['route']}]" if "route" in f else ""
        print(f"  {f['name']}({ins}) -> {outs}{route}")
    section("cross-check (relative residual bound over random states and parameter sets)")
    for c in man["crosscheck"]:
        print(f"  {c['mode']:7s} {c['pair']:32s} {c['quantity']:30s} < {c['residual_below']}")


def main(out: Path | str = Path("reports") / "demo") -> None:
    """Summaries of the generated models, then each registered study's demo in its order."""
    from .studies import available

    for name in available_models():
        summary(load(name))
    for study in available().values():
        if study.demo is not None:
            section(f"{study.title} ({study.name})")
            study.demo()
