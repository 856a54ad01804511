"""Inference / training cost of the ScanTalk network, ours vs the published dense decoder.

    python benchmarks/model.py [--json PATH] [--quick]

Cases (each in its own subprocess, so peak RSS is clean; 3 s of audio = 89 frames at 30 fps):

* FLAME_sample (5,023 v) and thanos (10,229 v), 1 and 2 torch threads: inference time and peak
  RSS of our model (HuBERT-base-sized audio encoder with random weights, no download; operators
  precomputed, not timed), on the 5k mesh also of the embedded default model (Whisper tiny.en) and
  of a baseline that evaluates the SAME weights the published way (decoder with dense (T, V, V) operators broadcast over the frames, README of the
  parity vectors, section 2); a training step (forward + backward, decoder activation checkpointing).
* the 47k-vertex raw head scan: repair (drop debris / unreferenced vertices) + operators + inference.

Ours, the default model and the dense baseline all get the same warm-up (a 0.5 s run) and the
best of the same number of repetitions (2). Also reports the arithmetic floor: the decoder's FLOPs per frame (``DiffusionNet.flops_per_item``)
and the time it would take at the measured SGEMM rate of this machine.

JSON: ``{"cases": [{"mesh", "vertices", "frames", "threads", "ours_s", "baseline_s",
"ours_peak_rss_mb", "baseline_peak_rss_mb", ...extra timings}], "floor_gflop_per_frame", ...}``.
``--quick``: the 5k mesh on one thread only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_report, save_json  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", REPO.parent / "shared"))
MESHES = {
    "FLAME_sample": SHARED / "data/meshes/flame/FLAME_sample.ply",
    "thanos": SHARED / "data/meshes/other_topologies/thanos.ply",
    "head_scan_47k": SHARED / "data/meshes/scans/head_scan_47k.obj",
}
AUDIO_SECONDS = 3.0
SAMPLE_RATE = 16000
FPS = 30.0


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass


def _waveform(seconds: float):
    import torch

    g = torch.Generator().manual_seed(0)
    n = int(seconds * SAMPLE_RATE)
    t = torch.arange(n) / SAMPLE_RATE
    env = 0.5 * (1 + torch.sin(2 * torch.pi * 3.0 * t))
    return (0.3 * env * torch.randn(n, generator=g)).float()


def _load_mesh(name: str) -> tuple[Any, Any, dict[str, Any]]:
    """(vertices (V,3) f64, faces, info) of a benchmark mesh; the raw scan is repaired first."""
    from scantalk.geometry.io import read_mesh

    mesh = read_mesh(MESHES[name])
    info: dict[str, Any] = {"input_vertices": int(mesh.vertices.shape[0])}
    if name == "head_scan_47k":
        t = time.perf_counter()
        try:
            from scantalk.geometry.repair import repair_mesh

            res = repair_mesh(mesh)
            mesh = res.mesh
        except ImportError:  # pragma: no cover - fallback: drop unreferenced vertices only
            import numpy as np

            from scantalk.geometry.mesh import Mesh

            used = np.unique(mesh.faces)
            remap = -np.ones(mesh.vertices.shape[0], dtype=np.int64)
            remap[used] = np.arange(used.size)
            mesh = Mesh(mesh.vertices[used], remap[mesh.faces])
        info["repair_s"] = time.perf_counter() - t
    return mesh.vertices, mesh.faces, info


def _operators(verts, faces, k: int = 128):
    from scantalk.geometry.operators import compute_operators
    from scantalk.nn.diffusion_net import TorchOperators

    t = time.perf_counter()
    surf = compute_operators(verts, faces, k_eig=k)
    ops_s = time.perf_counter() - t
    return surf, TorchOperators.from_surface(surf), ops_s


class _Surf:
    """The SurfaceOperators fields the benchmark needs, reloaded from the parent's npz."""

    def __init__(self, path: str) -> None:
        import numpy as np
        import scipy.sparse as sp

        d = np.load(path)
        self.verts, self.faces = d["verts"], d["faces"]
        self.mass, self.evals, self.evecs = d["mass"], d["evals"], d["evecs"]
        n = self.mass.shape[0]
        self.grad_x = sp.csr_matrix((d["gx_data"], d["gx_indices"], d["gx_indptr"]), shape=(n, n))
        self.grad_y = sp.csr_matrix((d["gy_data"], d["gy_indices"], d["gy_indptr"]), shape=(n, n))


