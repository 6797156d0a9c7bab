"""The seed paper's Figure 1, reproduced and measured.

A small cube (edge 1) stands centred on a big one (edge 2), once with sharp edges
and once with every edge blended with a fillet of radius r (0.2 by default;
convex edges rounded, the concave junction filleted, see :mod:`synthetic.parts`),
sampled uniformly with isotropic Gaussian noise.  Each cloud goes through the
service's own analysis (:func:`hks.analyze_points`, default parameters: SPCL,
100 eigenpairs); the HKS is then evaluated at three *large* times common to all
models, ``t = (0.5, 1, 2, 9.21) / lambda_1`` of the exact sharp part (the heat
has spread over the whole part; ``9.21 / lambda_1 = 4 ln10 / lambda_1`` is the
end of the default HKS range, where the signature is nearly flat), and the
points of high HKS are "highlighted".

Thresholds, all scale-free (the HKS tends to 1 / area at large t, and the
fillets change the area):

* ``mean x c``: HKS above c times the model's own mean, c in {1.1, 1.2, 1.3};
* ``pooled qXX``: the HKS times the model's estimated area, above the XX %
  quantile of that quantity pooled over the sharp and the filleted cloud (so
  both models are held to the same absolute bar);
* ``top XX % of range``: above ``max - XX % (max - min)`` of the model's own
  values, what a colour map stretched over each model shows in red (the
  likeliest reading of the paper's figure).

To tell geometry from numerics, the sharp part is also solved exactly: the
cotangent Laplacian of its polycube mesh (:func:`synthetic.parts.union_of_cubes_mesh`)
gives the true HKS, and the highlighted *area fraction* of the mesh is compared
with the highlighted point fraction of the clouds.  Each highlighted point is
classified by where it lies: at a convex or concave corner, on a convex or
concave edge, or on a face (bands of ``r + 0.1`` around the sharp part's
features), and on the small or the big cube.

Run::

    python studies/figure1.py --out docs/img            # full (a few minutes)
    python studies/figure1.py --out /tmp/f1 --quick     # the test's size

Writes ``figure1.png`` (the four panels), ``figure1_where.png`` (where the
highlighted points are), ``figure1.md`` (tables) and ``figure1.json``.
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
from hks.sampling_criterion import sampling_criterion
from synthetic import parts


@dataclass(frozen=True)
class Config:
    densities: tuple[int, ...]
    noises: tuple[float, ...]
    main_n: int
    main_noise: float
    fillet: float
    n_eigenpairs: int
    mesh_edge: float
    # large times as multiples of 1 / lambda_1 of the exact sharp part: the heat has
    # spread over the whole part (diffusion length sqrt(4 t) >= 1.8, the big edge
    # is 2) but the HKS still varies by 20-45 % over the surface; later it is flat
    # 4 ln 10 = 9.21 is the largest default HKS scale, where the signature is nearly flat
    time_factors: tuple[float, ...] = (0.5, 1.0, 2.0, 4 * math.log(10))
    multiples: tuple[float, ...] = (1.1, 1.2, 1.3)
    # "red" on a colour map stretched over the model's own [min, max]: the top part
    range_tops: tuple[float, ...] = (0.2, 0.1)
    quantiles: tuple[float, ...] = (0.9, 0.95, 0.99)
    plot_points: int = 7000


FULL = Config(
    densities=(5000, 10000, 20000),
    noises=(0.0, 0.005, 0.01, 0.02),
    main_n=20000,
    main_noise=0.01,
    fillet=0.2,
    n_eigenpairs=100,
    mesh_edge=1 / 32,
)
QUICK = Config(
    densities=(2500,),
    noises=(0.01,),
    main_n=2500,
    main_noise=0.01,
    fillet=0.2,
    n_eigenpairs=40,
    mesh_edge=1 / 8,
    plot_points=2500,
)
BIG, SMALL = 2.0, 1.0
LOCATIONS = ("convex corner", "concave corner", "convex edge", "concave edge", "face")
HIGHLIGHT_TOP = 0.1  # panels and "where": the top 10 % of each model's own HKS range
MAIN_T = 1  # index into the times of the panels and the "where" analysis (t = 1 / lambda_1)


@dataclass
class Model:
    """One analysed cloud, with everything indexed like the cleaned points."""

    name: str
    n: int
    noise: float
    fillet: float
    sample: parts.PartSample
    points: np.ndarray  # (n, 3) in the part's coordinates
    hks: np.ndarray  # (n, T), times the model's area (dimensionless)
    mass: np.ndarray
    eigenvalues: np.ndarray
    location: np.ndarray  # (n,) index into LOCATIONS
    on_small: np.ndarray  # (n,) bool
    diagnostics: dict[str, Any]
    seconds: float


def classify(
    sample: parts.PartSample, surface: np.ndarray, band: float
) -> tuple[np.ndarray, np.ndarray]:
    """Location class (index into LOCATIONS) and small-cube flag of surface points."""
    dc = sample.corner_distance(surface)
    ic = sample.nearest_corner(surface)
    de, ie = sample.nearest_edge(surface)
    loc = np.full(surface.shape[0], 4)
    edge = de < band
    loc[edge] = np.where(sample.edge_convex[ie[edge]], 2, 3)
    corner = dc < 1.5 * band
    loc[corner] = np.where(sample.corner_convex[ic[corner]], 0, 1)
    return loc, surface[:, 2] > 0.5 * BIG + 1e-9


def analyse(name: str, n: int, noise: float, r: float, times: np.ndarray, cfg: Config) -> Model:
    t0 = time.perf_counter()
    sample = parts.union_of_cubes(
        n, big_edge=BIG, small_edge=SMALL, fillet_radius=r, noise=noise, seed=7
    )
    res = hks.analyze_points(sample.points, hks.AnalysisParams(n_eigenpairs=cfg.n_eigenpairs))
    idx = res.cloud.input_index
    eig = C.Eig(res.eigenvalues, res.eigenvectors, res.mass, 0.0)
    area = float(res.mass.sum())
    h = eig.hks(times) * area
    crit = sampling_criterion(res.cloud.points, spacing=res.diagnostics["spacing"])
    sub = parts.PartSample(
        points=sample.points[idx],
        surface=sample.surface[idx],
        normals=sample.normals[idx],
        kind=sample.kind[idx],
        concave=sample.concave[idx],
        area=sample.area,
        fillet_radius=sample.fillet_radius,
        edges=sample.edges,
        edge_convex=sample.edge_convex,
        corners=sample.corners,
        corner_convex=sample.corner_convex,
    )
    loc, small = classify(sub, sub.surface, r + 0.1)
    diag = {
        "area_estimated": area,
        "area_exact": sample.area,
        "spacing": res.diagnostics["spacing"],
        "solver": res.diagnostics["solver"],
        "criterion": crit.as_dict(),
    }
    return Model(
        name,
        n,
        noise,
        r,
        sub,
        sub.points,
        h,
        res.mass,
        res.eigenvalues,
        loc,
        small,
        diag,
        time.perf_counter() - t0,
    )


@dataclass
class MeshReference:
    verts: np.ndarray
    mass: np.ndarray
    eigenvalues: np.ndarray
    hks: np.ndarray  # times area
    location: np.ndarray
    on_small: np.ndarray


def mesh_reference(cfg: Config) -> tuple[MeshReference, np.ndarray]:
    """Exact sharp part: cotangent Laplacian of the polycube mesh; and the common times."""
    verts, faces = parts.union_of_cubes_mesh(
        big_edge=BIG, small_edge=SMALL, edge_length=cfg.mesh_edge
    )
    L, M = C.cotan_laplacian(verts, faces)
    eig = C.symmetric_eig(L, M, cfg.n_eigenpairs)
    lam1 = float(eig.values[eig.values > 1e-9].min())
    times = np.array(cfg.time_factors) / lam1
    area = float(eig.mass.sum())
    sharp = parts.union_of_cubes(10, big_edge=BIG, small_edge=SMALL)  # for its features
    loc, small = classify(sharp, verts, 0.1)
    return MeshReference(verts, eig.mass, eig.values, eig.hks(times) * area, loc, small), times


def highlight_table(
    models: list[Model], ref: MeshReference | None, times: np.ndarray, cfg: Config
) -> list[dict[str, Any]]:
    """Highlighted counts of the sharp and filleted clouds at each (n, noise)."""
    rows: list[dict[str, Any]] = []
    keys = sorted({(m.n, m.noise) for m in models})
    for n, noise in keys:
        pair = {m.name: m for m in models if m.n == n and m.noise == noise}
        if set(pair) != {"sharp", "filleted"}:
            continue
        for j, t in enumerate(times):
            pooled = np.concatenate([pair["sharp"].hks[:, j], pair["filleted"].hks[:, j]])
            thresholds: list[tuple[str, dict[str, float]]] = []
            for c in cfg.multiples:
                thresholds.append(
                    (f"mean x {c:g}", {k: c * float(m.hks[:, j].mean()) for k, m in pair.items()})
                )
            for q in cfg.quantiles:
                v = float(np.quantile(pooled, q))
                thresholds.append((f"pooled q{round(100 * q)}", {"sharp": v, "filleted": v}))
            for c in cfg.range_tops:
                thresholds.append(
                    (
                        f"top {round(100 * c)} % of range",
                        {
                            k: float(m.hks[:, j].max() - c * np.ptp(m.hks[:, j]))
                            for k, m in pair.items()
                        },
                    )
                )
            for label, thr in thresholds:
                row: dict[str, Any] = {"n": n, "noise": noise, "t": float(t), "threshold": label}
                for k, m in pair.items():
                    sel = m.hks[:, j] > thr[k]
                    row[f"{k}_count"] = int(sel.sum())
                    row[f"{k}_pct"] = 100.0 * float(sel.mean())
                if ref is not None:
                    hr = ref.hks[:, j]
                    if label.startswith("mean"):
                        c = float(label.split("x")[1])
                        bar = c * float(np.average(hr, weights=ref.mass))
                    elif label.startswith("top"):
                        c = float(label.split()[1]) / 100
                        bar = float(hr.max() - c * np.ptp(hr))
                    else:
                        bar = thr["sharp"]
                    row["sharp_exact_pct"] = 100.0 * float(
                        ref.mass[ref.hks[:, j] > bar].sum() / ref.mass.sum()
                    )
                rows.append(row)
    return rows


def _range_top(h: np.ndarray, c: float = HIGHLIGHT_TOP) -> float:
    return float(h.max() - c * np.ptp(h))


def where(
    models: list[Model], ref: MeshReference | None, cfg: Config, times: np.ndarray
) -> list[dict[str, Any]]:
    """Where the highlighted points lie (top 10 % of each model's range), main config."""
    main = {m.name: m for m in models if m.n == cfg.main_n and m.noise == cfg.main_noise}
    j = MAIN_T
    out = []
    entries: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = [
        (k, m.hks[:, j] > _range_top(m.hks[:, j]), np.ones(m.n), m.location, m.on_small)
        for k, m in main.items()
    ]
    if ref is not None:
        h = ref.hks[:, j]
        entries.append(
            ("sharp exact (mesh)", h > _range_top(h), ref.mass, ref.location, ref.on_small)
        )
    for name, sel, w, loc, small in entries:
        tot = float(w[sel].sum())
        row: dict[str, Any] = {
            "model": name,
            "t": float(times[j]),
            "highlighted_pct": 100 * tot / float(w.sum()),
        }
        for i, lname in enumerate(LOCATIONS):
            row[lname] = 100 * float(w[sel & (loc == i)].sum()) / tot if tot else math.nan
        row["on small cube"] = 100 * float(w[sel & small].sum()) / tot if tot else math.nan
        out.append(row)
    return out


def numerics(models: list[Model], ref: MeshReference | None) -> list[dict[str, Any]]:
    """Area bias near edges and eigenvalue error of each cloud (sharp: vs the exact mesh)."""
    rows = []
    for m in models:
        eps = math.sqrt(m.sample.area / m.n)
        de = m.sample.edge_distance()
        near = de < m.fillet + 2 * eps
        far = de > m.fillet + 4 * eps
        expected = m.sample.area / m.n
        row: dict[str, Any] = {
            "model": m.name,
            "n": m.n,
            "noise": m.noise,
            "area_error_pct": 100 * (m.diagnostics["area_estimated"] / m.sample.area - 1),
            "area_bias_edges_pct": 100 * (m.mass[near].mean() / expected - 1),
            "area_bias_faces_pct": 100 * (m.mass[far].mean() / expected - 1),
            "criterion": m.diagnostics["criterion"]["verdict"],
            "eps_cover": m.diagnostics["criterion"]["eps_cover"],
            "rho_min": m.diagnostics["criterion"]["rho_min"],
            "failing_pct": 100 * m.diagnostics["criterion"]["fraction_failing"],
        }
        if ref is not None and m.name == "sharp":
            err = C.relative_eig_error(m.eigenvalues, ref.eigenvalues)
            row["eig_error_1_10_pct"] = 100 * float(err[:10].mean())
            row["eig_bias_1_10_pct"] = 100 * float(
                np.mean(m.eigenvalues[1:11] / ref.eigenvalues[1:11] - 1)
            )
        rows.append(row)
    return rows


def peaks(
    models: list[Model], ref: MeshReference | None, times: np.ndarray, cfg: Config
) -> list[dict[str, Any]]:
    """Top of each model's HKS x area distribution, main density and noise, every time.

    The range thresholds hang on the maximum: a too-high peak at the small cube's
    corners highlights fewer points near the top of the colour scale.
    """
    rows = []
    main = [m for m in models if m.n == cfg.main_n and m.noise == cfg.main_noise]
    for j, t in enumerate(times):
        row: dict[str, Any] = {"t": float(t)}
        for m in main:
            h = m.hks[:, j]
            row[f"{m.name} max"] = float(h.max())
            row[f"{m.name} q99.9"] = float(np.quantile(h, 0.999))
            row[f"{m.name} median"] = float(np.median(h))
        if ref is not None:
            h = ref.hks[:, j]
            row["sharp exact max"] = float(h.max())
            row["sharp exact median"] = float(_weighted_median(h, ref.mass))
        rows.append(row)
    return rows


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cw = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cw, 0.5 * cw[-1])])


