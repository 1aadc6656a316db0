"""The paper's result tables (docs/method.md §7) with our rows beside the published ones, as Markdown and JSON.

Table 1 (LERF-OVS 3D object selection): per-scene mIoU and mAcc@0.25 for figurines, teatime, ramen, waldo_kitchen
and their mean. Table 2 (ScanNet class-agnostic instance segmentation): mIoU and mAcc@0.25 over the ten scenes.
Values are printed x 100 with two decimals, as the paper prints them. Our mean is over the scenes that ran; a
partial mean is marked with the count of scenes.
"""

from __future__ import annotations

from typing import Dict, List, Mapping, Optional, Sequence, Tuple

LERF_SCENES: Tuple[str, ...] = ("figurines", "teatime", "ramen", "waldo_kitchen")
"""Table 1's column order."""
SCANNET_SCENES: Tuple[str, ...] = ("0000_00", "0062_00", "0070_00", "0097_00", "0140_00", "0200_00", "0347_00",
                                   "0400_00", "0590_00", "0645_00")  # fmt: skip
"""OpenGaussian's ScanNet scenes (Table 2's evaluation set)."""

PAPER_TABLE1: Dict[str, Dict[str, Tuple[float, ...]]] = {
    # method: {"miou": (figurines, teatime, ramen, waldo_kitchen, mean), "macc": (...)}
    "LangSplat": {"miou": (10.16, 11.38, 7.92, 9.18, 9.66), "macc": (8.93, 20.34, 11.27, 9.09, 12.41)},
    "LEGaussians": {"miou": (17.99, 19.27, 15.79, 11.78, 16.21), "macc": (23.21, 27.12, 26.76, 18.18, 23.82)},
    "OpenGaussian": {"miou": (39.29, 60.44, 31.01, 22.70, 38.36), "macc": (55.36, 76.27, 42.25, 31.82, 51.43)},
    "Ilov3Splat": {"miou": (45.94, 62.21, 21.70, 23.95, 38.45), "macc": (64.15, 79.17, 36.36, 40.91, 55.15)},
}
"""Paper Table 1 (mIoU and mAcc@0.25, x 100)."""
PAPER_TABLE2: Dict[str, Tuple[float, float]] = {
    "Sam3D (with depth)": (34.45, 58.24),
    "GaussianGrouping": (22.55, 30.54),
    "OpenGaussian": (27.32, 52.44),
    "Ilov3Splat": (32.08, 59.29),
}
"""Paper Table 2 (mIoU, mAcc@0.25, x 100)."""

OURS = "Ilov3Splat (ours, this run)"


def _fmt(value: Optional[float]) -> str:
    return "–" if value is None else f"{value:.2f}"


def _mean(values: Sequence[float]) -> Optional[float]:
    return sum(values) / len(values) if values else None


def _row(name: str, cells: Sequence[str]) -> str:
    return "| " + " | ".join([name, *cells]) + " |"


def selection_table(
    results: Mapping[str, Mapping], scenes: Sequence[str] = LERF_SCENES, paper: bool = True
) -> Tuple[str, Dict]:
    """Table 1's layout from per-scene results {scene: {"selection_miou", "selection_macc", ...}} (fractions)."""
    ours = {s: results[s] for s in scenes if s in results and results[s].get("selection_miou") is not None}
    miou = [100 * ours[s]["selection_miou"] if s in ours else None for s in scenes]
    macc = [100 * ours[s]["selection_macc"] if s in ours else None for s in scenes]
    mean_miou = _mean([v for v in miou if v is not None])
    mean_macc = _mean([v for v in macc if v is not None])
    partial = "" if len(ours) == len(scenes) else f" ({len(ours)}/{len(scenes)} scenes)"
    header = _row("method", [f"mIoU {s}" for s in scenes] + ["mIoU mean"] +
                  [f"mAcc@0.25 {s}" for s in scenes] + ["mAcc@0.25 mean"])  # fmt: skip
    lines = [header, "|" + " --- |" * (2 * len(scenes) + 3)]
    if paper:
        for method, row in PAPER_TABLE1.items():
            lines.append(_row(f"{method} (paper)", [_fmt(v) for v in row["miou"]] + [_fmt(v) for v in row["macc"]]))
    lines.append(_row(OURS + partial, [_fmt(v) for v in miou] + [_fmt(mean_miou)] + [_fmt(v) for v in macc] +
                      [_fmt(mean_macc)]))  # fmt: skip
    table = {"columns": list(scenes) + ["mean"], "paper": PAPER_TABLE1 if paper else {},
             "ours": {"miou": miou + [mean_miou], "macc": macc + [mean_macc], "scenes": sorted(ours)}}  # fmt: skip
    return "\n".join(lines), table