def _prepare_mesh(name: str, path: Path) -> dict[str, Any]:
    """Read (and for the scan, repair) a mesh, compute its operators once, save them for the children."""
    import numpy as np

    verts, faces, info = _load_mesh(name)
    surf, _, ops_s = _operators(verts, faces)
    gx, gy = surf.grad_x.tocsr(), surf.grad_y.tocsr()
    np.savez(path, verts=verts, faces=faces, mass=surf.mass, evals=surf.evals, evecs=surf.evecs,
             gx_data=gx.data, gx_indices=gx.indices, gx_indptr=gx.indptr,
             gy_data=gy.data, gy_indices=gy.indices, gy_indptr=gy.indptr)
    return {**info, "operators_s": ops_s, "nnz_grad": int(gx.nnz), "vertices": int(verts.shape[0])}


def _model(checkpoint_decoder: bool = False):
    """Our default ScanTalk (HuBERT-base architecture from transformers' HubertConfig defaults), random weights."""
    import torch

    from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig

    torch.manual_seed(0)
    model = ScanTalk(ScanTalkConfig(checkpoint_decoder=checkpoint_decoder))
    with torch.no_grad():  # non-trivial decoder output and diffusion times (the reference starts at 0 / 1e-8)
        g = torch.Generator().manual_seed(1)
        for p in (model.decoder.last_lin.weight, model.decoder.last_lin.bias):
            p.copy_(1e-3 * torch.randn(p.shape, generator=g))
        for blk in (*model.encoder.blocks, *model.decoder.blocks):
            t = blk.diffusion.diffusion_time
            t.copy_(torch.exp(torch.empty(t.shape).uniform_(-9.2, -4.6, generator=g)))
    return model


def _dense_reference_decode(decoder, geometry, latent, surf):
    """The published decoder semantics: concat input (T, V, 2h) and dense (T, V, V) operators, per frame batch."""
    import torch

    t_frames, v = latent.shape[0], geometry.shape[0]
    f32 = torch.float32
    mass = torch.from_numpy(surf.mass).to(f32).expand(t_frames, v)
    evecs = torch.from_numpy(surf.evecs).to(f32).expand(t_frames, v, surf.evecs.shape[1])
    evals = torch.from_numpy(surf.evals).to(f32).expand(t_frames, surf.evals.shape[0])
    gx = torch.from_numpy(surf.grad_x.toarray()).to(f32).expand(t_frames, v, v)  # the published densification
    gy = torch.from_numpy(surf.grad_y.toarray()).to(f32).expand(t_frames, v, v)
    x = torch.cat([geometry[None].expand(t_frames, v, -1), latent[:, None].expand(t_frames, v, -1)], -1)
    x = decoder.first_lin(x)
    for blk in decoder.blocks:
        t = torch.clamp(blk.diffusion.diffusion_time, min=1e-8)
        spec = evecs.transpose(1, 2) @ (x * mass[..., None])
        x_dif = evecs @ (torch.exp(-evals[..., None] * t) * spec)
        gxv, gyv = gx @ x_dif, gy @ x_dif
        gfm = blk.gradient_features
        bre = gfm.A_re(gxv) - gfm.A_im(gyv)
        bim = gfm.A_re(gyv) + gfm.A_im(gxv)
        gf = torch.tanh(gxv * bre + gyv * bim)
        x = x + blk.mlp(torch.cat([x, x_dif, gf], -1))
    return decoder.last_lin(x)


_LAST_CPU = [0.0]  # best CPU time (this process) of the last _best call


def _best(fn, repeats: int) -> tuple[float, Any]:
    """(best wall time, last output); the best CPU time goes to ``_LAST_CPU`` (robust to a loaded machine:
    a descheduled process loses wall time, not CPU time)."""
    best, best_cpu, out = float("inf"), float("inf"), None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t)
        best_cpu = min(best_cpu, time.process_time() - c)
    _LAST_CPU[0] = best_cpu
    return best, out


# ------------------------------------------------------------------------------------------------
# child processes


