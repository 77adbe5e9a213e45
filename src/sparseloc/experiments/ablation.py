"""The ablation of ``reproduce``: what each addition to the paper's pose graph is worth.

Rows start from the paper's configuration (:meth:`LocalizerConfig.paper`) and put in one
:data:`~sparseloc.backend.ADDITIONS` entry at a time, in that order, up to the default; each
row for D+ and D. Three more D+ rows change only the cost map's combination of distance and
probability on the default (``combine``: the default ``dist``, the paper's ``dist_plus_prob``,
``dist_conf``). All rows run in one pass over the network's perception
(:func:`~sparseloc.run.localize_sequence_multi`): they differ by their configuration only.
"""

from __future__ import annotations

import dataclasses

from ..backend import ADDITIONS, LocalizerConfig
from ..costmap.costmap import COMBINE_MODES

PAPER_ROW = "paper"
DEFAULT_COMBINE = LocalizerConfig().costmap_config.combine


def ablation_rows() -> list[dict]:
    """The rows: ``{"name", "costmap" ("D+"|"D"), "config", "default" (bool), "kind"}``,
    ``kind`` "cumulative" (paper + additions so far) or "combine" (the default with each cost-map
    combination; its ``dist`` row is the default itself, marked default once above). D rows whose addition touches only the D+ cost map are left out (D has
    no combination: the row would repeat the one above)."""
    rows = []
    names = list(ADDITIONS)
    for costmap in ("D+", "D"):
        cm = costmap.lower()
        for i in range(len(names) + 1):
            added = names[:i]
            if costmap == "D" and i and _dplus_only(names[i - 1]):
                continue
            cfg = LocalizerConfig.paper(costmap=cm).with_additions(*added)
            name = PAPER_ROW if i == 0 else f"+ {names[i - 1]}"
            rest = names[i:]
            default = i == len(names) or (costmap == "D" and all(_dplus_only(n) for n in rest))
            rows.append({"name": name, "costmap": costmap, "config": cfg, "default": default,
                         "kind": "cumulative"})
    for combine in COMBINE_MODES:
        cfg = dataclasses.replace(LocalizerConfig(), costmap_config=dataclasses.replace(
            LocalizerConfig().costmap_config, combine=combine))
        rows.append({"name": f"default, combine={combine}", "costmap": "D+", "config": cfg,
                     "default": False, "kind": "combine"})
    return rows


def _dplus_only(addition: str) -> bool:
    """Whether an addition changes only the D+ cost map (D has no combination)."""
    return set(ADDITIONS[addition]) == {"costmap_config"}


def unique_configs(rows: list[dict]) -> dict[str, LocalizerConfig]:
    """Run name → configuration, one run per distinct configuration (rows that repeat one,
    e.g. the default's own combination row, share its run): see :func:`run_of`."""
    runs: dict[str, LocalizerConfig] = {}
    for r in rows:
        if run_of(r, runs) is None:
            runs[row_key(r)] = r["config"]
    return runs


def run_of(row: dict, runs: dict[str, LocalizerConfig]) -> str | None:
    """The run name in ``runs`` whose configuration is the row's, or None."""
    return next((k for k, c in runs.items() if c == row["config"]), None)


def row_key(row: dict) -> str:
    """A unique run name for a row (``"D+ | + road-surface"``)."""
    return f"{row['costmap']} | {row['name']}"


def ablation_markdown(results: list[dict]) -> str:
    """``results``: dicts with name, costmap, default, kind, mae, max_lat (as in report.json)."""
    lines = ["| cost map | configuration | MAE lon m | MAE lat m | MAE z m | MAE yaw ° | max \\|lat\\| m |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        m = r["mae"]
        name = f"**{r['name']} (default)**" if r["default"] else r["name"]
        lines.append(f"| {r['costmap']} | {name} | {m['lon']:.3f} | {m['lat']:.3f} | {m['z']:.3f} | "
                     f"{m['yaw']:.3f} | {r['max_lat']:.2f} |")
    return "\n".join(lines)


__all__ = ["PAPER_ROW", "ablation_markdown", "ablation_rows", "row_key", "run_of", "unique_configs"]
