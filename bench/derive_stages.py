"""Seconds per derivation stage of every model (kinematics, each method, cross-check, linearization,
emission), and peak memory, each model derived in a fresh process as `make models` does.

    python bench/derive_stages.py [models...]

Reads the ``timings.json`` that ``python -m derive`` writes beside each manifest (not committed:
machine timings are not byte-stable). Timings only; nothing here asserts.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def run(model: str, out: Path) -> tuple[dict, float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-m", "derive", "--force", "--out", str(out), model], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    timings = json.loads((out / model / "timings.json").read_text())
    return timings, cpu, after.ru_maxrss / 1024


def main() -> None:
    sys.path.insert(0, str(REPO))
    from derive.pipeline import available_models

    models = sys.argv[1:] or available_models()
    with tempfile.TemporaryDirectory() as tmp:
        for model in models:
            timings, cpu, rss = run(model, Path(tmp))
            print(f"\n{model}: process CPU {cpu:.1f} s (includes imports), peak RSS so far {rss:.0f} MB")
            for stage, sec in timings["seconds"].items():
                print(f"  {stage:32s} {sec:8.3f} s")
            print(f"  {'total of the stages':32s} {timings['total_seconds']:8.3f} s")


if __name__ == "__main__":
    main()