def instance_table(
    results: Mapping[str, Mapping], scenes: Sequence[str] = SCANNET_SCENES, paper: bool = True
) -> Tuple[str, Dict]:
    """Table 2's layout (mean over scenes) and a per-scene breakdown, from {scene: {"instance_miou", ...}}."""
    ours = {s: results[s] for s in scenes if s in results and results[s].get("instance_miou") is not None}
    miou = _mean([100 * r["instance_miou"] for r in ours.values()])
    macc = _mean([100 * r["instance_macc"] for r in ours.values()])
    partial = "" if len(ours) == len(scenes) else f" ({len(ours)}/{len(scenes)} scenes)"
    lines = [_row("method", ["mIoU", "mAcc@0.25"]), "| --- | --- | --- |"]
    if paper:
        lines += [_row(f"{method} (paper)", [_fmt(a), _fmt(b)]) for method, (a, b) in PAPER_TABLE2.items()]
    lines.append(_row(OURS + partial, [_fmt(miou), _fmt(macc)]))
    lines += ["", _row("scene", ["mIoU", "mAcc@0.25", "GT instances"]), "| --- | --- | --- | --- |"]
    for scene in scenes:
        r = ours.get(scene)
        lines.append(_row(scene, [_fmt(100 * r["instance_miou"]), _fmt(100 * r["instance_macc"]),
                                  str(r.get("instance_count", "–"))] if r else ["–", "–", "–"]))  # fmt: skip
    table = {"paper": PAPER_TABLE2 if paper else {}, "ours": {"miou": miou, "macc": macc, "scenes": sorted(ours),
             "per_scene": {s: {"miou": 100 * r["instance_miou"], "macc": 100 * r["instance_macc"]}
                           for s, r in ours.items()}}}  # fmt: skip
    return "\n".join(lines), table


def _worst(value: Optional[float], view: Optional[str], scale: float = 1.0) -> str:
    """The "value (view)" cell of a worst-view entry; "–" when absent."""
    if value is None:
        return "–"
    return f"{scale * value:.2f}" + (f" ({view})" if view else "")


def timing_table(results: Mapping[str, Mapping], scenes: Sequence[str]) -> str:
    """Per-scene status, seconds per stage, mean and worst-view PSNR, worst-view selection mIoU (x 100)."""
    lines = [_row("scene", ["status", "preprocess s", "train s", "eval s", "PSNR", "worst-view PSNR",
                            "worst-view selection mIoU"]), "|" + " --- |" * 8]  # fmt: skip
    for scene in scenes:
        r = results.get(scene, {})
        t = r.get("timings_s", {})
        psnr = r.get("psnr")
        lines.append(_row(scene, [r.get("status", "missing"), *(f"{t[k]:.1f}" if k in t else "–" for k in
                                  ("preprocess", "train", "eval")), f"{psnr:.2f}" if psnr is not None else "–",
                                  _worst(r.get("psnr_min"), r.get("psnr_min_view")),
                                  _worst(r.get("selection_worst_view_miou"), r.get("selection_worst_view"), 100)]))  # fmt: skip
    return "\n".join(lines)


def fragment_table(results: Mapping[str, Mapping], scenes: Sequence[str]) -> str:
    """Per scene, what the best-match mIoU hides (x 100): GT vs predicted instances, predicted-instance precision at
    IoU 0.25 / 0.5, the worst GT instance's IoU, and the share of text queries answering the right instance count."""
    lines = [_row("scene", ["GT instances", "predicted", "precision@0.25", "precision@0.5", "worst instance IoU",
                            "queries counted right"]), "|" + " --- |" * 7]  # fmt: skip
    for scene in scenes:
        r = results.get(scene, {})
        cells = [str(r.get("instance_count", "–")), str(r.get("instance_predicted", "–"))]
        for key in ("instance_precision_25", "instance_precision_50", "instance_min_iou", "selection_count_right"):
            cells.append(_fmt(100 * r[key]) if r.get(key) is not None else "–")
        lines.append(_row(scene, cells))
    return "\n".join(lines)


def suite_tables(suite: str, results: Mapping[str, Mapping], scenes: Sequence[str]) -> Tuple[str, Dict]:
    """The Markdown document and JSON of one suite's tables."""
    parts: List[str] = [f"# Ilov3Splat benchmark: {suite}", ""]
    data: Dict = {"suite": suite, "scenes": {s: dict(results[s]) for s in scenes if s in results}}
    if suite == "lerf-ovs":
        md, data["table1"] = selection_table(results, LERF_SCENES)
        parts += ["## 3D object selection (paper Table 1, LERF-OVS; x 100)", "", md]
    elif suite == "scannet":
        md, data["table2"] = instance_table(results, SCANNET_SCENES)
        parts += ["## Class-agnostic 3D instance segmentation (paper Table 2, ScanNet; x 100)", "", md]
    else:
        # The paper has no synthetic rows: our rows in both tables' formats.
        md1, data["selection"] = selection_table(results, scenes, paper=False)
        md2, data["instances"] = instance_table(results, scenes, paper=False)
        parts += ["SYNTHETIC scenes with oracle semantics (ground-truth masks and pseudo-embeddings): these numbers",
                  "measure the 3D pipeline only; the paper has no rows for them.", "",
                  "## 3D object selection (Table 1 format; x 100)", "", md1, "",
                  "## Class-agnostic 3D instance segmentation (Table 2 format; x 100)", "", md2]  # fmt: skip
    missing = [s for s in scenes if results.get(s, {}).get("status") in (None, "missing")]
    if any(results.get(s, {}).get("instance_predicted") is not None for s in scenes):
        parts += ["", "## Fragments and counts (x 100)", "", fragment_table(results, scenes)]
    parts += ["", "## Scenes", "", timing_table(results, scenes)]
    if missing:
        parts += ["", "Missing (not under --data-root): " + ", ".join(missing)]
    data["missing"] = missing
    return "\n".join(parts) + "\n", data