def hks_error(models: list[Model], ref: MeshReference, times: np.ndarray) -> list[dict[str, Any]]:
    """Relative HKS error of the sharp clouds against the exact mesh, edges vs faces."""
    rows = []
    for m in models:
        if m.name != "sharp":
            continue
        h_ref = C.interpolate(ref.verts, ref.hks, m.sample.surface)
        rel = np.abs(m.hks - h_ref) / h_ref
        row: dict[str, Any] = {"n": m.n, "noise": m.noise}
        for j, t in enumerate(times):
            for i, lname in enumerate(LOCATIONS):
                sel = m.location == i
                row[f"t={t:.3g} {lname}"] = (
                    100 * float(rel[sel, j].mean()) if sel.any() else math.nan
                )
        rows.append(row)
    return rows


def plot_panels(models: list[Model], cfg: Config, times: np.ndarray, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    main = {m.name: m for m in models if m.n == cfg.main_n and m.noise == cfg.main_noise}
    j = MAIN_T
    fig = plt.figure(figsize=(7.2, 7.4))
    rng = np.random.default_rng(0)
    letters = iter("abcd")
    for row, name in enumerate(("sharp", "filleted")):
        m = main[name]
        pick = rng.permutation(m.n)[: cfg.plot_points]
        p = m.points[pick]
        bar = _range_top(m.hks[:, j])
        hi = m.hks[pick, j] > bar
        for col in range(2):
            ax = fig.add_subplot(2, 2, 2 * row + col + 1, projection="3d")
            if col == 0:
                ax.scatter(
                    p[:, 0], p[:, 1], p[:, 2], s=0.8, c="0.3", depthshade=False, linewidths=0
                )
                title = f"({next(letters)}) {name}, noisy cloud"
            else:
                ax.scatter(
                    p[~hi, 0], p[~hi, 1], p[~hi, 2], s=0.6, c="0.7", depthshade=False, linewidths=0
                )
                ax.scatter(
                    p[hi, 0], p[hi, 1], p[hi, 2], s=2.0, c="red", depthshade=False, linewidths=0
                )
                n_hi = int((m.hks[:, j] > bar).sum())
                title = f"({next(letters)}) {name}: {n_hi} points of high HKS"
            ax.set_title(title, fontsize=9)
            ax.view_init(elev=22, azim=-58)
            lim = 0.5 * BIG + 0.05
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_zlim(-lim, 0.5 * BIG + SMALL + 0.05)
            ax.set_box_aspect((1, 1, 1.5), zoom=1.15)
            ax.set_axis_off()
    fig.suptitle(
        f"n = {cfg.main_n}, noise {cfg.main_noise}, fillet r = {cfg.fillet}; "
        f"red: HKS(t = {times[j]:.3g}) in the top {round(100 * HIGHLIGHT_TOP)} % "
        "of the model's range",
        fontsize=9,
    )
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92, wspace=0, hspace=0.06)
    fig.savefig(out / "figure1.png", dpi=85)
    plt.close(fig)


