"""Figures 2 and 3 of the paper from the aggregated learning curves (:func:`isps_ros.experiment.summarise`).

Every panel plots the mean return over the initial policies, with standard-error bars,
against the number of trials (Section 8).  LQR panels use a symmetric-log y axis
because divergent runs (``ps``, ``ps+b``, ``cmaes``) reach returns of order -1e5 while
the others end near the optimum -0.13 (linear within ±0.1).  A second LQR panel plots
the closed-form expected return of the policy run instead of the sample mean.

This module never imports rclpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Labels of Section 8 (upper case in the paper's legends).
LABELS = {
    "ours": "OUR (MAT)", "ours-vec": "OUR-VEC", "ours-rec": "REC", "ours-b": "OUR-B (GLO)",
    "ours-m": "OUR-M", "ours-e": "OUR-E", "ps": "PS", "ps+m": "PS+M", "ps+b": "PS+B", "ps+e": "PS+E",
    "gp": "GP", "isgp": "ISGP", "reinforce": "REINFORCE", "cmaes": "CMA-ES",
}
_COLORS = {
    "ours": "tab:red", "ours-vec": "tab:olive", "ours-rec": "tab:purple", "ours-b": "tab:brown",
    "ours-m": "tab:pink", "ours-e": "tab:cyan", "ps": "tab:blue", "ps+m": "tab:orange", "ps+b": "tab:olive",
    "ps+e": "tab:purple", "gp": "tab:green", "isgp": "tab:gray", "reinforce": "black", "cmaes": "gold",
    "isps": "navy", "bo": "magenta",
}
_MAIN = ["ours", "ps", "gp", "isgp", "reinforce", "cmaes"]
#: the product's comparison (issue 11): isps against the paper's method and what a user already has
_PRODUCT = ("isps", "ours", "bo", "cmaes", "gp", "ps+m")


@dataclass(frozen=True)
class Panel:
    """One figure: file stem, title, testbed and the algorithms it shows (in legend order)."""

    stem: str
    title: str
    testbed: str
    algorithms: tuple
    #: summary column plotted: "mean" (mean return of the trials run) or "true_mean" (LQR closed form)
    value: str = "mean"


#: The figures of docs/figures (paper's numbering where it has one).
PANELS = (
    Panel("fig2a_cartpole_baselines", "Fig. 2a  cartpole: baselines (MAT, REC, GLO, vector)", "cartpole",
          ("ours", "ours-rec", "ours-b", "ours-vec", "gp", "isgp")),
    Panel("fig2b_lqr", "Fig. 2b  LQR", "lqr", tuple(_MAIN)),
    Panel("fig2b_lqr_closed_form", "Fig. 2b  LQR, closed-form expected return of the policy run", "lqr",
          tuple(_MAIN), value="true_mean"),
    Panel("fig2c_cartpole", "Fig. 2c  cartpole", "cartpole", tuple(_MAIN)),
    Panel("fig3a_cartpole_memory", "Fig. 3a  cartpole: memory", "cartpole", ("ps", "ps+m", "ours-m", "ours", "gp", "isgp")),
    Panel("fig3b_cartpole_baselines", "Fig. 3b  cartpole: baselines", "cartpole", ("ps", "ps+b", "ours-b", "ours", "gp", "isgp")),
    Panel("fig3c_cartpole_ess", "Fig. 3c  cartpole: ESS region", "cartpole", ("ps", "ps+e", "ours-e", "ours", "gp", "isgp")),
    Panel("mountain_car", "mountain car", "mountain_car", tuple(_MAIN)),
    Panel("acrobot", "acrobot", "acrobot", tuple(_MAIN)),
    Panel("lqr_ablations", "LQR: ablations (as Fig. 3, not in the paper)", "lqr",
          ("ps", "ps+m", "ps+b", "ps+e", "ours-m", "ours-b", "ours-e", "ours")),
    Panel("mountain_car_ablations", "mountain car: ablations (not in the paper)", "mountain_car",
          ("ps", "ps+m", "ps+b", "ps+e", "ours-m", "ours-b", "ours-e", "ours")),
    Panel("acrobot_ablations", "acrobot: ablations (not in the paper)", "acrobot",
          ("ps", "ps+m", "ps+b", "ps+e", "ours-m", "ours-b", "ours-e", "ours")),
    Panel("product_lqr", "LQR: isps against ours, bo, cmaes, gp, ps+m", "lqr", _PRODUCT),
    Panel("product_lqr_closed_form", "LQR, closed form: isps against ours, bo, cmaes, gp, ps+m", "lqr", _PRODUCT,
          value="true_mean"),
    Panel("product_cartpole", "cartpole: isps against ours, bo, cmaes, gp, ps+m", "cartpole", _PRODUCT),
    Panel("product_mountain_car", "mountain car: isps against ours, bo, cmaes, gp, ps+m", "mountain_car", _PRODUCT),
    Panel("product_acrobot", "acrobot: isps against ours, bo, cmaes, gp, ps+m", "acrobot", _PRODUCT),
)


def _curves(summary: list[dict], testbed: str) -> dict:
    out: dict = {}
    for r in summary:
        if r["testbed"] == testbed:
            out.setdefault(r["algorithm"], []).append(r)
    return out


def plot_panel(summary: list[dict], panel: Panel, path: Path) -> Path | None:
    """Draw one panel to ``path`` (PNG); None (nothing written) if none of its algorithms has data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = _curves(summary, panel.testbed)
    algs = [a for a in panel.algorithms if a in curves]
    if not algs:
        return None
    fig, ax = plt.subplots(figsize=(7.0, 4.6), dpi=110)
    n_runs = set()
    for i, alg in enumerate(algs):
        rows = sorted(curves[alg], key=lambda r: r["trials"])
        x = np.array([r["trials"] for r in rows], float)
        y = np.array([r[panel.value] for r in rows], float)
        se_key = "stderr" if panel.value == "mean" else "true_stderr"
        se = np.nan_to_num(np.array([r[se_key] for r in rows], float))
        n_runs.update(r["n_runs"] for r in rows)
        style = "-" if alg in ("ours", "ps") else "--" if alg in ("gp", "isgp") else "-."
        ax.errorbar(x + 1.2 * (i - len(algs) / 2), y, yerr=se, label=LABELS.get(alg, alg), color=_COLORS.get(alg),
                    linestyle=style, linewidth=2.0 if alg == "ours" else 1.3, capsize=2, elinewidth=0.8,
                    errorevery=max(1, len(x) // 12), alpha=0.95)
    if panel.testbed == "lqr":
        ax.set_yscale("symlog", linthresh=0.1)
        ax.set_ylabel(("expected return U(theta)" if panel.value == "true_mean" else "mean return")
                      + " (symlog, linear in ±0.1)")
    else:
        ax.set_ylabel("mean return")
    ax.set_xlabel("number of trials")
    runs = "/".join(str(n) for n in sorted(n_runs))
    ax.set_title(f"{panel.title}\nmean ± s.e. over {runs} runs (initial policies x seeds)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best", ncol=2 if len(algs) > 4 else 1, framealpha=0.85)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_all(summary: list[dict], out_dir: Path | str) -> list[Path]:
    """Every panel of :data:`PANELS` with data for at least half its algorithms, as ``<out_dir>/<stem>.png``."""
    written = []
    for panel in PANELS:
        have = {r["algorithm"] for r in summary if r["testbed"] == panel.testbed}
        if 2 * len(have & set(panel.algorithms)) < len(panel.algorithms):
            continue
        p = plot_panel(summary, panel, Path(out_dir) / f"{panel.stem}.png")
        if p is not None:
            written.append(p)
    return written


__all__ = ["LABELS", "PANELS", "Panel", "plot_all", "plot_panel"]
