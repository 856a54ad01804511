"""Time and peak memory of ``compute_operators`` (k = 128) against the reference pipeline.

    python benchmarks/operators.py [--json PATH] [--quick] [--threads 1] [--baseline-max-v 60000]

Cases: ~1k (the 845-vertex SFM reference face), FLAME_sample (5,023), BIWI (23,370), the raw
47k head scan (after dropping its unreferenced vertices; cotan, like the baseline, although
``method="auto"`` would pick the robust Laplacian for its non-manifold edges) and the 134k statue
(from ``../shared`` or ``$SCANTALK_SHARED``; icospheres of similar sizes when it is absent).

Every measurement runs in a fresh subprocess with single-threaded BLAS (``--threads``), so the
peak RSS (``os.wait4`` -> ``ru_maxrss``) is that case's own:

* ``ours_s``: ``scantalk.geometry.operators.compute_operators`` cold (no cache), best of 5 runs
  up to 10k vertices, 3 up to 30k, 1 above; after a warm-up on a tiny mesh so that imports are
  excluded. ``ours_cpu_s`` is the mean CPU time per run (robust to other load on the machine).
  The baseline gets exactly the same treatment (its own warm-up on the tiny mesh, the same
  number of runs, best wall time, mean CPU time).
* ``cache_hit_s``: median of 5 ``OperatorCache.get`` hits on the entry written by that run.
* ``baseline_s``: the same operators computed the way the reference does (potpourri3d cotan
  Laplacian and vertex areas, per-vertex Python loop for the gradients, ``eigsh(L + 1e-8 I, k,
  M, sigma=1e-8)`` with its retry loop), skipped (null) above ``--baseline-max-v`` vertices.
* ``peak_rss_mb``: peak RSS of the ``ours`` worker (mesh + compute + cache); ``rss_before_mb``
  is its RSS just before the cold compute, so ``peak - before`` is the operator's own memory.

JSON: ``{"cases": [{"mesh", "vertices", "ours_s", "baseline_s", "cache_hit_s", "peak_rss_mb",
...}, ...], "machine": {...}}``.

``--report JSON`` prints the README's operators section (table and targets, met or missed as the
numbers say) from a saved run; the README's table is that output.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and "--worker" in sys.argv:
    # Pin BLAS before numpy is imported (the parent also passes these variables).
    _threads = os.environ.get("OPENBLAS_NUM_THREADS", "1")
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        os.environ.setdefault(_var, _threads)

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    WorkerError,
    best_of,
    format_table,
    peak_rss_mb,
    rss_mb,
    run_worker,
    print_report,
    save_json,
)

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", ROOT.parent / "shared"))

# name -> (path under ../shared, icosphere subdivisions used when ../shared is absent, method)
CASES: dict[str, tuple[str, int, str]] = {
    "sfm_reference_845": ("data/meshes/other_topologies/sfm_reference_845.obj", 3, "auto"),
    "FLAME_sample": ("data/meshes/flame/FLAME_sample.ply", 4, "auto"),
    "BIWI_23k": ("data/meshes/biwi_full/BIWI.ply", 5, "auto"),
    "head_scan_47k": ("data/meshes/scans/head_scan_47k.obj", 6, "cotan"),
    "igea_statue_134k": ("data/meshes/scans/igea_statue_134k.ply", 7, "auto"),
}
QUICK = ("sfm_reference_845", "FLAME_sample", "BIWI_23k")
K_EIG = 128

#: the README's targets: FLAME cold (s), speed-up over the baseline (every mesh), FLAME cache hit (s), 134k cold (s)
TARGET_FLAME_S = 0.5
TARGET_SPEEDUP = 3.0
TARGET_CACHE_S = 0.05
TARGET_134K_S = 30.0


def repeats_for(num_vertices: int) -> int:
    """Runs per measurement (best wall time is kept), the same for ours and the baseline."""
    return 5 if num_vertices <= 10_000 else (3 if num_vertices <= 30_000 else 1)


# ------------------------------------------------------------------------------------ meshes


def load_case(name: str):
    """(vertices (V,3) f64, faces (F,3) i64, label) of a case; unreferenced vertices dropped."""
    import numpy as np

    rel, subdiv, _ = CASES[name]
    path = SHARED / rel
    if path.exists():
        try:
            from scantalk.geometry.io import read_mesh

            mesh = read_mesh(path)
            v, f = mesh.vertices, mesh.faces
        except Exception:  # noqa: BLE001 - fall back to trimesh while io is in flux
            import trimesh

            m = trimesh.load(path, process=False, force="mesh")
            v, f = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
        label = rel
    else:
        import trimesh

        m = trimesh.creation.icosphere(subdivisions=subdiv, radius=0.1)
        v, f = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
        label = f"icosphere({subdiv}) (../shared absent)"
    used = np.zeros(v.shape[0], dtype=bool)
    used[f.reshape(-1)] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        v, f = v[used], remap[f]
    return np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64), label


# ----------------------------------------------------------------------------- the baseline


def reference_operators(v, f, k: int = K_EIG) -> dict[str, Any]:
    """The operators computed the way the reference pipeline does (for timing only)."""
    import numpy as np
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    from scantalk.geometry.operators import cotan_laplacian, tangent_frames, vertex_mass, vertex_normals

    V = v.shape[0]
    eps = 1e-8
    timings: dict[str, float] = {}
    t = time.perf_counter()
    try:
        import potpourri3d as pp3d

        L = pp3d.cotan_laplacian(v, f, denom_eps=1e-10)
        mass = pp3d.vertex_areas(v, f)
        mass = mass + eps * np.mean(mass)
    except Exception:  # noqa: BLE001 - non-manifold scan: same matrices, built with numpy
        L = cotan_laplacian(v, f)
        mass = vertex_mass(v, f)
    timings["laplacian"] = time.perf_counter() - t
    t = time.perf_counter()
    normals, _ = vertex_normals(v, f)
    frames = tangent_frames(normals)
    timings["frames"] = time.perf_counter() - t
    # gradient: the reference's per-vertex Python loop
    t = time.perf_counter()
    coo = sp.coo_matrix(L)
    rows, cols = coo.row, coo.col
    outgoing: list[list[int]] = [[] for _ in range(V)]
    for e in range(rows.shape[0]):
        if rows[e] != cols[e]:
            outgoing[rows[e]].append(e)
    r_i, c_i, vals = [], [], []
    for i in range(V):
        nb = outgoing[i]
        n = len(nb)
        lhs = np.zeros((n, 2))
        rhs = np.zeros((n, n + 1))
        lookup = [i]
        for a, e in enumerate(nb):
            j = cols[e]
            lookup.append(j)
            ev = v[j] - v[i]
            lhs[a] = (ev @ frames[i, 0], ev @ frames[i, 1])
            rhs[a, 0] = -1.0
            rhs[a, a + 1] = 1.0
        lhs_inv = np.linalg.inv(lhs.T @ lhs + 1e-5 * np.identity(2)) @ lhs.T
        sol = lhs_inv @ rhs
        coefs = sol[0] + 1j * sol[1]
        for a in range(n + 1):
            r_i.append(i)
            c_i.append(lookup[a])
            vals.append(coefs[a])
    G = sp.coo_matrix((np.array(vals), (np.array(r_i), np.array(c_i))), shape=(V, V)).tocsc()
    timings["gradient"] = time.perf_counter() - t
    t = time.perf_counter()
    L_eigsh = (L + sp.identity(V) * eps).tocsc()
    M = sp.diags(mass)
    failcount = 0
    while True:
        try:
            evals, evecs = sla.eigsh(L_eigsh, k=k, M=M, sigma=eps)
            evals = np.clip(evals, 0.0, None)
            break
        except Exception:  # noqa: BLE001 - the reference's retry loop
            if failcount > 3:
                raise
            failcount += 1
            L_eigsh = L_eigsh + sp.identity(V) * (eps * 10**failcount)
    timings["eigen"] = time.perf_counter() - t
    gx = np.real(G).astype(np.float32)
    gy = np.imag(G).astype(np.float32)
    L32 = sp.csr_matrix(L).astype(np.float32)
    return {"timings": timings, "evals": evals, "evecs": evecs, "mass": mass, "gx": gx, "gy": gy, "L": L32}


# ------------------------------------------------------------------------------------ workers


def worker(name: str, variant: str) -> dict[str, Any]:
    import numpy as np

    from scantalk.geometry.cache import OperatorCache
    from scantalk.geometry.operators import compute_operators

    v, f, label = load_case(name)
    method = CASES[name][2]
    # warm-up (imports, lazy library loading) on a tiny mesh, with the variant that is measured
    import trimesh

    tiny = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    tv, tf = np.asarray(tiny.vertices, dtype=np.float64), np.asarray(tiny.faces, dtype=np.int64)
    if variant == "ours":
        compute_operators(tv, tf, 16)
    else:
        reference_operators(tv, tf, k=16)
    out: dict[str, Any] = {"mesh": name, "source": label, "vertices": int(v.shape[0]), "faces": int(f.shape[0])}
    repeats = repeats_for(int(v.shape[0]))
    out["repeats"] = repeats
    if variant == "ours":
        out["rss_before_mb"] = round(rss_mb(), 1)
        cpu0 = time.process_time()
        best, runs, ops = best_of(lambda: compute_operators(v, f, K_EIG, method=method), repeats)
        out["ours_cpu_s"] = (time.process_time() - cpu0) / repeats
        out["ours_s"] = best
        out["ours_runs_s"] = runs
        out["method"] = ops.method
        out["solver"] = ops.report["eigen"].get("solver")
        out["krylov_dim"] = ops.report["eigen"].get("krylov_dim")
        out["stage_s"] = {k: round(x, 4) for k, x in ops.report["timings_s"].items()}
        out["compute_peak_rss_mb"] = round(peak_rss_mb(), 1)
        with tempfile.TemporaryDirectory() as tmp:
            cache = OperatorCache(tmp)
            entry = cache.put(v, f, ops, K_EIG, method=method)
            hits = []
            for _ in range(5):
                t = time.perf_counter()
                hit = cache.get(v, f, K_EIG, method=method)
                hits.append(time.perf_counter() - t)
            assert hit.report.get("cache", {}).get("hit") is True
            out["cache_hit_s"] = sorted(hits)[len(hits) // 2]
            out["cache_entry_mb"] = round(os.path.getsize(entry) / 2**20, 2)
    else:
        cpu0 = time.process_time()
        out["baseline_s"], out["baseline_runs_s"], ref = best_of(lambda: reference_operators(v, f), repeats)
        out["baseline_cpu_s"] = (time.process_time() - cpu0) / repeats
        out["baseline_stage_s"] = {k: round(x, 4) for k, x in ref["timings"].items()}
        if v.shape[0] <= 30_000:
            # same operators? (eigenvalues relative to max, projector on a random signal, gradients)
            ops = compute_operators(v, f, K_EIG, method="cotan")
            x = np.random.default_rng(0).standard_normal((v.shape[0], 4))
            p_ref = ref["evecs"] @ (ref["evecs"].T @ (ref["mass"][:, None] * x))
            p_us = ops.evecs @ (ops.evecs.T @ (ops.mass[:, None] * x))
            out["agree"] = {
                "evals": float(np.abs(ops.evals - ref["evals"]).max() / ref["evals"].max()),
                "projection": float(np.abs(p_us - p_ref).max() / np.abs(p_ref).max()),
                "grad_x": float(abs(ops.grad_x - ref["gx"]).max() / abs(ref["gx"]).max()),
                "grad_y": float(abs(ops.grad_y - ref["gy"]).max() / abs(ref["gy"]).max()),
            }
    return out


# ------------------------------------------------------------------------------------- report

LABELS = {"sfm_reference_845": "SFM reference", "FLAME_sample": "FLAME_sample", "BIWI_23k": "BIWI (full)",
          "head_scan_47k": "raw head scan", "igea_statue_134k": "Igea statue"}


def _verdict(ok: bool) -> str:
    return "met" if ok else "missed"


def report(result: dict[str, Any]) -> str:
    """The README's operators table and target verdicts, from a saved ``--json`` result."""
    rows = {c["mesh"]: c for c in result["cases"]}
    lines = [
        "| mesh | V | ours s (CPU s) | baseline s (CPU s) | speed-up wall / CPU | cache hit | peak RSS |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, c in rows.items():
        base = (f"{c['baseline_s']:.3g} ({c['baseline_cpu_s']:.3g})" if c.get("baseline_s") else "not run")
        speed = f"{c['speedup']:.1f}x / {c['cpu_speedup']:.1f}x" if c.get("speedup") else "-"
        lines.append(
            f"| {LABELS.get(name, name)} | {c['vertices']:,} | {c['ours_s']:.3g} ({c['ours_cpu_s']:.3g}) | {base} | "
            f"{speed} | {c['cache_hit_s'] * 1e3:.0f} ms | {c['peak_rss_mb']:,.0f} MB |"
        )
    targets = []
    if "FLAME_sample" in rows:
        c = rows["FLAME_sample"]
        targets.append(f"FLAME under {TARGET_FLAME_S} s cold: {_verdict(c['ours_s'] < TARGET_FLAME_S)} "
                       f"({c['ours_s']:.2f} s wall, {c['ours_cpu_s']:.2f} s CPU)")
    speeds = [(c["speedup"], c["cpu_speedup"]) for c in rows.values() if c.get("speedup")]
    if speeds:
        lo = min(w for w, _ in speeds)
        targets.append(f"at least {TARGET_SPEEDUP:g}x the baseline on every mesh: {_verdict(lo >= TARGET_SPEEDUP)} "
                       f"(wall {lo:.1f}x-{max(w for w, _ in speeds):.1f}x, CPU "
                       f"{min(c for _, c in speeds):.1f}x-{max(c for _, c in speeds):.1f}x)")
    if "FLAME_sample" in rows:
        hit = rows["FLAME_sample"]["cache_hit_s"]
        targets.append(f"FLAME under {TARGET_CACHE_S * 1e3:.0f} ms from cache: {_verdict(hit < TARGET_CACHE_S)} "
                       f"({hit * 1e3:.0f} ms)")
    if "igea_statue_134k" in rows:
        c = rows["igea_statue_134k"]
        targets.append(f"134k under {TARGET_134K_S:g} s: {_verdict(c['ours_s'] < TARGET_134K_S)} "
                       f"({c['ours_s']:.1f} s wall, {c['ours_cpu_s']:.1f} s CPU)")
    load = result.get("machine", {})
    start, end = load.get("load_average_at_start", [float("nan")])[0], load.get("load_average_at_end", [float("nan")])[0]
    lines += ["", "Targets (wall time decides): " + "; ".join(targets) + ".",
              f"Load average {start:.1f} at the start, {end:.1f} at the end (1 min; {load.get('cpu_count')} cores)."]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------- parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}")
    ap.add_argument("--threads", type=int, default=1, help="BLAS threads per worker (default 1)")
    ap.add_argument("--baseline-max-v", type=int, default=60_000, help="skip the baseline above this V")
    ap.add_argument("--cases", nargs="*", choices=sorted(CASES), help="run only these cases")
    ap.add_argument("--worker", nargs=2, metavar=("CASE", "VARIANT"), help=argparse.SUPPRESS)
    ap.add_argument("--report", type=Path, metavar="JSON", help="print the README section of a saved run and exit")
    ap.add_argument("--update-readme", action="store_true", help="with --report: write it into README.md")
    args = ap.parse_args(argv)

    if args.report:
        return print_report(args.report, report, "operators-benchmark", update=args.update_readme)
    load_at_start = list(os.getloadavg())

    if args.worker:
        print(json.dumps(worker(args.worker[0], args.worker[1])), flush=True)
        return 0

    names = args.cases or (list(QUICK) if args.quick else list(CASES))
    rows: list[dict[str, Any]] = []
    for name in names:
        try:
            ours, peak = run_worker(__file__, ["--worker", name, "ours"], threads=args.threads, timeout_s=900)
        except WorkerError as exc:
            print(f"[{name}] ours failed: {exc}", file=sys.stderr)
            continue
        ours["peak_rss_mb"] = round(peak, 1)
        ours["baseline_s"] = None
        if ours["vertices"] <= args.baseline_max_v:
            try:
                base, base_peak = run_worker(
                    __file__, ["--worker", name, "baseline"], threads=args.threads, timeout_s=900
                )
                ours["baseline_s"] = base["baseline_s"]
                ours["baseline_cpu_s"] = base["baseline_cpu_s"]
                ours["baseline_runs_s"] = base["baseline_runs_s"]
                ours["baseline_stage_s"] = base["baseline_stage_s"]
                ours["baseline_peak_rss_mb"] = round(base_peak, 1)
                if "agree" in base:
                    ours["agree"] = base["agree"]
            except WorkerError as exc:
                print(f"[{name}] baseline failed: {exc}", file=sys.stderr)
        if ours["baseline_s"]:
            ours["speedup"] = ours["baseline_s"] / ours["ours_s"]
            ours["cpu_speedup"] = ours["baseline_cpu_s"] / ours["ours_cpu_s"]
        ours["cache_hit_ms"] = ours["cache_hit_s"] * 1e3
        rows.append(ours)
        print(
            f"[{name}] V={ours['vertices']} ours {ours['ours_s']:.3f} s (cpu {ours['ours_cpu_s']:.3f}), "
            f"baseline {ours['baseline_s'] if ours['baseline_s'] is not None else '-'}, "
            f"cache {ours['cache_hit_ms']:.1f} ms, peak {ours['peak_rss_mb']:.0f} MB",
            file=sys.stderr,
            flush=True,
        )

    columns = [
        ("mesh", "mesh", ""),
        ("vertices", "V", "d"),
        ("method", "method", ""),
        ("solver", "solver", ""),
        ("ours_s", "ours s", ".3f"),
        ("ours_cpu_s", "ours cpu s", ".3f"),
        ("baseline_s", "baseline s", ".3f"),
        ("baseline_cpu_s", "baseline cpu s", ".3f"),
        ("speedup", "speedup", ".1f"),
        ("cpu_speedup", "cpu speedup", ".1f"),
        ("cache_hit_ms", "cache hit ms", ".1f"),
        ("rss_before_mb", "RSS before MB", ".0f"),
        ("peak_rss_mb", "peak RSS MB", ".0f"),
    ]
    print(format_table(rows, columns))
    result = {
        "cases": rows,
        "k_eig": K_EIG,
        "threads": args.threads,
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "load_average_at_start": load_at_start,
            "load_average_at_end": list(os.getloadavg()),
        },
    }
    if args.json:
        save_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
