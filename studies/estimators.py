"""Laplacian estimators on parts with sharp and filleted edges.

Compares ``pcl``, ``spcl``, ``spcl_average``, ``robust`` and two SPCL variants
(``spcl_analytic``: the paper's factor 1/(4 pi t^2) and 4 sigma reach;
``spcl_t1``: a narrower kernel, ``t = eps^2``) on the 2 x 2 x 2 box with edge
fillets of radius r (r = 0: sharp; r = 1: the unit sphere, the no-feature
baseline), against the cotangent Laplacian of a fine mesh of the same surface
(vertices exactly on it; its own discretisation error is reported).

Measured, as functions of the density n and of r:

* area: total (against the exact area) and the local bias of the point areas
  near the edges (within ``r + 2 eps`` of an edge of the sharp box) and on the
  faces (farther than ``r + 5 eps``);
* eigenvalues: mean relative error of lambda_1 .. lambda_{K-1};
* HKS: mean relative error at three times (small, medium, large: log-spaced
  over the reference's ``[4 ln10 / lambda_K, 4 ln10 / lambda_1]``) near edges
  and on faces;
* maxima: one-ring maxima of the HKS at the small time over the 12-NN graph:
  how many, and how many lie near one of the 8 corners (their true place).

Run::

    python studies/estimators.py --out docs/img            # full (a few minutes)
    python studies/estimators.py --out /tmp/est --quick    # the test's size

Writes ``estimators.md`` (tables), ``estimators.json`` (all numbers),
``estimators_eigen.png``, ``estimators_edges.png`` and ``estimators_hks.png``
to ``--out``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C

import hks
from hks.neighbors import local_frames
from hks.sampling_criterion import sampling_criterion
from synthetic import parts


@dataclass(frozen=True)
class Config:
    radii: tuple[float, ...]
    densities: tuple[int, ...]
    # the PCL's local Delaunay of ~200 neighbours costs ~4 ms a point: (r, n) it runs at
    pcl_runs: tuple[tuple[float, int], ...]
    n_eigenpairs: int
    mesh_edge: float
    check_mesh: bool
    analytic_max_points: int  # 4 sigma reach: ~200 neighbours a row, slow beyond 8k


FULL = Config(
    radii=(0.0, 0.1, 0.25, 0.5, 1.0),
    densities=(4000, 8000, 16000),
    pcl_runs=((0.0, 4000), (0.0, 8000), (0.25, 4000), (1.0, 4000)),
    n_eigenpairs=50,
    mesh_edge=0.02,
    check_mesh=True,
    analytic_max_points=8000,
)
QUICK = Config(
    radii=(0.0, 0.25),
    densities=(1500, 3000),
    pcl_runs=((0.0, 1500),),
    n_eigenpairs=20,
    mesh_edge=0.05,
    check_mesh=False,
    analytic_max_points=3000,
)

# name -> (method, estimate_operator keywords)
METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "spcl": ("spcl", {}),
    "spcl_analytic": ("spcl", {"normalization": "analytic"}),
    "spcl_t1": ("spcl", {"t_factor": 1.0}),
    "robust": ("robust", {}),
    "pcl": ("pcl", {}),
    "spcl_average": ("spcl_average", {}),
}
SYMMETRIC = ("spcl", "spcl_analytic", "spcl_t1", "robust")
TIME_NAMES = ("small", "medium", "large")
PROFILE_STEP = 0.5  # bins of the area profile, in units of eps
PROFILE_CENTRES = PROFILE_STEP * (np.arange(12) + 0.5)  # up to 6 eps


@dataclass
class Reference:
    eig: C.Eig
    verts: np.ndarray
    times: np.ndarray
    hks: np.ndarray  # (v, 3)
    uncertainty: float  # mean relative eigenvalue change from h to 2h (NaN if not checked)


def reference(r: float, cfg: Config) -> Reference:
    """Cotangent Laplacian of a fine mesh of the rounded box, and its HKS."""
    verts, faces = parts.rounded_box_mesh(fillet_radius=r, edge_length=cfg.mesh_edge)
    L, M = C.cotan_laplacian(verts, faces)
    eig = C.symmetric_eig(L, M, cfg.n_eigenpairs)
    unc = math.nan
    if cfg.check_mesh:
        v2, f2 = parts.rounded_box_mesh(fillet_radius=r, edge_length=2 * cfg.mesh_edge)
        L2, M2 = C.cotan_laplacian(v2, f2)
        coarse = C.symmetric_eig(L2, M2, cfg.n_eigenpairs)
        unc = float(C.relative_eig_error(coarse.values, eig.values).mean())
    pos = eig.values[eig.values > 1e-9]
    t_lo, t_hi = 4 * math.log(10) / pos.max(), 4 * math.log(10) / pos.min()
    times = np.geomspace(t_lo, t_hi, 5)[[0, 2, 3]]
    return Reference(eig, verts, times, eig.hks(times), unc)


def run_method(name: str, points: np.ndarray, k: int) -> tuple[hks.LaplacianOperator, C.Eig]:
    method, kw = METHODS[name]
    op = hks.estimate_operator(points, method=method, **kw)  # type: ignore[arg-type]
    # pcl is asymmetric and spcl_average not PSD: neither fits the service's solver
    symmetric = name in SYMMETRIC
    return op, C.symmetric_eig(op.L, op.M, k) if symmetric else C.general_eig(op.L, op.areas, k)


def evaluate(
    name: str,
    sample: parts.PartSample,
    op: hks.LaplacianOperator,
    eig: C.Eig,
    ref: Reference,
    seconds: float,
) -> dict[str, Any]:
    n = sample.points.shape[0]
    eps = math.sqrt(sample.area / n)  # the exact spacing (all methods alike)
    r = sample.fillet_radius
    de = sample.edge_distance()
    near = de < r + 2 * eps
    far = de > r + 4 * eps
    mass = eig.mass
    expected = sample.area / n
    h = eig.hks(ref.times)
    h_ref = C.interpolate(ref.verts, ref.hks, sample.surface)
    rel = np.abs(h - h_ref) / h_ref
    lam_err = C.relative_eig_error(eig.values, ref.eig.values)
    nb = local_frames(sample.points, 12).neighbors
    maxima = hks.one_ring_maxima(h[:, 0], nb)
    at_corner = sample.corner_distance(sample.surface[maxima]) < r * math.sqrt(3) + 3 * eps
    row: dict[str, Any] = {
        "method": name,
        "r": r,
        "n": n,
        "eps": eps,
        "seconds": seconds,
        "area_error": float(mass.sum() / sample.area - 1),
        "area_bias_edges": float(mass[near].mean() / expected - 1),
        "area_bias_faces": float(mass[far].mean() / expected - 1),
        "eig_error": float(lam_err.mean()),
        "eig_bias": float(np.mean((eig.values[1 : ref.eig.values.size] / ref.eig.values[1:]) - 1)),
        "n_negative": int((eig.values < -1e-8 * abs(eig.values).max()).sum()),
        "max_imag": eig.max_imag,
        "eig_error_first": float(lam_err[: min(9, lam_err.size)].mean()),
        "eig_error_max": float(lam_err.max()),
        "n_maxima": int(maxima.size),
        "maxima_at_corners": int(at_corner.sum()),
        "corners_found": int(
            np.unique(sample.nearest_corner(sample.surface[maxima[at_corner]])).size
        )
        if at_corner.any()
        else 0,
    }
    # mean point area against the distance to the nearest edge, in units of eps:
    # how far from an edge the local Delaunay areas feel it
    bins = (de / eps / PROFILE_STEP).astype(int)
    keep = bins < len(PROFILE_CENTRES)
    prof = np.bincount(bins[keep], weights=mass[keep], minlength=len(PROFILE_CENTRES))
    cnt = np.bincount(bins[keep], minlength=len(PROFILE_CENTRES))
    with np.errstate(invalid="ignore", divide="ignore"):
        row["area_profile"] = (prof / cnt / expected - 1).tolist()
    for j, tn in enumerate(TIME_NAMES):
        row[f"hks_{tn}_edges"] = float(rel[near, j].mean())
        row[f"hks_{tn}_faces"] = float(rel[far, j].mean())
    return row


def run(cfg: Config, out: Path, *, log: bool = True) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    refs: dict[str, Any] = {}
    criteria: list[dict[str, Any]] = []
    for r in cfg.radii:
        t0 = time.perf_counter()
        ref = reference(r, cfg)
        refs[str(r)] = {
            "n_vertices": int(ref.verts.shape[0]),
            "eigenvalues": ref.eig.values[:10].tolist(),
            "times": ref.times.tolist(),
            "mesh_uncertainty": ref.uncertainty,
            "seconds": time.perf_counter() - t0,
        }
        if log:
            print(
                f"reference r={r}: {ref.verts.shape[0]} vertices, lambda_1..3 = "
                f"{np.round(ref.eig.values[1:4], 4)}, h-vs-2h {ref.uncertainty:.2e}",
                flush=True,
            )
        runs = [
            (n, name)
            for n in cfg.densities
            for name in SYMMETRIC
            if name != "spcl_analytic" or n <= cfg.analytic_max_points
        ]
        runs += [(n, name) for rr, n in cfg.pcl_runs if rr == r for name in ("pcl", "spcl_average")]
        pcl_cache: dict[int, tuple[hks.LaplacianOperator, float]] = {}
        for n, name in runs:
            sample = parts.rounded_box(n, fillet_radius=r, seed=1)
            if n not in {c["n"] for c in criteria if c["r"] == r}:
                rep = sampling_criterion(sample.points)
                criteria.append({"r": r, "n": n, **rep.as_dict()})
            t1 = time.perf_counter()
            if name == "spcl_average" and n in pcl_cache:
                # the same patches as the PCL: symmetrise its matrix instead of rebuilding
                p_op, build = pcl_cache[n]
                L_avg = C.spcl_average_from_pcl(p_op.L)
                eig = C.general_eig(L_avg, p_op.areas, cfg.n_eigenpairs)
                op = p_op
                secs = build + eig.seconds
            else:
                op, eig = run_method(name, sample.points, cfg.n_eigenpairs)
                secs = time.perf_counter() - t1
                if name == "pcl":
                    pcl_cache[n] = (op, secs - eig.seconds)
            row = evaluate(name, sample, op, eig, ref, secs)
            rows.append(row)
            if log:
                print(
                    f"  r={r:<5} n={n:<6} {name:14s} {secs:6.1f}s  area {row['area_error']:+.3f}"
                    f"  eig {row['eig_error']:.4f}  hks(small) edges {row['hks_small_edges']:.4f}"
                    f" faces {row['hks_small_faces']:.4f}  maxima {row['n_maxima']}"
                    f" ({row['maxima_at_corners']} at corners)",
                    flush=True,
                )
    result = {
        "config": cfg.__dict__,
        "references": refs,
        "rows": rows,
        "criterion": criteria,
        "seconds": time.perf_counter() - t_start,
    }
    C.write_json(out / "estimators.json", C.clean_floats(result))
    (out / "estimators.md").write_text(tables(rows, criteria, refs))
    plot(rows, cfg, out)
    if log:
        print(tables(rows, criteria, refs))
        print(f"total {result['seconds']:.0f} s; wrote {out}/estimators.{{md,json}} and PNGs")
    return result


def tables(rows: list[dict[str, Any]], criteria: list[dict[str, Any]], refs: dict[str, Any]) -> str:
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    keys = sorted({(r["r"], r["n"]) for r in rows})

    def cell(rr: float, n: int, m: str, field: str) -> Any:
        hit = [x for x in rows if x["r"] == rr and x["n"] == n and x["method"] == m]
        if not hit:
            return "–"
        x = hit[0]
        if field.startswith("hks") and x["n_negative"] > 0:
            return "diverges"  # exp(-lambda t) of a negative eigenvalue
        return 100.0 * x[field]

    def pivot(field: str, cols: list[str]) -> list[dict[str, Any]]:
        return [{"r": rr, "n": n, **{m: cell(rr, n, m, field) for m in cols}} for rr, n in keys]

    md = ["# Estimators near sharp and filleted edges (generated by studies/estimators.py)\n"]
    unc = ", ".join(
        f"r={k}: {100 * v['mesh_uncertainty']:.2f} %"
        for k, v in refs.items()
        if v["mesh_uncertainty"] is not None and math.isfinite(v["mesh_uncertainty"])
    )
    md.append(
        "Reference: cotangent Laplacian of a fine mesh of the same box (vertices on the "
        "exact surface). "
        + (
            f"Mesh check, mean relative eigenvalue change from edge h to 2h: {unc}.\n"
            if unc
            else ""
        )
    )
    area_cols = [m for m in ("spcl", "robust") if m in methods]
    for title, field, cols in (
        ("Mean relative eigenvalue error, lambda_1..lambda_K-1 (%)", "eig_error", methods),
        ("Mean signed eigenvalue error (%): negative = too low", "eig_bias", methods),
        (
            "Total area error (%); every PCL/SPCL variant shares the spcl areas",
            "area_error",
            area_cols,
        ),
        (
            "Point-area bias within r + 2 eps of an edge (%): mean area vs A/n",
            "area_bias_edges",
            area_cols,
        ),
        ("Point-area bias on faces, farther than r + 4 eps (%)", "area_bias_faces", area_cols),
        ("HKS relative error near edges, small t (%)", "hks_small_edges", methods),
        ("HKS relative error on faces, small t (%)", "hks_small_faces", methods),
        ("HKS relative error near edges, medium t (%)", "hks_medium_edges", methods),
        ("HKS relative error on faces, medium t (%)", "hks_medium_faces", methods),
    ):
        md.append(f"## {title}\n")
        md.append(C.markdown_table(pivot(field, cols)))
    md.append(
        "## One-ring HKS maxima at small t: count / near a corner / distinct corners (of 8)\n"
    )
    mx = []
    for rr, n in keys:
        d: dict[str, Any] = {"r": rr, "n": n}
        for m in methods:
            hit = [x for x in rows if x["r"] == rr and x["n"] == n and x["method"] == m]
            d[m] = (
                f"{hit[0]['n_maxima']} / {hit[0]['maxima_at_corners']} / {hit[0]['corners_found']}"
                if hit
                else "–"
            )
        mx.append(d)
    md.append(C.markdown_table(mx))
    neg = [x for x in rows if x["n_negative"] > 0]
    if neg:
        md.append(
            "Negative eigenvalues (not a Laplacian): "
            + ", ".join(f"{x['method']} r={x['r']} n={x['n']}: {x['n_negative']}" for x in neg)
            + "\n"
        )
    md.append("## Sampling criterion eps < rho/16 on these clouds\n")
    md.append(
        C.markdown_table(
            [
                {k: c[k] for k in ("r", "n", "eps_cover", "rho_min", "fraction_failing", "verdict")}
                for c in criteria
            ]
        )
    )
    return "\n".join(md)


def plot(rows: list[dict[str, Any]], cfg: Config, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    colours = dict(zip(METHODS, ("C0", "C1", "C2", "C3", "C4", "C5"), strict=True))
    fig, axes = plt.subplots(1, len(cfg.radii), figsize=(3.2 * len(cfg.radii), 3.0), sharey=True)
    for ax, r in zip(np.atleast_1d(axes), cfg.radii, strict=True):
        for m in methods:
            pts = sorted((x["n"], x["eig_error"]) for x in rows if x["r"] == r and x["method"] == m)
            if pts:
                ns, es = zip(*pts, strict=True)
                ax.loglog(ns, 100 * np.array(es), "o-", color=colours[m], label=m, ms=4)
        ax.set_title(f"r = {r}" + (" (sharp)" if r == 0 else ""))
        ax.set_xlabel("points")
        ax.grid(True, which="both", alpha=0.3)
        if r >= 1.0:
            ax.set_title(f"r = {r} (sphere)")
    np.atleast_1d(axes)[0].set_ylabel("mean eigenvalue error (%)")
    np.atleast_1d(axes)[-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "estimators_eigen.png", dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(8.5, 3.2))
    styles = ("-", "--", ":")
    for r, colour in zip(cfg.radii, ("k", "C0", "C1", "C2", "C3"), strict=False):
        if r >= 1.0:
            continue
        for n, ls in zip(cfg.densities, styles, strict=False):
            hit = [x for x in rows if x["r"] == r and x["n"] == n and x["method"] == "spcl"]
            if hit:
                prof = 100 * np.array(hit[0]["area_profile"], dtype=float)
                axes[0].plot(PROFILE_CENTRES, prof, ls, color=colour, label=f"r={r}, n={n}")
    axes[0].axhline(0, color="0.6", lw=0.8)
    axes[0].set_xlabel("distance to the sharp edge / eps")
    axes[0].set_ylabel("mean point area vs A/n (%)")
    axes[0].set_title("local Delaunay areas near edges (spcl, pcl)", fontsize=9)
    axes[0].legend(fontsize=5.5, ncol=2)
    axes[0].grid(True, alpha=0.3)
    n_top = max(cfg.densities)
    for m in SYMMETRIC:
        sel = sorted((x["r"], x["eig_error"]) for x in rows if x["method"] == m and x["n"] == n_top)
        if sel:
            rs, es = zip(*sel, strict=True)
            axes[1].semilogy(rs, 100 * np.array(es), "o-", color=colours[m], label=m, ms=4)
    axes[1].set_xlabel("fillet radius r (1 = sphere)")
    axes[1].set_ylabel("mean eigenvalue error (%)")
    axes[1].set_title(f"eigenvalue error against the fillet radius, n = {n_top}", fontsize=9)
    axes[1].legend(fontsize=7)
    axes[1].grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "estimators_edges.png", dpi=90)
    plt.close(fig)

    n_mid = max(
        n for n in cfg.densities if any(x["n"] == n and x["method"] == "spcl" for x in rows)
    )
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    for ax, tn in zip(axes, ("small", "medium"), strict=True):
        for m in SYMMETRIC:
            sel = sorted(
                (x["r"], x[f"hks_{tn}_edges"], x[f"hks_{tn}_faces"])
                for x in rows
                if x["method"] == m and x["n"] == n_mid
            )
            if sel:
                rs, ed, fa = zip(*sel, strict=True)
                ax.plot(rs, 100 * np.array(ed), "o-", color=colours[m], label=f"{m} edges", ms=4)
                ax.plot(
                    rs,
                    100 * np.array(fa),
                    "s--",
                    color=colours[m],
                    label=f"{m} faces",
                    ms=3,
                    alpha=0.6,
                )
        ax.set_yscale("log")
        ax.set_xlabel("fillet radius r")
        ax.set_title(f"HKS error, {tn} t, n = {n_mid}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("mean relative HKS error (%)")
    axes[1].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "estimators_hks.png", dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    ap.add_argument("--quick", action="store_true", help="the reduced version the tests run")
    args = ap.parse_args(argv)
    run(QUICK if args.quick else FULL, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