def run_case(spec: dict[str, Any]) -> dict[str, Any]:
    """One measurement in this (fresh) process; returns a JSON-able dict."""
    _set_threads(int(spec["threads"]))
    import torch

    from scantalk.frames import num_frames
    from scantalk.nn.diffusion_net import TorchOperators

    surf = _Surf(spec["operators"])
    ops = TorchOperators.from_surface(surf)
    tmpl = torch.from_numpy(surf.verts).float()
    wav = _waveform(AUDIO_SECONDS)
    frames = num_frames(wav.shape[0], FPS)
    res: dict[str, Any] = {"vertices": int(tmpl.shape[0]), "frames": frames}
    kind = spec["kind"]
    repeats = int(spec.get("repeats", 1))
    if kind == "ours":
        model = _model().eval()
        model.predict(tmpl, wav[:8000], ops, fps=FPS)  # warm-up (library init, allocator)
        res["ours_s"], out = _best(lambda: model.predict(tmpl, wav, ops, fps=FPS), repeats)
        res["ours_cpu_s"] = _LAST_CPU[0]
        with torch.no_grad():
            res["audio_s"], lat = _best(lambda: model.encode_audio(wav[None], frames)[0], 1)
            res["encoder_s"], geom = _best(lambda: model.encode_mesh(tmpl, ops), 1)
            res["decoder_s"], _ = _best(lambda: model.decode(geom, lat, ops), repeats)
            res["decoder_cpu_s"] = _LAST_CPU[0]
        res["decoder_ms_per_frame"] = 1e3 * res["decoder_s"] / frames
        res["output_finite"] = bool(torch.isfinite(out).all())
        res["ours_peak_rss_mb"] = _peak_rss_mb()
    elif kind == "baseline":
        model = _model().eval()
        with torch.no_grad():
            def baseline():
                lat = model.encode_audio(wav[None], frames)[0]
                geom = model.encode_mesh(tmpl, ops)
                disp = _dense_reference_decode(model.decoder, geom, lat, surf)
                return tmpl[None] + disp, (geom, lat, disp)

            # the same warm-up and repetitions as ours (a short run first, then best of `repeats`)
            _dense_reference_decode(model.decoder, model.encode_mesh(tmpl, ops),
                                    model.encode_audio(wav[None, :8000], 8)[0], surf)
            res["baseline_s"], (out, (geom, lat, d_ref)) = _best(baseline, repeats)
            res["baseline_cpu_s"] = _LAST_CPU[0]
            d_ours = model.decode(geom, lat, ops)  # displacements compared before adding the template
            res["baseline_vs_ours_max_rel_diff"] = float((d_ref - d_ours).abs().max() / d_ref.abs().max())
        res["baseline_peak_rss_mb"] = _peak_rss_mb()
    elif kind == "default":
        from scantalk.assets import default_model_path
        from scantalk.nn.checkpoint import load_model

        model = load_model(default_model_path())  # Whisper tiny.en (our encoder) + the shipped weights
        model.predict(tmpl, wav[:8000], ops, fps=FPS)  # warm-up
        res["default_s"], out = _best(lambda: model.predict(tmpl, wav, ops, fps=FPS), repeats)
        res["default_cpu_s"] = _LAST_CPU[0]
        with torch.no_grad():  # where the default model's time goes (Whisper: a padded 30 s window)
            res["default_audio_s"], lat = _best(lambda: model.encode_audio(wav[None], frames)[0], repeats)
            geom = model.encode_mesh(tmpl, ops)
            res["default_decoder_s"], _ = _best(lambda: model.decode(geom, lat, ops), repeats)
        res["default_peak_rss_mb"] = _peak_rss_mb()
        res["default_output_finite"] = bool(torch.isfinite(out).all())
    elif kind == "train":
        model = _model(checkpoint_decoder=True).train()
        target = tmpl[None].expand(frames, -1, -1) + 1e-3

        def step():
            model.zero_grad(set_to_none=True)
            loss = (model(tmpl, wav, ops, frames) - target).square().mean()
            loss.backward()
            return float(loss.detach())

        model(tmpl, wav[:8000], ops, 12).square().mean().backward()  # warm-up
        res["train_step_s"], _ = _best(step, repeats)
        res["train_peak_rss_mb"] = _peak_rss_mb()
    else:
        raise ValueError(kind)
    return res


def _child(spec: dict[str, Any]) -> dict[str, Any]:
    env = {**os.environ, "OMP_NUM_THREADS": str(spec["threads"]), "MKL_NUM_THREADS": str(spec["threads"]),
           "OPENBLAS_NUM_THREADS": str(spec["threads"]), "PYTHONWARNINGS": "ignore"}
    if int(spec["threads"]) > 1:
        # On a shared machine, spinning OpenMP workers wait for a descheduled peer at every parallel
        # region (measured here: 281 vs 42 ms per decoder frame at 2 threads under load 4).
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--case", json.dumps(spec)]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(REPO))
    if proc.returncode != 0:
        raise RuntimeError(f"case {spec} failed:\n{proc.stderr[-4000:]}")
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")][-1]
    out = json.loads(line)
    out["wall_s"] = time.perf_counter() - t
    return out


