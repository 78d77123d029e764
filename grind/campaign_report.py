"""A campaign's report: pass rate per criterion and overall with a 95 % Wilson score interval (per case
and over all), histograms of the peak, nominal and gouge, each of those against the sampled key it
depends on most (Spearman rank correlation), and the 10 worst draws with the `grind sim` line that reruns
each. DIR/report.png, DIR/report.html, DIR/failed.txt (every failed run's rerun line), DIR/summary.json.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa

from grind.campaign import judge
from grind.campaign_spec import Spec

HEADLINE = ("fn_max_N", "fn_nominal_N", "gouge_max_mm")
Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials (0, 1 for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def _rate(vals: list) -> dict:
    judged = [v for v in vals if v is not None]
    k, n = sum(1 for v in judged if v), len(judged)
    lo, hi = wilson(k, n)
    return {"passed": k, "n": n, "rate": k / n if n else None, "ci95": [lo, hi]}


def spearman_best(rows: list[dict], metric: str, keys: list[str]) -> tuple[str | None, float | None, dict]:
    """The sampled key with the largest |rank correlation| with `metric` over the ok runs."""
    from scipy.stats import spearmanr

    rhos = {}
    for k in keys:
        pts = [(r[k], r[metric]) for r in rows if r.get("status") == "ok" and isinstance(r.get(k), (int, float))
               and not isinstance(r.get(k), bool) and r.get(metric) is not None and math.isfinite(r[metric])]
        if len(pts) < 3:
            continue
        x, y = np.array(pts, dtype=float).T
        if np.ptp(x) == 0 or np.ptp(y) == 0:
            continue
        rho = float(spearmanr(x, y).statistic)
        if math.isfinite(rho):
            rhos[k] = rho
    if not rhos:
        return None, None, rhos
    best = max(rhos, key=lambda k: abs(rhos[k]))
    return best, rhos[best], rhos


def score(spec: Spec, row: dict) -> float:
    """How badly a run fails: its worst criterion margin (> 0 fails), +inf for a run that is not ok."""
    if row.get("status") != "ok":
        return math.inf
    ms = [c.margin(row) for c in spec.criteria]
    ms = [m for m in ms if m is not None]
    return max(ms) if ms else -math.inf


def summarize(spec: Spec, table: pa.Table) -> dict:
    rows = table.to_pylist()
    for r in rows:  # re-judged with the spec's criteria as they are now
        r.update(judge(spec, r))
    cases = [c.name for c in spec.cases if any(r["case"] == c.name for r in rows)]
    crit = [c.name for c in spec.criteria]
    rates = {}
    for group in ["all", *cases]:
        sel = [r for r in rows if group == "all" or r["case"] == group]
        rates[group] = {c: _rate([r[f"pass.{c}"] for r in sel]) for c in crit}
        rates[group]["overall"] = _rate([r["pass"] for r in sel])
        rates[group]["not_ok"] = sum(1 for r in sel if r["status"] != "ok")
    numeric = [k for k in spec.vary if any(isinstance(r.get(k), (int, float)) and not isinstance(r.get(k), bool)
                                           for r in rows)]
    influence = {}
    for m in HEADLINE:
        key, rho, allr = spearman_best(rows, m, numeric)
        influence[m] = {"key": key, "rho": rho, "all": allr}
    for r in rows:
        r["_score"] = score(spec, r)
    failed = sorted((r for r in rows if not r["pass"]), key=lambda r: -r["_score"])
    worst = failed[:10] if failed else sorted(rows, key=lambda r: -r["_score"])[:10]
    for r in rows:
        r["rerun"] = spec.rerun_line(r["overrides"]) if r.get("overrides") is not None else None
    draws = sorted({r["draw"] for r in rows})
    return {"name": spec.name, "runs": len(rows), "draws": len(draws), "cases": cases, "criteria":
            {c.name: c.text for c in spec.criteria}, "rates": rates, "influence": influence,
            "failed": [_brief(r) for r in failed], "worst": [_brief(r) for r in worst], "_rows": rows}


def _brief(r: dict) -> dict:
    fails = [k[5:] for k, v in r.items() if k.startswith("pass.") and v is False]
    return {"draw": r["draw"], "case": r["case"], "seed": r["seed"], "status": r["status"], "failed": fails,
            "score": None if not math.isfinite(r["_score"]) else round(r["_score"], 4),
            **{m: r.get(m) for m in HEADLINE}, "rerun": r.get("rerun")}


def _pct(d: dict) -> str:
    if not d["n"]:
        return "n/a"
    lo, hi = d["ci95"]
    return f"{100 * d['rate']:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}] ({d['passed']}/{d['n']})"


def write_report(spec: Spec, table: pa.Table, out: Path, plots: bool = True) -> dict:
    s = summarize(spec, table)
    rows = s.pop("_rows")
    (out / "failed.txt").write_text("".join(
        f"# draw {f['draw']} case {f['case']}: {f['status']}; failed {', '.join(f['failed']) or '-'}\n{f['rerun']}\n"
        for f in s["failed"]))
    brief = {**s, "failed_count": len(s["failed"]), "failed": s["failed"][:100]}  # all of them: failed.txt
    (out / "summary.json").write_text(json.dumps(brief, indent=2, default=str) + "\n")
    if plots:
        plot_report(spec, s, rows, out / "report.png")
        write_html(spec, s, out / "report.html")
    return s


def print_summary(spec: Spec, s: dict, out: Path, plots: bool = True) -> None:
    groups = ["all", *s["cases"]] if len(s["cases"]) > 1 else ["all"]
    names = [*s["criteria"], "overall"]
    w = max(len(n) for n in names)
    print(f"\n{s['name']}: {s['runs']} runs ({s['draws']} draws x {len(s['cases'])} case(s)); pass rate, "
          "95 % Wilson interval")
    for g in groups:
        r = s["rates"][g]
        print(f"  {g}" + (f"  ({r['not_ok']} not ok: unstable, error or invalid)" if r["not_ok"] else ""))
        for n in names:
            crit = f"  {s['criteria'][n]}" if n in s["criteria"] else ""
            print(f"    {n:<{w}}  {_pct(r[n])}{crit}")
    for m, inf in s["influence"].items():
        if inf["key"]:
            print(f"  {m}: most influenced by {inf['key']} (Spearman rho {inf['rho']:+.2f})")
    if s["failed"]:
        print(f"{len(s['failed'])} failed run(s); the worst, each rerun by its line (all in {out}/failed.txt):")
        for f in s["failed"][:10]:
            print(f"  draw {f['draw']} {f['case']}: {f['status']}; failed {', '.join(f['failed']) or '-'}; "
                  + ", ".join(f"{m} {_num(f[m])}" for m in HEADLINE))
            print(f"    {f['rerun']}")
    else:
        print("no run failed")
    print(f"wrote {out}/runs.parquet, summary.json, failed.txt" + (", report.png, report.html" if plots else ""))


def _num(v) -> str:
    return "-" if v is None else f"{v:.4g}"


def plot_report(spec: Spec, s: dict, rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = s["cases"]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig = plt.figure(figsize=(16, 17), constrained_layout=True)
    gs = fig.add_gridspec(4, 3, height_ratios=[1.0, 1.0, 1.0, 0.9])
    fig.suptitle(f"campaign {s['name']}: {s['runs']} runs, {s['draws']} draws x {len(cases)} case(s)", fontsize=14)

    # pass rates with the 95 % interval, per criterion and overall, a bar per case (and all)
    ax = fig.add_subplot(gs[0, :])
    names = [*s["criteria"], "overall"]
    groups = ["all", *cases] if len(cases) > 1 else ["all"]
    width = 0.8 / len(groups)
    for gi, g in enumerate(groups):
        xs, ys, lo, hi = [], [], [], []
        for i, n in enumerate(names):
            d = s["rates"][g][n]
            if not d["n"]:
                continue
            xs.append(i + (gi - (len(groups) - 1) / 2) * width)
            ys.append(100 * d["rate"])
            lo.append(max(0.0, 100 * (d["rate"] - d["ci95"][0])))
            hi.append(max(0.0, 100 * (d["ci95"][1] - d["rate"])))
        ax.bar(xs, ys, width * 0.95, yerr=[lo, hi], capsize=3, label=g,
               color="0.35" if g == "all" else colours[(gi - 1) % len(colours)])
        for x, y in zip(xs, ys, strict=True):
            ax.text(x, y + 1, f"{y:.0f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(names)), [n if n == "overall" else f"{n}\n{s['criteria'][n]}" for n in names],
                  fontsize=8)
    ax.set_ylabel("pass rate, % (95 % Wilson interval)")
    ax.set_ylim(0, 105)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=min(len(groups), 5))

    thresholds = {}
    base_cfg = next(iter(spec.base_configs.values()))
    for c in spec.criteria:
        t = c.rhs_constant(base_cfg)
        if t is not None:
            thresholds.setdefault(t[0], []).append(t[1])
    ok = [r for r in rows if r["status"] == "ok"]
    for j, m in enumerate(HEADLINE):
        ax = fig.add_subplot(gs[1, j])
        allv = [r[m] for r in ok if r.get(m) is not None]
        if allv:
            bins = np.histogram_bin_edges(allv, bins=30)
            for ci, c in enumerate(cases):
                v = [r[m] for r in ok if r["case"] == c and r.get(m) is not None]
                if v:
                    ax.hist(v, bins=bins, histtype="step", lw=1.5, label=c, color=colours[ci % len(colours)])
        for t in thresholds.get(m, []):
            ax.axvline(t, color="firebrick", ls="--", lw=1)
        ax.set_xlabel(m)
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
        if j == 0 and len(cases) > 1:
            ax.legend(fontsize=7)

        ax = fig.add_subplot(gs[2, j])
        inf = s["influence"][m]
        k = inf["key"]
        if k is None:
            ax.text(0.5, 0.5, "no numeric sampled key", ha="center", va="center", transform=ax.transAxes)
        else:
            for ci, c in enumerate(cases):
                pts = [(r[k], r[m]) for r in ok if r["case"] == c and r.get(m) is not None and r.get(k) is not None]
                if pts:
                    x, y = zip(*pts, strict=True)
                    ax.scatter(x, y, s=8, alpha=0.6, color=colours[ci % len(colours)], label=c)
            for t in thresholds.get(m, []):
                ax.axhline(t, color="firebrick", ls="--", lw=1)
            ax.set_xlabel(k)
            ax.set_title(f"{m} vs the most influential key: Spearman rho {inf['rho']:+.2f}", fontsize=9)
        ax.set_ylabel(m)
        ax.grid(alpha=0.3)

    ax = fig.add_subplot(gs[3, :])
    ax.axis("off")
    worst = s["worst"]
    title = "the 10 worst runs (worst criterion margin; rerun lines in report.html / failed.txt)"
    if worst:
        cells = [[w["draw"], w["case"], w["seed"], w["status"][:40], ", ".join(w["failed"]) or "-",
                  *(_num(w[m]) for m in HEADLINE), _num(w["score"])] for w in worst]
        t = ax.table(cellText=cells, colLabels=["draw", "case", "seed", "status", "failed", *HEADLINE, "margin"],
                     loc="upper center", cellLoc="left",
                     colWidths=[0.05, 0.19, 0.08, 0.2, 0.12, 0.08, 0.09, 0.09, 0.06])
        t.auto_set_font_size(False)
        t.set_fontsize(8)
        t.scale(1, 1.3)
    ax.set_title(title, fontsize=10)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def write_html(spec: Spec, s: dict, path: Path) -> None:
    e = html.escape
    groups = ["all", *s["cases"]] if len(s["cases"]) > 1 else ["all"]
    names = [*s["criteria"], "overall"]
    parts = [f"<!doctype html><meta charset='utf-8'><title>campaign {e(s['name'])}</title>",
             "<style>body{font-family:sans-serif;margin:2em}td,th{padding:2px 8px;border-bottom:1px solid #ddd;"
             "text-align:left}code{font-size:85%}</style>",
             f"<h1>campaign {e(s['name'])}</h1><p>{s['runs']} runs: {s['draws']} draws x {len(s['cases'])} case(s). "
             f"Spec <code>{e(str(spec.path))}</code>, base <code>{e(str(spec.base))}</code>, seed {spec.seed}.</p>",
             "<h2>pass rate (95 % Wilson interval)</h2><table><tr><th>criterion</th>"
             + "".join(f"<th>{e(g)}</th>" for g in groups) + "</tr>"]
    for n in names:
        label = n if n == "overall" else f"{n}: <code>{e(s['criteria'][n])}</code>"
        parts.append(f"<tr><td>{label}</td>" + "".join(f"<td>{e(_pct(s['rates'][g][n]))}</td>" for g in groups)
                     + "</tr>")
    parts.append("</table><h2>sampled keys</h2><table><tr><th>key</th><th>distribution</th>"
                 + "".join(f"<th>Spearman rho, {m}</th>" for m in HEADLINE) + "</tr>")
    for k, d in spec.vary.items():
        parts.append(f"<tr><td><code>{e(k)}</code></td><td><code>{e(d.text())}</code></td>" + "".join(
            f"<td>{_num(s['influence'][m]['all'].get(k))}</td>" for m in HEADLINE) + "</tr>")
    parts.append("</table><p><img src='report.png' style='max-width:100%'></p>")
    parts.append(f"<h2>failed runs ({len(s['failed'])}), worst first, each with the line that reruns it</h2><ol>")
    for f in s["failed"]:
        parts.append(f"<li>draw {f['draw']} <b>{e(f['case'])}</b>: {e(f['status'])}; failed "
                     f"{e(', '.join(f['failed']) or '-')}; " + ", ".join(f"{m} {_num(f[m])}" for m in HEADLINE)
                     + f"<br><code>{e(f['rerun'] or '')}</code></li>")
    parts.append("</ol>")
    path.write_text("\n".join(parts) + "\n")
