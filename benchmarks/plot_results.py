"""Plot the latest benchmark results kept in ``docs/benchmarks.json`` (one
panel per benchmark: the ratio or time against its target) to
``docs/figures/benchmarks.png``.

Usage::

    python benchmarks/plot_results.py
"""

from __future__ import annotations

import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
DOCS = os.path.join(HERE, "..", "docs")


def main() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    with open(os.path.join(DOCS, "benchmarks.json")) as f:
        data = json.load(f)
    panels = data["panels"]
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.6 * len(panels)))
    for ax, p in zip(np.atleast_1d(axes), panels, strict=True):
        x = np.arange(len(p["labels"]))
        width = 0.8 / len(p["series"])
        for i, (name, vals) in enumerate(p["series"].items()):
            ax.bar(x + (i - (len(p["series"]) - 1) / 2) * width, vals, width, label=name)
        ax.axhline(p["target"], color="k", ls="--", lw=1,
                   label=("target (at most)" if p.get("lower_is_better") else "target"))
        ax.set_xticks(x, p["labels"])
        ax.set_title(p["title"], fontsize=10)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"mrviz benchmarks, {data['measured']}", fontsize=9)
    fig.tight_layout()
    out = os.path.join(DOCS, "figures", "benchmarks.png")
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