def plot_where(where_rows: list[dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.0))
    x = np.arange(len(LOCATIONS))
    w = 0.8 / max(len(where_rows), 1)
    for i, row in enumerate(where_rows):
        vals = [row[k] for k in LOCATIONS]
        ax.bar(
            x + (i - (len(where_rows) - 1) / 2) * w,
            vals,
            w,
            label=f"{row['model']} ({row['highlighted_pct']:.1f} % highlighted)",
        )
    ax.set_xticks(x, LOCATIONS)
    ax.set_ylabel("% of the highlighted area")
    ax.set_title(
        f"where the points of high HKS lie (top {round(100 * HIGHLIGHT_TOP)} % of each "
        f"model's range, t = {where_rows[0]['t']:.3g})",
        fontsize=9,
    )
    ax.legend(fontsize=7)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "figure1_where.png", dpi=90)
    plt.close(fig)


def run(cfg: Config, out: Path, *, log: bool = True) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    ref, times = mesh_reference(cfg)
    if log:
        print(
            f"exact sharp part: {ref.verts.shape[0]} mesh vertices, lambda_1..3 = "
            f"{np.round(ref.eigenvalues[1:4], 4)}; large times {np.round(times, 4)}",
            flush=True,
        )
    combos = sorted(
        {(n, cfg.main_noise) for n in cfg.densities} | {(cfg.main_n, s) for s in cfg.noises}
    )
    models: list[Model] = []
    for n, noise in combos:
        for name, r in (("sharp", 0.0), ("filleted", cfg.fillet)):
            m = analyse(name, n, noise, r, times, cfg)
            models.append(m)
            if log:
                c = m.diagnostics["criterion"]
                print(
                    f"  {name:9s} n={n:<6} noise={noise:<6} {m.seconds:5.1f}s "
                    f"area {m.diagnostics['area_estimated']:.3f}/{m.sample.area:.3f} "
                    f"criterion {c['verdict']} (eps {c['eps_cover']:.3g}, rho_min "
                    f"{c['rho_min'] if c['rho_min'] is None else round(c['rho_min'], 3)})",
                    flush=True,
                )
    hl = highlight_table(models, ref, times, cfg)
    wh = where(models, ref, cfg, times)
    nu = numerics(models, ref)
    he = hks_error(models, ref, times)
    pk = peaks(models, ref, times, cfg)
    plot_panels(models, cfg, times, out)
    plot_where(wh, out)
    md = report(hl, wh, nu, he, pk, cfg, times)
    (out / "figure1.md").write_text(md)
    result = {
        "config": cfg.__dict__,
        "times": times.tolist(),
        "highlighted": hl,
        "where": wh,
        "numerics": nu,
        "hks_error": he,
        "peaks": pk,
        "models": [
            {"name": m.name, "n": m.n, "noise": m.noise, "seconds": m.seconds, **m.diagnostics}
            for m in models
        ],
        "seconds": time.perf_counter() - t_start,
    }
    C.write_json(out / "figure1.json", C.clean_floats(result))
    if log:
        print(md)
        print(f"total {result['seconds']:.0f} s; wrote {out}/figure1.{{png,md,json}}")
    return result