def _sgemm_gflops(threads: int) -> float:
    _set_threads(threads)
    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    best, _ = _best(lambda: a @ b, 3)
    return 2 * 2048**3 / best / 1e9


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--quick", action="store_true", help="5k mesh, one thread only")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--report", type=Path, help="print the README section of a saved run and exit")
    ap.add_argument("--update-readme", action="store_true", help="with --report: write it into README.md")
    args = ap.parse_args(argv)
    if args.report:
        return print_report(args.report, render, "model-benchmark", update=args.update_readme)
    if args.case:
        print(json.dumps(run_case(json.loads(args.case))))
        return 0
    missing = [str(p) for p in MESHES.values() if not p.exists()]
    if missing:
        print(f"benchmark meshes not found (set SCANTALK_SHARED): {missing}", file=sys.stderr)
        return 2
    threads_list = [1] if args.quick else [1, 2]
    meshes = ["FLAME_sample"] if args.quick else ["FLAME_sample", "thanos", "head_scan_47k"]
    repeats = 2
    import tempfile

    from scantalk.nn.diffusion_net import DiffusionNet

    _set_threads(max(threads_list))
    tmpdir = Path(tempfile.mkdtemp(prefix="scantalk-bench-"))
    prepared = {}
    for mesh in meshes:
        print(f"[{mesh}] operators ...", file=sys.stderr, flush=True)
        prepared[mesh] = _prepare_mesh(mesh, tmpdir / f"{mesh}.npz")
    v5k = prepared["FLAME_sample"]["vertices"]
    floor = DiffusionNet(64, 3).flops_per_item(v5k, prepared["FLAME_sample"]["nnz_grad"], 128) / 1e9
    peaks = {str(t): _sgemm_gflops(t) for t in threads_list}
    result: dict[str, Any] = {
        "cases": [],
        "floor_gflop_per_frame": floor,
        "dense_baseline_gflop_per_frame": floor + 4 * 2 * 2 * (v5k**2 - prepared["FLAME_sample"]["nnz_grad"]) * 32 / 1e9,
        "sgemm_gflops": peaks,
        "floor_ms_per_frame": {t: 1e3 * floor / g for t, g in peaks.items()},
        "audio_seconds": AUDIO_SECONDS,
        "fps": FPS,
        "cpu_count": os.cpu_count(),
        "note": "ours_s / baseline_s: inference with precomputed operators (operators_s, repair_s: one-time, "
                "2 threads); training: forward + backward, decoder activation checkpointing; runs with more than "
                "one thread use OMP_WAIT_POLICY=PASSIVE unless set",
        "load_average_start": os.getloadavg(),
    }
    for mesh in meshes:
        for threads in threads_list:
            info = prepared[mesh]
            row: dict[str, Any] = {"mesh": mesh, "threads": threads, "baseline_s": None, "baseline_peak_rss_mb": None,
                                   **{k: info[k] for k in ("input_vertices", "operators_s", "repair_s") if k in info}}
            spec = {"mesh": mesh, "threads": threads, "operators": str(tmpdir / f"{mesh}.npz")}
            print(f"[{mesh}, {threads} thread(s)] ours ...", file=sys.stderr, flush=True)
            row.update(_child({**spec, "kind": "ours", "repeats": repeats}))
            if mesh == "FLAME_sample":
                print(f"[{mesh}, {threads} thread(s)] dense baseline ...", file=sys.stderr, flush=True)
                b = _child({**spec, "kind": "baseline", "repeats": repeats})
                row.update({k: v for k, v in b.items() if k.startswith("baseline")})
                row["speedup"] = row["baseline_s"] / row["ours_s"]
            if mesh == "FLAME_sample":
                print(f"[{mesh}, {threads} thread(s)] default model (Whisper tiny.en) ...", file=sys.stderr, flush=True)
                d = _child({**spec, "kind": "default", "repeats": repeats})
                row.update({k: v for k, v in d.items() if k.startswith("default")})
            row["load_average"] = os.getloadavg()[0]
            if mesh != "head_scan_47k" and not args.quick:
                print(f"[{mesh}, {threads} thread(s)] training step ...", file=sys.stderr, flush=True)
                t = _child({**spec, "kind": "train", "repeats": 1})
                row.update({k: v for k, v in t.items() if k.startswith("train")})
            if mesh == "head_scan_47k":
                row["end_to_end_s"] = row.get("repair_s", 0.0) + row["operators_s"] + row["ours_s"]
            row.pop("wall_s", None)
            result["cases"].append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
            if args.json:  # partial results survive an interrupted run
                save_json(args.json, result)
    result["load_average_end"] = os.getloadavg()
    if args.json:
        save_json(args.json, result)
    _print_table(result)
    for f in tmpdir.iterdir():
        f.unlink()
    tmpdir.rmdir()
    return 0