def report(
    hl: list[dict[str, Any]],
    wh: list[dict[str, Any]],
    nu: list[dict[str, Any]],
    he: list[dict[str, Any]],
    pk: list[dict[str, Any]],
    cfg: Config,
    times: np.ndarray,
) -> str:
    md = ["# Figure 1 of the seed paper, measured (generated by studies/figure1.py)\n"]
    md.append(
        f"Large times (common to all models): {', '.join(f'{t:.4g}' for t in times)}; "
        f"fillet r = {cfg.fillet}; panels and 'where' at t = {times[MAIN_T]:.4g}.\n"
    )
    main_t = float(times[MAIN_T])
    md.append(
        f"## Highlighted points, main configuration (n = {cfg.main_n}, "
        f"noise {cfg.main_noise}), every time and threshold\n"
    )
    cols = [
        "t",
        "threshold",
        "sharp_count",
        "filleted_count",
        "sharp_pct",
        "filleted_pct",
        "sharp_exact_pct",
    ]
    md.append(
        C.markdown_table(
            [r for r in hl if r["n"] == cfg.main_n and r["noise"] == cfg.main_noise], cols
        )
    )
    md.append(f"## Highlighted points over densities and noise levels (t = {main_t:.4g})\n")
    cols = [
        "n",
        "noise",
        "threshold",
        "sharp_count",
        "filleted_count",
        "sharp_pct",
        "filleted_pct",
        "sharp_exact_pct",
    ]
    md.append(C.markdown_table([r for r in hl if math.isclose(r["t"], main_t)], cols))
    md.append(
        f"## Where the highlighted points lie (top {round(100 * HIGHLIGHT_TOP)} % of each "
        "model's range), % of the highlighted area\n"
    )
    md.append(C.markdown_table(wh))
    md.append(
        "## Numerics: PCL areas near edges, eigenvalues (sharp vs the exact mesh), criterion\n"
    )
    md.append(C.markdown_table(nu))
    md.append("## HKS error of the sharp clouds against the exact mesh, by location (%)\n")
    md.append(C.markdown_table(he))
    md.append(f"## Top of the HKS x area distribution (n = {cfg.main_n}, noise {cfg.main_noise})\n")
    md.append(C.markdown_table(pk))
    return "\n".join(md)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    ap.add_argument("--quick", action="store_true", help="the reduced version the tests run")
    args = ap.parse_args(argv)
    run(QUICK if args.quick else FULL, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