def _fmt(x: Any, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def render(r: dict[str, Any]) -> str:
    """The README section (markdown table, floor, targets) of one saved run."""
    lines = ["| mesh | V | T | threads | ours s (CPU s) | RSS MB | dense baseline s (CPU s) | RSS MB | speed-up "
             "| decoder ms/frame | audio s | default model s (CPU s) | of it: Whisper s + decoder s | train step s "
             "| train RSS MB | load |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def with_cpu(c: dict[str, Any], key: str) -> str:
        cpu = c.get(key.replace("_s", "_cpu_s"))
        return _fmt(c.get(key)) + ("" if cpu is None else f" ({cpu:.2f})")

    for c in r["cases"]:
        split = ("-" if c.get("default_audio_s") is None
                 else f"{c['default_audio_s']:.2f} + {c['default_decoder_s']:.2f}")
        lines.append(
            f"| {c['mesh']} | {c['vertices']} | {c['frames']} | {c['threads']} | {with_cpu(c, 'ours_s')} | "
            f"{_fmt(c['ours_peak_rss_mb'], '.0f')} | {with_cpu(c, 'baseline_s')} | "
            f"{_fmt(c.get('baseline_peak_rss_mb'), '.0f')} | {_fmt(c.get('speedup'), '.1f')} | "
            f"{_fmt(c.get('decoder_ms_per_frame'), '.1f')} | {_fmt(c.get('audio_s'))} | {with_cpu(c, 'default_s')} | "
            f"{split} | {_fmt(c.get('train_step_s'))} | {_fmt(c.get('train_peak_rss_mb'), '.0f')} | "
            f"{_fmt(c.get('load_average'), '.1f')} |")
    rates = ", ".join(f"{r['sgemm_gflops'][k]:.0f} GFLOP/s with {k} thread(s) -> {v:.1f} ms per frame"
                      for k, v in r["floor_ms_per_frame"].items())
    lines.append("")
    lines.append(f"Decoder floor: {r['floor_gflop_per_frame']:.3f} GFLOP per frame (the dense baseline does "
                 f"{r['dense_baseline_gflop_per_frame']:.1f}); at the measured SGEMM rate ({rates}).")
    for c in r["cases"]:
        if "end_to_end_s" in c:
            lines.append(f"{c['mesh']} ({c['input_vertices']} -> {c['vertices']} v), {c['threads']} thread(s): repair "
                         f"{c.get('repair_s', 0):.1f} s + operators {c['operators_s']:.1f} s + inference "
                         f"{c['ours_s']:.1f} s = {c['end_to_end_s']:.1f} s, peak RSS {c['ours_peak_rss_mb']:.0f} MB.")
    five = [c for c in r["cases"] if c["mesh"] == "FLAME_sample" and c["threads"] == 1]
    if five:
        c = five[0]
        verdicts = []
        for label, value, limit in (("HuBERT-base-sized model <= 1.5 s", c["ours_s"], 1.5),
                                    ("default (Whisper tiny.en) model <= 0.6 s", c.get("default_s"), 0.6)):
            if value is not None:
                cpu = c.get("ours_cpu_s" if label.startswith("HuBERT") else "default_cpu_s")
                verdicts.append(f"{label}: {'met' if value <= limit else 'missed'} ({value:.2f} s wall"
                                + ("" if cpu is None else f", {cpu:.2f} s CPU") + ")")
        lines.append("")
        lines.append(f"Targets (5,023 vertices, {c['frames']} frames, 1 thread; wall time decides, CPU time shows "
                     "what a loaded machine took away): " + "; ".join(verdicts) + ".")
    end = r.get("load_average_end")
    lines.append(f"Load average {r['cases'][0].get('load_average', 0):.1f} at the start"
                 + (f", {end[0]:.1f} at the end" if end else "") + " (1 min; 2 cores).")
    return "\n".join(lines)


def _print_table(r: dict[str, Any]) -> None:
    print(render(r))


if __name__ == "__main__":
    sys.exit(main())
